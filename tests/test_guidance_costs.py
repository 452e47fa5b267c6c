"""Guidance costs (epd_jax.guidance_costs) against hand cases, the metric's road-edge distance,
plots.kinematics and central finite differences; masks and safe gradients; a real parity scene."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _scenes import parity_record

from epd_jax import geometry
from epd_jax import guidance_costs as gc
from epd_jax.comfort import AGGRESSIVE_BANDS
from epd_jax.metrics import features as mfeat
from epd_jax.metrics.scene import metric_scene_from_record
from epd_jax.plots import kinematics as plot_kinematics
from epd_jax.schema import A2_BOXES, AGENT_TYPES

CAR = A2_BOXES["vehicle"][1:3]  # 4.8 x 2.0
PED = A2_BOXES["pedestrian"][1:3]  # 0.6 x 0.6
VEHICLE, PEDESTRIAN = AGENT_TYPES.index("vehicle"), AGENT_TYPES.index("pedestrian")


def _record(
    pos,
    *,
    heading=None,
    types=None,
    sizes=None,
    valid=None,
    lanes=(),
    crosswalks=(),
    road_edges=(),
    origin=(100.0, 50.0),
    theta=0.7,
):
    """A minimal WOMD-style record: current poses, lane cubics (4 control points each, scene
    frame), road-edge polylines (scene frame, road on the left)."""
    pos = np.asarray(pos, np.float32).reshape(-1, 2)
    a = len(pos)
    agent_x = np.zeros((a, 1, 5), np.float32)
    agent_x[:, 0, :2] = pos
    agent_x[:, 0, 2] = 0.0 if heading is None else heading
    elems = [(c, 0) for c in lanes] + [(c, 3) for c in crosswalks]
    m = max(len(elems), 1)
    map_cps = np.zeros((m, 3, 4, 2), np.float32)
    map_type = np.full(m, -1, np.int32)
    for i, (c, t) in enumerate(elems):
        map_cps[i, 2] = c
        map_type[i] = t
    rec = {
        "agent_valid": np.ones(a, bool) if valid is None else np.asarray(valid, bool),
        "agent_type": np.full(a, VEHICLE, np.int32) if types is None else np.asarray(types),
        "agent_x": agent_x,
        "map_cps": map_cps,
        "map_valid": map_type >= 0,
        "map_type": map_type,
        "global_origin": np.asarray(origin, np.float64),
        "global_theta": np.float64(theta),
        "source": {"dataset": "waymo"},
        "map_features": [
            {"kind": "road_edge", "id": i, "xy": np.asarray(e, np.float32), "z": np.zeros(0)}
            for i, e in enumerate(road_edges)
        ],
    }
    if sizes is not None:
        rec["agent_size"] = np.concatenate(
            [np.asarray(sizes, np.float32), np.ones((a, 1), np.float32)], 1
        )
    return rec


def _fut(traj, heading=None, vel=None):
    traj = np.asarray(traj, np.float32)
    out = {"traj": traj, "heading": np.zeros(traj.shape[:3], np.float32)}
    if heading is not None:
        out["heading"] = np.broadcast_to(np.asarray(heading, np.float32), traj.shape[:3]).copy()
    if vel is not None:
        out["vel"] = np.asarray(vel, np.float32)
    return out


def _static(pos, s=1, t=2):
    """(S, A, T, 2) futures that hold each agent at ``pos``."""
    pos = np.asarray(pos, np.float32).reshape(1, -1, 1, 2)
    return np.broadcast_to(pos, (s, pos.shape[1], t, 2)).copy()


def _line_cubic(p0, p1):
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    return np.stack([p0 + (p1 - p0) * k / 3 for k in range(4)])


# --- collision ---------------------------------------------------------------------------------


def test_collision_hand_cases():
    # Two cars nose to tail, centres 4 m apart (0.8 m overlap): 3 discs each at -1.6, 0, 1.6 m,
    # radius sqrt(0.8^2 + 1^2). Centre gaps 0.8 (once) and 2.4 (twice) are within 2r.
    scene = gc.guidance_scene(_record([[0, 0], [4, 0]], sizes=[CAR, CAR]))
    r = math.sqrt(0.8**2 + 1.0**2)
    per_step = (2 * r - 0.8) ** 2 + 2 * (2 * r - 2.4) ** 2
    got = gc.collision(_fut(_static([[0, 0], [4, 0]], s=2, t=3)), scene)
    np.testing.assert_allclose(np.asarray(got), [3 * per_step] * 2, rtol=1e-5)
    # an invalid third row on top of both (or at the origin, the focal agent's spot) adds nothing
    rec3 = _record([[0, 0], [4, 0], [2, 0]], sizes=[CAR, CAR, CAR], valid=[True, True, False])
    for third in ([2, 0], [0, 0]):
        got = gc.collision(_fut(_static([[0, 0], [4, 0], third], t=3)), gc.guidance_scene(rec3))
        np.testing.assert_allclose(np.asarray(got), [3 * per_step], rtol=1e-5)
    # 10 m apart: 10 - 2 * 1.6 = 6.8 > 2r, exactly zero.
    far = gc.collision(_fut(_static([[0, 0], [10, 0]])), scene)
    assert np.all(np.asarray(far) == 0.0)
    # Side by side in adjacent lanes (3.5 m): discs reach 2r = 2.56 m, no cost.
    side = gc.collision(_fut(_static([[0, 0], [0, 3.5]])), scene)
    assert np.all(np.asarray(side) == 0.0)
    # Two pedestrians: one disc each, the half diagonal 0.3 sqrt(2); centres 0.5 m apart.
    peds = gc.guidance_scene(_record([[0, 0], [0.5, 0]], sizes=[PED, PED], types=[1, 1]))
    got = gc.collision(_fut(_static([[0, 0], [0.5, 0]], t=1)), peds)
    np.testing.assert_allclose(np.asarray(got), [(0.6 * math.sqrt(2) - 0.5) ** 2], rtol=1e-5)
    # margin: the pedestrians 1.0 m apart touch once each radius grows by 0.15 m.
    got = gc.collision(_fut(_static([[0, 0], [1.0, 0]], t=1)), peds, margin=0.3)
    np.testing.assert_allclose(np.asarray(got), [(0.6 * math.sqrt(2) + 0.3 - 1.0) ** 2], rtol=1e-5)


def test_collision_neighbours_equal_the_dense_cost():
    """The nearest-neighbour form: all neighbours (N = A - 1) and a small N on a scene whose
    overlapping pairs are all near give the dense cost, each pair counted once; a far pair left
    out of every list is dropped (hand case: 3 overlapping agents in a row, 2 far away)."""
    pos = [[0, 0], [4, 0], [8, 0], [200, 0], [203, 1]]
    rng = np.random.default_rng(3)
    traj = _static(pos, s=3, t=4) + rng.normal(0, 0.3, (3, 5, 4, 2)).astype(np.float32)
    heading = rng.normal(0, 0.1, (3, 5, 4)).astype(np.float32)
    scene = gc.guidance_scene(_record(pos))
    fut = _fut(traj, heading)
    dense = np.asarray(gc.collision(fut, scene))
    assert np.all(dense > 1.0)  # the test is not vacuous
    for n in (4, 2, 1):
        got = np.asarray(gc.collision(fut, scene, neighbors=n))
        np.testing.assert_allclose(got, dense, rtol=1e-5, err_msg=f"neighbors={n}")
    # Gradients agree too (the neighbour choice carries no gradient).
    g_dense = jax.grad(lambda t: jnp.sum(gc.collision({**fut, "traj": t}, scene)))(traj)
    g_nb = jax.grad(lambda t: jnp.sum(gc.collision({**fut, "traj": t}, scene, neighbors=2)))(traj)
    np.testing.assert_allclose(np.asarray(g_nb), np.asarray(g_dense), rtol=1e-4, atol=1e-5)

    # ... with respect to the headings as well (the neighbour form's gradient is written out).
    def by_heading(h, n):
        return jnp.sum(gc.collision({**fut, "heading": h}, scene, neighbors=n))

    gh_dense = jax.grad(by_heading)(heading, None)
    assert np.max(np.abs(np.asarray(gh_dense))) > 0.1  # the headings matter here
    np.testing.assert_allclose(
        np.asarray(jax.grad(by_heading)(heading, 2)), np.asarray(gh_dense), rtol=1e-4, atol=1e-5
    )
    # Coincident disc centres (two cars on one spot): a finite gradient (the safe norm's).
    spot = [[0, 0], [0, 0], [50, 0]]
    same, spot_scene = _fut(_static(spot, t=2)), gc.guidance_scene(_record(spot))
    g_same = jax.grad(
        lambda t: jnp.sum(gc.collision({**same, "traj": t}, spot_scene, neighbors=1))
    )(same["traj"])
    assert np.all(np.isfinite(np.asarray(g_same)))
    # Boxes with different disc counts (a pedestrian's one disc beside the cars' three): the
    # neighbours' radii and disc use are taken per neighbour, so the sum still equals the dense.
    mixed = gc.guidance_scene(_record(pos, sizes=[PED, CAR, PED, CAR, CAR]))
    dense_m = np.asarray(gc.collision(fut, mixed))
    assert np.all(dense_m > 0.1) and not np.allclose(dense_m, dense)
    np.testing.assert_allclose(
        np.asarray(gc.collision(fut, mixed, neighbors=2)), dense_m, rtol=1e-5
    )
    # One neighbour each for a triangle of three mutually overlapping cars: the pair the lists
    # miss is dropped, the others count once (independent numpy sum over the listed pairs).
    tri = [[0, 0], [3.0, 0], [1.5, 0.8]]
    sc3 = gc.guidance_scene(_record(tri))
    f3 = _fut(_static(tri, t=1))
    pair_cost = {}
    for i in range(3):
        for j in range(i + 1, 3):
            sel = np.zeros(3, bool)
            sel[[i, j]] = True
            pair_cost[(i, j)] = float(gc.collision(f3, sc3, agents=sel)[0])
    d = {(i, j): np.hypot(*np.subtract(tri[i], tri[j])) for i in range(3) for j in range(3)}
    nearest = {i: min((j for j in range(3) if j != i), key=lambda j: d[i, j]) for i in range(3)}
    listed = {tuple(sorted((i, nearest[i]))) for i in range(3)}
    want = sum(pair_cost[p] for p in listed)
    got = float(gc.collision(f3, sc3, neighbors=1)[0])
    np.testing.assert_allclose(got, want, rtol=1e-5)
    assert got < float(gc.collision(f3, sc3)[0])


def test_collision_step_stride():
    """``step_stride=k`` penalises steps k-1, 2k-1, ... only (hand case: overlap at step 1)."""
    traj = _static([[0, 0], [10, 0]], t=4)
    traj[0, 1, 1] = [4.0, 0.0]  # overlaps at step 1 only
    scene = gc.guidance_scene(_record([[0, 0], [10, 0]]))
    full = float(gc.collision(_fut(traj), scene)[0])
    assert full > 0
    assert float(gc.collision(_fut(traj), scene, step_stride=2)[0]) == pytest.approx(full)
    assert float(gc.collision(_fut(traj), scene, step_stride=3)[0]) == 0.0


@pytest.mark.parametrize("pair", [("vehicle", "vehicle"), ("bus", "pedestrian")])
def test_collision_positive_wherever_the_metric_boxes_overlap(pair):
    """The disc cover contains each box: any overlap by the metric's exact rectangle signed
    distance costs > 0; boxes far apart by that distance cost 0."""
    rng = np.random.default_rng(1)
    sizes = np.array([A2_BOXES[p][1:3] for p in pair], np.float32)
    n = 400
    xy = np.zeros((n, 2, 1, 2), np.float32)
    xy[:, 1, 0] = rng.uniform(-9, 9, (n, 2))
    h = rng.uniform(-np.pi, np.pi, (n, 2, 1)).astype(np.float32)
    scene = gc.guidance_scene(_record(np.zeros((2, 2)), sizes=sizes))
    cost = np.asarray(gc.collision(_fut(xy, h), scene))
    sd = np.asarray(
        mfeat.rect_signed_distance(
            xy[:, 0, 0], h[:, 0, 0], sizes[0][None] / 2, xy[:, 1, 0], h[:, 1, 0], sizes[1][None] / 2
        )
    )
    assert np.sum(sd < 0) > 20
    assert np.all(cost[sd < 0] > 0)
    # every disc point lies within its radius, at most the box's half diagonal, of the box
    reach = float(np.sum(np.hypot(sizes[:, 0], sizes[:, 1]) / 2))
    assert np.sum(sd > reach) > 20 and np.all(cost[sd > reach] == 0)


# --- road edge / offroad ----------------------------------------------------------------------


def _straight_edge_scene(**kw):
    # one open road edge along x, direction +x: the road is on its left (y > 0)
    return gc.guidance_scene(_record([[0, 0]], road_edges=[[[-10, 0], [10, 0]]], **kw))


def test_road_edge_signed_distance_hand_cases():
    scene = _straight_edge_scene()
    pts = np.array([[0, -1.5], [0, 2.0], [13, -4], [-13, 4], [5, 0]], np.float32)
    got = np.asarray(gc.road_edge_signed_distance(pts, scene))
    # off-road > 0; beyond the end: distance to the end point (3-4-5), side of the line
    np.testing.assert_allclose(got, [1.5, -2.0, 5.0, -5.0, 0.0], atol=2e-5)
    none = gc.guidance_scene(_record([[0, 0]]))
    assert np.all(np.asarray(gc.road_edge_signed_distance(pts, none)) <= -1e9)


def test_road_edge_sign_at_sharp_corners():
    """Points nearest to a vertex take the sign of the convexity rule, not of the (first on ties)
    nearest segment's line: a spike of road (convex tip, open polyline), a spike of off-road
    (concave tip) and the start vertex of a closed ring (the neighbour wraps)."""
    tip = [1.0, -0.5]  # beyond each tip at distance sqrt(1.25); every tip is at the origin
    r = math.sqrt(1.25)
    cases = [
        ([[-10, 0], [0, 0], [-10, 1]], [[1.0, 0.5], tip, [-5, 0.2]], [r, r, -0.2]),  # road wedge
        ([[-10, 1], [0, 0], [-10, 0]], [[1.0, 0.5], tip], [-r, -r]),  # off-road wedge
        (
            [[0, 0], [-10, 1], [-10, 0], [0, 0]],
            [tip, [-9, 0.5]],
            [r, -0.4 / math.sqrt(1.01)],
        ),  # closed
    ]
    for edge, pts, want in cases:
        scene = gc.guidance_scene(_record([[0, 0]], road_edges=[edge], origin=(0, 0), theta=0))
        got = np.asarray(gc.road_edge_signed_distance(np.float32(pts), scene))
        np.testing.assert_allclose(got, want, atol=1e-5, err_msg=str(edge))


def test_offroad_hand_cases():
    scene = _straight_edge_scene(sizes=[(2.0, 1.0)])
    centre = dict(points="centre")
    got = gc.offroad(_fut(_static([[0, -1.5]], t=2)), scene, **centre)
    np.testing.assert_allclose(np.asarray(got), [2 * 1.5**2], rtol=1e-5)
    assert float(gc.offroad(_fut(_static([[0, 1.5]])), scene, **centre)[0]) == 0.0
    got = gc.offroad(_fut(_static([[0, 0.2]], t=1)), scene, margin=0.5, **centre)
    np.testing.assert_allclose(np.asarray(got), [0.3**2], rtol=1e-4)
    # corners: a 2 x 1 box at y = -0.2 heading 0 has two corners at y = -0.7
    got = gc.offroad(_fut(_static([[0, -0.2]], t=1)), scene)
    np.testing.assert_allclose(np.asarray(got), [2 * 0.7**2], rtol=1e-5)
    # turned by 90 degrees at y = 0.5: the rear corners at y = -0.5
    got = gc.offroad(_fut(_static([[0, 0.5]], t=1), heading=np.pi / 2), scene)
    np.testing.assert_allclose(np.asarray(got), [2 * 0.5**2], rtol=1e-4)
    # pedestrians are not penalised by default, but are with agents=None
    ped = _straight_edge_scene(types=[PEDESTRIAN], sizes=[PED])
    assert float(gc.offroad(_fut(_static([[0, -3]], t=1)), ped)[0]) == 0.0
    assert float(gc.offroad(_fut(_static([[0, -3]], t=1)), ped, agents=None)[0]) > 0


def _s2_record_with_drivable_area():
    """Parity scene S2 with what the metric scene builder needs, and a cross of two drivable
    areas (non-convex after merging) in the scene frame."""
    rec = dict(parity_record("S2"))
    a = len(rec["agent_valid"])
    rec.update(
        scenario_id="S2",
        agent_ids=[str(100 + i) for i in range(a)],
        av_index=np.int32(1),
        agent_size=np.array([A2_BOXES[AGENT_TYPES[t]][1:] for t in rec["agent_type"]], np.float32),
        source={"dataset": "argoverse2"},
        map_features=[
            {"kind": "drivable_area", "id": 1, "xy": _rect(-60, 60, -8, 8), "z": np.zeros(0)},
            {"kind": "drivable_area", "id": 2, "xy": _rect(-8, 8, -60, 60), "z": np.zeros(0)},
        ],
    )
    return rec


def _rect(x0, x1, y0, y1):
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], np.float32)


def test_road_edge_distance_matches_the_metric():
    """Scene-frame signed distance == the metric's ``distance_to_road_edge`` of the metric scene
    the record gives (global frame, zero-size boxes so the corners are the point)."""
    rec = _s2_record_with_drivable_area()
    scene = gc.guidance_scene(rec)
    ms = metric_scene_from_record(rec)
    rng = np.random.default_rng(2)
    pts = rng.uniform(-70, 70, (300, 2))
    pts[:4] = [[0, 0], [30, 0], [0, -30], [20, 20]]  # inside, inside, inside, off-road corner
    g = geometry.from_frame(pts, rec["global_origin"], float(rec["global_theta"]))
    xyzh = np.concatenate([g, np.zeros((len(g), 2))], 1).astype(np.float32)[None]
    seg = mfeat.road_edge_segments(ms.road_edge, ms.road_edge_valid)
    want = mfeat.distance_to_road_edge(
        xyzh, np.zeros((1, 3), np.float32), np.ones((1, len(g)), bool), seg, prune=False
    )[0]
    got = gc.road_edge_signed_distance(pts.astype(np.float32), scene)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), atol=2e-3)
    assert np.all(np.asarray(got)[:3] < 0) and np.asarray(got)[3] > 0
    batched = gc.road_edge_signed_distance(pts.astype(np.float32), scene, query_batch=64)
    np.testing.assert_allclose(np.asarray(batched), np.asarray(got), atol=1e-6)
    assert scene.edge_start.shape[0] % gc.SEGMENT_MULTIPLE == 0
    assert scene.edge_valid.sum() == np.sum(np.asarray(seg["valid"]))


# --- goal, speed, comfort, lane ----------------------------------------------------------------


def test_goal_hand_cases():
    scene = gc.guidance_scene(_record(np.zeros((3, 2)), valid=[True, True, False]))
    traj = np.zeros((2, 3, 12, 2), np.float32)
    traj[:, 1] = np.arange(1, 13)[None, :, None] * np.array([0.6, 0.8])  # (0.6k, 0.8k)
    fut = _fut(traj)
    got = gc.goal(fut, scene, agent=1, xy=(0.0, 0.0), t=4)  # step 5: (3, 4)
    np.testing.assert_allclose(np.asarray(got), [5.0, 5.0], rtol=1e-6)
    got = gc.goal(fut, scene, agent=1, xy=(0.0, 0.0))  # last step: (7.2, 9.6)
    np.testing.assert_allclose(np.asarray(got), [12.0, 12.0], rtol=1e-6)
    got = gc.goal(fut, scene, agent=1, xy=(3.0, 0.0), t=4, squared=True)
    np.testing.assert_allclose(np.asarray(got), [16.0, 16.0], rtol=1e-6)
    # two goals add up; an invalid agent's goal counts nothing
    got = gc.goal(fut, scene, agent=[1, 0, 2], xy=[[0, 0], [0, 2], [50, 50]], t=[4, 0, 0])
    np.testing.assert_allclose(np.asarray(got), [7.0, 7.0], rtol=1e-6)


def test_speed_hand_cases():
    scene = gc.guidance_scene(_record(np.zeros((1, 2))))
    vel = np.broadcast_to(np.float32([3, 4]), (2, 1, 5, 2))
    fut = _fut(np.zeros((2, 1, 5, 2)), vel=vel)
    np.testing.assert_allclose(np.asarray(gc.speed(fut, scene, limit=4.0)), [5.0, 5.0], rtol=1e-6)
    assert np.all(np.asarray(gc.speed(fut, scene, limit=6.0)) == 0.0)
    assert np.all(np.asarray(gc.speed(fut, scene, limit=np.array([5.0]))) == 0.0)
    # without vel: finite differences from the current position, 2 m per 0.1 s = 20 m/s
    traj = np.zeros((1, 1, 5, 2), np.float32)
    traj[0, 0, :, 0] = 2.0 * np.arange(1, 6)
    got = gc.speed(_fut(traj), scene, limit=15.0)
    np.testing.assert_allclose(np.asarray(got), [5 * 25.0], rtol=1e-4)


def test_longitudinal_kinematics_match_plots():
    rng = np.random.default_rng(3)
    t = 12
    start = np.array([[1.0, -2.0], [0.0, 0.0]])
    head0 = np.array([0.3, -1.0])
    steps = rng.normal(0, 1, (3, 2, t, 2)) + np.array([2.0, 0.5])
    traj = start[None, :, None] + np.cumsum(steps, axis=2)
    heading = head0[None, :, None] + np.cumsum(rng.normal(0, 0.1, (3, 2, t)), axis=2)
    rec = _record(start, heading=head0)
    scene = gc.guidance_scene(rec)
    lon, acc, jerk = gc.longitudinal_kinematics(_fut(traj, heading), scene)
    for a in range(2):
        want = plot_kinematics(traj[:, a], heading[:, a], start[a], head0[a])
        np.testing.assert_allclose(np.asarray(lon[:, a]), want["lon_speed"], rtol=1e-4, atol=1e-3)
        np.testing.assert_allclose(np.asarray(acc[:, a]), want["lon_accel"][:, 1:], atol=0.05)
        np.testing.assert_allclose(np.asarray(jerk[:, a]), want["lon_jerk"][:, 2:], atol=0.5)


def _accelerating(a, v0=10.0, t=10, dt=0.1):
    tt = dt * np.arange(1, t + 1)
    traj = np.zeros((1, 1, t, 2))
    traj[0, 0, :, 0] = v0 * tt + 0.5 * a * tt**2
    return _fut(traj)


def test_comfort_hand_cases():
    scene = gc.guidance_scene(_record(np.zeros((1, 2))))
    lo, hi = AGGRESSIVE_BANDS["lon_accel"]
    # constant acceleration: a = 5 m/s^2 at the 9 defined steps, jerk 0
    got = float(gc.comfort(_accelerating(5.0), scene)[0])
    assert got == pytest.approx(9 * (5.0 - hi) ** 2, rel=2e-3)
    got = float(gc.comfort(_accelerating(-6.0, v0=30.0), scene)[0])
    assert got == pytest.approx(9 * (lo + 6.0) ** 2, rel=2e-3)
    assert float(gc.comfort(_accelerating(1.0), scene)[0]) == pytest.approx(0.0, abs=1e-6)
    # acceleration 0 -> 2 m/s^2 (inside the band) from 0.5 s on: the finite differences see it
    # ramp over two steps, two jerks of 10 m/s^3
    tt = 0.1 * np.arange(1, 11)
    x = 10.0 * tt + np.where(tt > 0.5, 0.5 * 2.0 * (tt - 0.5) ** 2, 0.0)
    traj = np.zeros((1, 1, 10, 2))
    traj[0, 0, :, 0] = x
    _, j_hi = AGGRESSIVE_BANDS["lon_jerk"]
    _, acc, jerk = gc.longitudinal_kinematics(_fut(traj), scene)
    np.testing.assert_allclose(np.asarray(acc)[0, 0], [0, 0, 0, 0, 1, 2, 2, 2, 2], atol=2e-3)
    got = float(gc.comfort(_fut(traj), scene, jerk_weight=0.5)[0])
    np.testing.assert_allclose(np.asarray(jerk)[0, 0], [0, 0, 0, 10, 10, 0, 0, 0], atol=0.05)
    assert got == pytest.approx(0.5 * 2 * (10.0 - j_hi) ** 2, rel=2e-3)


def test_lane_hand_cases():
    lane = _line_cubic([0, 0], [30, 0])
    crosswalk = _line_cubic([0, 2], [30, 2])  # passes through (5, 2): not a lane
    scene = gc.guidance_scene(_record(np.zeros((3, 2)), lanes=[lane], crosswalks=[crosswalk]))
    pts = [[5, 2], [-3, 0], [33, 4]]
    d = np.asarray(gc.lane_distance(np.float32(pts), scene))
    np.testing.assert_allclose(d, [2.0, 3.0, 5.0], rtol=1e-5)
    fut = _fut(_static(pts, t=2))
    np.testing.assert_allclose(np.asarray(gc.lane(fut, scene)), [2 * (4 + 9 + 25)], rtol=1e-5)
    got = gc.lane(fut, scene, tolerance=2.5)
    np.testing.assert_allclose(np.asarray(got), [2 * (0.5**2 + 2.5**2)], rtol=1e-5)
    soft = np.asarray(gc.lane_distance(np.float32(pts), scene, temperature=0.01))
    assert np.all(soft <= d + 1e-5) and np.allclose(soft, d, atol=0.05)
    none = gc.guidance_scene(_record(np.zeros((3, 2)), crosswalks=[crosswalk]))
    assert np.all(np.asarray(gc.lane(fut, none)) == 0.0)


# --- registry --------------------------------------------------------------------------------


def test_total_cost_is_the_weighted_sum_and_rejects_unknown_names():
    scene = _straight_edge_scene()
    fut = _fut(_static([[0, -1]], s=2, t=3))
    params = {"goal": {"agent": 0, "xy": (3.0, 3.0)}, "speed": {"limit": 1.0}}
    weights = {"offroad": 2.0, "goal": 0.5, "speed": 1.0, "lane": 3.0}
    want = 2.0 * gc.offroad(fut, scene) + 0.5 * gc.goal(fut, scene, **params["goal"])
    want = want + gc.speed(fut, scene, limit=1.0) + 3.0 * gc.lane(fut, scene)
    got = gc.total_cost(fut, scene, weights, params)
    assert got.shape == (2,)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-6)
    assert float(got[0]) > 0
    # a Python zero weight skips the cost (goal without its required params is never called)
    zero = gc.total_cost(fut, scene, {"offroad": 1.0, "goal": 0})
    np.testing.assert_allclose(np.asarray(zero), np.asarray(gc.offroad(fut, scene)), rtol=1e-6)
    with pytest.raises(ValueError, match="'colision'"):
        gc.total_cost(fut, scene, {"colision": 1.0, "offroad": 1.0})
    with pytest.raises(ValueError, match="'gaol'"):
        gc.total_cost(fut, scene, {"goal": 1.0}, {"gaol": {"agent": 0}})
    assert set(gc.COSTS) == {"collision", "offroad", "goal", "speed", "comfort", "lane"}


# --- gradients and masks ---------------------------------------------------------------------

_PARAMS = {
    "collision": {},
    "offroad": {},
    "goal": {"agent": 0, "xy": (5.0, 5.0), "t": 3},
    "speed": {"limit": 8.0},
    "comfort": {},
    "lane": {"tolerance": 0.5},
}


def _random_case(seed=0, s=2, t=6):
    """Three vehicles (one invalid) crowded near the edge of a square road (closed ring), with a
    curved lane; futures with collisions, off-road corners and aggressive kinematics."""
    rng = np.random.default_rng(seed)
    ring = [[-20, -20], [20, -20], [20, 20], [-20, 20], [-20, -20]]  # CCW: road inside
    lane = np.array([[-15, -5], [-5, 5], [5, -5], [15, 5]], float)
    start = np.array([[14.0, 1.0], [16.0, 2.0], [15.0, -1.0]])
    rec = _record(
        start,
        sizes=[CAR, CAR, (2.0, 0.6)],
        valid=[True, True, False],
        lanes=[lane],
        road_edges=[ring],
    )
    scene = gc.guidance_scene(rec)
    steps = rng.normal(0, 0.3, (s, 3, t, 2)) + np.array([0.5, 0.2])
    traj = start[None, :, None] + np.cumsum(steps, axis=2)
    heading = rng.uniform(-0.5, 0.5, (s, 3, t))
    vel = rng.normal(8.0, 3.0, (s, 3, t, 2))
    return scene, traj, heading, vel


def _cost_of(name, scene, shapes):
    """f(flat futures) -> summed cost, for a cost's gradient check."""
    n_traj = int(np.prod(shapes[0]))
    n_head = int(np.prod(shapes[1]))

    def f(x):
        fut = {
            "traj": x[:n_traj].reshape(shapes[0]),
            "heading": x[n_traj : n_traj + n_head].reshape(shapes[1]),
            "vel": x[n_traj + n_head :].reshape(shapes[0]),
        }
        return jnp.sum(gc.COSTS[name](fut, scene, **_PARAMS[name]))

    return f


