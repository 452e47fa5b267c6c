"""WOSAC feature and estimator maths against hand cases and independent numpy computations."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from epd_jax.metrics import config as mcfg
from epd_jax.metrics import displacement, estimators, features
from epd_jax.metrics.types import a2_road_edges

# --- estimators ---------------------------------------------------------------------------------


def test_histogram_edges_match_reference_float32_values():
    acc = mcfg.CONFIG_2024.hist("linear_acceleration").edges()
    np.testing.assert_allclose(
        acc[[0, 1, 2, 6, 11]], [-12, -9.818182, -7.6363635, 1.09091, 12], rtol=0, atol=2e-6
    )
    ang = mcfg.CONFIG_2024.hist("angular_speed").edges()
    np.testing.assert_allclose(
        ang[[1, 5, 6, 10]], [-0.5138182, -0.05709088, 0.05709094, 0.51381826], rtol=0, atol=1e-7
    )
    assert acc.dtype == np.float32 and acc[-1] == np.float32(12.0)


def _np_hist_ll(sim, log, spec, alpha):
    """Independent numpy histogram estimator: np.histogram counts + explicit NaN/clip rules."""
    edges = spec.edges().astype(np.float64)
    k = spec.bins
    out = np.zeros(log.shape)
    for m in range(sim.shape[1]):
        v = sim[:, m].reshape(-1).astype(np.float64)
        nan = np.isnan(v)
        counts, _ = np.histogram(np.clip(v[~nan], edges[0], edges[-1]), bins=edges)
        counts[-1] += nan.sum()
        p = (counts + alpha) / (v.size + k * alpha)
        for j, x in enumerate(log[m]):
            if np.isnan(x):
                b = k - 1
            else:
                b = min(
                    np.searchsorted(edges, np.clip(x, edges[0], edges[-1]), side="right") - 1, k - 1
                )
            out[m, j] = np.log(p[b])
    return out


def test_histogram_log_likelihood_matches_numpy():
    rng = np.random.default_rng(0)
    spec = mcfg.CONFIG_2024.hist("linear_speed")
    sim = rng.uniform(-3, 30, size=(6, 3, 20)).astype(np.float32)
    sim[:, :, -1] = np.nan  # NaN pads fall in the top bin
    sim[0, 0, :3] = [0.0, 2.5, 25.0]  # exactly on edges
    log = rng.uniform(-3, 30, size=(3, 20)).astype(np.float32)
    log[1, 4] = np.nan
    log[2, 5] = 25.0
    got = jax.jit(lambda s, l: estimators.histogram_log_likelihood(s, l, spec, 0.1))(sim, log)
    np.testing.assert_allclose(np.asarray(got), _np_hist_ll(sim, log, spec, 0.1), rtol=1e-5)


def test_bernoulli_log_likelihood_and_masked_mean():
    sim = np.array([[1, 0], [1, 0], [0, 0], [1, 1]], bool)
    log = np.array([True, False])
    got = np.asarray(estimators.bernoulli_log_likelihood(jnp.asarray(sim), jnp.asarray(log), 0.001))
    np.testing.assert_allclose(got, np.log([(3 + 0.001) / 4.002, (3 + 0.001) / 4.002]), rtol=1e-6)
    assert np.isnan(float(estimators.masked_mean(jnp.ones(3), jnp.zeros(3, bool))))


# --- kinematics ---------------------------------------------------------------------------------


def test_kinematics_central_differences_and_masks():
    rng = np.random.default_rng(1)
    t = 20
    xyzh = np.cumsum(rng.normal(size=(2, t, 4)), axis=1).astype(np.float32)
    xyzh[..., 3] = rng.uniform(-np.pi, np.pi, size=(2, t))
    v, a, w, al = (np.asarray(x) for x in features.kinematics(jnp.asarray(xyzh), 0.1))
    p = xyzh.astype(np.float64)
    d = (p[:, 2:, :3] - p[:, :-2, :3]) / 2
    v_ref = np.linalg.norm(d, axis=-1) / 0.1
    np.testing.assert_allclose(v[:, 1:-1], v_ref, rtol=1e-4)
    assert np.all(np.isnan(v[:, [0, -1]])) and np.all(np.isnan(a[:, [0, 1, -2, -1]]))
    np.testing.assert_allclose(
        a[:, 2:-2], (v_ref[:, 2:] - v_ref[:, :-2]) / 2 / 0.1, rtol=1e-3, atol=1e-2
    )
    wrap = lambda x: (x + np.pi) % (2 * np.pi) - np.pi
    ws = wrap(p[:, 2:, 3] - p[:, :-2, 3]) / 2
    np.testing.assert_allclose(w[:, 1:-1], ws / 0.1, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(
        al[:, 2:-2], wrap(ws[:, 2:] - ws[:, :-2]) / 2 / 0.01, rtol=1e-3, atol=1e-2
    )
    valid = np.ones((1, 10), bool)
    valid[0, 5] = False
    s, acc = (np.asarray(x) for x in features.kinematic_masks(jnp.asarray(valid)))
    np.testing.assert_array_equal(s[0], [0, 1, 1, 1, 0, 1, 0, 1, 1, 0])
    np.testing.assert_array_equal(acc[0], [0, 0, 1, 0, 1, 0, 1, 0, 0, 0])  # V[j-2] & V[j] & V[j+2]


# --- boxes: distance, collision, TTC -------------------------------------------------------------


def _np_rect_sd(ca, cb):
    """Generic convex-polygon signed distance: SAT penetration or min point-segment distance."""

    def axes(c):
        e = np.roll(c, -1, 0) - c
        n = np.stack([-e[:, 1], e[:, 0]], 1)
        return n / np.linalg.norm(n, axis=1, keepdims=True)

    pen = np.inf
    for n in np.concatenate([axes(ca), axes(cb)]):
        pa, pb = ca @ n, cb @ n
        pen = min(pen, min(pa.max() - pb.min(), pb.max() - pa.min()))
    if pen >= 0:
        return -pen

    def psd(p, a, b):
        t = np.clip(np.dot(p - a, b - a) / np.dot(b - a, b - a), 0, 1)
        return np.linalg.norm(p - a - t * (b - a))

    return (
        min(psd(p, c[k], c[(k + 1) % 4]) for p, c in ((p, cb) for p in ca) for k in range(4))
        if False
        else min(
            min(psd(p, cb[k], cb[(k + 1) % 4]) for p in ca for k in range(4)),
            min(psd(p, ca[k], ca[(k + 1) % 4]) for p in cb for k in range(4)),
        )
    )


def test_rect_signed_distance_matches_generic_polygon_method():
    rng = np.random.default_rng(2)
    n = 300
    xy_a, xy_b = rng.uniform(-4, 4, (n, 2)), rng.uniform(-4, 4, (n, 2))
    ha, hb = rng.uniform(-4, 4, n), rng.uniform(-4, 4, n)
    half_a, half_b = rng.uniform(0.3, 2.5, (n, 2)), rng.uniform(0.3, 2.5, (n, 2))
    got = np.asarray(
        jax.jit(features.rect_signed_distance)(
            *(jnp.asarray(x, jnp.float32) for x in (xy_a, ha, half_a, xy_b, hb, half_b))
        )
    )
    ca = np.asarray(
        features.box_corners(
            jnp.asarray(xy_a),
            jnp.asarray(ha),
            jnp.asarray(2 * half_a[:, 0]),
            jnp.asarray(2 * half_a[:, 1]),
        ),
        np.float64,
    )
    cb = np.asarray(
        features.box_corners(
            jnp.asarray(xy_b),
            jnp.asarray(hb),
            jnp.asarray(2 * half_b[:, 0]),
            jnp.asarray(2 * half_b[:, 1]),
        ),
        np.float64,
    )
    ref = np.array([_np_rect_sd(ca[i], cb[i]) for i in range(n)])
    assert (ref < 0).sum() > 30 and (ref > 0).sum() > 30  # both regimes exercised
    np.testing.assert_allclose(got, ref, atol=2e-5)


def test_known_collision_distance():
    # Two 4.8 x 2 vehicles, same heading, centres 4 m apart: they overlap by 0.8 m. With rounded
    # corners r = 0.7 each and cores 3.4 x 0.6 the distance is (4 - 3.4) - 1.4 = -0.8.
    f = 3
    xe = jnp.zeros((1, f, 4)).at[0, :, 0].set(0.0)
    xa = jnp.stack([xe[0], jnp.zeros((f, 4)).at[:, 0].set(jnp.array([4.0, 6.0, 20.0]))])
    box = jnp.array([[4.8, 2.0, 1.5], [4.8, 2.0, 1.5]])
    d = jax.jit(features.distance_to_nearest_object)(
        xe, box[:1], jnp.array([0]), jnp.ones((1, f), bool), xa, box, jnp.ones((2, f), bool)
    )
    np.testing.assert_allclose(np.asarray(d[0]), [-0.8, 6 - 3.4 - 1.4, 20 - 3.4 - 1.4], atol=1e-5)
    d_inv = jax.jit(features.distance_to_nearest_object)(
        xe,
        box[:1],
        jnp.array([0]),
        jnp.ones((1, f), bool),
        xa,
        box,
        jnp.array([[True] * f, [False] * f]),
    )
    assert np.all(np.asarray(d_inv) == features.BIG)  # self and invalid objects ignored


def test_known_time_to_collision():
    # Ego at 10 m/s, leader 10 m ahead (centre to centre) at 5 m/s in the same lane:
    # gap = 10 - 2.4 - 2.4 = 5.2 m, closing at 5 m/s -> TTC 1.04 s, shrinking 0.05 s per step.
    t = 12
    k = np.arange(t) * 0.1
    ego = np.stack([10 * k, np.zeros(t), np.zeros(t), np.zeros(t)], 1)
    lead = np.stack([10 + 5 * k, np.full(t, 0.3), np.zeros(t), np.full(t, 0.05)], 1)
    side = np.stack([5 + 10 * k, np.full(t, 4.0), np.zeros(t), np.zeros(t)], 1)  # other lane
    xa = jnp.asarray(np.stack([ego, lead, side]), jnp.float32)
    box = jnp.asarray([[4.8, 2.0, 1.5]] * 3, jnp.float32)
    s2 = features.speed_2d(xa, 0.1)
    ttc_fn = jax.jit(features.time_to_collision)
    ttc = np.asarray(ttc_fn(xa[:1], box[:1], s2[:1], xa, box, s2, jnp.ones((3, t), bool)))[0]
    c, s = abs(np.cos(0.05)), abs(np.sin(0.05))
    gap = 10 + 5 * k - 10 * k - 2.4 - (2.4 * c + 1.0 * s)
    np.testing.assert_allclose(ttc[1:-1], gap[1:-1] / 5, rtol=1e-4)
    assert ttc[0] == 5.0 and ttc[-1] == 5.0  # NaN speeds at the ends -> cap
    # an invalid leader is ignored; a reversed heading (|dpsi| > 75 deg) is not a leader
    v = jnp.ones((3, t), bool).at[1].set(False)
    assert np.all(np.asarray(ttc_fn(xa[:1], box[:1], s2[:1], xa, box, s2, v)) == 5)
    xr = xa.at[1, :, 3].set(np.pi)
    assert np.all(
        np.asarray(ttc_fn(xr[:1], box[:1], s2[:1], xr, box, s2, jnp.ones((3, t), bool))) == 5
    )


# --- road edge ----------------------------------------------------------------------------------


def _square_ring():
    return np.array([[0, 0, 0], [10, 0, 0], [10, 10, 0], [0, 10, 0], [0, 0, 0]], np.float32)


def _edge_dist(points, polylines, v=None):
    """Signed distance of tiny boxes centred at ``points`` (P, 2) to the padded polylines."""
    v = v or max(len(p) for p in polylines)
    re = np.zeros((len(polylines), v, 3), np.float32)
    rv = np.zeros((len(polylines), v), bool)
    for i, p in enumerate(polylines):
        re[i, : len(p)] = p
        rv[i, : len(p)] = True
    n = len(points)
    xyzh = (
        jnp.zeros((n, 1, 4)).at[:, 0, :2].set(jnp.asarray(points, jnp.float32)).at[:, 0, 2].set(0.5)
    )
    box = jnp.asarray([[1e-4, 1e-4, 1.0]] * n)

    @jax.jit
    def both(xyzh, re, rv):
        seg = features.road_edge_segments(re, rv)
        return [
            features.distance_to_road_edge(xyzh, box, jnp.ones((n, 1), bool), seg, prune=p)
            for p in (True, False)
        ]

    out = [np.asarray(o)[:, 0] for o in both(xyzh, jnp.asarray(re), jnp.asarray(rv))]
    np.testing.assert_array_equal(out[0], out[1])  # pruned search is exact
    return out[0]


def test_known_offroad_against_shapely_signed_distance():
    from shapely.geometry import Point, Polygon

    rng = np.random.default_rng(3)
    pts = rng.uniform(-6, 16, size=(200, 2))
    ring = _square_ring()
    got = _edge_dist(pts, [ring])
    poly = Polygon(ring[:, :2])
    ref = np.array(
        [(-1 if poly.contains(Point(p)) else 1) * poly.exterior.distance(Point(p)) for p in pts]
    )
    np.testing.assert_allclose(got, ref, atol=2e-4)
    np.testing.assert_allclose(
        _edge_dist(np.array([[5.0, -3.0], [5.0, 2.0]]), [ring]), [3, -2], atol=2e-4
    )


def test_closed_ring_wrap_only_for_longest_polyline():
    # A closed ring links its first and last segments only when it is the longest polyline
    # (reference quirk 8: shorter rings "wrap" onto zero padding and keep open ends).
    def links(polylines, v):
        re = np.zeros((len(polylines), v, 3), np.float32)
        rv = np.zeros((len(polylines), v), bool)
        for i, p in enumerate(polylines):
            re[i, : len(p)] = p
            rv[i, : len(p)] = True
        seg = jax.jit(features.road_edge_segments)(jnp.asarray(re), jnp.asarray(rv))
        return np.asarray(seg["prev"]), np.asarray(seg["next"]), np.asarray(seg["convex_prev"])

    ring = _square_ring()
    prev, nxt, convex = links([ring], 9)  # padded beyond its 5 points
    assert prev[0] == 3 and nxt[3] == 0 and nxt[0] == 1 and prev[4] == -1
    assert convex[0]  # left turn from the last segment
    far = np.stack([np.linspace(100, 200, 8), np.full(8, 100.0), np.zeros(8)], 1).astype(np.float32)
    prev, nxt, _ = links([ring, far], 9)
    assert prev[0] == -1 and nxt[3] == -1 and prev[8] == -1 and nxt[8 + 6] == -1
    # an open polyline end: beyond the first segment's start the sign is that segment's own side
    np.testing.assert_allclose(
        _edge_dist(np.array([[-1.0, 1.0]]), [ring[:3]]), [-np.sqrt(2)], atol=1e-4
    )


def test_pruned_road_edge_search_is_exact_on_dense_edges():
    rng = np.random.default_rng(4)
    s = np.linspace(0, 400, 801)
    polys = [
        np.stack([s, 30 * np.sin(s / 60 + k), np.full_like(s, 0.1 * k)], 1).astype(np.float32)
        + np.array([0, 25 * k, 0], np.float32)
        for k in range(6)
    ]
    pts = rng.uniform([0, -40], [400, 160], size=(300, 2))
    _edge_dist(pts, polys)  # asserts pruned == brute


def test_uncertified_groups_alone_get_the_exhaustive_search():
    """A few corners far from every edge fail the pruning certificate: they alone are searched
    exhaustively (the rest keep the pruned answer), or, when more fail than ``fallback_groups``,
    the whole search falls back; both equal the exhaustive search exactly."""
    s = np.linspace(0, 400, 801)
    polys = [
        np.stack([s, 30 * np.sin(s / 60 + k), np.full_like(s, 0.1 * k)], 1).astype(np.float32)
        + np.array([0, 25 * k, 0], np.float32)
        for k in range(6)
    ]
    re = jnp.asarray(np.stack(polys))
    seg = features.road_edge_segments(re, jnp.ones(re.shape[:2], bool))
    rng = np.random.default_rng(5)
    near = rng.uniform([0, -40], [400, 160], size=(40, 2))
    far = rng.uniform([-3000, -3000], [-2000, 3000], size=(12, 2))  # km from every edge
    pts = np.concatenate([near[:20], far[:5], near[20:], far[5:]]).astype(np.float32)
    n = len(pts)
    xyzh = jnp.zeros((n, 1, 4)).at[:, 0, :2].set(pts).at[:, 0, 2].set(0.5)
    box = jnp.asarray([[2.0, 1.0, 1.5]] * n)
    valid = jnp.ones((n, 1), bool)
    # one group per object here (1 step x 4 corners); which fail the certificate at 2 chunks?
    corners = features._bottom_corners(xyzh, box).reshape(n, 4, 3)
    _, ok = features._nearest_pruned(corners, seg, 16, 2)
    n_bad = int(np.sum(~np.asarray(ok)))
    assert 8 < n_bad < n // 2  # the far corners (12), and not every group

    def dist(prune, fallback_groups):
        return np.asarray(
            jax.jit(
                lambda x: features.distance_to_road_edge(
                    x,
                    box,
                    valid,
                    seg,
                    k_chunks=(2,),
                    group_batch=8,
                    prune=prune,
                    fallback_groups=fallback_groups,
                )
            )(xyzh)
        )

    want = dist(False, 8)
    for fallback_groups in (n_bad, 8, 64):  # enough for the failing groups / too few / all
        np.testing.assert_array_equal(dist(True, fallback_groups), want)
    is_far = np.zeros(n, bool)
    is_far[20:25] = is_far[45:] = True
    d = np.abs(want[:, 0])
    assert np.all(d[is_far] > 1000) and np.all(d[~is_far] < 100)  # the far ones really are


def test_a2_road_edges_merges_and_orients_ccw():
    from shapely.geometry import Polygon

    a = np.array([[0, 0], [0, 10], [10, 10], [10, 0]], float)  # clockwise input
    b = a + np.array([9.5, 0])  # overlaps a
    far = a + np.array([100, 0])  # small separate piece
    far = far[:, :] * 0.5 + np.array([50, 0])
    (ring,) = a2_road_edges([a, b, far])
    poly = Polygon(ring[:, :2])
    assert poly.exterior.is_ccw and np.allclose(ring[0], ring[-1]) and np.all(ring[:, 2] == 0)
    assert 180 < poly.area < 215  # a U b (~195 m^2), 'far' dropped
    (single,) = a2_road_edges([a])
    assert Polygon(single[:, :2]).exterior.is_ccw
    np.testing.assert_allclose(Polygon(single[:, :2]).area, 100.0, rtol=1e-6)


# --- traffic lights -----------------------------------------------------------------------------


def test_red_light_violation_hand_case():
    lane = np.stack([np.arange(100, 201, 10.0), np.full(11, 50.0)], 1).astype(np.float32)
    t = 12
    x = 141 + 2.0 * np.arange(t)  # crosses the stop line x = 150 at t = 5
    xy = jnp.asarray(np.stack([x, np.full(t, 50.0)], 1)[None], jnp.float32)
    valid = jnp.ones((1, t), bool)
    stop = jnp.asarray(np.tile([[[150.0, 50.0]]], (t, 1, 1)), jnp.float32)
    lane_xy, lane_valid = jnp.asarray(lane[None]), jnp.ones((1, 11), bool)

    @functools.partial(jax.jit, static_argnames="max_events")
    def _viol(state, lane_index, max_events):
        return features.traffic_light_violation(
            xy,
            valid,
            lane_xy,
            lane_valid,
            jnp.reshape(lane_index, (1,)),
            jnp.full((t, 1), state, jnp.int32),
            stop,
            max_events=max_events,
        )

    def viol(state, lane_index=0, max_events=256):
        return np.asarray(_viol(state, lane_index, max_events))[0]

    expect = np.zeros(t, bool)
    expect[5] = True  # x(4) = 149 -> x(5) = 151
    np.testing.assert_array_equal(viol(4), expect)
    np.testing.assert_array_equal(viol(1), expect)  # STOP and ARROW_STOP count
    assert viol(7).sum() == 0 and viol(3).sum() == 0  # FLASHING_STOP, GO do not
    assert viol(4, lane_index=-1).sum() == 0  # signal not on a surface lane
    np.testing.assert_array_equal(viol(4, max_events=0), viol(4))  # full-search fallback agrees


# --- displacement -------------------------------------------------------------------------------


def test_min_ade_fde_and_coverage_against_numpy():
    rng = np.random.default_rng(5)
    pred = rng.normal(size=(5, 3, 7, 2)).astype(np.float32)
    log = rng.normal(size=(3, 7, 2)).astype(np.float32)
    valid = rng.random((3, 7)) > 0.3
    valid[:, 0] = True
    ade, fde, ok = (np.asarray(x) for x in displacement.min_ade_fde(pred, log, valid))
    for m in range(3):
        err = np.linalg.norm(pred[:, m] - log[m][None], axis=-1)
        np.testing.assert_allclose(ade[m], (err[:, valid[m]].mean(-1)).min(), rtol=1e-5)
        last = np.nonzero(valid[m])[0][-1]
        np.testing.assert_allclose(fde[m], err[:, last].min(), rtol=1e-5)
    am = np.array([True, False, True])
    cov = float(displacement.coverage(pred, am))
    q = pred[:, :, -1]
    pairs = [np.linalg.norm(q[i] - q[j], axis=-1) for i in range(5) for j in range(i + 1, 5)]
    np.testing.assert_allclose(cov, np.mean(pairs, 0)[am].mean(), rtol=1e-5)


def test_a2_road_edges_matches_reference_conversion():
    """The real A2 scene's merged drivable area equals the ring the original conversion wrote."""
    import json

    from conftest import shared_path
    from shapely.geometry import Polygon

    ref = np.load(shared_path("data", "parity", "prep_a2_0a1e6f0a.npz"))["sim_road_edge_points"]
    scen = shared_path(
        "data", "real", "argoverse2", "motion_forecasting", "0a1e6f0a-1817-4a98-b02e-db8c9327d151"
    )
    m = json.loads(next(scen.glob("log_map_archive_*.json")).read_text())
    areas = [
        np.array([[p["x"], p["y"]] for p in a["area_boundary"]])
        for a in m["drivable_areas"].values()
    ]
    (ring,) = a2_road_edges(areas)
    got, want = Polygon(ring[:, :2]), Polygon(ref[:, :2])
    assert len(ring) == len(ref) and got.exterior.is_ccw and want.exterior.is_ccw
    assert got.symmetric_difference(want).area < 1e-6 * want.area
