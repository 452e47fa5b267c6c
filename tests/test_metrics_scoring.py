"""WOSAC scoring end to end: hand-built scenes, invariances, 2024 vs 2025, submission checks."""

from __future__ import annotations

import glob

import jax
import numpy as np
import pytest

from epd_jax.metrics import (
    CONFIG_2024,
    CONFIG_2025,
    StepConfig,
    SubmissionError,
    make_metric_scene,
    make_scorer,
    rollouts_from_joint_scenes,
    synthetic,
)

ST = StepConfig.womd()
R = 8
N = 20
PAD = dict(n_agents=N, n_edges=40, edge_points=64, n_lanes=2, lane_points=16, n_signals=2)


def _score(scene, rollouts, cfg):
    return {k: float(v) for k, v in make_scorer(cfg, ST, 8)(scene, rollouts).items()}


def _straight(x0, v, y=0.0, h=0.0, t=ST.n_total):
    k = np.arange(t) * ST.dt
    return np.stack(
        [x0 + v * k * np.cos(h), y + v * k * np.sin(h), np.full(t, 0.8), np.full(t, h)], 1
    )


def _hand_scene(agents, types, eval_mask, signals=None, lanes=(), lane_ids=()):
    """Scene with a straight road (edges y = +-7 along x in [-200, 400]) and the given tracks."""
    xs = np.linspace(-200, 400, 60)
    edges = [
        np.stack([xs, np.full(60, -7.0), np.zeros(60)], 1),
        np.stack([xs[::-1], np.full(60, 7.0), np.zeros(60)], 1),
    ]
    n = len(agents)
    boxes = np.array([[4.8, 2.0, 1.6] if t == 1 else [0.6, 0.6, 1.7] for t in types])
    return make_metric_scene(
        xyzh=np.stack(agents),
        valid=np.ones((n, ST.n_total), bool),
        box=boxes,
        object_type=np.array(types),
        object_id=np.arange(n) + 7,
        eval_mask=np.array(eval_mask),
        current_index=ST.current_index,
        road_edges=edges,
        lanes=lanes,
        lane_ids=lane_ids,
        signals=signals,
        **PAD,
    )


def _rollouts_from(traj_rn):
    """(R, n, T, 4) full trajectories -> (R, N, F, 4) padded rollouts."""
    out = np.zeros((traj_rn.shape[0], N, ST.n_sim, 4), np.float32)
    out[:, : traj_rn.shape[1]] = traj_rn[:, :, ST.current_index + 1 :]
    return out


@pytest.fixture(scope="module")
def synth():
    sc = synthetic.synthetic_scene(N, ST, n_eval=6, seed=3, n_agents_padded=N)
    sc = make_metric_scene(
        xyzh=sc.xyzh,
        valid=sc.valid,
        box=sc.box,
        object_type=sc.object_type,
        object_id=sc.object_id,
        eval_mask=sc.eval_mask,
        current_index=ST.current_index,
        road_edges=[e[m] for e, m in zip(sc.road_edge, sc.road_edge_valid)],
        **PAD,
    )
    return sc


def test_logged_replay_beats_constant_velocity(synth):
    replay = _score(synth, synthetic.logged_rollouts(synth, ST, R), "2024")
    cv = _score(synth, synthetic.constant_velocity_rollouts(synth, ST, R, speed_noise=0.1), "2024")
    assert replay["realism_meta_metric"] > cv["realism_meta_metric"] + 0.02
    assert replay["min_average_displacement_error"] == pytest.approx(0.0, abs=1e-5)
    assert cv["min_average_displacement_error"] > 0.3
    # meta metric = plain weighted sum of the likelihoods; buckets = weighted means
    w = dict(CONFIG_2024.weights)
    meta = sum(w[f] * replay[f + "_likelihood"] for f in w)
    assert replay["realism_meta_metric"] == pytest.approx(meta, rel=1e-5)
    assert replay["map_based_metrics"] == pytest.approx(
        (
            0.1 * replay["distance_to_road_edge_likelihood"]
            + 0.25 * replay["offroad_indication_likelihood"]
        )
        / 0.35,
        rel=1e-5,
    )


def test_invariant_to_rollout_and_agent_order(synth):
    rolls = synthetic.constant_velocity_rollouts(synth, ST, R, speed_noise=0.2, seed=1)
    base = _score(synth, rolls, "2025")
    rng = np.random.default_rng(0)
    perm_r = rng.permutation(R)
    perm_a = rng.permutation(N)
    permuted = jax.tree_util.tree_map(lambda x: x[perm_a] if x.shape[:1] == (N,) else x, synth)
    got = _score(permuted, rolls[perm_r][:, perm_a], "2025")
    for k in base:
        assert got[k] == pytest.approx(base[k], rel=2e-5, abs=1e-6), k