@pytest.mark.parametrize("name", sorted(_PARAMS))
def test_gradients_match_finite_differences(name):
    scene, traj, heading, vel = _random_case()
    x0 = np.concatenate([traj.ravel(), heading.ravel(), vel.ravel()])
    with jax.enable_x64(True):
        f = _cost_of(name, scene, (traj.shape, heading.shape))
        fj, gj = jax.jit(f), jax.jit(jax.grad(f))
        assert float(fj(x0)) > 0, f"{name}: the random case must exercise the cost"
        grad = np.asarray(gj(x0))
        eps = 1e-6
        eye = np.eye(len(x0))
        fd = np.array(
            [(float(fj(x0 + eps * e)) - float(fj(x0 - eps * e))) / (2 * eps) for e in eye]
        )
    np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-5 * max(1.0, np.abs(fd).max()))
    # the invalid agent (row 2) has no gradient, the valid ones have
    n, m = traj.size, heading.size
    rows = [
        grad[:n].reshape(traj.shape),
        grad[n : n + m].reshape(heading.shape),
        grad[n + m :].reshape(vel.shape),
    ]
    assert all(np.all(g[:, 2] == 0.0) for g in rows)
    assert any(np.any(g[:, :2] != 0.0) for g in rows)


def test_heading_dir_stands_in_for_the_heading_angle():
    """Given ``heading_dir`` = (cos h, sin h), every cost and its gradient with respect to the
    positions equal those computed from the angle h; a direction that disagrees with h is what
    the box costs read; a wrongly shaped one is refused."""
    scene, traj, heading, vel = _random_case(seed=2)
    hd = np.stack([np.cos(heading), np.sin(heading)], axis=-1).astype(np.float32)
    params = dict(_PARAMS, collision={"neighbors": 1}, offroad={"step_stride": 2})

    def each(tr, with_dir, h=heading, d=hd):
        fut = {"traj": tr, "heading": h, "vel": vel}
        if with_dir:
            fut["heading_dir"] = d
        return jnp.stack([gc.COSTS[k](fut, scene, **params[k]) for k in sorted(params)])

    tr = jnp.asarray(traj, jnp.float32)
    angle, unit = each(tr, False), each(tr, True)
    assert np.all(np.asarray(angle)[[0, 1, 4]] > 0)  # collision, comfort, offroad exercised
    np.testing.assert_allclose(np.asarray(unit), np.asarray(angle), rtol=1e-5, atol=1e-6)
    ga = jax.grad(lambda t: jnp.sum(each(t, False)))(tr)
    gu = jax.grad(lambda t: jnp.sum(each(t, True)))(tr)
    np.testing.assert_allclose(np.asarray(gu), np.asarray(ga), rtol=1e-4, atol=1e-4)
    # the direction, not the angle, is read: a quarter turn of it equals a quarter turn of h
    turned = np.stack([-hd[..., 1], hd[..., 0]], axis=-1)
    np.testing.assert_allclose(
        np.asarray(each(tr, True, d=turned)),
        np.asarray(each(tr, False, h=heading + np.pi / 2)),
        rtol=1e-5,
        atol=1e-6,
    )
    with pytest.raises(ValueError, match="heading_dir"):
        each(tr, True, d=hd[..., :1])


