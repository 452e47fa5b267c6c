"""History tracking: the polynomial Kalman tracker of reference-notes §2.5 ("trajectories as Markov states").

Each agent's state is the 12-vector of interleaved degree-5 Bernstein control points of its trajectory
over a sliding 4.9 s window that ends at the agent's latest processed time, with a 12x12 covariance, in
global coordinates. Steps t = 0..T-1 are processed for all agents at once:

1. birth of agents first observed at t (a backward constant-velocity prior, one synthetic update with
   the observed velocity at 5 window times and position 0 at the window end, then a shift by the
   observed position); no further update at the birth step;
2. prediction (window shifted forward by the time since the agent's last observation) of agents seen
   before and observed at t; at the last step of every agent seen before, observed or not;
3. Kalman update of those observed with position and velocity at the window end (R_pos / 9 at the last
   step).

Everything is float64, including the prediction bases (reference-notes §2.5 numerical note: the original's
float32 bases move its control points by up to ~1 cm; float64 results are reproducible to ~1e-10 m).

Only the loop over time steps is Python: births, transition matrices and noise covariances are computed
for all (agent, step) pairs up front and each step is a handful of batched array operations.

Degree: 5 (P = 6, reference-notes §1.2) by default; the tracker takes it from the priors' history
covariances (``load_priors(..., hist_degree=d)``), so degree ablations run the same algorithm with
P = d + 1 control points. Two constants of the reference are per control point and are generalised
for other degrees (the default degree gives the reference values bit for bit): the birth prior mean
is the same backward constant-velocity line for every degree (``c_k = -(d - k) (5 / d) v0``, i.e.
``-(5 - k) v0`` at degree 5), and the process noise puts (0.3, 0.2, 0.1) m on the three newest
control points and 0 on the older ones (``process_std``).

Dimension letters: A agents, T history steps (the last is the current step), P = d + 1 control points
(6 at the default degree 5).

References: reference-notes §2.5 and pitfall §12.23.
"""

from __future__ import annotations

import numpy as np

from data_prep import noise
from data_prep.priors import Priors, degree_of_priors
from epd_jax import polynomials

DEGREE = polynomials.HIST_DEGREE  # 5 (default; the priors' history covariances set the degree)
HORIZON = polynomials.HIST_HORIZON  # 4.9 s
NUM_CPS = DEGREE + 1

# Birth (synthetic observation) noise, reference-notes §2.5 step 1.
BIRTH_VEL_STD = 3.0
BIRTH_VEL_STD_EGO = 0.5
BIRTH_POS_STD = 0.1
BIRTH_NUM_VEL = 5
BIRTH_MEAN_SPAN = 5.0  # s: prior mean c_k = -(d - k) (5 / d) v0 = -(5 - k) v0 at degree 5
# Prediction: regulariser (inverse of a 2e5 I motion prior) and process noise on the cps.
PRED_REG = 5e-6
PROCESS_STD = np.array([0.0, 0.0, 0.0, 0.3, 0.2, 0.1])  # degree 5; see ``process_std``
# Update: velocity noise (non-ego isotropic; AV lon/lat rotated by its heading), final-step factor.
VEL_STD = 3.0
VEL_STD_EGO_LON, VEL_STD_EGO_LAT = 0.5, 0.1
LAST_STEP_POS_DIVISOR = 9.0


def process_std(degree: int = DEGREE) -> np.ndarray:
    """(P,) process-noise standard deviations (m) on the control points, oldest -> newest.

    ``PROCESS_STD`` at degree 5 (reference-notes §2.5); for other degrees the same (0.3, 0.2, 0.1) on the
    three newest control points (the part of the window the shift extrapolates) and 0 on the older
    ones (degrees 1 and 2 keep the newest 2 / 3 of those values).
    """
    degree = polynomials.check_degree(degree, "history degree")
    if degree == DEGREE:
        return PROCESS_STD.copy()
    tail = PROCESS_STD[-3:]
    p = degree + 1
    return np.concatenate([np.zeros(max(p - 3, 0)), tail[max(3 - p, 0) :]])


def _kron_i2_stack(m: np.ndarray) -> np.ndarray:
    """(..., R, C) -> (..., 2R, 2C) = m kron I2 on interleaved vectors."""
    out = np.einsum("...ij,cd->...icjd", m, np.eye(2))
    return out.reshape(m.shape[:-2] + (2 * m.shape[-2], 2 * m.shape[-1]))


