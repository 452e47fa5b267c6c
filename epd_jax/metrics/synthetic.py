"""Synthetic WOMD-like / A2-like scenes for tests and benchmarks (numpy, deterministic by seed).

A straight 4-lane road along +x (lanes at y = +-1.75, +-5.25 m, edges at y = +-7 m, each edge split
into polylines of 30 points) with vehicles following their lanes at smoothly varying speeds (one base speed per lane) and pedestrians walking on the sidewalks.
"""

from __future__ import annotations

import numpy as np

from epd_jax.metrics.config import StepConfig
from epd_jax.metrics.types import MetricScene, make_metric_scene


def _edges(
    x_min: float,
    x_max: float,
    pts_per_poly: int = 30,
    spacing: float = 2.0,
    z: float = 0.0,
    n_side_streets: int = 0,
):
    xs = np.arange(x_min, x_max + spacing, spacing)
    polys = []
    # side-street edges perpendicular to the road (clutter like WOMD's many road-edge polylines)
    ys = 10.0 + np.arange(pts_per_poly) * spacing
    for k, x0 in enumerate(
        np.linspace(x_min + 30, x_max - 30, max(n_side_streets, 1))[:n_side_streets]
    ):
        sgn = 1.0 if k % 2 == 0 else -1.0
        polys.append(np.stack([np.full_like(ys, x0), sgn * ys, np.full_like(ys, z)], 1))
    for i in range(0, len(xs) - 1, pts_per_poly - 1):
        seg = xs[i : i + pts_per_poly]
        if len(seg) < 2:
            continue
        lower = np.stack([seg, np.full_like(seg, -7.0), np.full_like(seg, z)], 1)  # runs +x
        upper = np.stack([seg[::-1], np.full_like(seg, 7.0), np.full_like(seg, z)], 1)  # runs -x
        polys += [lower, upper]
    return polys