def test_invalid_agents_contribute_nothing():
    scene, traj, heading, vel = _random_case(seed=4)
    weights = dict.fromkeys(_PARAMS, 1.0)

    @jax.jit
    def costs(tr, h, v):
        fut = {"traj": tr, "heading": h, "vel": v}
        each = {k: f(fut, scene, **_PARAMS[k]) for k, f in gc.COSTS.items()}
        each["invalid_goal"] = gc.goal(fut, scene, agent=2, xy=(0.0, 0.0))
        return each, gc.total_cost(fut, scene, weights, _PARAMS)

    fut = _fut(traj, heading, vel)
    base, _ = costs(fut["traj"], fut["heading"], fut["vel"])
    bad = {k: v.copy() for k, v in fut.items()}
    bad["traj"][:, 2] = [np.nan, 1e30]  # garbage in the invalid row
    bad["heading"][:, 2] = np.inf
    bad["vel"][:, 2] = np.nan
    got, _ = costs(bad["traj"], bad["heading"], bad["vel"])
    for k in base:
        np.testing.assert_array_equal(np.asarray(got[k]), np.asarray(base[k]), err_msg=k)
    assert np.all(np.asarray(got["invalid_goal"]) == 0.0)
    grads = jax.jit(jax.grad(lambda *x: jnp.sum(costs(*x)[1]), argnums=(0, 1, 2)))(
        bad["traj"], bad["heading"], bad["vel"]
    )
    for g in grads:
        g = np.asarray(g)
        assert np.all(np.isfinite(g)) and np.all(g[:, 2] == 0.0) and np.any(g[:, :2] != 0.0)


