"""Reference predictors run through the same post-processing-free path as the model's futures.

Each returns global-frame rollouts for one scene record (reference-notes §9, issue "Evaluation" item 7):
  * ``constant_velocity``: every agent keeps its current velocity (scene frame ``agent_x[:, -1, 3:5]``)
    and heading;
  * ``logged_replay``: the logged future, S identical copies: a reference (the log scored as if it
    were a simulation), not a ceiling; the log's gaps are filled without creating contacts;
  * ``logged_with_noise``: the logged future plus i.i.d. Gaussian position noise per sample.

Shapes: S samples, A agents (padded), T future steps. Outputs are numpy float64 dicts with
``global_xy (S, A, T, 2)`` and ``global_heading (S, A, T)``; padded agents hold their current pose
(constant velocity); the logged ones fill the log's gaps as ``_logged_future`` says.
"""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np

from epd_jax import geometry


def _to_global(record: Mapping[str, Any], scene_xy: np.ndarray, scene_heading: np.ndarray):
    origin = np.asarray(record["global_origin"], np.float64)
    theta = float(record["global_theta"])
    return (
        geometry.from_frame(scene_xy.astype(np.float64), origin, theta),
        geometry.wrap_angle(scene_heading.astype(np.float64) + theta),
    )


def constant_velocity(
    record: Mapping[str, Any], num_samples: int, dt: float = 0.1, num_steps: int | None = None
) -> dict[str, np.ndarray]:
    """Constant-velocity extrapolation from the current step.

    Args:
      record: scene record (``epd_jax.schema``).
      num_samples: S (all copies are identical: the baseline is deterministic).
      dt: step (s).
      num_steps: T (default: the record's future steps).

    Returns:
      dict with global_xy (S, A, T, 2), global_heading (S, A, T).
    """
    cur = np.asarray(record["agent_x"], np.float64)[:, -1]  # (A, 5)
    t = int(num_steps or np.asarray(record["agent_y"]).shape[1])
    k = np.arange(1, t + 1) * dt
    xy = cur[:, None, :2] + cur[:, None, 3:5] * k[None, :, None]  # (A, T, 2)
    head = np.broadcast_to(cur[:, None, 2], xy.shape[:2])
    gxy, gh = _to_global(record, xy, head)
    return {
        "global_xy": np.broadcast_to(gxy, (num_samples,) + gxy.shape).copy(),
        "global_heading": np.broadcast_to(gh, (num_samples,) + gh.shape).copy(),
    }


# Where the log has no pose, replayed context agents are moved this far from the scene (metres,
# scene frame), each to its own spot: a held pose would be a box standing where the logged agent is
# not (WOSAC simulates every agent at every step), colliding with the others.
AWAY_M = 2.0e3  # far beyond any interaction radius, still exact to ~1e-4 m in float32
AWAY_SPACING_M = 100.0
SCORED_CATEGORY = 2  # schema.TRACK_CATEGORIES: SCORED 2, FOCAL 3 (evaluated with the AV)


def _logged_future(record: Mapping[str, Any]):
    """Logged future (A, T, 2) / (A, T) in the scene frame, with the log's gaps filled so that they
    create no contacts the log does not have.

    At a gap, an evaluated agent (the AV and categories >= SCORED) holds its last valid pose: its
    own features at every step are scored, and a pose far away would read as off-road and
    teleporting. A context agent is moved out of the scene (``AWAY_M`` plus its own spot): held, it
    stands as a parked box in the others' way (WOMD 637f20cafde22ff8: collision likelihood 0.126
    and realism 0.602 held, 1.0 and 0.848 moved; ``tests/test_baselines_subsets.py``)."""
    x = np.asarray(record["agent_x"], np.float64)
    y = np.asarray(record["agent_y"], np.float64)
    mask = np.asarray(record["agent_y_mask"], bool)
    poses = np.concatenate([x[:, -1:, :3], y[:, :, :3]], axis=1)  # (A, 1 + T, 3)
    valid = np.concatenate([np.ones((x.shape[0], 1), bool), mask], axis=1)
    idx = np.where(valid, np.arange(valid.shape[1])[None, :], 0)
    idx = np.maximum.accumulate(idx, axis=1)
    held = np.take_along_axis(poses, idx[..., None], axis=1)[:, 1:]
    a = x.shape[0]
    evaluated = np.asarray(record["agent_category"]) >= SCORED_CATEGORY
    evaluated[int(record["av_index"])] = True
    away = np.stack([AWAY_M + AWAY_SPACING_M * np.arange(a), np.full(a, AWAY_M)], -1)
    move = ~mask & ~evaluated[:, None]
    return np.where(move[..., None], away[:, None, :], held[..., :2]), held[..., 2]


def logged_replay(record: Mapping[str, Any], num_samples: int) -> dict[str, np.ndarray]:
    """The logged future, ``num_samples`` identical copies."""
    xy, head = _logged_future(record)
    gxy, gh = _to_global(record, xy, head)
    return {
        "global_xy": np.broadcast_to(gxy, (num_samples,) + gxy.shape).copy(),
        "global_heading": np.broadcast_to(gh, (num_samples,) + gh.shape).copy(),
    }


def logged_with_noise(
    record: Mapping[str, Any], num_samples: int, sigma: float = 0.5, seed: int = 0
) -> dict[str, np.ndarray]:
    """The logged future plus N(0, sigma^2) position noise, independent per sample, agent and step."""
    xy, head = _logged_future(record)
    rng = np.random.default_rng(seed)
    noisy = xy[None] + rng.normal(scale=sigma, size=(num_samples,) + xy.shape)
    gxy, gh = _to_global(record, noisy, np.broadcast_to(head, (num_samples,) + head.shape))
    return {"global_xy": gxy, "global_heading": gh}


BASELINES = {
    "constant_velocity": constant_velocity,
    "logged_replay": logged_replay,
    "logged_with_noise": logged_with_noise,
}
