"""Bernstein polynomial core shared by data prep (numpy float64) and the model (jnp float32).

Conventions (reference-notes §1):
  * A curve of degree n on normalised time tau in [0, 1] is ``p(tau) = sum_k b_{k,n}(tau) c_k`` with
    ``b_{k,n}(tau) = C(n,k) tau^k (1-tau)^(n-k)`` and control points ``c_k`` in R^2.
  * Basis rows are built as (monomial row ``[1, tau, ..., tau^n]``) @ ``bernstein_matrix(n)``.
  * The k-th physical time derivative divides by ``horizon**k`` (metres per second for k = 1 when the
    horizon is in seconds).
  * "Interleaved" flat vectors are ``[x0, y0, x1, y1, ...]``; ``kron_i2`` lifts a (T, P) basis to the
    (2T, 2P) matrix acting on them.

Basis matrices are numpy constants (float64); every function that takes control points works for any
leading shape and in numpy or jnp, whichever the inputs are.

Dimension names: P control points (n + 1), T time samples, ``...`` any leading shape.

References: Yao et al., "EP-Diffuser", IEEE RA-L 2025.
"""

from __future__ import annotations

from math import comb

import numpy as np

from epd_jax._xp import array_namespace, matmul_kwargs

# Degrees and horizons of the released model (reference-notes §1.2).
HIST_DEGREE = 5
HIST_HORIZON = 4.9  # seconds: (50 - 1) / 10
FUT_DEGREE = 6
FUT_HORIZON = 6.0  # seconds, also for WOMD (only 4.1 s of ground truth there)
MAP_DEGREE = 3
MAP_HORIZON = 1.0  # unitless arc parameter
NUM_FUTURE_STEPS = 60  # 0.1 .. 6.0 s
MAP_REFERENCE_TAU = 0.5

_TAU_TOL = 1e-9


def check_degree(degree, name: str = "degree") -> int:
    """``degree`` as an int, or ValueError naming ``name`` unless it is an integer >= 1."""
    if isinstance(degree, bool) or not isinstance(degree, (int, np.integer)) or degree < 1:
        raise ValueError(f"{name} must be an integer >= 1, got {degree!r}")
    return int(degree)


def bernstein_matrix(degree: int) -> np.ndarray:
    """Change of basis between monomials and Bernstein polynomials.

    ``M[i, j] = C(n, j) C(n - j, i - j) (-1)^(i + j)`` for j <= i, else 0 (rows: monomial power i,
    columns: Bernstein index j). Two readings of the same matrix:
      * basis: ``bernstein_row(tau) = monomial_row(tau) @ M``;
      * coefficients: monomial coefficients ``a = M @ c`` for Bernstein control points ``c``.

    Returns:
      (n + 1, n + 1) float64, lower triangular.
    """
    n = int(degree)
    m = np.zeros((n + 1, n + 1))
    for i in range(n + 1):
        for j in range(i + 1):
            m[i, j] = comb(n, j) * comb(n - j, i - j) * (-1.0) ** (i + j)
    return m


def monomial_row(tau, degree: int, deriv: int = 0) -> np.ndarray:
    """Rows ``d^k/dtau^k [1, tau, ..., tau^n]`` (k = ``deriv``) at the given tau values.

    Args:
      tau: (T,) values (any real; range checks happen in ``basis``).
      degree: n.
      deriv: order of the derivative with respect to tau.

    Returns:
      (T, n + 1) float64.
    """
    tau = np.asarray(tau, dtype=np.float64).reshape(-1)
    n = int(degree)
    rows = np.zeros((tau.shape[0], n + 1))
    for j in range(deriv, n + 1):
        # d^k/dtau^k tau^j = j! / (j - k)! tau^(j - k)
        coef = float(np.prod(np.arange(j - deriv + 1, j + 1))) if deriv > 0 else 1.0
        rows[:, j] = coef * tau ** (j - deriv)
    return rows