def test_gradients_are_finite_at_coincident_points():
    ring = [[-20, -20], [20, -20], [20, 20], [-20, 20], [-20, -20]]
    lane = _line_cubic([0, 0], [0, 30])
    # agents 0 and 1 at the same pose, agent 2 on a road-edge vertex, agent 3 on an edge segment
    pos = np.array([[0.0, 6.0], [0.0, 6.0], [20.0, 20.0], [5.0, -20.0]], np.float32)
    scene = gc.guidance_scene(_record(pos, lanes=[lane], road_edges=[ring], sizes=[CAR] * 4))
    traj = _static(pos, s=1, t=4)  # standing still: zero finite-difference speed
    heading = np.zeros((1, 4, 4), np.float32)
    vel = np.zeros_like(traj)  # zero speed
    weights = dict.fromkeys(_PARAMS, 1.0)
    params = dict(_PARAMS, goal={"agent": 0, "xy": (0.0, 6.0)}, offroad={"points": "centre"})

    @jax.jit
    def value_and_grads(tr, h, v):
        def total(tr, h, v):
            out = gc.total_cost({"traj": tr, "heading": h, "vel": v}, scene, weights, params)
            soft = gc.lane({"traj": tr, "heading": h}, scene, temperature=0.1)
            fd_speed = gc.speed({"traj": tr, "heading": h}, scene, limit=0.0)
            return jnp.sum(out + soft + fd_speed)

        return jax.value_and_grad(total, argnums=(0, 1, 2))(tr, h, v)

    value, grads = value_and_grads(traj, heading, vel)
    assert np.isfinite(float(value)) and float(value) > 0  # the coincident cars collide
    for g in grads:
        assert np.all(np.isfinite(np.asarray(g)))
    # on the edge: distance 0 (vertex and segment)
    d = gc.road_edge_signed_distance(pos[2:], scene)
    np.testing.assert_allclose(np.asarray(d), [0.0, 0.0], atol=1e-6)


