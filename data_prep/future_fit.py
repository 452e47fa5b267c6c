"""Future fitting: Bayesian linear regression of degree-6 futures (reference-notes §2.6), train/val only.

The degree (6 by default) is that of the priors' future precisions (``load_priors(...,
fut_degree=d)``); everything below holds for any degree d with P = d + 1 coefficients.

For each agent with >= 1 observation in steps current..end, all its observed samples from the current
step on (current included) are fitted with a degree-6 monomial in seconds since the current step,
relative to the first sample's position p0:

* position rows for every sample; velocity rows (time derivative) for samples with index >= s_v,
  s_v = 15 for the AV and min(15, N - 1) for the others (the first 15 future velocities are ignored);
* position noise: AV constant ego covariance (degree-6 entry of ``ego_6s.json``), its last sample's
  covariance divided by 16; others the polar model w.r.t. the AV's pose at the same step; velocity
  noise: AV (0.5, 0.1) m/s (lon, lat) rotated by its heading, others 4 m/s isotropic;
* posterior mean with the monomial prior (1e8 intercept, prior mean 0), converted to Bernstein control
  points on the 6 s horizon (coefficient k scaled by 6^k), plus p0.

Vectorised over agents: samples are padded to the T - current future steps with zero weights.

Dimension letters: A agents, T scenario steps, F = T - current_index fitted steps, P = d + 1
coefficients (7 at the default degree 6).

References: reference-notes §2.6 and pitfall §12.24.
"""

from __future__ import annotations

import numpy as np

from data_prep import noise
from data_prep.priors import Priors, degree_of_priors
from epd_jax import polynomials

DEGREE = polynomials.FUT_DEGREE  # 6 (default; the priors' future precisions set the degree)
HORIZON = polynomials.FUT_HORIZON  # 6.0 s
NUM_COEFFS = DEGREE + 1
VEL_START = 15  # first sample index with a velocity row
AV_LAST_POS_DIVISOR = 16.0
VEL_STD = 4.0
VEL_STD_EGO_LON, VEL_STD_EGO_LAT = 0.5, 0.1


def _sample_weights(pos_cov, vel_cov, valid, is_ego):
    """Information matrices (inverse covariances) of position and velocity rows, zero where unused.

    Args:
      pos_cov: (A, F, 2, 2) position covariances.
      vel_cov: (A, F, 2, 2) velocity covariances.
      valid: (A, F) observed.
      is_ego: (A,) bool (the AV).

    Returns:
      (w_pos (A, F, 2, 2), w_vel (A, F, 2, 2)).
    """
    a, f = valid.shape
    index = np.cumsum(valid, axis=1) - 1  # sample number among the agent's observations
    count = valid.sum(axis=1)
    last = valid & (index == (count - 1)[:, None])
    av_last = (last & is_ego[:, None])[..., None, None]
    pos_cov = np.where(av_last, pos_cov / AV_LAST_POS_DIVISOR, pos_cov)
    s_v = np.where(is_ego, VEL_START, np.minimum(VEL_START, count - 1))
    use_vel = valid & (index >= s_v[:, None])
    w_pos = np.linalg.inv(pos_cov) * valid[..., None, None]
    w_vel = np.linalg.inv(vel_cov) * use_vel[..., None, None]
    return w_pos, w_vel