def basis(degree: int, tau, deriv: int = 0, horizon: float = 1.0) -> np.ndarray:
    """Bernstein basis of ``degree`` (or its ``deriv``-th derivative in physical time) at ``tau``.

    Args:
      degree: polynomial degree n.
      tau: (T,) normalised times in [0, 1].
      deriv: derivative order k >= 0.
      horizon: physical duration of tau in [0, 1]; the k-th derivative is divided by horizon**k.

    Returns:
      (T, n + 1) float64 matrix B with ``p^(k)(tau_t) = sum_j B[t, j] c_j``.

    >>> basis(6, [0.5])[0] * 64
    array([ 1.,  6., 15., 20., 15.,  6.,  1.])
    """
    tau = np.asarray(tau, dtype=np.float64).reshape(-1)
    if tau.size and (tau.min() < -_TAU_TOL or tau.max() > 1.0 + _TAU_TOL):
        raise ValueError(f"Bernstein tau must lie in [0, 1], got range [{tau.min()}, {tau.max()}]")
    if deriv < 0:
        raise ValueError(f"deriv must be >= 0, got {deriv}")
    return monomial_row(tau, degree, deriv) @ bernstein_matrix(degree) / float(horizon) ** deriv


def kron_i2(basis_tp: np.ndarray) -> np.ndarray:
    """(T, P) basis -> (2T, 2P) matrix acting on interleaved ``[x0, y0, x1, y1, ...]`` vectors."""
    return np.kron(np.asarray(basis_tp), np.eye(2))


def future_taus(num_steps: int = NUM_FUTURE_STEPS) -> np.ndarray:
    """The network's future grid: ``linspace(0, 1, num_steps + 1)[1:]`` (drops tau = 0, the present).

    Returns:
      (num_steps,) float64; for 60 steps these are 0.1 .. 6.0 s of a 6 s horizon.
    """
    return np.linspace(0.0, 1.0, num_steps + 1)[1:]


def future_basis(
    num_steps: int = NUM_FUTURE_STEPS,
    degree: int = FUT_DEGREE,
    deriv: int = 0,
    horizon: float = FUT_HORIZON,
) -> np.ndarray:
    """(num_steps, degree + 1) future basis on ``future_taus`` (positions, or derivatives)."""
    return basis(degree, future_taus(num_steps), deriv=deriv, horizon=horizon)


def evaluate(ctrl, basis_tp):
    """Evaluates curves at the rows of a basis.

    Args:
      ctrl: (..., P, 2) control points.
      basis_tp: (T, P) basis rows (from ``basis``; numpy constant or jnp array).

    Returns:
      (..., T, 2) points, same array namespace as ``ctrl``.
    """
    xp = array_namespace(ctrl, basis_tp)
    b = xp.asarray(basis_tp, dtype=ctrl.dtype) if xp is not np else np.asarray(basis_tp)
    return xp.einsum("tp,...pc->...tc", b, ctrl, **matmul_kwargs(xp))


def ctrl_to_deltas(ctrl):
    """(..., P, 2) control points -> (..., P - 1, 2) consecutive differences ``c_{k+1} - c_k``."""
    return ctrl[..., 1:, :] - ctrl[..., :-1, :]


def deltas_to_ctrl(deltas, first=None):
    """Inverse of ``ctrl_to_deltas``: prepend ``first`` (default 0) and take the cumulative sum.

    Args:
      deltas: (..., P - 1, 2).
      first: (..., 2) first control point; zeros (the agent-frame origin) when None.

    Returns:
      (..., P, 2).
    """
    xp = array_namespace(deltas, first)
    if first is None:
        first = xp.zeros(deltas.shape[:-2] + (2,), dtype=deltas.dtype)
    csum = xp.cumsum(deltas, axis=-2)
    return xp.concatenate([first[..., None, :], first[..., None, :] + csum], axis=-2)


def flatten_interleaved(points):
    """(..., P, 2) -> (..., 2P) as ``[x0, y0, x1, y1, ...]``."""
    return points.reshape(points.shape[:-2] + (points.shape[-2] * 2,))