def test_wosac_ade_definition(synth):
    rolls = synthetic.logged_rollouts(synth, ST, R)
    rolls[:, :, :, 0] += np.arange(1, R + 1, dtype=np.float32)[
        :, None, None
    ]  # rollout r off by r+1 m
    out = _score(synth, rolls, "2024")
    ev = np.asarray(synth.eval_mask)
    valid = np.asarray(synth.valid)[ev]
    # history steps count in the denominator with zero error (WOSAC quirk 10)
    frac = (valid[:, ST.current_index + 1 :].sum(1) / valid.sum(1)).mean()
    assert out["min_average_displacement_error"] == pytest.approx(1.0 * frac, rel=1e-4)
    assert out["average_displacement_error"] == pytest.approx((R + 1) / 2 * frac, rel=1e-4)


def test_known_collision_and_offroad_scores():
    # ego 0 drives into a stopped car (collides from t ~ 2.9 s on) in the log and in every rollout
    # except one; ego 1 leaves the road (y from 0 to 9 m) in rollouts only.
    ego0 = _straight(0, 10, y=-3.5)
    stopped = _straight(60, 0, y=-3.5)
    ego1 = _straight(0, 8, y=3.5)
    log = np.stack([ego0, stopped, ego1])
    scene = _hand_scene(list(log), [1, 1, 1], [True, False, True])
    traj = np.repeat(log[None], R, 0).copy()
    traj[0, 0, ST.current_index + 1 :, 1] = -3.5 + 0.0 * traj[0, 0, ST.current_index + 1 :, 1]
    traj[0, 0, ST.current_index + 1 :, 0] = np.minimum(traj[0, 0, ST.current_index + 1 :, 0], 40.0)
    drift = np.linspace(0, 5.5, ST.n_sim)
    traj[:, 2, ST.current_index + 1 :, 1] = 3.5 + drift  # bottom corners cross y = 7
    out = _score(scene, _rollouts_from(traj), "2024")
    a = 0.001
    ll_col = [np.log((R - 1 + a) / (R + 2 * a)), np.log((R + a) / (R + 2 * a))]
    assert out["collision_indication_likelihood"] == pytest.approx(
        np.exp(np.mean(ll_col)), rel=1e-5
    )
    assert out["simulated_collision_rate"] == pytest.approx((R - 1) / (2 * R))
    ll_off = [np.log((R + a) / (R + 2 * a)), np.log(a / (R + 2 * a))]
    assert out["offroad_indication_likelihood"] == pytest.approx(np.exp(np.mean(ll_off)), rel=1e-5)
    assert out["simulated_offroad_rate"] == pytest.approx(0.5)
    # both evaluated agents are vehicles: the vehicle rates are the rates
    assert out["vehicle_collision_rate"] == pytest.approx((R - 1) / (2 * R))
    assert out["vehicle_offroad_rate"] == pytest.approx(0.5)
    # ego 1 a pedestrian (0.6 m box: its corners still cross y = 7): it still counts in the
    # all-agent off-road rate, not in the vehicle rates, which are ego 0's alone
    ped = _hand_scene(list(log), [1, 1, 2], [True, False, True])
    out = _score(ped, _rollouts_from(traj), "2024")
    assert out["simulated_offroad_rate"] == pytest.approx(0.5)
    assert out["vehicle_offroad_rate"] == pytest.approx(0.0)
    assert out["vehicle_collision_rate"] == pytest.approx((R - 1) / R)
    assert out["simulated_collision_rate"] == pytest.approx((R - 1) / (2 * R))


def _tl_scene(eval_types):
    """A red light at x = 150 on a surface lane along y = 0; the ego runs it in every rollout but
    stops at x = 140 in the log; an optional pedestrian is evaluated too."""
    lane = np.stack([np.arange(100, 201, 10.0), np.zeros(11)], 1)
    signals = [{77: (4, 150.0, 0.0)} for _ in range(ST.n_total)]
    k = np.arange(ST.n_total) * ST.dt
    ego_log = _straight(100, 0, y=0.0)
    ego_log[:, 0] = np.minimum(100 + 10 * k, 140.0)
    agents = [ego_log, _straight(0, 0, y=-30.0)]
    types = [1, 2]
    scene = _hand_scene(
        agents[: len(eval_types)] + agents[len(eval_types) :],
        types,
        [True, len(eval_types) > 1],
        signals=signals,
        lanes=[lane],
        lane_ids=[77],
    )
    traj = np.repeat(np.stack(agents)[None], R, 0).copy()
    traj[:, 0, :, 0] = 100.5 + 10 * k  # crosses x = 150 near t = 5 s
    return scene, _rollouts_from(traj)


