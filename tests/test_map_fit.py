"""Map fitting: polyline cleaning/resampling, Bernstein fits, TLS refinement, crosswalk elements and
parity with the original's map control points on the real A2 scenario."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from conftest import shared_path

from data_prep import map_fit
from data_prep.raw import RawDataError
from data_prep.readers import argoverse2
from epd_jax import polynomials

SCENARIO = "0a1e6f0a-1817-4a98-b02e-db8c9327d151"


@pytest.fixture(scope="module")
def raw():
    return argoverse2.read_scenario_folder(
        shared_path("data", "real", "argoverse2", "motion_forecasting", SCENARIO)
    )


@pytest.fixture(scope="module")
def fixture():
    return np.load(shared_path("data", "parity", "prep_a2_0a1e6f0a.npz"))


@pytest.fixture(scope="module")
def elements(raw):
    return map_fit.fit_map(raw.map)


def _point_to_polyline(p, line):
    """(P, 2) points -> (P,) distances to the polyline (K, 2) (exact point-segment distances)."""
    a, b = line[:-1], line[1:]
    ab = b - a
    w = np.clip(np.einsum("pkc,kc->pk", p[:, None] - a[None], ab) / np.sum(ab * ab, -1), 0, 1)
    foot = a[None] + w[..., None] * ab[None]
    return np.sqrt(np.min(np.sum((p[:, None] - foot) ** 2, -1), axis=1))


def _curve_distance(a, b, num=101, dense=1001):
    """Symmetric Hausdorff distance between two cubic curves: samples of one against a dense
    polyline of the other (chord error of the dense polyline ~1e-5 m for map-sized curves)."""
    grid, fine = np.linspace(0, 1, num), np.linspace(0, 1, dense)
    pa, pb = polynomials.basis(3, grid) @ a, polynomials.basis(3, grid) @ b
    la, lb = polynomials.basis(3, fine) @ a, polynomials.basis(3, fine) @ b
    return max(_point_to_polyline(pa, lb).max(), _point_to_polyline(pb, la).max())


def _orthogonal_sq_error(cps, pts, num=20001):
    curve = polynomials.basis(3, np.linspace(0, 1, num)) @ cps
    return float(np.sum(np.min(np.sum((pts[:, None] - curve[None]) ** 2, -1), axis=1)))


# ------------------------------------------------------------------------------------------
# Building blocks
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("deriv", [0, 1])
def test_bernstein_matches_core(deriv):
    t = np.random.default_rng(0).uniform(0, 1, size=(3, 7))
    got = map_fit.bernstein(t, 3, deriv)
    for i in range(3):
        np.testing.assert_allclose(got[i], polynomials.basis(3, t[i], deriv=deriv), atol=1e-13)


def test_clean_polyline_duplicates_by_raw_predecessor():
    # A run 3 cm apart keeps only its first point: 1.06 is 6 cm from the kept 1.00 but only 3 cm
    # from its raw predecessor 1.03 (a last-kept-point rule would keep it).
    run = np.array([[0, 0], [1, 0], [1.03, 0], [1.06, 0], [1.09, 0], [2, 0], [3, 0]], float)
    np.testing.assert_array_equal(map_fit.clean_polyline(run), run[[0, 1, 5, 6]])
    # The last point is not exempt: within 5 cm of its predecessor, it goes too.
    tail = np.array([[0, 0], [1, 0], [2, 0], [2.04, 0]], float)
    np.testing.assert_array_equal(map_fit.clean_polyline(tail), tail[[0, 1, 2]])
    # 0.05 m exactly is not "more than 0.05 m".
    edge = np.array([[0, 0], [1, 0], [1.0, 0.05], [2, 0]], float)
    assert len(map_fit.clean_polyline(edge)) == 3
    # Exactly two points are never cleaned.
    two = np.array([[0, 0], [0.01, 0]], float)
    np.testing.assert_array_equal(map_fit.clean_polyline(two), two)


def _turn(heading_deg, start=(1.0, 0.0)):
    h = np.deg2rad(heading_deg)
    return [start[0] + np.cos(h), start[1] + np.sin(h)]


def test_clean_polyline_signed_turn():
    # At (1, 0) the heading turns from 0 to -120 degrees: a right turn, kept however sharp.
    right = np.array([[0, 0], [1, 0], _turn(-120)], float)
    np.testing.assert_array_equal(map_fit.clean_polyline(right), right)
    # A 100-degree left turn: the vertex is dropped.
    left = np.array([[0, 0], [1, 0], _turn(100)], float)
    np.testing.assert_array_equal(map_fit.clean_polyline(left), left[[0, 2]])
    # 89 degrees left is kept (the threshold is pi / 2).
    mild = np.array([[0, 0], [1, 0], _turn(89)], float)
    np.testing.assert_array_equal(map_fit.clean_polyline(mild), mild)
    # Headings are unwrapped before differencing: 170 -> -170 degrees is a 20-degree left turn.
    wrap = np.array([[0, 0], _turn(170, (0, 0)), _turn(-170, _turn(170, (0, 0)))], float)
    np.testing.assert_array_equal(map_fit.clean_polyline(wrap), wrap)


def test_clean_polyline_backward_rule_keeps_ends():
    # The last segment doubles back (a 153-degree left turn at (2, 0)): the interior vertex goes,
    # the first and the last point stay, although the last one is "behind".
    back = np.array([[0, 0], [1, 0], [2, 0], [1, 0.5]], float)
    np.testing.assert_array_equal(map_fit.clean_polyline(back), back[[0, 1, 3]])
    # Duplicates are removed first, then the turn rule runs on what is left: (1, 0.03) is a
    # duplicate, so the turn at (1, 0) is measured towards (2, 0) (straight) and kept.
    both = np.array([[0, 0], [1, 0], [1, 0.03], [2, 0]], float)
    np.testing.assert_array_equal(map_fit.clean_polyline(both), both[[0, 1, 3]])


def test_clean_polyline_single_point_left_keeps_raw_ends():
    """Our definition of the case where the original raises: keep the raw first and last points."""
    tiny = np.array([[5, 5], [5.03, 5], [5.06, 5], [5.09, 5]], float)
    np.testing.assert_array_equal(map_fit.clean_polyline(tiny), tiny[[0, -1]])
    plain = map_fit.fit_line(tiny)  # the 9 cm segment, uniformly timed
    np.testing.assert_allclose(
        plain, np.stack([np.linspace(5, 5.09, 4), np.full(4, 5.0)], -1), atol=1e-6
    )
    tls = map_fit.fit_line(tiny, tls=True)  # the same segment, possibly re-timed along itself
    np.testing.assert_allclose(tls[:, 1], 5.0, atol=1e-9)
    np.testing.assert_allclose(tls[[0, -1], 0], [5.0, 5.09], atol=1e-6)


def test_resample_hand_case():
    pts = np.array([[0, 0], [2, 0], [2, 2]], float)
    np.testing.assert_allclose(
        map_fit.resample(pts, 5), [[0, 0], [1, 0], [2, 0], [2, 1], [2, 2]], atol=1e-12
    )


def test_straight_uniform_cubic_recovered_exactly():
    cps = np.array([[0.0, 0.0], [1.0, 2.0], [2.0, 4.0], [3.0, 6.0]]) * 3.0 + [100.0, -50.0]
    pts = polynomials.basis(3, np.linspace(0, 1, 37)) @ cps  # uniform speed: tau = arc length
    # The 1e-8 ridge biases ~100 m coordinates by < 1e-6 m.
    np.testing.assert_allclose(map_fit.fit_line(pts), cps, atol=1e-6)
    # TLS keeps the line but may re-time it along itself (the orthogonal error ignores that).
    tls = map_fit.fit_line(pts, tls=True)
    assert _curve_distance(tls, cps) < 1e-5
    np.testing.assert_allclose(tls[[0, -1]], cps[[0, -1]], atol=1e-5)


def test_synthetic_cubic_recovered():
    """A curved cubic sampled densely: the TLS fit reproduces the curve (geometry and ends)."""
    cps = np.array([[0.0, 0.0], [10.0, 0.0], [18.0, 6.0], [20.0, 15.0]]) + [300.0, 1200.0]
    pts = polynomials.basis(3, np.linspace(0, 1, 400)) @ cps
    fit = map_fit.fit_line(pts, tls=True)
    assert _curve_distance(fit, cps) < 5e-3
    np.testing.assert_allclose(fit[[0, -1]], cps[[0, -1]], atol=5e-3)
    # The plain uniform-parameter fit of arc-length samples is visibly worse.
    assert _curve_distance(map_fit.fit_line(pts), cps) > 2 * _curve_distance(fit, cps)


def test_tls_lowers_orthogonal_error():
    """On a quarter circle (15 vertices), TLS beats uniform least squares by far."""
    ang = np.linspace(0, np.pi / 2, 15) ** 1.5 / np.sqrt(np.pi / 2)
    arc = 25.0 * np.stack([np.cos(ang), np.sin(ang)], -1) + [500.0, 800.0]
    pts = map_fit.resample(arc, map_fit.NUM_SAMPLES)
    ls = map_fit.fit_line(arc)
    tls = map_fit.fit_line(arc, tls=True)
    e_ls, e_tls = _orthogonal_sq_error(ls, pts), _orthogonal_sq_error(tls, pts)
    assert e_tls < 0.05 * e_ls, (e_ls, e_tls)


def _fd_blocks(t, pts, h=1e-6):
    """Central differences, per interior tau_i, of (a) the residual r(tau) = X - B lstsq(B, X) and
    (b) the first Golub-Pereyra term P_perp B'(tau_i) C with P_perp and C frozen at tau.

    Returns (2, N, N - 2) arrays: fd_r[d] = dr_d / dtau (the exact Jacobian, block d) and
    fd_t1[d] = d(P_perp B C_d) / dtau with P_perp, C fixed."""
    n = len(t)
    b0 = polynomials.basis(3, t)
    c0 = np.linalg.lstsq(b0, pts, rcond=None)[0]
    perp0 = np.eye(n) - b0 @ np.linalg.pinv(b0)

    def resid(tt):
        b = polynomials.basis(3, tt)
        return pts - b @ np.linalg.lstsq(b, pts, rcond=None)[0]

    fd_r, fd_t1 = np.zeros((2, n, n - 2)), np.zeros((2, n, n - 2))
    for i in range(1, n - 1):
        tp, tm = t.copy(), t.copy()
        tp[i] += h
        tm[i] -= h
        dr = (resid(tp) - resid(tm)) / (2 * h)
        dt1 = perp0 @ (polynomials.basis(3, tp) - polynomials.basis(3, tm)) @ c0 / (2 * h)
        fd_r[:, :, i - 1], fd_t1[:, :, i - 1] = dr.T, dt1.T
    return fd_r, fd_t1


def _jacobian_case():
    rng = np.random.default_rng(2)
    n = 12
    t = np.sort(np.concatenate([[0, 1], rng.uniform(0.05, 0.95, n - 2)]))
    pts = rng.normal(size=(n, 2)) * 3 + np.stack([np.linspace(0, 20, n), np.linspace(0, 8, n)], -1)
    return t, pts


def test_system_matrix_is_the_originals_rule_by_finite_differences():
    """G = -dr_x/dtau in the x block; in the y block the first Golub-Pereyra term of y plus the
    SECOND term of x (x residual in both blocks): -dr_x/dtau - T1_x + T1_y, all by differences."""
    t, pts = _jacobian_case()
    fd_r, fd_t1 = _fd_blocks(t, pts)
    expected = np.concatenate([-fd_r[0], fd_t1[1] + (-fd_r[0] - fd_t1[0])])
    g, rhs, resid, err = map_fit.tls_system(t[None], pts[None])
    np.testing.assert_allclose(g[0], expected, rtol=1e-5, atol=1e-6)
    r = pts - polynomials.basis(3, t) @ np.linalg.lstsq(polynomials.basis(3, t), pts, rcond=None)[0]
    np.testing.assert_allclose(rhs[0], np.concatenate([r[:, 0], r[:, 1]]), atol=1e-12)
    np.testing.assert_allclose(resid[0], r, atol=1e-12)
    assert abs(err[0] - np.sum(r * r)) < 1e-10


def test_exact_derivative_gives_a_different_step():
    """The exact Gauss-Newton step (Jacobian of r in both blocks) is not the original's step: the
    deviation is real, so it cannot silently disappear. Shown on a hand case and on the fixture."""
    t, pts = _jacobian_case()
    fd_r, _ = _fd_blocks(t, pts)
    b = polynomials.basis(3, t)
    r = pts - b @ np.linalg.lstsq(b, pts, rcond=None)[0]
    # Gauss-Newton on r: J s = -r with J the exact (finite-difference) Jacobian of both blocks.
    exact = np.linalg.lstsq(np.concatenate([fd_r[0], fd_r[1]]), -r.T.ravel(), rcond=None)[0]
    g, rhs, _, _ = map_fit.tls_system(t[None], pts[None])
    ours = np.linalg.pinv(g[0]) @ rhs[0]
    assert np.abs(ours - exact).max() > 0.05 * np.abs(exact).max(), (ours, exact)
    # On the original's own system matrices (fixture): the exact rule does not reproduce them.
    fx = np.load(shared_path("data", "parity", "tls_a2_0a1e6f0a.npz"))
    tin, x = fx["p00_it0_t_in"], fx["p00_resampled"]
    fd_r, _ = _fd_blocks(tin, x, h=1e-7)
    assert np.abs(-np.concatenate([fd_r[0], fd_r[1]]) - fx["p00_it0_G"]).max() > 1e-3


def test_batched_equals_single(raw):
    lanes = raw.map.lanes[:12]
    batched = map_fit.fit_lanes([(la.left, la.right, la.centerline) for la in lanes])
    for la, b in zip(lanes, batched):
        np.testing.assert_allclose(map_fit.fit_lane(la.left, la.right, la.centerline), b, atol=1e-9)


def test_crosswalk_elements_hand_case():
    # Walking direction +y; edge1 at x = +2 is on the right, edge2 at x = -2 on the left.
    e1 = np.array([[2.0, 0.0], [2.0, 10.0]])
    e2 = np.array([[-2.0, 0.0], [-2.0, 10.0]])
    d1, d2 = map_fit.fit_crosswalk(e1, e2)
    ys = np.linspace(0, 10, 4)
    np.testing.assert_allclose(d1[0], np.stack([-2 * np.ones(4), ys], -1), atol=1e-7)  # left
    np.testing.assert_allclose(d1[1], np.stack([2 * np.ones(4), ys], -1), atol=1e-7)
    np.testing.assert_allclose(d1[2], np.stack([np.zeros(4), ys], -1), atol=1e-7)
    np.testing.assert_allclose(d2[0], d1[1][::-1], atol=0)  # reversed: left/right swap
    np.testing.assert_allclose(d2[1], d1[0][::-1], atol=0)
    np.testing.assert_allclose(d2[2], d1[2][::-1], atol=0)


def test_cache_reuses_fits(raw, elements):
    cache = map_fit.LaneFitCache()
    first = map_fit.fit_map(raw.map, cache)
    assert len(cache) == 71 and cache.hits == 0
    second = map_fit.fit_map(raw.map, cache)
    assert cache.hits == 71
    np.testing.assert_array_equal(first.cps, elements.cps)
    np.testing.assert_array_equal(second.cps, elements.cps)


# ------------------------------------------------------------------------------------------
# Parity with the original preprocessing
# ------------------------------------------------------------------------------------------


def _tls_used(raw):
    """(M, 3) bool: which fits use TLS (reference-notes §2.7 rule 5); crosswalks never do."""
    out = np.zeros((83, 3), bool)
    for i, lane in enumerate(raw.map.lanes):
        tl, tr = len(lane.left) > 6, len(lane.right) > 6
        out[i] = [tl, tr, tl or tr]
    return out


def _scene(elements, fixture):
    return (elements.cps - fixture["global_origin"]) @ fixture["global_R"]


def test_element_attributes_match_original(elements, fixture):
    assert elements.num_elements == 83 == 71 + 2 * 6
    np.testing.assert_array_equal(elements.ids, fixture["mapel_ids"])
    np.testing.assert_array_equal(elements.type, fixture["mapel_type"])
    np.testing.assert_array_equal(elements.boundary_type, fixture["mapel_boundary_type"])
    np.testing.assert_array_equal(elements.is_intersection, fixture["mapel_is_intersection"])


def test_untls_fits_match_original(raw, elements, fixture):
    """Cleaning, resampling, uniform least squares and av2 centrelines: every lane fit without
    TLS refinement equals the original's mapel_cps (f64) to 1e-9 m."""
    plain = ~_tls_used(raw)
    plain[71:] = False
    assert plain.sum() >= 100  # most boundaries are short
    diff = np.abs(_scene(elements, fixture) - fixture["mapel_cps_f64"]).max(axis=(-2, -1))
    assert diff[plain].max() < 1e-9, diff[plain].max()