def _bernstein_rows(tau: np.ndarray, degree: int = DEGREE) -> np.ndarray:
    """(..., K) tau values -> (..., K, P) Bernstein rows (vectorised ``polynomials.basis``)."""
    powers = tau[..., None] ** np.arange(degree + 1)
    return powers @ polynomials.bernstein_matrix(degree)


def _symmetrize(m: np.ndarray) -> np.ndarray:
    return 0.5 * (m + np.swapaxes(m, -1, -2))


def kalman_update(x, p, h, z, r, mask=None):
    """Batched Kalman update with a symmetrised innovation covariance.

    ``S = H P H^T + R`` (symmetrised), ``K = P H^T S^-1``, ``x += K (z - H x)``, ``P -= K H P``
    (symmetrised).

    Args:
      x: (A, n) means.
      p: (A, n, n) covariances.
      h: (m, n) or (A, m, n) observation matrices.
      z: (A, m) observations.
      r: (A, m, m) observation covariances.
      mask: (A,) bool, agents to update (others are returned unchanged, bit for bit).

    Returns:
      (x, p) updated.
    """
    hp = h @ p  # (A, m, n)
    s = _symmetrize(hp @ np.swapaxes(h, -1, -2) + r)
    # K^T = S^-1 H P (P and S symmetric). A batched inverse of the small S plus matmuls is several
    # times faster than np.linalg.solve / einsum on stacks this small.
    kt = np.linalg.inv(s) @ hp  # (A, m, n)
    if mask is not None:
        kt = kt * mask[:, None, None]
    innov = z - (h @ x[:, :, None])[:, :, 0]
    x_new = x + (np.swapaxes(kt, -1, -2) @ innov[:, :, None])[:, :, 0]
    p_new = _symmetrize(p - np.swapaxes(kt, -1, -2) @ hp)
    if mask is None:
        return x_new, p_new
    return x_new, np.where(mask[:, None, None], p_new, p)


def _check_inputs(position, velocity, heading, valid, timestamps, families, av_index):
    a, t = valid.shape
    shapes = {
        "position": (position.shape, (a, t, 2)),
        "velocity": (velocity.shape, (a, t, 2)),
        "heading": (heading.shape, (a, t)),
        "timestamps": (timestamps.shape, (t,)),
        "families": (families.shape, (a,)),
    }
    for name, (got, want) in shapes.items():
        if got != want:
            raise ValueError(f"{name} has shape {got}, expected {want} (valid is {valid.shape})")
    if not 0 <= av_index < a:
        raise ValueError(f"av_index {av_index} out of range for {a} agents")
    if families[av_index] != "ego":
        raise ValueError(
            f"the AV (row {av_index}) must use the 'ego' prior family, got {families[av_index]!r}"
        )
    never = np.nonzero(~valid.any(axis=1))[0]
    if never.size:
        raise ValueError(
            f"agents {never.tolist()} have no valid step (agents must be observed at least once)"
        )


def birth_states(position0, velocity0, is_ego, prior_cov):
    """Initial states of agents at their first observation (reference-notes §2.5 step 1).

    Args:
      position0: (A, 2) first observed positions.
      velocity0: (A, 2) first observed velocities.
      is_ego: (A,) bool.
      prior_cov: (A, 2P, 2P) Bernstein history priors (their size sets the degree; 12 x 12 at 5).

    Returns:
      (x (A, 2P) interleaved cps, global; p (A, 2P, 2P)).
    """
    a = position0.shape[0]
    degree = degree_of_priors(prior_cov, None, "history")
    num_cps = degree + 1
    k = np.arange(num_cps)
    # -(5 - k) v0 at degree 5 (5 / 5 = 1.0 exactly: the same bits); the same line for any degree.
    mean = (
        (-(degree - k) * (BIRTH_MEAN_SPAN / degree))[None, :, None] * velocity0[:, None, :]
    ).reshape(a, 2 * num_cps)
    tau_v = np.linspace(0.0, HORIZON, BIRTH_NUM_VEL) / HORIZON
    h = polynomials.kron_i2(
        np.concatenate(
            [
                polynomials.basis(degree, tau_v, deriv=1, horizon=HORIZON),
                polynomials.basis(degree, [1.0]),
            ]
        )
    )
    z = np.concatenate([np.tile(velocity0, (1, BIRTH_NUM_VEL)), np.zeros((a, 2))], axis=1)
    vel_var = np.where(is_ego, BIRTH_VEL_STD_EGO, BIRTH_VEL_STD) ** 2
    diag = np.concatenate(
        [np.repeat(vel_var[:, None], 2 * BIRTH_NUM_VEL, axis=1), np.full((a, 2), BIRTH_POS_STD**2)],
        axis=1,
    )
    r = diag[:, :, None] * np.eye(2 * (BIRTH_NUM_VEL + 1))
    x, p = kalman_update(mean, prior_cov, h, z, r)
    return x + np.tile(position0, (1, num_cps)), p