def test_red_light_violation_and_2024_vs_2025():
    scene, rolls = _tl_scene([1, 2])
    s24, s25 = _score(scene, rolls, "2024"), _score(scene, rolls, "2025")
    a = 0.001
    # vehicle: log False, all rollouts True; pedestrian forced False but counted (quirk)
    ll = [np.log(a / (R + 2 * a)), np.log((R + a) / (R + 2 * a))]
    assert s25["traffic_light_violation_likelihood"] == pytest.approx(np.exp(np.mean(ll)), rel=1e-5)
    assert s25["simulated_traffic_light_violation_rate"] == pytest.approx(0.5)
    assert "traffic_light_violation_likelihood" not in s24
    assert "simulated_traffic_light_violation_rate" not in s24
    w = dict(CONFIG_2025.weights)
    assert s25["map_based_metrics"] == pytest.approx(
        (
            0.05 * s25["distance_to_road_edge_likelihood"]
            + 0.25 * s25["offroad_indication_likelihood"]
            + 0.05 * s25["traffic_light_violation_likelihood"]
        )
        / 0.35,
        rel=1e-5,
    )
    assert s25["realism_meta_metric"] == pytest.approx(
        sum(w[f] * s25[f + "_likelihood"] for f in w), rel=1e-5
    )
    for f in (
        "linear_speed",
        "angular_speed",
        "distance_to_nearest_object",
        "offroad_indication",
        "distance_to_road_edge",
    ):
        assert s24[f + "_likelihood"] == pytest.approx(s25[f + "_likelihood"], rel=1e-6)


def test_2025_ttc_only_on_vehicles():
    scene, rolls = _tl_scene([1, 2])
    ped_only = jax.tree_util.tree_map(lambda x: x, scene)
    ped_only = type(scene)(**{**scene.__dict__, "eval_mask": np.eye(N, dtype=bool)[1]})
    s24, s25 = _score(ped_only, rolls, "2024"), _score(ped_only, rolls, "2025")
    assert np.isfinite(s24["time_to_collision_likelihood"])
    assert np.isnan(s25["time_to_collision_likelihood"])  # empty mask -> NaN (quirk 12)


def test_submission_validation(synth):
    sim_ids = np.asarray(synth.object_id)[np.asarray(synth.sim_mask)]
    rng = np.random.default_rng(0)

    def joint(ids, f=ST.n_sim):
        return {
            "object_id": ids,
            **{
                k: rng.normal(size=(len(ids), f))
                for k in ("center_x", "center_y", "center_z", "heading")
            },
        }

    good = [joint(rng.permutation(sim_ids)) for _ in range(32)]
    out = rollouts_from_joint_scenes(synth, "sc", good, ST.n_sim)
    row = int(np.nonzero(np.asarray(synth.object_id) == good[3]["object_id"][0])[0][0])
    np.testing.assert_allclose(out[3, row, :, 1], good[3]["center_y"][0].astype(np.float32))
    with pytest.raises(SubmissionError, match="scenario_id"):
        rollouts_from_joint_scenes(synth, "", good, ST.n_sim)
    with pytest.raises(SubmissionError, match="31 joint scenes"):
        rollouts_from_joint_scenes(synth, "sc", good[:31], ST.n_sim)
    with pytest.raises(SubmissionError, match="missing"):
        rollouts_from_joint_scenes(synth, "sc", good[:31] + [joint(sim_ids[1:])], ST.n_sim)
    with pytest.raises(SubmissionError, match="not sim agents"):
        rollouts_from_joint_scenes(
            synth, "sc", good[:31] + [joint(np.r_[sim_ids, 99999])], ST.n_sim
        )
    with pytest.raises(SubmissionError, match="duplicate"):
        rollouts_from_joint_scenes(
            synth, "sc", good[:31] + [joint(np.r_[sim_ids, sim_ids[:1]])], ST.n_sim
        )
    with pytest.raises(SubmissionError, match="shape"):
        rollouts_from_joint_scenes(synth, "sc", good[:31] + [joint(sim_ids, 79)], ST.n_sim)


def test_no_retrace_on_second_call(synth):
    fn = make_scorer("2024", ST, 8)
    rolls = synthetic.logged_rollouts(synth, ST, R)
    fn(synth, rolls)
    n = fn._cache_size()
    fn(synth, rolls + 0.5)
    assert fn._cache_size() == n == 1


def test_real_womd_replay_beats_constant_velocity():
    from conftest import shared_path

    from data_prep import waymo
    from epd_jax.metrics.scene import metric_scene_from_scenario

    path = sorted(
        glob.glob(str(shared_path("data", "real", "womd", "scenario_proto")) + "/*.tfrecord")
    )[0]
    _, msg = next(waymo.read_scenarios(path))
    scene = metric_scene_from_scenario(msg, ST)
    assert int(np.sum(scene.eval_mask)) == 4 and int(np.sum(scene.sim_mask)) == 50
    fn = make_scorer("2025", ST, 4)
    replay = fn(scene, synthetic.logged_rollouts(scene, ST, 4))
    cv = fn(scene, synthetic.constant_velocity_rollouts(scene, ST, 4, speed_noise=0.1))
    assert float(replay["realism_meta_metric"]) > float(cv["realism_meta_metric"]) + 0.1
    assert float(replay["min_average_displacement_error"]) == pytest.approx(0.0, abs=1e-4)