def test_crosswalk_fits_match_original(elements, fixture):
    """Crosswalk elements are rounded to float32 in the global frame, as the original's array did:
    then they equal the original's to 1e-9 m (without the rounding they would differ by ~6e-5 m)."""
    np.testing.assert_array_equal(
        elements.cps[71:], elements.cps[71:].astype(np.float32).astype(np.float64)
    )
    np.testing.assert_allclose(
        _scene(elements, fixture)[71:], fixture["mapel_cps_f64"][71:], atol=1e-9
    )


def test_all_control_points_within_1mm(raw, elements, fixture):
    """All 83 map elements of the real scenario against the original's preprocessing: the TLS-refined
    polylines within 1e-4 m (the line search's flat minimum; two runs of the original on different
    machines differ by 7e-6 m), every other polyline within 1e-9 m."""
    diff = np.abs(_scene(elements, fixture) - fixture["mapel_cps_f64"]).max(axis=(-2, -1))
    used = _tls_used(raw)
    assert used.sum() == 64
    assert diff[used].max() < 1e-4, diff[used].max()
    assert diff[~used].max() < 1e-9, diff[~used].max()


# ------------------------------------------------------------------------------------------
# Every intermediate of the original's TLS refinement (tls_a2_0a1e6f0a.npz)
# ------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tls_trace():
    return np.load(shared_path("data", "parity", "tls_a2_0a1e6f0a.npz"))


