"""Record / proto -> MetricScene (epd_jax.metric_scene) on the real A2 and WOMD scenes: road-edge
orientation, fields against the raw data, id alignment under permutations, baselines ordering."""

from __future__ import annotations

import glob

import numpy as np
import pytest
from conftest import shared_path
from matplotlib.path import Path as MplPath

from epd_jax import baselines
from epd_jax.metrics import StepConfig, SubmissionError, score_scenario
from epd_jax.metrics import scene as ms
from epd_jax.schema import SceneSizes

A2_ID = "0a1e6f0a-1817-4a98-b02e-db8c9327d151"
R = 4  # rollouts in these tests (the scorer accepts any R; 32 only matters for submissions)
AGENT_FIELDS = (
    "agent_valid",
    "agent_type",
    "agent_category",
    "agent_x",
    "agent_y",
    "agent_x_mask",
    "agent_y_mask",
    "agent_time_window",
    "agent_cps_hist",
    "agent_cps_fut",
    "agent_has_future_fit",
    "agent_size",
    "agent_z",
)


@pytest.fixture(scope="module")
def a2():
    from data_prep.priors import load_priors
    from data_prep.readers.argoverse2 import read_scenario_folder
    from data_prep.scene import prepare_scenario

    folder = shared_path("data", "real", "argoverse2", "motion_forecasting", A2_ID)
    rec, _ = prepare_scenario(
        folder, load_priors(shared_path("data", "priors"), "argoverse2"), SceneSizes()
    )
    return rec, read_scenario_folder(folder)


@pytest.fixture(scope="module")
def womd():
    from data_prep import waymo
    from data_prep.priors import load_priors

    pri = load_priors(shared_path("data", "priors"), "waymo")
    files = sorted(
        glob.glob(str(shared_path("data", "real", "womd", "scenario_proto") / "*.tfrecord"))
    )
    out = []
    for f in files:
        msg = next(iter(waymo.read_scenarios(f)))[1]
        recs = list(waymo.prepare_file(f, pri, waymo.sizes_for_layout("homogenized")))
        assert len(recs) == 1
        out.append((recs[0][0], msg))
    return out


def permute_record(rec, perm):
    """The record with its agent rows reordered: new row k = old row perm[k]."""
    out = dict(rec)
    for f in AGENT_FIELDS:
        out[f] = np.asarray(rec[f])[perm]
    out["agent_ids"] = [rec["agent_ids"][i] for i in perm]
    inv = np.argsort(perm)
    out["av_index"] = np.asarray(inv[int(rec["av_index"])], np.int32)
    out["focal_index"] = np.asarray(inv[int(rec["focal_index"])], np.int32)
    return out


def shoelace(xy):
    x, y = xy[:, 0], xy[:, 1]
    return 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y)


def padded(rec):
    return ms.pad_scene(ms.metric_scene_from_record(rec), n_agents=ms.bucket(len(rec["agent_ids"])))


def score(scene, rec, fut, steps):
    r = ms.rollouts_from_futures(rec, fut["global_xy"], fut["global_heading"], scene=scene)
    return score_scenario(scene, r, "2024", steps)


# --- A2 ----------------------------------------------------------------------------------------


def test_a2_road_edge_is_one_ccw_ring_around_the_traffic(a2):
    rec, raw = a2
    scene = ms.metric_scene_from_record(rec)
    assert scene.road_edge.shape[0] == 1
    ring = scene.road_edge[0][scene.road_edge_valid[0]].astype(np.float64)
    np.testing.assert_allclose(ring[0], ring[-1], atol=1e-6)  # closed
    assert shoelace(ring[:-1, :2]) > 1000.0  # CCW (road on the left)
    np.testing.assert_array_equal(ring[:, 2], 0.0)
    # The same ring from the raw map's global polygons (the record goes through the scene frame).
    from epd_jax.metrics import a2_road_edges

    areas = [f["xy"] for f in raw.map.features if f["kind"] == "drivable_area"]
    assert len(areas) == 2
    ref = a2_road_edges(areas)[0]
    assert ref.shape == ring.shape
    np.testing.assert_allclose(ring[:, :2], ref[:, :2], atol=5e-3)
    # Every logged centre of the evaluated vehicles lies inside the drivable area.
    path = MplPath(ring[:, :2])
    for k in np.flatnonzero(scene.eval_mask):
        pts = scene.xyzh[k][scene.valid[k]][:, :2]
        assert path.contains_points(pts).all()


