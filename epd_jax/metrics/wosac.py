"""WOSAC scoring: features of the log and of every rollout, likelihoods, buckets, meta metric, ADE.

Entry points:
  * ``score_scenario(scene, rollouts, config, steps)``: one scenario, numpy/jnp in, dict of floats.
  * ``make_scorer(config, steps, max_eval)``: a jitted ``(scene, rollouts) -> dict``; vmap-able.
  * ``make_batch_scorer(...)``: the same, vmapped over a leading scenario axis.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from epd_jax.metrics import estimators, features
from epd_jax.metrics.config import BUCKETS, StepConfig, WosacConfig, get_config
from epd_jax.metrics.types import MetricResult, MetricScene, MetricSceneError, register_metric

VEHICLE = 1
_FIELD = {
    f: f"{f}_likelihood"
    for f in (
        "linear_speed",
        "linear_acceleration",
        "angular_speed",
        "angular_acceleration",
        "distance_to_nearest_object",
        "collision_indication",
        "time_to_collision",
        "distance_to_road_edge",
        "offroad_indication",
        "traffic_light_violation",
    )
}


def _eval_order(scene: MetricScene, max_eval: int):
    """Evaluated agents sorted by id, padded to ``max_eval``; plus the TTC agent order (evaluated
    first by id, then the others in track order)."""
    n = scene.eval_mask.shape[0]
    big = jnp.iinfo(jnp.int32).max
    order = jnp.argsort(jnp.where(scene.eval_mask, scene.object_id, big), stable=True)
    eval_idx = order[:max_eval]
    eval_valid = scene.eval_mask[eval_idx]
    rank = jnp.zeros((n,), jnp.int32).at[order].set(jnp.arange(n, dtype=jnp.int32))
    ttc_perm = jnp.argsort(jnp.where(scene.eval_mask, rank, n + jnp.arange(n)), stable=True)
    return eval_idx, eval_valid, ttc_perm


def _trajectory_features(scene, xyzh, valid, eval_idx, ttc_perm, steps: StepConfig):
    """Per-step features of one trajectory set (the log or one rollout), future steps only; the
    road-edge features are computed separately over all rollouts at once (``_road_edge``).

    Args:
      xyzh: (N, T, 4) full trajectories; valid: (N, T) trajectory validity (False off sim agents).

    Returns:
      dict of (M, F) arrays.
    """
    c = steps.current_index
    xe = xyzh[eval_idx]
    speed, accel, ang_speed, ang_accel = features.kinematics(xe, steps.dt)
    s2 = features.speed_2d(xyzh, steps.dt)[:, c + 1 :]
    xf, vf = xyzh[:, c + 1 :], valid[:, c + 1 :]
    box = scene.box
    xef, vef, be = xf[eval_idx], vf[eval_idx], box[eval_idx]
    d_obj = features.distance_to_nearest_object(xef, be, eval_idx, vef, xf, box, vf)
    ttc = features.time_to_collision(
        xef, be, s2[eval_idx], xf[ttc_perm], box[ttc_perm], s2[ttc_perm], vf[ttc_perm]
    )
    out = dict(
        linear_speed=speed[:, c + 1 :],
        linear_acceleration=accel[:, c + 1 :],
        angular_speed=ang_speed[:, c + 1 :],
        angular_acceleration=ang_accel[:, c + 1 :],
        distance_to_nearest_object=d_obj,
        collision=d_obj < 0,
        time_to_collision=ttc,
    )
    return out


def _traffic_light(scene, xy, valid, c: int):
    """(..., M, T, 2) centres, (..., M, T) validity -> (..., M, F) violations (all rollouts at
    once, outside the per-rollout loop, so its sparse/full ``lax.cond`` stays a real branch)."""
    tl = features.traffic_light_violation(
        xy,
        valid,
        scene.lane_xy,
        scene.lane_valid,
        scene.signal_lane,
        scene.signal_state,
        scene.signal_stop,
    )
    return tl[..., c + 1 :]


def _road_edge(xyzh_f, box_e, valid_f, seg, edge_prune: bool):
    """Road-edge distance and offroad for (..., M, F, 4) future states of the evaluated objects.

    Done over all rollouts at once, outside the per-rollout loop, so that the certified pruned
    search has a single ``lax.cond`` fallback that is never turned into a select by vmap.
    """
    box = jnp.broadcast_to(box_e, xyzh_f.shape[:-2] + (3,))
    d = features.distance_to_road_edge(xyzh_f, box, valid_f, seg, prune=edge_prune)
    return d, d > 0


def _score(
    scene: MetricScene,
    rollouts,
    *,
    config: WosacConfig,
    steps: StepConfig,
    max_eval: int,
    rollout_chunk: int,
    edge_prune: bool,
):
    """Un-jitted core of ``make_scorer`` (one scenario). rollouts: (R, N, F, 4)."""
    c, f_steps = steps.current_index, steps.n_sim
    r = rollouts.shape[0]
    xyzh = scene.xyzh.astype(jnp.float32)
    sim = scene.sim_mask
    log_valid = scene.valid & sim[:, None]
    eval_idx, eval_valid, ttc_perm = _eval_order(scene, max_eval)
    seg = features.road_edge_segments(scene.road_edge.astype(jnp.float32), scene.road_edge_valid)
    feat = functools.partial(
        _trajectory_features, scene, eval_idx=eval_idx, ttc_perm=ttc_perm, steps=steps
    )
    log_f = feat(xyzh, log_valid)
    box_e = scene.box[eval_idx]
    # The padding slots of the evaluated agents (up to max_eval) are masked here: their rows are
    # other agents' tracks or all zeros, and zeros lie kilometres from a WOMD or A2 map, which
    # would send the pruned road-edge search to its exhaustive fallback (their values are
    # masked out of every score anyway).
    log_f["distance_to_road_edge"], log_f["offroad"] = _road_edge(
        xyzh[eval_idx, c + 1 :],
        box_e,
        log_valid[eval_idx, c + 1 :] & eval_valid[:, None],
        seg,
        edge_prune,
    )
    sim_valid = (
        jnp.concatenate(
            [scene.valid[:, : c + 1], jnp.ones((scene.valid.shape[0], f_steps), bool)], 1
        )
        & sim[:, None]
    )

    def one_rollout(roll):
        full = jnp.concatenate([xyzh[:, : c + 1], roll.astype(jnp.float32)], axis=1)
        return feat(full, sim_valid)

    sim_f = jax.lax.map(one_rollout, rollouts, batch_size=rollout_chunk)  # dict of (R, M, F)
    roll_e = rollouts[:, eval_idx].astype(jnp.float32)  # (R, M, F, 4)
    sim_f["distance_to_road_edge"], sim_f["offroad"] = _road_edge(
        roll_e,
        box_e,
        jnp.broadcast_to(eval_valid[None, :, None], roll_e.shape[:-1]),
        seg,
        edge_prune,
    )
    if config.traffic_light:
        log_f["traffic_light"] = _traffic_light(
            scene, xyzh[eval_idx, :, :2], log_valid[eval_idx], c
        )
        hist_e = jnp.broadcast_to(
            xyzh[None, eval_idx, : c + 1, :2], (r, eval_idx.shape[0], c + 1, 2)
        )
        xy_e = jnp.concatenate([hist_e, roll_e[..., :2]], axis=2)  # (R, M, T, 2)
        sim_f["traffic_light"] = _traffic_light(
            scene, xy_e, jnp.broadcast_to(sim_valid[None, eval_idx], xy_e.shape[:-1]), c
        )

    V = log_valid[eval_idx][:, c + 1 :] & eval_valid[:, None]  # (M, F)
    S, A = features.kinematic_masks(V)
    is_vehicle = (scene.object_type[eval_idx] == VEHICLE) & eval_valid
    masks = dict(
        linear_speed=S,
        linear_acceleration=A,
        angular_speed=S,
        angular_acceleration=A,
        distance_to_nearest_object=V,
        distance_to_road_edge=V,
        time_to_collision=V & is_vehicle[:, None] if config.ttc_vehicles_only else V,
    )
    scores = {}
    for name, mask in masks.items():
        ll = estimators.histogram_log_likelihood(
            sim_f[name], log_f[name], config.hist(name), config.hist_alpha
        )
        scores[name] = jnp.exp(estimators.masked_mean(ll, mask))

    n_eval = jnp.sum(eval_valid.astype(jnp.float32))
    rates = {}

    def bernoulli(name, key, obj_mask, rate_name, rate_mask=None):
        m = V & obj_mask[:, None]
        sim_ind = jnp.any(sim_f[key] & m[None], axis=-1)  # (R, M)
        log_ind = jnp.any(log_f[key] & m, axis=-1)
        ll = estimators.bernoulli_log_likelihood(sim_ind, log_ind, config.bernoulli_alpha)
        scores[name] = jnp.exp(jnp.sum(jnp.where(eval_valid, ll, 0.0)) / n_eval)
        rm = V if rate_mask is None else rate_mask
        rate_ind = jnp.any(sim_f[key] & rm[None], axis=-1) & eval_valid[None]
        rates[rate_name] = jnp.sum(rate_ind.astype(jnp.float32)) / (r * n_eval)

    bernoulli("collision_indication", "collision", eval_valid, "simulated_collision_rate")
    bernoulli("offroad_indication", "offroad", eval_valid, "simulated_offroad_rate")
    # The same rates over the evaluated vehicles only (not part of WOSAC): pedestrians and
    # cyclists legitimately leave the drivable area, so the all-agent off-road rate cannot show
    # what a vehicles-only guidance cost does. NaN for a scene without an evaluated vehicle.
    n_veh = jnp.sum(is_vehicle.astype(jnp.float32))
    for key, rate_name in (
        ("collision", "vehicle_collision_rate"),
        ("offroad", "vehicle_offroad_rate"),
    ):
        ind = jnp.any(sim_f[key] & V[None], axis=-1) & is_vehicle[None]
        rates[rate_name] = jnp.where(
            n_veh > 0, jnp.sum(ind.astype(jnp.float32)) / (r * jnp.maximum(n_veh, 1.0)), jnp.nan
        )
    if config.traffic_light:
        bernoulli(
            "traffic_light_violation",
            "traffic_light",
            is_vehicle,
            "simulated_traffic_light_violation_rate",
        )

    out = {_FIELD[k]: v for k, v in scores.items()}
    meta = sum(config.weight(k) * scores[k] for k in config.features)
    out["realism_meta_metric"] = meta
    for bucket, members in BUCKETS.items():
        members = [k for k in members if k in config.features]
        w = sum(config.weight(k) for k in members)
        out[bucket] = sum(config.weight(k) * scores[k] for k in members) / w
    out.update(rates)

    # ADE / minADE exactly as WOSAC: history inside numerator and denominator, scene-level min.
    vfull = scene.valid[eval_idx] & eval_valid[:, None]  # (M, T)
    p_log = xyzh[eval_idx][..., :3]
    p_sim = jnp.concatenate(
        [
            jnp.broadcast_to(p_log[None, :, : c + 1], (r,) + p_log[:, : c + 1].shape),
            rollouts[:, eval_idx, :, :3].astype(jnp.float32),
        ],
        axis=2,
    )
    err = jnp.sqrt(jnp.sum((p_sim - p_log[None]) ** 2, -1))  # (R, M, T)
    ade = (
        jnp.sum(jnp.where(vfull[None], err, 0.0), -1)
        / jnp.maximum(jnp.sum(vfull.astype(jnp.float32), -1), 1.0)[None]
    )  # (R, M)
    per_rollout = jnp.sum(jnp.where(eval_valid[None], ade, 0.0), -1) / n_eval
    out["average_displacement_error"] = jnp.mean(per_rollout)
    out["min_average_displacement_error"] = jnp.min(per_rollout)
    return out


@functools.lru_cache(maxsize=None)
def make_scorer(
    config: WosacConfig | str = "2024",
    steps: StepConfig = StepConfig.womd(),
    max_eval: int = 16,
    rollout_chunk: int = 8,
    edge_prune: bool = True,
    batched: bool = False,
):
    """Builds the jitted scorer ``fn(scene, rollouts) -> dict`` of WOSAC fields.

    Args:
      config: a WosacConfig or its name ("2024" paper, "2025" current).
      steps: the time layout (StepConfig.womd() / .a2() / .womd_homogenized()).
      max_eval: static number of evaluated-agent slots (>= the scene's evaluated agents).
      rollout_chunk: rollouts processed together (memory vs speed).
      edge_prune: certified pruned road-edge search (exact; falls back to exhaustive search).
      batched: map over a leading scenario axis of both arguments. ``lax.map`` rather than vmap:
        on CPU it costs nothing, and it keeps the road-edge fallback a real branch.

    Returns:
      A jitted function; fields are float32 scalars (or (B,) when batched).
    """
    cfg = get_config(config) if isinstance(config, str) else config
    fn = functools.partial(
        _score,
        config=cfg,
        steps=steps,
        max_eval=max_eval,
        rollout_chunk=rollout_chunk,
        edge_prune=edge_prune,
    )
    if batched:
        single = fn
        fn = lambda scenes, rolls: jax.lax.map(lambda a: single(*a), (scenes, rolls))
    return jax.jit(fn)


def make_batch_scorer(
    config="2024",
    steps: StepConfig = StepConfig.womd(),
    max_eval: int = 16,
    rollout_chunk: int = 8,
    edge_prune: bool = True,
    vmap: bool = False,
):
    """Scorer over a leading scenario axis of scenes and rollouts (equal padded sizes).

    ``vmap=True`` vectorises over scenarios (for accelerators; use ``edge_prune=False`` there, since
    vmap turns the pruning fallback into a select that evaluates both branches); the default maps
    sequentially, which is as fast on CPU.
    """
    if vmap:
        cfg = get_config(config) if isinstance(config, str) else config
        return jax.jit(
            jax.vmap(
                functools.partial(
                    _score,
                    config=cfg,
                    steps=steps,
                    max_eval=max_eval,
                    rollout_chunk=rollout_chunk,
                    edge_prune=edge_prune,
                )
            )
        )
    return make_scorer(config, steps, max_eval, rollout_chunk, edge_prune, True)


def check_inputs(
    scene: MetricScene, rollouts, steps: StepConfig, max_eval: int, where: str = "score_scenario"
) -> None:
    """Raises on shapes that do not match ``steps`` or more evaluated agents than ``max_eval``."""
    scene.validate(where)
    n, t = np.shape(scene.valid)
    if t != steps.n_total:
        raise MetricSceneError(f"{where}: scene has {t} steps, config expects {steps.n_total}")
    shape = tuple(np.shape(rollouts))
    if len(shape) != 4 or shape[1:] != (n, steps.n_sim, 4):
        raise MetricSceneError(
            f"{where}: rollouts have shape {shape}, expected (R, {n}, {steps.n_sim}, 4)"
        )
    n_eval = int(np.sum(np.asarray(scene.eval_mask)))
    if n_eval > max_eval:
        raise MetricSceneError(f"{where}: {n_eval} evaluated agents exceed max_eval={max_eval}")
    if not np.all(np.isfinite(np.asarray(rollouts)[:, np.asarray(scene.sim_mask)])):
        raise MetricSceneError(f"{where}: rollouts of sim agents contain non-finite values")


def score_scenario(
    scene: MetricScene,
    rollouts,
    config="2024",
    steps: StepConfig = StepConfig.womd(),
    max_eval: int = 16,
) -> dict:
    """WOSAC scores of one scenario (validated, jitted, returns Python floats).

    Args:
      scene: un-batched MetricScene.
      rollouts: (R, N, F, 4) x, y, z, heading aligned with the scene's agents (see
        ``rollouts_from_joint_scenes``); rows of non-sim agents are ignored.
      config: "2024" (paper) or "2025" (or a WosacConfig).
      steps: time layout.
      max_eval: evaluated-agent slots (padding; does not change results).

    Returns:
      dict with ``<feature>_likelihood``, ``kinematic_metrics``, ``interactive_metrics``,
      ``map_based_metrics``, ``realism_meta_metric``, ``average_displacement_error``,
      ``min_average_displacement_error``, ``simulated_collision_rate``, ``simulated_offroad_rate``
      (and ``vehicle_collision_rate`` / ``vehicle_offroad_rate``: the same over vehicles only)
      (and ``simulated_traffic_light_violation_rate`` for 2025).
    """
    check_inputs(scene, rollouts, steps, max_eval)
    out = make_scorer(config, steps, max_eval)(
        jax.tree_util.tree_map(jnp.asarray, scene), jnp.asarray(rollouts, jnp.float32)
    )
    return {k: float(v) for k, v in out.items()}


def _as_results(out: dict) -> dict:
    return {k: MetricResult(v, jnp.isfinite(v)) for k, v in out.items()}


@register_metric("wosac_2024")
def wosac_2024(scene, rollouts, steps: StepConfig = StepConfig.womd(), max_eval: int = 16):
    """All WOSAC 2024 fields as MetricResults."""
    return _as_results(make_scorer("2024", steps, max_eval)(scene, rollouts))


@register_metric("wosac_2025")
def wosac_2025(scene, rollouts, steps: StepConfig = StepConfig.womd(), max_eval: int = 16):
    """All WOSAC 2025 fields as MetricResults."""
    return _as_results(make_scorer("2025", steps, max_eval)(scene, rollouts))