@pytest.fixture(scope="module")
def tls_run(tls_trace):
    return map_fit.tls_refine(tls_trace["all_resampled"], tls_trace["all_cps_init"], trace=True)


def _rows(tr):
    return range(int(tr["n_polylines"]))


def _iters(tr, p):
    return [
        {k[len(f"p{p:02d}_it{j}_") :]: tr[k] for k in tr.files if k.startswith(f"p{p:02d}_it{j}_")}
        for j in range(int(tr[f"p{p:02d}_n_iter"]))
    ]


def test_tls_trace_rows_are_our_tls_rows(raw, tls_trace):
    used = _tls_used(raw)
    np.testing.assert_array_equal(np.argwhere(used), tls_trace["index"])


def test_tls_cleaning_resampling_and_initial_fit(tls_trace):
    for p in _rows(tls_trace):
        raw, part = tls_trace[f"p{p:02d}_raw"], tls_trace["index"][p, 1]
        clean = raw if part == 2 else map_fit.clean_polyline(raw)  # centrelines are not cleaned
        np.testing.assert_array_equal(clean, tls_trace[f"p{p:02d}_clean"], err_msg=f"row {p}")
        res = map_fit.resample(clean, map_fit.NUM_SAMPLES)
        np.testing.assert_allclose(res, tls_trace[f"p{p:02d}_resampled"], atol=1e-9, rtol=0)
        init = map_fit.fit_line(clean, clean=False)
        np.testing.assert_allclose(init, tls_trace[f"p{p:02d}_cps_init"], atol=1e-9, rtol=0)