def test_a2_fields_match_the_raw_scenario(a2):
    rec, raw = a2
    scene = ms.metric_scene_from_record(rec)
    tr = raw.tracks
    row = {tid: i for i, tid in enumerate(tr.ids)}
    n = int(np.sum(rec["agent_valid"]))
    assert scene.xyzh.shape == (n, 110, 4)
    assert scene.sim_mask.sum() == rec["agent_x_mask"][:, -1].sum()
    for k in range(n):
        tid = rec["agent_ids"][k]
        i = row[tid]
        assert scene.object_id[k] == (0 if tid == "AV" else int(tid))
        np.testing.assert_array_equal(scene.valid[k], tr.valid[i])
        v = tr.valid[i]
        np.testing.assert_allclose(scene.xyzh[k, v, :2], tr.position[i, v], atol=2e-3)
        dh = np.angle(np.exp(1j * (scene.xyzh[k, v, 3] - tr.heading[i, v])))
        assert np.abs(dh).max() < 1e-5
        np.testing.assert_array_equal(scene.xyzh[k, ~v], 0.0)
        np.testing.assert_array_equal(scene.xyzh[k, :, 2], 0.0)
        want_eval = tid == "AV" or tr.category[i] >= 2
        assert bool(scene.eval_mask[k]) == want_eval
    # Boxes / WOMD types of reference-notes §9.3 (vehicle 4.8 x 2.0 x 1.0 -> type 1; pedestrian 2).
    atype = rec["agent_type"][:n]
    veh, ped = atype == 0, atype == 1
    np.testing.assert_allclose(scene.box[veh], np.tile([4.8, 2.0, 1.0], (veh.sum(), 1)))
    np.testing.assert_array_equal(scene.object_type[atype == 0], 1)
    np.testing.assert_array_equal(scene.object_type[atype == 1], 2)
    np.testing.assert_allclose(scene.box[ped], np.tile([0.6, 0.6, 1.7], (ped.sum(), 1)))


def test_a2_ids_non_numeric_are_stable_and_unique(a2):
    rec, _ = a2
    r2 = dict(rec, agent_ids=list(rec["agent_ids"]))
    r2["agent_ids"][0] = "ped-x"
    a, b = ms.agent_object_ids(r2), ms.agent_object_ids(dict(r2))
    np.testing.assert_array_equal(a, b)
    assert a[0] >= 2**30
    assert len(set(a[rec["agent_valid"]].tolist())) == int(rec["agent_valid"].sum())
    r2["agent_ids"][1] = r2["agent_ids"][2]
    with pytest.raises(ms.MetricSceneBuildError, match="duplicate"):
        ms.agent_object_ids(r2)