# --- a real scene ------------------------------------------------------------------------------


def test_total_cost_on_the_parity_scene_under_jit():
    rec = parity_record("S1")
    plain = gc.guidance_scene(rec)  # the parity scenes have no map features: no road edge
    assert not plain.edge_valid.any() and plain.lane_valid.any()
    rec = dict(rec, map_features=_s2_record_with_drivable_area()["map_features"])
    scene = gc.guidance_scene(rec, n_segments=256)
    assert scene.edge_valid.any() and scene.edge_start.shape == (256, 2)
    a = len(rec["agent_valid"])
    s, t = 2, 60
    rng = np.random.default_rng(5)
    pos = rec["agent_x"][:, -1, :2]
    traj = pos[None, :, None] + np.cumsum(rng.normal(0.5, 0.3, (s, a, t, 2)), 2)
    fut = _fut(traj, rng.uniform(-np.pi, np.pi, (s, a, t)), rng.normal(0, 8, (s, a, t, 2)))
    weights = dict.fromkeys(gc.COSTS, 1.0)
    params = {"goal": {"agent": 0, "xy": (30.0, 0.0)}, "speed": {"limit": 15.0}}

    @jax.jit
    def fn(f, sc):
        each = {k: gc.COSTS[k](f, sc, **params.get(k, {})) for k in gc.COSTS}
        return gc.total_cost(f, sc, weights, params), each

    out, each = fn(fut, scene)
    out = np.asarray(out)
    assert out.shape == (s,) and np.all(np.isfinite(out)) and np.all(out > 0)
    for k, v in each.items():
        assert v.shape == (s,) and np.all(np.isfinite(np.asarray(v))), k
    for k in ("offroad", "goal", "speed", "comfort", "lane"):  # random walks violate all of these
        assert np.all(np.asarray(each[k]) > 0), k
    np.testing.assert_allclose(out, sum(np.asarray(v) for v in each.values()), rtol=1e-4)