def test_tls_start_parameters_exact(tls_trace):
    grid_idx, t_search, t = map_fit.tls_start(tls_trace["all_resampled"], tls_trace["all_cps_init"])
    for p in _rows(tls_trace):
        np.testing.assert_array_equal(grid_idx[p], tls_trace[f"p{p:02d}_grid_idx"])
        np.testing.assert_array_equal(t_search[p], tls_trace[f"p{p:02d}_t_search"])
    np.testing.assert_array_equal(t, tls_trace["all_t_start"])


def test_tls_iteration_pieces_on_the_originals_inputs(tls_trace):
    """Fed the original's tau at the start of each iteration: residual, system matrix and raw step
    to 1e-9, the step limit and its flag exactly, the limited step to rounding."""
    worst = dict(G=0.0, step_raw=0.0, resid=0.0)
    for p in _rows(tls_trace):
        x = tls_trace["all_resampled"][p]
        for j, it in enumerate(_iters(tls_trace, p)):
            g, rhs, resid, err = map_fit.tls_system(it["t_in"][None], x[None])
            step_raw = np.linalg.pinv(g[0]) @ rhs[0]
            worst["G"] = max(worst["G"], np.abs(g[0] - it["G"]).max())
            worst["resid"] = max(worst["resid"], np.abs(resid[0] - it["resid"]).max())
            worst["step_raw"] = max(
                worst["step_raw"], np.abs(step_raw - it["step_raw"][1:-1]).max()
            )
            assert abs(err[0] - it["err_in"]) <= 1e-9 * it["err_in"], (p, j)
            step, limit, limited = map_fit.limit_step(it["t_in"][None], it["step_raw"][None, 1:-1])
            assert bool(limited[0]) == bool(it["limited"]), (p, j)
            if np.isfinite(it["limit"]):
                assert abs(limit[0] - it["limit"]) <= 1e-12 * abs(it["limit"]), (p, j)
            else:
                assert limit[0] == it["limit"] or (np.isnan(limit[0]) and np.isnan(it["limit"]))
            np.testing.assert_allclose(step[0], it["step"][1:-1], rtol=1e-14, atol=1e-16)
    assert max(worst.values()) < 1e-9, worst