def _prediction_tables(valid, timestamps, degree: int = DEGREE):
    """Which agents are predicted at which step, and their transition matrices.

    Returns:
      pred: (A, T) bool, prediction at step t.
      f6: (A, T, P, P) F on control points (identity where not predicted).
      row0: (A, T, P) Bernstein row at tau = Delta / T (the curve point the window is shifted about;
        zeros where not predicted, so that F (x - x0) + x0 = x there exactly).
      f12: (A, T, 2P, 2P) F kron I2 (identity where not predicted).
    """
    a, t = valid.shape
    steps = np.arange(t)
    last_valid = np.maximum.accumulate(np.where(valid, steps, -1), axis=1)
    prev = np.concatenate([np.full((a, 1), -1), last_valid[:, :-1]], axis=1)  # last valid step < t
    seen_before = prev >= 0
    pred = seen_before & valid
    pred[:, -1] = seen_before[:, -1]
    num_cps = polynomials.check_degree(degree, "history degree") + 1
    f6 = np.broadcast_to(np.eye(num_cps), (a, t, num_cps, num_cps)).copy()
    f12 = np.broadcast_to(np.eye(2 * num_cps), (a, t, 2 * num_cps, 2 * num_cps)).copy()
    row0 = np.zeros((a, t, num_cps))
    ia, it = np.nonzero(pred)
    if ia.size:
        delta = np.clip(timestamps[it] - timestamps[prev[ia, it]], 0.0, HORIZON)
        # Few distinct (exact) Delta values occur (mostly one step); build F once per value.
        d_u, inverse = np.unique(delta, return_inverse=True)
        u = np.linspace(0.0, 1.0, num_cps)
        b1 = _bernstein_rows(u[None, :] * (HORIZON - d_u[:, None]) / HORIZON, degree)
        b2 = _bernstein_rows(
            (d_u[:, None] + u[None, :] * (HORIZON - d_u[:, None])) / HORIZON, degree
        )
        b1t = np.swapaxes(b1, -1, -2)
        # (B1^T B1 + 5e-6 I)^-1 B1^T B2 on the P x P level: both bases are kron I2, so F is too.
        f_u = np.linalg.solve(b1t @ b1 + PRED_REG * np.eye(num_cps), b1t @ b2)
        f6[ia, it] = f_u[inverse]
        f12[ia, it] = _kron_i2_stack(f_u)[inverse]
        row0[ia, it] = _bernstein_rows(d_u[:, None] / HORIZON, degree)[:, 0][inverse]
    return pred, f6, row0, f12