# --- road-edge search tiles ----------------------------------------------------------------------


def _many_edges_record():
    """S2 with a street grid of drivable areas: ~90 road-edge segments, concave and
    convex corners, so tiles see long candidate lists and near-ties."""
    rec = _s2_record_with_drivable_area()
    feats = []
    for i, x in enumerate(range(-90, 91, 30)):
        feats.append(
            {
                "kind": "drivable_area",
                "id": 10 + i,
                "xy": _rect(x - 4, x + 4, -95, 95),
                "z": np.zeros(0),
            }
        )
    for i, y in enumerate(range(-90, 91, 45)):
        feats.append(
            {
                "kind": "drivable_area",
                "id": 40 + i,
                "xy": _rect(-95, 95, y - 5, y + 5),
                "z": np.zeros(0),
            }
        )
    rec["map_features"] = feats
    return rec


def _nearest_np(q, s, e):
    """Brute-force nearest segment index of each point (float64 numpy, first on ties)."""
    d = e - s
    a = q[:, None] - s[None]
    den = np.sum(d * d, -1)
    tau = np.clip(np.sum(a * d[None], -1) / np.where(den > 0, den, 1), 0, 1)
    r = a - tau[..., None] * d[None]
    return np.argmin(np.sum(r * r, -1), axis=1), np.sqrt(np.min(np.sum(r * r, -1), axis=1))