def synthetic_scene(
    n_agents: int = 50,
    steps: StepConfig = StepConfig.womd(),
    n_eval: int = 8,
    seed: int = 0,
    n_pedestrians: int = 4,
    z: float = 0.0,
    n_agents_padded: int | None = None,
    edge_spacing: float = 2.0,
    edge_points: int = 30,
    n_side_streets: int = 0,
) -> MetricScene:
    """Builds a realistic-looking synthetic scene.

    Args:
      n_agents: tracks (all valid at the current step, some with gaps elsewhere).
      steps: time layout.
      n_eval: evaluated agents (the first n_eval tracks; ids are shuffled so sorting matters).
      seed: rng seed.
      n_pedestrians: how many of the tracks are pedestrians on the sidewalks.
      z: constant ground elevation.
      n_agents_padded: pad the agent axis.
      edge_spacing, edge_points, n_side_streets: road-edge sampling (m), points per polyline and
        extra perpendicular polylines; (0.5, 726, ~20) resembles a WOMD scene (28 x 726).

    Returns:
      MetricScene (numpy).
    """
    rng = np.random.default_rng(seed)
    t = np.arange(steps.n_total) * steps.dt
    lanes_y = np.array([-5.25, -1.75, 1.75, 5.25])
    lane_speed = rng.uniform(5.0, 13.0, size=4)
    phase = rng.uniform(0, 6, size=4)
    xyzh = np.zeros((n_agents, steps.n_total, 4), np.float64)
    box = np.zeros((n_agents, 3))
    otype = np.ones(n_agents, np.int32)
    for i in range(n_agents):
        if i >= n_agents - n_pedestrians:
            otype[i] = 2
            y0 = rng.choice([-9.0, 9.0])
            v = rng.uniform(0.8, 1.6) * rng.choice([-1, 1])
            x = rng.uniform(-50, 250) + v * t
            y = y0 + 0.2 * np.sin(0.5 * t + rng.uniform(0, 6))
            box[i] = (0.6, 0.6, 1.7)
        else:
            lane = i % 4
            y_a = lanes_y[lane]
            # one base speed per lane, so followers keep their gaps (no collisions in the log)
            v = lane_speed[lane] + 0.8 * np.sin(0.3 * t + phase[lane]) + rng.uniform(-0.2, 0.2)
            x = -40.0 + 18.0 * (i // 4) + rng.uniform(-2, 2) + np.cumsum(v) * steps.dt
            y = y_a + 0.3 * np.sin(0.4 * t + rng.uniform(0, 6))  # lateral wander
            box[i] = (rng.uniform(4.2, 5.2), rng.uniform(1.8, 2.1), 1.6)
        dx, dy = np.gradient(x), np.gradient(y)
        h = np.arctan2(dy, dx)
        xyzh[i] = np.stack([x, y, np.full_like(x, z + box[i, 2] / 2), h], 1)
    valid = np.ones((n_agents, steps.n_total), bool)
    c = steps.current_index
    for i in rng.choice(n_agents, size=max(n_agents // 6, 1), replace=False):
        a = rng.integers(c + 1, steps.n_total - 5)
        valid[i, a : a + rng.integers(2, 8)] = False  # occlusion gap in the future
    for i in rng.choice(n_agents, size=max(n_agents // 8, 1), replace=False):
        valid[i, : rng.integers(1, c)] = False  # late appearance
    xyzh[~valid] = 0.0  # WOMD stores invalid states as 0
    ids = rng.permutation(np.arange(100, 100 + 3 * n_agents))[:n_agents]
    eval_mask = np.zeros(n_agents, bool)
    eval_mask[:n_eval] = True
    x_max = float(np.max(np.abs(xyzh[..., 0]))) + 20.0
    return make_metric_scene(
        xyzh=xyzh,
        valid=valid,
        box=box,
        object_type=otype,
        object_id=ids,
        eval_mask=eval_mask,
        current_index=c,
        road_edges=_edges(-x_max, x_max, edge_points, edge_spacing, z, n_side_streets),
        n_agents=n_agents_padded,
    )


def logged_rollouts(
    scene: MetricScene, steps: StepConfig, n_rollouts: int = 32, noise: float = 0.0, seed: int = 0
) -> np.ndarray:
    """Replays the log (invalid future steps filled by the last valid state) plus optional noise.

    Returns:
      (R, N, F, 4) float32.
    """
    c = steps.current_index
    fut = np.array(scene.xyzh[:, c + 1 :], np.float64)
    v = np.asarray(scene.valid)[:, c + 1 :]
    prev = np.asarray(scene.xyzh)[:, c]
    for j in range(fut.shape[1]):
        fut[:, j] = np.where(v[:, j, None], fut[:, j], prev)
        prev = fut[:, j]
    rng = np.random.default_rng(seed)
    out = np.repeat(fut[None], n_rollouts, 0)
    out[..., :2] += noise * rng.standard_normal(out[..., :2].shape)
    return out.astype(np.float32)


def constant_velocity_rollouts(
    scene: MetricScene,
    steps: StepConfig,
    n_rollouts: int = 32,
    speed_noise: float = 0.0,
    seed: int = 0,
) -> np.ndarray:
    """Constant-velocity extrapolation from the last two history steps (heading kept).

    Returns:
      (R, N, F, 4) float32.
    """
    c = steps.current_index
    x = np.asarray(scene.xyzh, np.float64)
    vel = (x[:, c, :3] - x[:, c - 1, :3]) / steps.dt
    ok = np.asarray(scene.valid)[:, c - 1] & np.asarray(scene.valid)[:, c]
    vel = np.where(ok[:, None], vel, 0.0)
    rng = np.random.default_rng(seed)
    k = np.arange(1, steps.n_sim + 1) * steps.dt
    out = np.zeros((n_rollouts, x.shape[0], steps.n_sim, 4))
    for r in range(n_rollouts):
        scale = 1.0 + speed_noise * rng.standard_normal((x.shape[0], 1, 1))
        out[r, :, :, :3] = x[:, c, None, :3] + scale * vel[:, None, :] * k[None, :, None]
        out[r, :, :, 3] = x[:, c, None, 3]
    return out.astype(np.float32)