def test_tls_refinement_reproduces_the_original(tls_trace, tls_run):
    """Our own run from the same data: iteration counts, stopping flags, line-search flags exactly;
    tau after each iteration within 1e-6; the searched alpha within xtol; final control points
    within 1e-4 m (rows without a line search within 1e-9 m)."""
    n_searches = 0
    for p in _rows(tls_trace):
        ref_iters, ours = _iters(tls_trace, p), tls_run.trace["iters"][p]
        assert len(ours) == len(ref_iters) == tls_run.n_iter[p], p
        assert bool(tls_run.converged[p]) == bool(tls_trace[f"p{p:02d}_converged"]), p
        searched = False
        for j, (ref, it) in enumerate(zip(ref_iters, ours)):
            assert bool(it["line_search"]) == bool(ref["line_search"]), (p, j)
            np.testing.assert_allclose(it["t_out"], ref["t_out"], atol=1e-6, rtol=0)
            if ref["line_search"]:
                searched = True
                n_searches += 1
                # Within Brent's xtol (the searched function is flat to last-bit rounding there).
                assert abs(it["ls_alpha"] - ref["ls_alpha"]) < map_fit.TLS_LS_XTOL, (p, j)
                # The first evaluations of Brent's method are at the same alphas.
                k = min(5, len(ref["ls_trace"]))
                np.testing.assert_allclose(it["ls_trace"][:k, 0], ref["ls_trace"][:k, 0], atol=1e-6)
        np.testing.assert_allclose(tls_run.t[p], tls_trace[f"p{p:02d}_t_final"], atol=1e-6, rtol=0)
        tol = 1e-4 if searched else 1e-9
        np.testing.assert_allclose(
            tls_run.cps[p], tls_trace[f"p{p:02d}_cps_final"], atol=tol, rtol=0, err_msg=f"row {p}"
        )
    assert n_searches == 50  # the fixture's count: the search is exercised, not bypassed