def test_search_tiles_hold_every_points_nearest_segment():
    """Every tile's list holds the brute-force nearest segment of points all over the tile (its
    corners included), and the tiled search gives the all-segment search's distances bit for
    bit, at random points and at points a hair off the edges (near-ties between segments)."""
    rec = _many_edges_record()
    tiled = gc.guidance_scene(rec)
    dense = gc.guidance_scene(rec, tiles=None)
    n = int(tiled.edge_valid.sum())
    assert n > 60 and dense.edge_tile_cand.shape[-1] == 0
    cand = tiled.edge_tile_cand
    nt, k = cand.shape[0], cand.shape[-1]
    assert nt == gc.EDGE_TILES and 1 <= k < n  # fewer candidates than segments
    org, size = tiled.edge_tile_origin.astype(np.float64), float(tiled.edge_tile_size)
    rng = np.random.default_rng(0)
    # points at random inside random tiles, and every tile's corners (the worst case of the bound)
    ti = rng.integers(0, nt, (4000, 2))
    pts = org + (ti + rng.uniform(0, 1, (4000, 2))) * size
    corners = (
        org + np.stack(np.meshgrid(np.arange(nt + 1), np.arange(nt + 1)), -1).reshape(-1, 2) * size
    )
    s, e = tiled.edge_start[:n].astype(np.float64), tiled.edge_end[:n].astype(np.float64)
    for q in (pts, corners):
        want, _ = _nearest_np(q, s, e)
        ij = np.clip(np.floor((q - org) / size).astype(int), 0, nt - 1)
        lists = cand[ij[:, 1], ij[:, 0]]
        assert np.all(np.any(lists == want[:, None], axis=1))
    # points just off the edges (both sides) and random points: the same values bit for bit
    t = rng.uniform(0, 1, (3000, 1))
    seg = rng.integers(0, n, 3000)
    on = s[seg] + t * (e[seg] - s[seg]) + rng.normal(0, 0.05, (3000, 2))
    q = np.concatenate([pts, on]).astype(np.float32)
    got = np.asarray(gc.road_edge_signed_distance(q, tiled))
    ref = np.asarray(gc.road_edge_signed_distance(q, dense))
    np.testing.assert_array_equal(got, ref)
    # and the magnitude is the brute-force distance (an independent computation)
    _, dist = _nearest_np(q.astype(np.float64), s, e)
    np.testing.assert_allclose(np.abs(got), dist, atol=1e-3)


