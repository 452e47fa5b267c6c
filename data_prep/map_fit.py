"""Cubic Bernstein fits of map polylines (reference-notes §2.7, §2.8): lanes and crosswalks -> map elements.

``fit_line`` is the original's polyline fit: cleaning, arc-length resampling, ridge least squares on
uniform parameters, optional total-least-squares (TLS) refinement of the parameters after Borges &
Pastva (2002) **with the original's deviations** (``tls_refine``; they move control points by metres,
so they are reproduced, and tested against every intermediate of the original's run). ``fit_map``
turns an A2 ``RawMap`` into the element arrays of the scene record, in the original order: all lanes,
all crosswalks in direction 1, all crosswalks in direction 2. ``split_fit_lanes`` is the WOMD lane-centre
fit (recursive splitting, always TLS).

Everything is float64 numpy in the global frame (the scene builder rotates afterwards): the TLS
refinement is not invariant to the frame's orientation, and the original ran it in global
coordinates. Lane fits depend only on the boundary coordinates, so ``LaneFitCache`` can memoise them
across scenarios of the same city by an md5 of the coordinates, as the original did.

The curve degree is ``MAP_DEGREE`` (3) unless a ``degree`` argument says otherwise (degree
ablations; ``data_prep.scene`` passes ``SceneSizes.map_degree``).

Dimension letters: K raw points, N resampled points, Q = degree + 1 control points (4 at the default
degree 3), L polylines, M elements.

References: C. F. Borges, T. Pastva, "Total least squares fitting of Bézier and B-spline curves to
ordered data", Computer Aided Geometric Design 19 (2002) 275-289. G. H. Golub, V. Pereyra, "The
differentiation of pseudo-inverses and nonlinear least squares problems whose variables separate",
SIAM J. Numer. Anal. 10 (1973) 413-432.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
from math import comb
from typing import Callable

import numpy as np
from scipy import linalg, optimize

from data_prep.raw import RawDataError, RawMap
from epd_jax import polynomials

MAP_DEGREE = polynomials.MAP_DEGREE
NUM_SAMPLES = 12  # resampled points per polyline
NUM_CROSSWALK_SAMPLES = 4
RIDGE = 1e-8
MIN_POINT_SPACING = 0.05  # metres
TLS_MIN_POINTS = 7  # TLS iff a boundary has > 6 raw points
TLS_MAX_ITER = 2
TLS_REL_TOL = 1e-8
TLS_ABS_TOL = 1e-5
TLS_SEARCH_POINTS = 1001
TLS_STEP_SHRINK = 0.95
TLS_SPAN_EPS = 1e-8  # added to max g - min g when normalising the start parameters
TLS_LS_XTOL = 1e-5  # Brent line search (scipy.optimize.fminbound defaults)
TLS_LS_MAXFUN = 500

PEDESTRIAN = 3  # MAP_TYPES index
CROSSWALK_MARK = 15  # BOUNDARY_TYPES index
INTERSECTION_NONE = 2


# --------------------------------------------------------------------------------------------
# Single polyline
# --------------------------------------------------------------------------------------------


def clean_polyline(points: np.ndarray) -> np.ndarray:
    """Drops near-duplicate and backward points, as the original does (reference-notes §2.7 step 1).

    Two single passes, in this order:

    a. duplicates: point n >= 1 is kept iff it is more than 0.05 m from its predecessor in the
       *raw* polyline (not from the last kept point); the last point is not exempt, so a run of
       points 3 cm apart keeps only its first point;
    b. backward points, on the result of (a): the first and last points are kept; an interior
       point is dropped iff the signed heading change there (segment headings unwrapped, then
       differenced: a value in [-pi, pi]) is >= pi/2. Only left (counter-clockwise) turns are
       dropped; a right turn of any size is kept.

    Polylines of exactly 2 points are returned unchanged (the original does not clean them).
    Where (a) leaves a single point the original raises and loses the scenario; here the raw first
    and last points are kept instead (our definition, reference-notes §2.7 1c).

    Args:
      points: (K, 2), K >= 2.

    Returns:
      (K', 2), 2 <= K' <= K.
    """
    points = np.asarray(points, np.float64)
    if len(points) <= 2:
        return points
    d = np.diff(points, axis=0)
    keep = np.concatenate([[True], np.hypot(d[:, 0], d[:, 1]) > MIN_POINT_SPACING])
    if keep.sum() < 2:
        return points[[0, -1]]
    pts = points[keep]
    if len(pts) <= 2:
        return pts
    d = np.diff(pts, axis=0)
    turn = np.diff(np.unwrap(np.arctan2(d[:, 1], d[:, 0])))  # signed, at interior points 1..K'-2
    keep = np.ones(len(pts), bool)
    keep[1:-1] = turn < np.pi / 2
    return pts[keep]


def resample(points: np.ndarray, num: int) -> np.ndarray:
    """(K, 2) polyline -> (num, 2) points equally spaced in arc length (ends kept)."""
    d = np.diff(points, axis=0)
    cum = np.empty(len(points))
    cum[0] = 0.0
    np.cumsum(np.hypot(d[:, 0], d[:, 1]), out=cum[1:])
    if cum[-1] <= 0.0:
        return np.repeat(points[:1], num, axis=0)
    s = _unit_grid(num) * cum[-1]
    out = np.empty((num, 2))
    out[:, 0] = np.interp(s, cum, points[:, 0])
    out[:, 1] = np.interp(s, cum, points[:, 1])
    return out


@functools.lru_cache(maxsize=None)
def _unit_grid(num: int) -> np.ndarray:
    return np.linspace(0.0, 1.0, num)


def bernstein(t: np.ndarray, degree: int = MAP_DEGREE, deriv: int = 0) -> np.ndarray:
    """Bernstein basis (or its first derivative in tau) for any leading shape.

    Closed form ``C(n,k) t^k (1-t)^(n-k)``; the derivative is ``n (b_{k-1,n-1} - b_{k,n-1})``.
    Same values as ``epd_jax.polynomials.basis`` but vectorised over batches of parameter vectors.

    Args:
      t: (..., N) parameters in [0, 1].
      degree: n.
      deriv: 0 or 1.

    Returns:
      (..., N, n + 1) float64.
    """
    t = np.asarray(t, np.float64)[..., None]
    if deriv == 0:
        k = np.arange(degree + 1)
        coef = np.array([comb(degree, i) for i in k], np.float64)
        return coef * t**k * (1.0 - t) ** (degree - k)
    if deriv != 1:
        raise ValueError(f"deriv must be 0 or 1, got {deriv}")
    low = bernstein(t[..., 0], degree - 1)
    zero = np.zeros(low.shape[:-1] + (1,))
    return degree * (np.concatenate([zero, low], -1) - np.concatenate([low, zero], -1))


@functools.lru_cache(maxsize=None)
def _uniform_basis(num: int, degree: int) -> np.ndarray:
    return bernstein(np.linspace(0.0, 1.0, num), degree)


@functools.lru_cache(maxsize=None)
def _uniform_solver(num: int, degree: int) -> np.ndarray:
    """(Q, N) ridge least-squares operator ``(B^T B + 1e-8 I)^-1 B^T`` on uniform parameters."""
    b = _uniform_basis(num, degree)
    return np.linalg.solve(b.T @ b + RIDGE * np.eye(degree + 1), b.T)


def _ridge_cps(b: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Ridge least squares ``(B^T B + 1e-8 I)^-1 B^T P``: (..., N, Q) basis, (..., N, 2) -> (..., Q, 2)."""
    q = b.shape[-1]
    bt = np.swapaxes(b, -1, -2)
    return np.linalg.solve(bt @ b + RIDGE * np.eye(q), bt @ pts)


# --------------------------------------------------------------------------------------------
# Total-least-squares refinement (reference-notes §2.7 step 4), with the original's deviations
# --------------------------------------------------------------------------------------------


def tls_error(t: np.ndarray, pts: np.ndarray, degree: int = MAP_DEGREE) -> np.ndarray:
    """Orthogonal-complement error ``E(tau) = ||(I - Q Q^T) X||_F^2`` (m^2), Q from a QR of B(tau).

    Args:
      t: (..., N) parameters; pts: (..., N, 2) data.

    Returns:
      (...) errors.
    """
    q, _ = np.linalg.qr(bernstein(t, degree))
    r = pts - q @ (np.swapaxes(q, -1, -2) @ pts)
    return np.sum(r * r, axis=(-2, -1))


def tls_start(pts: np.ndarray, cps0: np.ndarray, degree: int = MAP_DEGREE):
    """Starting parameters: nearest of 1001 samples of the initial curve, renormalised.

    Each point takes the grid value g_k = k / 1000 of its nearest curve sample (Euclidean, first
    index on ties); tau = (g - min g) / (max g - min g + 1e-8) with the min and max over ALL points,
    then tau_0 = 0 and tau_{N-1} = 1 exactly (the original's rule; the ends are not renormalised
    by their own values).

    Args:
      pts: (L, N, 2) data; cps0: (L, Q, 2) initial (uniform-parameter) control points.

    Returns:
      grid_idx (L, N) int64, t_search (L, N) before the ends are set, t (L, N) starting parameters.
    """
    curve = _uniform_basis(TLS_SEARCH_POINTS, degree) @ cps0  # (L, G, 2)
    grid_idx = np.empty(pts.shape[:2], np.int64)
    for lo in range(0, len(pts), 4):  # 4 rows at a time: the (4, N, G) temporaries stay in cache
        sl = slice(lo, lo + 4)
        dx = pts[sl, :, None, 0] - curve[sl, None, :, 0]  # (4, N, G)
        dy = pts[sl, :, None, 1] - curve[sl, None, :, 1]
        # sqrt keeps the ties of the Euclidean distance (distinct squares may round to one root).
        grid_idx[sl] = np.argmin(np.sqrt(dx * dx + dy * dy), axis=-1)
    g = _unit_grid(TLS_SEARCH_POINTS)[grid_idx]  # linspace values, as the original (not k / 1000)
    lo, hi = g.min(axis=1, keepdims=True), g.max(axis=1, keepdims=True)
    t_search = (g - lo) / (hi - lo + TLS_SPAN_EPS)
    t = t_search.copy()
    t[:, 0], t[:, -1] = 0.0, 1.0
    return grid_idx, t_search, t


def tls_system(t: np.ndarray, pts: np.ndarray, degree: int = MAP_DEGREE):
    """The original's Gauss-Newton system ``G s = [r_x; r_y]`` for the interior parameters.

    With Q R = B(tau) (thin QR), B+ = R^-1 Q^T, C = B+ X, r = X - B C, P_perp = I - Q Q^T, and for
    interior i the tangent v_i = B'(tau_i) C and w_i = (B+)^T B'(tau_i)^T:

        G[d N + n, i - 1] = P_perp[n, i] v_{i,d} + w_i[n] r_{i,x}      (d = 0: x block, 1: y block)

    The second term uses the x residual r_{i,x} in BOTH blocks. The exact Golub-Pereyra derivative
    of the variable-projection residual would use r_{i,d}; the original's rule is reproduced
    because it moves control points by metres (``tests/test_map_fit.py`` shows the two steps
    differ). Because x and y are treated differently, the step depends on the orientation of
    the frame the polyline is given in (not on its origin).

    Args:
      t: (L, N) parameters; pts: (L, N, 2) data.

    Returns:
      g (L, 2N, N - 2), rhs (L, 2N) = [r_x; r_y], resid (L, N, 2) = P_perp X, err (L,) = ||resid||^2.
    """
    num_l, n = t.shape
    b = bernstein(t, degree)
    db = bernstein(t, degree, deriv=1)  # row i depends on tau_i only
    q, rr = np.linalg.qr(b)  # (L, N, Q), (L, Q, Q)
    qt = np.swapaxes(q, -1, -2)
    pinv = np.linalg.solve(rr, qt)  # (L, Q, N) = R^-1 Q^T
    c = pinv @ pts  # (L, Q, 2)
    r = pts - b @ c  # (L, N, 2)
    perp = np.eye(n) - q @ qt  # (L, N, N)
    v = db @ c  # (L, N, 2): v[:, i] = B'(tau_i) C
    w = np.swapaxes(pinv, -1, -2) @ np.swapaxes(db, -1, -2)  # (L, N, N): column i = w_i
    g = perp[:, :, None, :] * np.swapaxes(v, -1, -2)[:, None, :, :]  # (L, N_rows, 2, N_i)
    g = g + (w * r[:, None, :, 0])[:, :, None, :]  # x residual in both blocks (the deviation)
    g = g[..., 1:-1].transpose(0, 2, 1, 3).reshape(num_l, 2 * n, n - 2)
    rhs = np.concatenate([r[:, :, 0], r[:, :, 1]], axis=1)
    resid = pts - q @ (qt @ pts)
    return g, rhs, resid, np.sum(resid * resid, axis=(-2, -1))


def limit_step(t: np.ndarray, step: np.ndarray):
    """The original's step limit: L = min_i max(tau_i / s_i, (tau_i - 1) / s_i) over interior i.

    IEEE arithmetic throughout: s_i = 0 gives +-inf and a NaN propagates into L, in which case
    nothing is scaled. If L <= 1 the whole step is scaled by 0.95 L. This is not the distance to
    the boundary of [0, 1] (for s_i > 0 it uses tau_i, not 1 - tau_i), tau is never clipped and
    its order is never checked: the original's rule, kept.

    Args:
      t: (L, N) parameters; step: (L, N - 2) interior steps.

    Returns:
      step (L, N - 2) after the limit, limit (L,), limited (L,) bool.
    """
    inner = t[:, 1:-1]
    with np.errstate(divide="ignore", invalid="ignore"):
        limit = np.min(np.maximum(inner / step, (inner - 1.0) / step), axis=1)
    limited = limit <= 1.0  # False for NaN
    return np.where(limited[:, None], TLS_STEP_SHRINK * limit[:, None] * step, step), limit, limited


_GEQRF, _ORGQR = linalg.get_lapack_funcs(("geqrf", "orgqr"), (np.zeros((2, 2)),))


def _error_one(t: np.ndarray, pts: np.ndarray, degree: int) -> float:
    """``tls_error`` of one (N,) parameter vector, through LAPACK directly (the line search makes
    ~600 of these per scene; ``np.linalg.qr`` costs 15 us of overhead each, this 1 us)."""
    b = bernstein(t, degree)
    qr, tau, _, _ = _GEQRF(b)
    q, _, _ = _ORGQR(qr, tau)
    r = pts - q @ (q.T @ pts)
    return float(np.sum(r * r))


def _line_search(t: np.ndarray, step: np.ndarray, pts: np.ndarray, degree: int):
    """Brent's bounded minimisation of phi(a) = E(tau + a s)^2 on [0, 1] (xtol 1e-5, maxfun 500).

    scipy's ``fminbound`` is the routine the original called, so it is used as it is: its
    evaluation sequence is part of the behaviour reproduced (the minimum is very flat).

    Args:
      t: (N,) parameters; step: (N - 2,) interior step; pts: (N, 2).

    Returns:
      alpha, and the (alpha, phi(alpha)) evaluations in order, (E, 2).
    """
    trace = []

    def phi(alpha):
        tt = t.copy()
        tt[1:-1] += alpha * step
        val = _error_one(tt, pts, degree) ** 2
        trace.append((float(alpha), val))
        return val

    alpha = optimize.fminbound(phi, 0.0, 1.0, xtol=TLS_LS_XTOL, maxfun=TLS_LS_MAXFUN)
    return float(alpha), np.array(trace, np.float64).reshape(-1, 2)


@dataclasses.dataclass
class TLSResult:
    """Outcome of ``tls_refine`` for L polylines.

    Attributes:
      t: (L, N) final parameters (the uniform grid where the refinement was skipped).
      cps: (L, Q, 2) control points refitted on ``t`` (the uniform fit where skipped).
      refined: (L,) bool, False where the start was degenerate (fewer than Q distinct parameters:
        the Bernstein basis is rank-deficient and the original breaks down) and the uniform fit kept.
      n_iter: (L,) Gauss-Newton iterations run.
      converged: (L,) bool, a stopping test fired.
      trace: per-row, per-iteration intermediates (only with ``trace=True``; see ``tls_refine``).
    """

    t: np.ndarray
    cps: np.ndarray
    refined: np.ndarray
    n_iter: np.ndarray
    converged: np.ndarray
    trace: dict | None = None


def tls_refine(
    pts: np.ndarray,
    cps0: np.ndarray,
    degree: int = MAP_DEGREE,
    max_iter: int = TLS_MAX_ITER,
    trace: bool = False,
) -> TLSResult:
    """The original's total-least-squares refinement of Bernstein fits, batched over polylines.

    After Borges & Pastva (2002), with the original's deviations reproduced (reference-notes §2.7 4):
    start parameters from ``tls_start``; up to ``max_iter`` Gauss-Newton iterations on the interior
    parameters, the first always run (no test before it); each solves ``tls_system`` for the
    minimum-norm step, limits it by ``limit_step``, and takes tau + s if that is strictly better,
    otherwise tau + a* s from a bounded Brent search over a in [0, 1] accepted unconditionally
    (even if worse); after each iteration it stops if |E_old - E_new| / E_old < 1e-8 or
    E_new < 1e-5 m^2. The control points are then refitted on the final tau (ridge 1e-8).

    The refinement runs in the frame the points are given in (global coordinates for A2 lanes, as
    in the original): the system treats x and y differently (see ``tls_system``), so rotating the
    frame changes the result by up to metres. Translation does not change it mathematically, but
    the points are NOT centred here either, to keep the original's rounding (the line search's
    minimum is so flat that last-bit differences move its result).

    Everything but the line search (scalar by nature) is vectorised across the L rows.

    Args:
      pts: (L, N, 2) resampled data points.
      cps0: (L, Q, 2) uniform-parameter fits of ``pts``.
      trace: also return every intermediate (``TLSResult.trace``: ``grid_idx``, ``t_search``,
        ``t_start``, ``err_start``, and ``iters``: a list per row of dicts with the keys of the
        parity fixture ``tls_a2_*.npz`` for one iteration).

    Returns:
      TLSResult.
    """
    num_l, n = pts.shape[:2]
    grid_idx, t_search, t = tls_start(pts, cps0, degree)
    t_start = t.copy()
    # Fewer distinct parameters than control points: B(tau) is rank-deficient (in particular when
    # every point projects to one grid sample, so every interior tau is 0). Keep the uniform fit.
    refined = np.array([len(np.unique(row)) > degree for row in t])
    n_iter = np.zeros(num_l, np.int64)
    converged = np.zeros(num_l, bool)
    iters: list[list[dict]] = [[] for _ in range(num_l)]
    err_start = np.full(num_l, np.nan)
    active = refined.copy()
    for it in range(max_iter):
        idx = np.flatnonzero(active)
        if idx.size == 0:
            break
        ti, pi = t[idx], pts[idx]
        g, rhs, resid, err = tls_system(ti, pi, degree)
        if it == 0:
            err_start[idx] = err
        step_raw = np.einsum("lij,lj->li", np.linalg.pinv(g), rhs)  # minimum-norm lstsq
        step, limit, limited = limit_step(ti, step_raw)
        t_trial = ti.copy()
        t_trial[:, 1:-1] += step
        err_trial = tls_error(t_trial, pi, degree)
        t_out, err_out = t_trial.copy(), err_trial.copy()
        search = ~(err_trial < err)  # not strictly better (NaN included)
        alphas = np.full(idx.size, np.nan)
        traces = [np.zeros((0, 2))] * idx.size
        for k in np.flatnonzero(search):
            alphas[k], traces[k] = _line_search(ti[k], step[k], pi[k], degree)
            t_out[k, 1:-1] = ti[k, 1:-1] + alphas[k] * step[k]
        if search.any():
            err_out[search] = tls_error(t_out[search], pi[search], degree)
        with np.errstate(divide="ignore", invalid="ignore"):
            rel = np.abs(err - err_out) / err
        stop = (rel < TLS_REL_TOL) | (err_out < TLS_ABS_TOL)
        t[idx] = t_out
        n_iter[idx] += 1
        converged[idx] = stop
        active[idx] = ~stop
        if trace:
            for k, row in enumerate(idx):
                iters[row].append(
                    dict(
                        t_in=ti[k],
                        err_in=err[k],
                        resid=resid[k],
                        G=g[k],
                        step_raw=np.concatenate([[0.0], step_raw[k], [0.0]]),
                        limit=limit[k],
                        limited=limited[k],
                        step=np.concatenate([[0.0], step[k], [0.0]]),
                        t_trial=t_trial[k],
                        err_trial=err_trial[k],
                        line_search=search[k],
                        ls_alpha=alphas[k],
                        ls_trace=traces[k],
                        t_out=t_out[k],
                        err_out=err_out[k],
                        rel_change=rel[k],
                    )
                )
    cps = np.array(cps0, np.float64, copy=True)
    t_final = np.where(refined[:, None], t, _unit_grid(n))
    if refined.any():
        cps[refined] = _ridge_cps(bernstein(t_final[refined], degree), pts[refined])
    tr = None
    if trace:
        tr = dict(
            grid_idx=grid_idx, t_search=t_search, t_start=t_start, err_start=err_start, iters=iters
        )
    return TLSResult(
        t=t_final, cps=cps, refined=refined, n_iter=n_iter, converged=converged, trace=tr
    )


def fit_lines(
    polylines,
    num_samples: int = NUM_SAMPLES,
    tls=False,
    clean=True,
    degree: int = MAP_DEGREE,
    names=None,
) -> np.ndarray:
    """Batched ``fit_line`` over L polylines (same ``num_samples``).

    Args:
      polylines: sequence of (K_l, 2) arrays.
      tls: bool or (L,) bools: which polylines get the TLS refinement.
      clean: bool or (L,) bools.
      names: optional L strings naming the polylines in error messages (default "polyline i").

    Returns:
      (L, degree + 1, 2) control points.

    Raises:
      RawDataError: a polyline with fewer than 2 points or non-finite coordinates (named).
    """
    num_l = len(polylines)
    if num_l == 0:
        return np.zeros((0, degree + 1, 2))
    tls = np.broadcast_to(np.asarray(tls, bool), (num_l,))
    clean = np.broadcast_to(np.asarray(clean, bool), (num_l,))
    pts = np.empty((num_l, num_samples, 2))
    for i, line in enumerate(polylines):
        line = np.asarray(line, np.float64)[:, :2]
        if len(line) < 2 or not np.all(np.isfinite(line)):
            name = names[i] if names is not None else f"polyline {i}"
            problem = (
                f"{len(line)} point(s), a fit needs >= 2"
                if len(line) < 2
                else "non-finite coordinates"
            )
            raise RawDataError(f"{name}: {problem}")
        if clean[i] and len(line) != 2:
            line = clean_polyline(line)
        pts[i] = resample(line, num_samples)
    cps = np.einsum("qn,lnc->lqc", _uniform_solver(num_samples, degree), pts)
    sel = np.flatnonzero(tls)
    if sel.size:
        cps[sel] = tls_refine(pts[sel], cps[sel], degree).cps
    return cps


def fit_line(
    points: np.ndarray,
    num_samples: int = NUM_SAMPLES,
    tls: bool = False,
    clean: bool = True,
    degree: int = MAP_DEGREE,
) -> np.ndarray:
    """Fits a polyline with a Bernstein curve (reference-notes §2.7 ``fit_line``).

    Steps: cleaning (unless ``clean`` is False or the polyline has exactly 2 points), resampling to
    ``num_samples`` equidistant arc-length points, ridge (1e-8) least squares on uniform
    parameters, optional TLS refinement of the parameters and a final least-squares refit.

    Args:
      points: (K, 2) polyline, K >= 2.
      num_samples: N equidistant arc-length points to fit (12; 4 for crosswalk edges).
      tls: refine the parameters by total least squares.
      clean: drop near-duplicate / backward points first (never for centrelines).
      degree: curve degree (3).

    Returns:
      (degree + 1, 2) control points.
    """
    return fit_lines([points], num_samples, tls, clean, degree)[0]


# --------------------------------------------------------------------------------------------
# Lanes and crosswalks
# --------------------------------------------------------------------------------------------


def fit_lanes(lanes, degree: int = MAP_DEGREE, names=None) -> np.ndarray:
    """[left, right, centreline] control points of lane segments, batched.

    TLS is used for a boundary iff it has > 6 raw points, for the centreline iff either boundary
    has; centrelines are never cleaned.

    Args:
      lanes: sequence of (left (K, 2), right (K', 2), centreline (K'', 2)).
      degree: curve degree (3).
      names: optional L strings naming the lanes in error messages.

    Returns:
      (L, 3, Q, 2) float64 ((L, 3, 4, 2) at degree 3), global frame.
    """
    degree = polynomials.check_degree(degree, "map degree")
    if len(lanes) == 0:
        return np.zeros((0, 3, degree + 1, 2))
    lines, tls, clean = [], [], []
    for left, right, centre in lanes:
        tl, tr = len(left) >= TLS_MIN_POINTS, len(right) >= TLS_MIN_POINTS
        lines += [left, right, centre]
        tls += [tl, tr, tl or tr]
        clean += [True, True, False]
    line_names = None
    if names is not None:
        line_names = [
            f"{n} {part}"
            for n in names
            for part in ("left boundary", "right boundary", "centreline")
        ]
    cps = fit_lines(lines, NUM_SAMPLES, np.array(tls), np.array(clean), degree, line_names)
    return cps.reshape(len(lanes), 3, degree + 1, 2)


def fit_lane(
    left: np.ndarray, right: np.ndarray, centerline: np.ndarray, degree: int = MAP_DEGREE
) -> np.ndarray:
    """(3, Q, 2) [left, right, centreline] control points of one lane segment (see ``fit_lanes``)."""
    return fit_lanes([(left, right, centerline)], degree)[0]


def fit_crosswalks(
    crosswalks, degree: int = MAP_DEGREE, names=None
) -> tuple[np.ndarray, np.ndarray]:
    """The two map elements of each crosswalk (both walking directions), batched.

    Each edge is fitted with 4 samples and no TLS. Direction = mean of the edge starts -> mean of the
    edge ends; the edge whose midpoint lies left of it (seen from the mean of the starts) is the
    left boundary.

    Args:
      crosswalks: sequence of (edge1 (K, 2), edge2 (K', 2)).
      degree: curve degree (3).
      names: optional C strings naming the crosswalks in error messages.

    Returns:
      dir1 (C, 3, Q, 2) = [left, right, mean of both], dir2 (C, 3, Q, 2) = dir1 with reversed
      control points and left/right swapped (Q = 4 at degree 3).
    """
    degree = polynomials.check_degree(degree, "map degree")
    c = len(crosswalks)
    if c == 0:
        z = np.zeros((0, 3, degree + 1, 2))
        return z, z.copy()
    edges = [np.asarray(e, np.float64)[:, :2] for pair in crosswalks for e in pair]
    edge_names = None if names is None else [f"{n} edge {k}" for n in names for k in (1, 2)]
    fits = fit_lines(edges, NUM_CROSSWALK_SAMPLES, degree=degree, names=edge_names)
    fits = fits.reshape(c, 2, degree + 1, 2)
    e1s = np.array([[e[0], e[-1]] for e in edges[0::2]])  # (C, 2 ends, 2)
    e2s = np.array([[e[0], e[-1]] for e in edges[1::2]])
    start = 0.5 * (e1s[:, 0] + e2s[:, 0])
    direction = 0.5 * (e1s[:, 1] + e2s[:, 1]) - start
    mid1 = 0.5 * (e1s[:, 0] + e1s[:, 1]) - start
    cross = direction[:, 0] * mid1[:, 1] - direction[:, 1] * mid1[:, 0]
    first_left = (cross > 0)[:, None, None]
    left = np.where(first_left, fits[:, 0], fits[:, 1])
    right = np.where(first_left, fits[:, 1], fits[:, 0])
    centre = 0.5 * (left + right)
    dir1 = np.stack([left, right, centre], axis=1)
    dir2 = np.stack([right[:, ::-1], left[:, ::-1], centre[:, ::-1]], axis=1)
    return dir1, dir2


def fit_crosswalk(
    edge1: np.ndarray, edge2: np.ndarray, degree: int = MAP_DEGREE
) -> tuple[np.ndarray, np.ndarray]:
    """(3, Q, 2) dir1 and dir2 elements of one crosswalk (see ``fit_crosswalks``)."""
    d1, d2 = fit_crosswalks([(edge1, edge2)], degree)
    return d1[0], d2[0]


class LaneFitCache:
    """md5(boundary coordinates) -> lane control points, shared across scenarios of one process.

    The original cached lane fits the same way (``processed_map.pkl``); A2 scenarios of one city
    share most lane segments. Fits of different degrees are kept apart.
    """

    def __init__(self):
        self._fits: dict[tuple[int, str], np.ndarray] = {}
        self.hits = 0

    def __len__(self) -> int:
        return len(self._fits)

    @staticmethod
    def key(left: np.ndarray, right: np.ndarray, centerline: np.ndarray) -> str:
        h = hashlib.md5()
        for a in (left, right, centerline):
            h.update(np.ascontiguousarray(a, np.float64).tobytes())
            h.update(b"|")
        return h.hexdigest()

    def fit_lanes(self, lanes, degree: int = MAP_DEGREE, names=None) -> np.ndarray:
        """Like module ``fit_lanes`` but fitting only the lanes not seen before (at ``degree``)."""
        degree = polynomials.check_degree(degree, "map degree")
        keys = [(degree, self.key(*lane)) for lane in lanes]
        missing = [i for i, k in enumerate(keys) if k not in self._fits]
        self.hits += len(keys) - len(missing)
        if missing:
            fits = fit_lanes(
                [lanes[i] for i in missing],
                degree,
                None if names is None else [names[i] for i in missing],
            )
            for i, f in zip(missing, fits):
                self._fits[keys[i]] = f
        return np.array([self._fits[k] for k in keys]).reshape(len(keys), 3, degree + 1, 2)


# --------------------------------------------------------------------------------------------
# WOMD lane centres: recursive splitting (reference-notes §2.8), always with TLS
# --------------------------------------------------------------------------------------------

LANE_SPLIT_TOL = 0.1  # metres between raw end points and end control points before splitting
LANE_SPLIT_MIN_POINTS = 8
LANE_SPLIT_MAX_DEPTH = 3  # <= 8 sub-elements per lane


class LaneSplitCache:
    """(degree, md5(lane polyline)) -> list of (degree + 1, 2) sub-element control points, shared
    across scenarios."""

    def __init__(self):
        self._fits: dict[tuple[int, str], list[np.ndarray]] = {}

    def __len__(self) -> int:
        return len(self._fits)

    def fit(self, points: np.ndarray, degree: int = 3) -> list[np.ndarray]:
        return self.fit_many([points], degree)[0]

    def fit_many(self, polylines, degree: int = 3) -> list[list[np.ndarray]]:
        """``split_fit_lanes`` with the cache: only the misses are fitted (in one batch)."""
        pts = [np.ascontiguousarray(p, np.float64) for p in polylines]
        keys = [(int(degree), hashlib.md5(p.tobytes()).hexdigest()) for p in pts]
        miss = [i for i, k in enumerate(keys) if k not in self._fits]
        for i, cps in zip(miss, split_fit_lanes([pts[i] for i in miss], degree=degree)):
            self._fits[keys[i]] = cps
        return [[c.copy() for c in self._fits[k]] for k in keys]


def split_fit_lane(
    points: np.ndarray,
    depth: int = 0,
    fit: Callable[..., np.ndarray] | None = None,
    degree: int = 3,
) -> list[np.ndarray]:
    """Recursive lane-centre fit of reference-notes §2.8.

    Fits (cleaning + 12-point resampling + TLS); if an end control point is more than 0.1 m from
    the matching raw end point and the polyline has >= 8 points, splits it into halves sharing the
    middle point (first floor(K/2)+1 points, last K-floor(K/2) points) and recurses, to depth 3.

    Args:
      points: (K, 2) lane polyline, K >= 2.
      depth: recursion depth of this call.
      fit: the polyline fit (default ``fit_line`` with 12 samples and TLS).
      degree: curve degree of the default fit (3).
    Returns:
      list of (degree + 1, 2) control points, in order along the lane (1 to 8 entries).
    """
    if fit is None:

        def fit(p):
            return fit_line(p, tls=True, clean=True, degree=degree)

    points = np.asarray(points, np.float64)[:, :2]
    cps = fit(points)
    k = len(points)
    gap = max(np.hypot(*(points[0] - cps[0])), np.hypot(*(points[-1] - cps[-1])))
    if gap > LANE_SPLIT_TOL and k >= LANE_SPLIT_MIN_POINTS and depth < LANE_SPLIT_MAX_DEPTH:
        h = k // 2
        return split_fit_lane(points[: h + 1], depth + 1, fit, degree) + split_fit_lane(
            points[h:], depth + 1, fit, degree
        )
    return [cps]


def split_fit_lanes(
    polylines, fit_many: Callable[..., np.ndarray] | None = None, degree: int = 3
) -> list[list[np.ndarray]]:
    """``split_fit_lane`` for many lanes at once: every piece pending at one recursion depth, over
    all lanes, is fitted in a single batched ``fit_lines`` call (the per-lane recursion
    spent ~1.3 ms per fit in Python overhead; the result is the same, piece for piece).

    Args:
      polylines: sequence of (K_l, 2+) lane polylines, K_l >= 2.
      fit_many: batched fit (default ``fit_lines`` with 12 samples and TLS).
      degree: curve degree of the default fit (3).

    Returns:
      per lane, the list of (degree + 1, 2) sub-element control points in order along the lane.
    """
    if fit_many is None:

        def fit_many(ps):
            return fit_lines(ps, tls=True, clean=True, degree=degree)

    # A piece is (lane, path, points, depth); ``path`` (0 = first half, 1 = second half at each
    # split) sorts the finished pieces of a lane into their order along it.
    pending = [(i, (), np.asarray(p, np.float64)[:, :2], 0) for i, p in enumerate(polylines)]
    done = []
    while pending:
        fits = fit_many([pts for _, _, pts, _ in pending])
        nxt = []
        for (lane, path, pts, depth), cps in zip(pending, fits):
            k = len(pts)
            gap = max(np.hypot(*(pts[0] - cps[0])), np.hypot(*(pts[-1] - cps[-1])))
            if gap > LANE_SPLIT_TOL and k >= LANE_SPLIT_MIN_POINTS and depth < LANE_SPLIT_MAX_DEPTH:
                h = k // 2
                nxt += [
                    (lane, path + (0,), pts[: h + 1], depth + 1),
                    (lane, path + (1,), pts[h:], depth + 1),
                ]
            else:
                done.append((lane, path, np.asarray(cps)))
        pending = nxt
    out: list[list[np.ndarray]] = [[] for _ in polylines]
    for lane, _, cps in sorted(done, key=lambda d: (d[0], d[1])):
        out[lane].append(cps)
    return out


@dataclasses.dataclass
class MapElements:
    """Fitted map elements, global frame, unpadded (M = lanes + 2 x crosswalks).

    Attributes:
      cps: (M, 3, Q, 2) float64 [left, right, centreline] control points (Q = 4 at degree 3).
      ids: (M,) int64 lane / crosswalk ids (a crosswalk id appears twice).
      type: (M,) int32 MAP_TYPES index.
      boundary_type: (M, 2) int32 BOUNDARY_TYPES index (left, right).
      is_intersection: (M,) int32 INTERSECTION_FLAGS index.
      has_boundaries: False when ``cps[:, :2]`` are zero-filled dummies (WOMD: centrelines only).
    """

    cps: np.ndarray
    ids: np.ndarray
    type: np.ndarray
    boundary_type: np.ndarray
    is_intersection: np.ndarray
    has_boundaries: bool = True

    @property
    def num_elements(self) -> int:
        return len(self.ids)


def fit_map(
    raw_map: RawMap, cache: LaneFitCache | None = None, degree: int = MAP_DEGREE, where: str = "map"
) -> MapElements:
    """Fits every lane segment and crosswalk of an A2 map (element order of reference-notes §2.7).

    Lanes are fitted in the global frame, as in the original (the TLS refinement depends on the
    frame's orientation, see ``tls_system``). Crosswalk control points are rounded to float32 in
    the global frame, as the original's float32 array did before its scene-frame transform (up to
    6e-5 m); lane control points are not.

    Args:
      raw_map: lanes with left/right boundaries and centrelines; crosswalks with edge1/edge2.
      cache: optional lane-fit memo.
      degree: curve degree (3; ``SceneSizes.map_degree``).
      where: the scenario (or file) named in error messages.

    Returns:
      MapElements (global frame): lanes, then crosswalks direction 1, then direction 2.

    Raises:
      RawDataError: naming ``where`` and the element (missing boundary, non-finite coordinates).
    """
    for lane in raw_map.lanes:
        if lane.left is None or lane.right is None:
            raise RawDataError(f"{where}: lane {lane.id}: A2 map fitting needs both boundaries")
    lanes = [(lane.left, lane.right, lane.centerline) for lane in raw_map.lanes]
    names = [f"{where}: lane {lane.id}" for lane in raw_map.lanes]
    lane_cps = (
        cache.fit_lanes(lanes, degree, names)
        if cache is not None
        else fit_lanes(lanes, degree, names)
    )
    dir1, dir2 = fit_crosswalks(
        [(cw.edge1, cw.edge2) for cw in raw_map.crosswalks],
        degree,
        [f"{where}: crosswalk {cw.id}" for cw in raw_map.crosswalks],
    )
    dir1 = dir1.astype(np.float32).astype(np.float64)
    dir2 = dir2.astype(np.float32).astype(np.float64)
    n_c = len(raw_map.crosswalks)
    cps = np.concatenate([lane_cps, dir1, dir2])
    cw_ids = [cw.id for cw in raw_map.crosswalks]
    ids = np.array([lane.id for lane in raw_map.lanes] + cw_ids + cw_ids, np.int64)
    mtype = np.array([lane.lane_type for lane in raw_map.lanes] + [PEDESTRIAN] * 2 * n_c, np.int32)
    btype = np.array(
        [(lane.left_mark, lane.right_mark) for lane in raw_map.lanes]
        + [(CROSSWALK_MARK, CROSSWALK_MARK)] * 2 * n_c,
        np.int32,
    ).reshape(-1, 2)
    inter = np.array(
        [lane.is_intersection for lane in raw_map.lanes] + [INTERSECTION_NONE] * 2 * n_c, np.int32
    )
    return MapElements(cps=cps, ids=ids, type=mtype, boundary_type=btype, is_intersection=inter)
