"""Conventional displacement metrics and coverage (reference-notes §9.6), future steps only."""

from __future__ import annotations

import jax.numpy as jnp


def min_ade_fde(pred_xy, log_xy, valid):
    """Per-agent minADE / minFDE over the simulated steps (the usual, non-WOSAC definition).

    Args:
      pred_xy: (R, M, F, 2) predictions; log_xy: (M, F, 2) ground truth; valid: (M, F) bool.

    Returns:
      min_ade (M,), min_fde (M,) (FDE at each agent's last valid step), agent_valid (M,) bool.
    """
    err = jnp.sqrt(jnp.sum((pred_xy - log_xy[None]) ** 2, -1))  # (R, M, F)
    vf = valid.astype(jnp.float32)[None]
    cnt = jnp.sum(vf, -1)
    ade = jnp.sum(jnp.where(vf > 0, err, 0.0), -1) / jnp.maximum(cnt, 1.0)  # (R, M)
    f = valid.shape[-1]
    last = f - 1 - jnp.argmax(valid[:, ::-1], axis=-1)  # (M,)
    fde = jnp.take_along_axis(
        err, jnp.broadcast_to(last[None, :, None], err.shape[:2] + (1,)), axis=-1
    )[..., 0]
    ok = jnp.any(valid, -1)
    return jnp.min(ade, 0), jnp.min(fde, 0), ok


def coverage(pred_xy, agent_valid):
    """Mean pairwise distance between the rollouts' final positions, averaged over agents.

    Args:
      pred_xy: (R, M, F, 2); agent_valid: (M,) bool.

    Returns:
      () scene coverage (mean over the R(R-1)/2 pairs r < r', then over valid agents).
    """
    q = pred_xy[:, :, -1]  # (R, M, 2)
    d = jnp.sqrt(jnp.sum((q[:, None] - q[None]) ** 2, -1))  # (R, R, M)
    r = q.shape[0]
    per_agent = jnp.sum(d, axis=(0, 1)) / (r * (r - 1))  # each pair twice
    return jnp.sum(jnp.where(agent_valid, per_agent, 0.0)) / jnp.sum(agent_valid)