def test_offroad_step_stride_and_no_road_edges():
    """``step_stride`` k penalises step 0 and steps k-1, 2k-1, ...; a batch without road edges
    pads no segment and the cost is 0 without a search."""
    rec = _s2_record_with_drivable_area()
    scene = gc.guidance_scene(rec)
    s, a, t = 2, len(rec["agent_valid"]), 9
    rng = np.random.default_rng(3)
    traj = rng.uniform(-40, 40, (s, a, t, 2)).astype(np.float32)
    heading = rng.uniform(-3, 3, (s, a, t)).astype(np.float32)
    full = gc.offroad({"traj": traj, "heading": heading}, scene)
    strided = gc.offroad({"traj": traj, "heading": heading}, scene, step_stride=3)
    keep = [0, 2, 5, 8]
    picked = gc.offroad({"traj": traj[:, :, keep], "heading": heading[:, :, keep]}, scene)
    np.testing.assert_allclose(np.asarray(strided), np.asarray(picked), rtol=1e-6)
    np.testing.assert_array_equal(gc.stride_steps(60, 3, first=True)[:3], [0, 2, 5])
    assert gc.stride_steps(60, 3, first=True)[-1] == 59 and len(gc.stride_steps(60, 3)) == 20
    assert float(np.sum(full)) > float(np.sum(strided)) > 0
    from epd_jax import guidance

    bare = {**parity_record("S1"), "scenario_id": "S1"}
    spec = guidance.GuidanceSpec(guidance.GuidanceConfig(costs=("offroad",)), {"offroad": 1.0})
    from epd_jax.config import ModelConfig

    g = guidance.guide_inputs([bare], spec, ModelConfig())
    assert g.scene.edge_valid.shape == (1, 0) and g.scene.edge_tile_cand.shape[-1] == 0
    sc0 = jax.tree.map(lambda x: x[0], g.scene)
    a1 = len(bare["agent_valid"])
    z = gc.offroad(
        {"traj": np.zeros((2, a1, 4, 2), np.float32), "heading": np.zeros((2, a1, 4), np.float32)},
        sc0,
    )
    np.testing.assert_array_equal(np.asarray(z), 0.0)