def track_histories(
    position,
    velocity,
    heading,
    valid,
    timestamps,
    families,
    av_index: int,
    priors: Priors,
    degree: int | None = None,
) -> np.ndarray:
    """Runs the polynomial Kalman tracker over the history steps (reference-notes §2.5).

    Args:
      position: (A, T, 2) global positions (any value where not valid).
      velocity: (A, T, 2) global velocities (m/s).
      heading: (A, T) global headings (rad).
      valid: (A, T) bool observed.
      timestamps: (T,) seconds.
      families: (A,) prior family names (``data_prep.priors.families_of``).
      av_index: row of the AV (its pose defines the polar noise of the others at each step).
      priors: ``load_priors`` output of the dataset; the size of its history covariances sets the
        degree (``load_priors(..., hist_degree=d)``).
      degree: expected degree (None: the priors'); a mismatch with the priors is an error.

    Returns:
      (A, d + 1, 2) float64 control points ((A, 6, 2) at the default degree 5), global frame,
      oldest -> newest; the window ends at ``timestamps[-1]`` for every agent.

    Raises:
      ValueError: inconsistent shapes, an agent without valid steps, the AV unobserved at a step
        where another agent is observed, or ``degree`` differing from the priors' degree.
    """
    position = np.asarray(position, np.float64)
    velocity = np.asarray(velocity, np.float64)
    heading = np.asarray(heading, np.float64)
    valid = np.asarray(valid, bool)
    timestamps = np.asarray(timestamps, np.float64)
    families = np.asarray(families).astype(str).reshape(-1)
    av_index = int(av_index)
    _check_inputs(position, velocity, heading, valid, timestamps, families, av_index)
    # Values at unobserved steps are never used, but must not be NaN/inf (masked products would
    # turn them into NaN); readers store 0 there, other callers may not.
    position = np.where(valid[..., None], position, 0.0)
    velocity = np.where(valid[..., None], velocity, 0.0)
    heading = np.where(valid, heading, 0.0)
    a, t = valid.shape
    missing = np.nonzero(valid.any(axis=0) & ~valid[av_index])[0]
    if missing.size:
        raise ValueError(
            f"the AV (row {av_index}) is not observed at history steps "
            f"{missing.tolist()} where other agents are; the polar noise model needs it"
        )

    params = noise.family_noise_arrays(priors, families, "hist")
    is_ego = params["is_ego"]
    prior_cov = np.stack([priors[f].hist_cov for f in families])
    degree = degree_of_priors(prior_cov, degree, "history")
    num_cps = degree + 1

    # Births of every agent at once (the masks below keep them untouched until their first step).
    first = np.argmax(valid, axis=1)
    rows = np.arange(a)
    x, p = birth_states(position[rows, first], velocity[rows, first], is_ego, prior_cov)
    cps = x.reshape(a, num_cps, 2)

    pred, f6, row0, f12 = _prediction_tables(valid, timestamps, degree)
    q = _kron_i2_stack(np.diag(process_std(degree) ** 2))

    # Observation model at the window end and its noise for every (agent, step).
    h = polynomials.kron_i2(
        np.concatenate(
            [
                polynomials.basis(degree, [1.0]),
                polynomials.basis(degree, [1.0], deriv=1, horizon=HORIZON),
            ]
        )
    )
    r_pos = noise.position_noise(position, position[av_index], heading[av_index], params)
    r_pos[:, -1] /= LAST_STEP_POS_DIVISOR
    r_vel = np.where(
        is_ego[:, None, None, None],
        noise.heading_aligned_cov(heading, VEL_STD_EGO_LON**2, VEL_STD_EGO_LAT**2),
        VEL_STD**2 * np.eye(2),
    )
    r = np.zeros((a, t, 4, 4))
    r[:, :, :2, :2] = r_pos
    r[:, :, 2:, 2:] = r_vel
    z = np.concatenate([position, velocity], axis=-1)[..., None]  # (A, T, 4, 1)
    upd = pred & valid
    ht = np.ascontiguousarray(h.T)
    f12t = np.ascontiguousarray(np.swapaxes(f12, -1, -2))
    x = x[:, :, None]  # (A, 2P, 1) column; cps below are a (A, P, 2) view of it

    for step in range(1, t):
        if not pred[:, step].any():
            continue
        # Prediction: shift the window by Delta about the curve point x0 at tau = Delta / T; the
        # tables hold F = I, x0 = 0 and Q = 0 for agents not predicted, which leaves them unchanged.
        cps = x.reshape(a, num_cps, 2)
        x0 = row0[:, step, None, :] @ cps  # (A, 1, 2)
        x = (f6[:, step] @ (cps - x0) + x0).reshape(a, 2 * num_cps, 1)
        p = f12[:, step] @ (p + pred[:, step, None, None] * q) @ f12t[:, step]
        # Kalman update of the observed ones (the same algebra as ``kalman_update``, inlined: this
        # loop is the tracker's whole cost). Gains of agents not updated are zeroed.
        u = upd[:, step]
        if u.any():
            hp = h @ p  # (A, 4, 2P)
            s_mat = _symmetrize(hp @ ht + r[:, step])
            k = np.swapaxes(np.linalg.inv(s_mat) @ hp * u[:, None, None], -1, -2)  # (A, 2P, 4)
            x = x + k @ (z[:, step] - h @ x)
            p = _symmetrize(p - k @ hp)
    cps = x.reshape(a, num_cps, 2)
    return cps
