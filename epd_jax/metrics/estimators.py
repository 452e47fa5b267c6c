"""Histogram and Bernoulli log-likelihood estimators (metrics-and-formats-notes WOSAC §5.1, §5.2)."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from epd_jax.metrics.config import HistogramSpec


def histogram_bins(x, edges: np.ndarray):
    """Bin index of each value: clip into [min, max], left-closed bins, last bin closed, NaN -> last.

    Args:
      x: (...) values; edges: (K + 1,) float32 edges.

    Returns:
      (...) int32 bin index in [0, K).
    """
    k = len(edges) - 1
    xc = jnp.clip(x, edges[0], edges[-1])
    inner = jnp.asarray(edges[1:-1]).reshape((1,) * jnp.ndim(xc) + (-1,))
    idx = jnp.sum((xc[..., None] >= inner).astype(jnp.int32), axis=-1)
    return jnp.where(jnp.isnan(x), k - 1, idx)


def histogram_log_likelihood(sim, log, spec: HistogramSpec, alpha: float):
    """Per-object histogram over all rollouts and steps, evaluated at the logged values.

    ``independent_timesteps: true``: the sample set of object m is every sim value sim[:, m, :]
    (R x F values, NaN included, whatever the validity), p(k) = (count_k + alpha) / (N + K alpha).

    Args:
      sim: (R, M, F) simulated feature values; log: (M, F) logged values.

    Returns:
      (M, F) log p(bin(log)).
    """
    edges = spec.edges()
    k = spec.bins
    bs = histogram_bins(sim, edges)  # (R, M, F)
    onehot = (bs[..., None] == jnp.arange(k).reshape(1, 1, 1, k)).astype(
        jnp.float32
    )  # (R, M, F, K)
    counts = jnp.sum(onehot, axis=(0, 2))  # (M, K)
    n = sim.shape[0] * sim.shape[2]
    logp = jnp.log((counts + alpha) / (n + k * alpha))
    bl = histogram_bins(log, edges)  # (M, F)
    return jnp.take_along_axis(logp, bl, axis=1)


def bernoulli_log_likelihood(sim, log, alpha: float):
    """Per-object Bernoulli estimate over rollouts: log((#{r: sim_r = log} + a) / (R + 2 a)).

    Args:
      sim: (R, M) bool; log: (M,) bool.

    Returns:
      (M,) log-likelihood.
    """
    match = jnp.sum((sim == log[None]).astype(jnp.float32), axis=0)
    return jnp.log((match + alpha) / (sim.shape[0] + 2 * alpha))


def masked_mean(x, mask):
    """Sum over mask / |mask|; an empty mask gives NaN (quirk 12)."""
    return jnp.sum(jnp.where(mask, x, 0.0)) / jnp.sum(mask.astype(jnp.float32))