def unflatten_interleaved(flat):
    """(..., 2P) interleaved -> (..., P, 2)."""
    return flat.reshape(flat.shape[:-1] + (flat.shape[-1] // 2, 2))


def bernstein_to_monomial(ctrl, horizon: float = 1.0):
    """Bernstein control points -> monomial coefficients in physical time t = tau * horizon.

    Args:
      ctrl: (..., P, 2) control points (P = n + 1).
      horizon: physical length of tau in [0, 1].

    Returns:
      (..., P, 2) coefficients ``a_k`` with ``p(t) = sum_k a_k t^k``.
    """
    xp = array_namespace(ctrl)
    n = ctrl.shape[-2] - 1
    m = bernstein_matrix(n)
    a_tau = xp.einsum("ik,...kc->...ic", xp.asarray(m, dtype=ctrl.dtype), ctrl, **matmul_kwargs(xp))
    scale = xp.asarray(float(horizon) ** -np.arange(n + 1), dtype=ctrl.dtype)
    return a_tau * scale.reshape((1,) * (ctrl.ndim - 2) + (n + 1, 1))


def monomial_to_bernstein(coeffs, horizon: float = 1.0):
    """Monomial coefficients in physical time -> Bernstein control points on tau = t / horizon.

    Scales coefficient k by ``horizon**k`` (reference-notes §2.3, §2.6) and applies the inverse of
    ``bernstein_matrix``.

    Args:
      coeffs: (..., P, 2).
      horizon: physical length of tau in [0, 1].

    Returns:
      (..., P, 2) control points.
    """
    xp = array_namespace(coeffs)
    n = coeffs.shape[-2] - 1
    scale = xp.asarray(float(horizon) ** np.arange(n + 1), dtype=coeffs.dtype)
    minv = xp.asarray(np.linalg.inv(bernstein_matrix(n)), dtype=coeffs.dtype)
    scaled = coeffs * scale.reshape((1,) * (coeffs.ndim - 2) + (n + 1, 1))
    return xp.einsum("ki,...ic->...kc", minv, scaled, **matmul_kwargs(xp))


def monomial_to_bernstein_cov(cov, degree: int, horizon: float = 1.0):
    """Transforms a covariance of interleaved monomial coefficients to interleaved control points.

    ``Sigma_B = (T kron I2) Sigma_mono (T kron I2)^T`` with ``T = M^-1 diag(horizon^k)``.

    Args:
      cov: (..., 2P, 2P) covariance of ``[a0x, a0y, a1x, a1y, ...]`` (physical time).
      degree: n (P = n + 1).
      horizon: physical length of tau.

    Returns:
      (..., 2P, 2P).
    """
    xp = array_namespace(cov)
    n = int(degree)
    t = np.linalg.inv(bernstein_matrix(n)) @ np.diag(float(horizon) ** np.arange(n + 1))
    t2 = xp.asarray(kron_i2(t), dtype=cov.dtype)
    kw = matmul_kwargs(xp)
    return xp.matmul(xp.matmul(t2, cov, **kw), t2.T, **kw)


def trajectory(ctrl, taus, horizon: float = 1.0):
    """Positions (..., T, 2) of (..., P, 2) control points at ``taus`` (T,)."""
    return evaluate(ctrl, basis(ctrl.shape[-2] - 1, taus, horizon=horizon))


def velocity(ctrl, taus, horizon: float):
    """Velocities (..., T, 2) in units per second of (..., P, 2) control points at ``taus``."""
    return evaluate(ctrl, basis(ctrl.shape[-2] - 1, taus, deriv=1, horizon=horizon))


def heading(ctrl, taus, horizon: float = 1.0):
    """Tangent headings (..., T) = atan2 of the first derivative at ``taus``."""
    xp = array_namespace(ctrl)
    v = velocity(ctrl, taus, horizon)
    return xp.arctan2(v[..., 1], v[..., 0])