def test_rollouts_are_aligned_by_id_under_a_permutation(a2):
    rec, _ = a2
    n = int(np.sum(rec["agent_valid"]))
    perm = np.concatenate([np.random.default_rng(0).permutation(n), np.arange(n, 64)])
    prec = permute_record(rec, perm)
    fut = baselines.logged_with_noise(rec, R, seed=1)
    pfut = {k: v[:, perm] for k, v in fut.items()}
    scene = padded(rec)
    a = ms.rollouts_from_futures(rec, fut["global_xy"], fut["global_heading"], scene=scene)
    b = ms.rollouts_from_futures(prec, pfut["global_xy"], pfut["global_heading"], scene=scene)
    np.testing.assert_array_equal(a, b)
    # Row k of the scene holds the agent with that id: compare with the raw futures directly.
    ids = ms.agent_object_ids(rec)
    for k in np.flatnonzero(scene.sim_mask)[:5]:
        src = int(np.flatnonzero(ids == scene.object_id[k])[0])
        np.testing.assert_allclose(a[:, k, :, :2], fut["global_xy"][:, src, :60], rtol=0, atol=1e-3)
    # A scene built from the permuted record scores the same as the original one.
    s0 = score(scene, rec, fut, StepConfig.a2())
    s1 = score(padded(prec), prec, pfut, StepConfig.a2())
    for key in s0:
        assert s1[key] == pytest.approx(s0[key], abs=1e-5), key
    # A sim agent missing from the record's rows is an error, not a silent zero.
    bad = dict(rec, agent_valid=np.asarray(rec["agent_valid"]).copy())
    victim = int(np.flatnonzero(scene.sim_mask & ~scene.eval_mask)[0])
    bad["agent_valid"][victim] = False
    with pytest.raises(SubmissionError, match="missing"):
        ms.rollouts_from_futures(bad, fut["global_xy"], fut["global_heading"], scene=scene)


def test_a2_logged_replay_beats_constant_velocity(a2):
    rec, _ = a2
    scene = padded(rec)
    rep = score(scene, rec, baselines.logged_replay(rec, R), StepConfig.a2())
    cv = score(scene, rec, baselines.constant_velocity(rec, R), StepConfig.a2())
    assert rep["min_average_displacement_error"] == pytest.approx(0.0, abs=1e-3)
    assert cv["min_average_displacement_error"] > 1.0
    assert rep["realism_meta_metric"] > cv["realism_meta_metric"] + 0.1
    assert rep["kinematic_metrics"] > cv["kinematic_metrics"]


# --- homogenized WOMD ----------------------------------------------------------------------------


def test_womd_record_scene_matches_the_proto(womd):
    for rec, msg in womd:
        sr = ms.metric_scene_from_record(rec)
        sp = ms.metric_scene_from_womd(msg, StepConfig.womd_homogenized())
        row = {int(i): k for k, i in enumerate(sp.object_id)}
        idx = np.array([row[int(i)] for i in sr.object_id])
        np.testing.assert_array_equal(sp.valid[idx], sr.valid)
        v = sr.valid
        np.testing.assert_allclose(sr.xyzh[v][:, :3], sp.xyzh[idx][v][:, :3], atol=2e-3)
        s = sr.sim_mask
        np.testing.assert_allclose(sr.box[s], sp.box[idx][s])
        np.testing.assert_array_equal(sr.eval_mask, sp.eval_mask[idx])
        assert sr.road_edge.shape == sp.road_edge.shape
        np.testing.assert_allclose(sr.road_edge, sp.road_edge, atol=2e-3)


def test_womd_logged_replay_beats_constant_velocity(womd):
    steps = StepConfig.womd_homogenized()
    scenes = [ms.metric_scene_from_record(rec) for rec, _ in womd]
    # One padded shape for both scenes: one compile.
    e = ms.round_up(max(s.road_edge.shape[0] for s in scenes), 8)
    v = ms.round_up(max(s.road_edge.shape[1] for s in scenes), 64)
    lanes = ms.bucket(max(s.lane_xy.shape[0] for s in scenes), 1)
    lp = ms.bucket(max(s.lane_xy.shape[1] for s in scenes), 2)
    u = ms.bucket(max(s.signal_lane.shape[0] for s in scenes), 1)
    for (rec, _), scene in zip(womd, scenes):
        sc = ms.pad_scene(
            scene, n_agents=64, n_edges=e, edge_points=v, n_lanes=lanes, lane_points=lp, n_signals=u
        )
        rep = score(sc, rec, baselines.logged_replay(rec, 1), steps)
        cv = score(sc, rec, baselines.constant_velocity(rec, 1), steps)
        assert rep["min_average_displacement_error"] == pytest.approx(0.0, abs=1e-3)
        assert rep["realism_meta_metric"] > cv["realism_meta_metric"], rec["scenario_id"]
        assert rep["kinematic_metrics"] > cv["kinematic_metrics"], rec["scenario_id"]


