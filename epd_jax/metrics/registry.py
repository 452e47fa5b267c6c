"""Registers the conventional displacement metrics by name (reference-notes §9.6)."""

from __future__ import annotations

import jax.numpy as jnp

from epd_jax.metrics import displacement
from epd_jax.metrics.types import MetricResult, register_metric


def _future(scene, rollouts, current_index: int):
    """(R, N, F, 2) predictions, (N, F, 2) log, (N, F) validity restricted to evaluated agents."""
    c = current_index
    valid = scene.valid[:, c + 1 :] & scene.eval_mask[:, None]
    return rollouts[..., :2], scene.xyzh[:, c + 1 :, :2], valid


@register_metric("min_ade")
def min_ade(scene, rollouts, current_index: int = 10) -> MetricResult:
    """Per-agent minADE over future steps, (N,) with validity = evaluated with a valid future."""
    ade, _, ok = displacement.min_ade_fde(*_future(scene, rollouts, current_index))
    return MetricResult(ade, ok)


@register_metric("min_fde")
def min_fde(scene, rollouts, current_index: int = 10) -> MetricResult:
    """Per-agent minFDE at each agent's last valid future step."""
    _, fde, ok = displacement.min_ade_fde(*_future(scene, rollouts, current_index))
    return MetricResult(fde, ok)


@register_metric("coverage")
def coverage(scene, rollouts, current_index: int = 10) -> MetricResult:
    """Scene coverage: mean pairwise final-position distance over rollouts, evaluated agents."""
    value = displacement.coverage(rollouts[..., :2], scene.eval_mask)
    return MetricResult(value, jnp.any(scene.eval_mask))
