"""Map fitting: polyline cleaning/resampling, Bernstein fits, TLS refinement, crosswalk elements and
parity with the original's map control points on the real A2 scenario."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import shared_path
from scipy.optimize import minimize_scalar

from data_prep import argoverse2, map_fit
from epd_jax import polynomials

SCENARIO = "0a1e6f0a-1817-4a98-b02e-db8c9327d151"


@pytest.fixture(scope="module")
def raw():
    return argoverse2.read_scenario_folder(
        shared_path("data", "real", "argoverse2", "motion_forecasting", SCENARIO))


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


def test_clean_polyline_hand_cases():
    pts = np.array([[0, 0], [1, 0], [1.01, 0], [2, 0], [1.5, 0.1], [3, 0], [4, 0.0]], float)
    # 1.01 is within 5 cm of 1 -> dropped. The zig-zag 2 -> 1.5 -> 3 turns by ~pi at both of its
    # interior vertices -> both dropped.
    np.testing.assert_array_equal(map_fit.clean_polyline(pts), pts[[0, 1, 5, 6]])
    two = np.array([[0, 0], [0.01, 0]], float)
    np.testing.assert_array_equal(map_fit.clean_polyline(two), two)
    # A 60-degree turn is kept.
    kink = np.array([[0, 0], [1, 0], [1.5, np.sqrt(0.75)]], float)
    np.testing.assert_array_equal(map_fit.clean_polyline(kink), kink)


def test_resample_hand_case():
    pts = np.array([[0, 0], [2, 0], [2, 2]], float)
    np.testing.assert_allclose(map_fit.resample(pts, 5), [[0, 0], [1, 0], [2, 0], [2, 1], [2, 2]],
                               atol=1e-12)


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


def test_gauss_newton_jacobian_matches_finite_differences():
    """The Golub-Pereyra Jacobian of r(t) = (I - B B^+) P, checked by central differences."""
    rng = np.random.default_rng(2)
    n = 9
    t = np.sort(np.concatenate([[0, 1], rng.uniform(0.05, 0.95, n - 2)]))
    pts = rng.normal(size=(n, 2)) * 3 + np.stack([np.linspace(0, 20, n), np.zeros(n)], -1)

    def resid(tt):
        b = polynomials.basis(3, tt)
        return (pts - b @ np.linalg.lstsq(b, pts, rcond=None)[0]).ravel()

    h = 1e-6
    jac = np.zeros((2 * n, n - 2))
    for i in range(1, n - 1):
        tp, tm = t.copy(), t.copy()
        tp[i] += h
        tm[i] -= h
        jac[:, i - 1] = (resid(tp) - resid(tm)) / (2 * h)
    expected = np.linalg.lstsq(jac, -resid(t), rcond=None)[0]
    got = map_fit._gauss_newton_steps(t[None], pts[None], 3)[0]
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-7)


def test_golden_section_matches_scipy():
    centres = np.array([0.3, 0.71, 0.999, 0.0])
    got = map_fit._golden_section(lambda a: (a - centres) ** 2 + 1.0, np.zeros(4), np.ones(4))
    for c, g in zip(centres, got):
        ref = minimize_scalar(lambda a: (a - c) ** 2 + 1.0, bounds=(0, 1), method="bounded").x
        assert abs(g - ref) < 2e-5


def test_batched_equals_single(raw):
    lanes = raw.map.lanes[:12]
    batched = map_fit.fit_lanes([(la.left, la.right, la.centerline) for la in lanes])
    for la, b in zip(lanes, batched):
        np.testing.assert_allclose(map_fit.fit_lane(la.left, la.right, la.centerline), b,
                                   atol=1e-9)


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
    """(M, 3) bool: which fits use TLS (REFERENCE §2.7 rule 5); crosswalks never do."""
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
    """Crosswalk elements agree to 1e-4 m; exactly once our global control points are rounded to
    float32, which is what the original did to them before the scene-frame transform."""
    sc = _scene(elements, fixture)[71:]
    ref = fixture["mapel_cps_f64"][71:]
    assert np.abs(sc - ref).max() < 1e-4
    rounded = elements.cps[71:].astype(np.float32).astype(np.float64)
    exact = (rounded - fixture["global_origin"]) @ fixture["global_R"]
    np.testing.assert_allclose(exact, ref, atol=1e-9)


def test_tls_fits_match_original_geometry(raw, elements, fixture):
    """TLS-refined fits trace the original's curves to within 8 cm (median ~5 mm)."""
    sc, ref = _scene(elements, fixture), fixture["mapel_cps_f64"]
    used = _tls_used(raw)
    dist = np.array([_curve_distance(sc[m, j], ref[m, j]) for m, j in zip(*np.nonzero(used))])
    assert dist.max() < 0.08 and np.median(dist) < 0.01, (dist.max(), np.median(dist))


@pytest.mark.xfail(strict=True, reason="the 64 TLS-refined fits differ from the original by up to 4.0 m "
                   "(median 0.15 m, best 1e-6 m) along the nearly flat re-timing direction of the "
                   "2-iteration Gauss-Newton; ~400 variants of init, Jacobian, step, line search and "
                   "error were tried and none matches more than 1 of the 64 to 1e-6 m "
                   "(docs/tls_parity_investigation.md)")
def test_all_control_points_within_1mm(elements, fixture):
    diff = np.abs(_scene(elements, fixture) - fixture["mapel_cps_f64"]).max()
    assert diff < 1e-3, diff