def test_womd_logged_replay_creates_no_contacts(womd):
    """Logged replay fills the log's gaps without parking boxes in the scene: its collision
    likelihood is ~1 (the log has no collision; 0.999 is the estimator's smoothing at one sample)
    on both real scenes. Holding the last pose of the context agents that leave the log scored
    0.126 (realism 0.602) on 637f20cafde22ff8 (32 samples)."""
    steps = StepConfig.womd_homogenized()
    scenes = [ms.metric_scene_from_record(rec) for rec, _ in womd]
    e = ms.round_up(max(s.road_edge.shape[0] for s in scenes), 8)  # the padding of the test above
    v = ms.round_up(max(s.road_edge.shape[1] for s in scenes), 64)
    lanes = ms.bucket(max(s.lane_xy.shape[0] for s in scenes), 1)
    lp = ms.bucket(max(s.lane_xy.shape[1] for s in scenes), 2)
    u = ms.bucket(max(s.signal_lane.shape[0] for s in scenes), 1)
    for (rec, _), scene in zip(womd, scenes):
        sc = ms.pad_scene(
            scene, n_agents=64, n_edges=e, edge_points=v, n_lanes=lanes, lane_points=lp, n_signals=u
        )
        rep = score(sc, rec, baselines.logged_replay(rec, 1), steps)
        assert rep["collision_indication_likelihood"] > 0.99, rec["scenario_id"]
        assert rep["realism_meta_metric"] > 0.8, (rec["scenario_id"], rep["realism_meta_metric"])


def test_pad_scene_is_neutral(a2, womd):
    """Padding keeps every real entry, masks the rest, and leaves the road-edge segment graph
    (closed-ring wrap-around included) unchanged."""
    import jax

    from epd_jax.metrics import features

    segments = jax.jit(features.road_edge_segments)  # eager op-by-op dispatch is slower
    for rec in (a2[0], womd[0][0]):
        s = ms.metric_scene_from_record(rec)
        p = ms.pad_scene(s, n_agents=128)
        n, e, v = s.valid.shape[0], *s.road_edge_valid.shape
        np.testing.assert_array_equal(p.xyzh[:n], s.xyzh)
        np.testing.assert_array_equal(p.object_id[n:], -1)
        assert not p.sim_mask[n:].any() and not p.eval_mask[n:].any() and not p.valid[n:].any()
        assert p.road_edge.shape[0] % 8 == 0 and p.road_edge.shape[1] % 64 == 0
        np.testing.assert_array_equal(p.road_edge[:e, :v], s.road_edge)
        assert not p.road_edge_valid[e:].any() and not p.road_edge_valid[:, v:].any()

        def graph(scene):
            g = segments(scene.road_edge, scene.road_edge_valid)
            ok = np.asarray(g["valid"])
            starts = np.asarray(g["start"])[ok]
            nxt = np.asarray(g["next"])[ok]
            # Successor as coordinates (indices differ between layouts).
            succ = np.where(nxt[:, None] >= 0, np.asarray(g["start"])[np.maximum(nxt, 0)], np.nan)
            return starts, succ

        a, b = graph(s), graph(p)
        np.testing.assert_array_equal(a[0], b[0])
        np.testing.assert_array_equal(a[1], b[1])
    # The A2 ring is closed: its last segment links back to the first.
    q = ms.metric_scene_from_record(a2[0])
    g = segments(q.road_edge, q.road_edge_valid)
    nseg = int(np.asarray(g["valid"]).sum())
    assert int(np.asarray(g["next"])[nseg - 1]) == 0