def fit_futures(
    position,
    velocity,
    heading,
    valid,
    timestamps,
    current_index: int,
    families,
    av_index: int,
    priors: Priors,
    horizon: float = HORIZON,
    degree: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Fits Bernstein futures (degree 6 by default) to the observed steps ``current_index..T-1``.

    Args:
      position: (A, T, 2) global positions over all scenario steps.
      velocity: (A, T, 2) global velocities (m/s).
      heading: (A, T) global headings (rad).
      valid: (A, T) bool observed.
      timestamps: (T,) seconds.
      current_index: the current step (49); tau = 0 of the fit is ``timestamps[current_index]``.
      families: (A,) prior family names (``data_prep.priors.families_of``).
      av_index: row of the AV.
      priors: ``load_priors`` output of the dataset; the size of its future precisions sets the
        degree (``load_priors(..., fut_degree=d)``).
      horizon: seconds mapped to tau in [0, 1] (6.0 for A2 and homogenized WOMD, reference-notes §1.2;
        8.0 for the native WOMD layout, whose logged future is 8 s long).
      degree: expected degree (None: the priors'); a mismatch with the priors is an error.

    Returns:
      cps: (A, d + 1, 2) float64 control points ((A, 7, 2) at the default degree 6), global frame
        (zeros where ``has_fit`` is False).
      has_fit: (A,) bool, the agent has >= 1 observation in ``current_index..T-1``.

    Raises:
      ValueError: inconsistent shapes, the AV unobserved at a future step where another agent is,
        or ``degree`` differing from the priors' degree.
    """
    position = np.asarray(position, np.float64)
    velocity = np.asarray(velocity, np.float64)
    heading = np.asarray(heading, np.float64)
    valid = np.asarray(valid, bool)
    timestamps = np.asarray(timestamps, np.float64)
    families = np.asarray(families).astype(str).reshape(-1)
    av_index, cur = int(av_index), int(current_index)
    a, t = valid.shape
    for name, got, want in (
        ("position", position.shape, (a, t, 2)),
        ("velocity", velocity.shape, (a, t, 2)),
        ("heading", heading.shape, (a, t)),
        ("timestamps", timestamps.shape, (t,)),
        ("families", families.shape, (a,)),
    ):
        if got != want:
            raise ValueError(f"{name} has shape {got}, expected {want} (valid is {valid.shape})")
    if not 0 <= cur < t:
        raise ValueError(f"current_index {cur} out of range for {t} steps")
    if not 0 <= av_index < a or families[av_index] != "ego":
        raise ValueError(f"av_index {av_index} must be a row with the 'ego' family")

    # Values at unobserved steps are never used, but must not be NaN/inf (masked products would
    # turn them into NaN); readers store 0 there, other callers may not.
    position = np.where(valid[..., None], position, 0.0)
    velocity = np.where(valid[..., None], velocity, 0.0)
    heading = np.where(valid, heading, 0.0)
    pos, vel, hd, vf = position[:, cur:], velocity[:, cur:], heading[:, cur:], valid[:, cur:]
    has_fit = vf.any(axis=1)
    missing = np.nonzero(vf.any(axis=0) & ~vf[av_index])[0]
    if missing.size:
        raise ValueError(
            f"the AV (row {av_index}) is not observed at future steps "
            f"{(missing + cur).tolist()} where other agents are; the polar noise "
            "model needs it"
        )

    precision = np.stack([priors[f].fut_precision for f in families])
    degree = degree_of_priors(precision, degree, "future")
    num_coeffs = degree + 1

    params = noise.family_noise_arrays(priors, families, "fut")
    is_ego = params["is_ego"]
    pos_cov = noise.position_noise(pos, pos[av_index], hd[av_index], params)
    vel_cov = np.where(
        is_ego[:, None, None, None],
        noise.heading_aligned_cov(hd, VEL_STD_EGO_LON**2, VEL_STD_EGO_LAT**2),
        VEL_STD**2 * np.eye(2),
    )
    w_pos, w_vel = _sample_weights(pos_cov, vel_cov, vf, is_ego)

    first = np.argmax(vf, axis=1)
    p0 = pos[np.arange(a), first]  # (A, 2)
    target = (pos - p0[:, None]) * vf[..., None]
    tt = timestamps[cur:] - timestamps[cur]
    phi = polynomials.monomial_row(tt, degree)  # (F, P)
    dphi = polynomials.monomial_row(tt, degree, deriv=1)

    # Normal equations on interleaved coefficients (j, c): sum over rows i (positions, then
    # velocities) of (phi_i phi_i^T) kron W_i, and phi_i kron (W_i y_i); as matmuls over i.
    rows = np.concatenate([phi, dphi])  # (2F, P)
    w = np.concatenate([w_pos, w_vel], axis=1)  # (A, 2F, 2, 2)
    y = np.concatenate([target, vel * vf[..., None]], axis=1)  # (A, 2F, 2)
    outer = (rows[:, :, None] * rows[:, None, :]).reshape(rows.shape[0], num_coeffs**2)
    gram = (np.swapaxes(w.reshape(a, -1, 4), 1, 2) @ outer).reshape(a, 2, 2, num_coeffs, num_coeffs)
    gram = gram.transpose(0, 3, 1, 4, 2).reshape(a, 2 * num_coeffs, 2 * num_coeffs)
    rhs = (rows.T @ (w @ y[..., None])[..., 0]).reshape(a, 2 * num_coeffs)
    lam = gram + precision
    coeffs = np.linalg.solve(lam, rhs[..., None])[..., 0].reshape(a, num_coeffs, 2)

    cps = polynomials.monomial_to_bernstein(coeffs, horizon) + p0[:, None]
    return np.where(has_fit[:, None, None], cps, 0.0), has_fit