def test_tls_depends_on_frame_orientation_not_origin(tls_trace):
    """The deviation makes the refinement orientation-dependent (reference-notes §2.7 4): a rotation of
    the data by 0.7 rad moves control points by far more than a translation does."""
    x, c0 = tls_trace["all_resampled"][:8], tls_trace["all_cps_init"][:8]
    base = map_fit.tls_refine(x, c0).cps
    shift = np.array([123.0, -45.0])
    moved = map_fit.tls_refine(x + shift, c0 + shift).cps - shift
    assert np.abs(moved - base).max() < 1e-3
    ang = 0.7
    rot = np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]])
    turned = map_fit.tls_refine(x @ rot.T, c0 @ rot.T).cps @ rot
    assert np.abs(turned - base).max() > 0.1


# ------------------------------------------------------------------------------------------
# Degenerate inputs
# ------------------------------------------------------------------------------------------


def test_tls_all_points_on_one_grid_sample_keeps_uniform_fit():
    """Every point nearest to one sample of the initial curve: the interior tau are all 0, B(tau) has
    rank 2 and the original breaks down; we keep the uniform fit and say so (refined False)."""
    pts = np.stack([np.linspace(0, 10, 12), np.zeros(12)], -1)
    far = np.array(
        [[-100.0, 0.0], [-100.0, 1e-3], [-100.0, 2e-3], [-100.0, 3e-3]]
    )  # curve far left
    res = map_fit.tls_refine(pts[None], far[None])
    assert not res.refined[0] and res.n_iter[0] == 0
    np.testing.assert_array_equal(res.cps[0], far)
    np.testing.assert_array_equal(res.t[0], np.linspace(0, 1, 12))
    # Through fit_line: a zero-length polyline (2 identical points) gives 12 identical samples.
    same = np.array([[3.0, 4.0], [3.0, 4.0]])
    fit = map_fit.fit_line(same, tls=True)
    np.testing.assert_allclose(fit, np.tile([3.0, 4.0], (4, 1)), atol=1e-6)


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_coordinates_name_element_and_scenario(raw, bad):
    lanes = [dataclasses.replace(la) for la in raw.map.lanes]
    left = lanes[3].left.copy()
    left[2, 0] = bad
    lanes[3] = dataclasses.replace(lanes[3], left=left)
    broken = dataclasses.replace(raw.map, lanes=lanes)
    with pytest.raises(
        RawDataError, match=f"{SCENARIO}: lane {lanes[3].id} left boundary: non-finite coordinates"
    ):
        map_fit.fit_map(broken, where=SCENARIO)
    with pytest.raises(RawDataError, match=f"{SCENARIO}: lane {lanes[3].id} left boundary"):
        map_fit.fit_map(broken, map_fit.LaneFitCache(), where=SCENARIO)
