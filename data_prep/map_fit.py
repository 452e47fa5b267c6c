"""Cubic Bernstein fits of map polylines (REFERENCE.md §2.7): lanes and crosswalks -> map elements.

``fit_line`` is the original's polyline fit: cleaning, arc-length resampling, ridge least squares on
uniform parameters, optional total-least-squares (TLS) refinement of the parameters after Borges &
Pastva (2002). ``fit_map`` turns a ``RawMap`` into the element arrays of the scene record, in the
original order: all lanes, all crosswalks in direction 1, all crosswalks in direction 2.

Everything is float64 numpy in the global frame (the scene builder rotates afterwards). Lane fits
depend only on the boundary coordinates, so ``LaneFitCache`` can memoise them across scenarios of the
same city by an md5 of the coordinates, as the original did.

The curve degree is ``MAP_DEGREE`` (3) unless a ``degree`` argument says otherwise (degree
ablations; ``data_prep.scene`` passes ``SceneSizes.map_degree``).

Dimension letters: K raw points, N resampled points, Q = degree + 1 control points (4 at the default
degree 3), M elements.

References: C. F. Borges, T. Pastva, "Total least squares fitting of Bézier and B-spline curves to
ordered data", Computer Aided Geometric Design 19 (2002) 275-289.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
from math import comb

import numpy as np

from data_prep.raw import RawMap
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

PEDESTRIAN = 3  # MAP_TYPES index
CROSSWALK_MARK = 15  # BOUNDARY_TYPES index
INTERSECTION_NONE = 2


# --------------------------------------------------------------------------------------------
# Single polyline
# --------------------------------------------------------------------------------------------

def clean_polyline(points: np.ndarray) -> np.ndarray:
    """Drops near-duplicate and backward-going points (REFERENCE §2.7 step 1).

    First drops points closer than 0.05 m to the previously kept point, then interior points at
    which the unwrapped segment heading turns by >= pi/2 (a turn of the unwrapped heading is the
    heading difference wrapped to [-pi, pi]). Polylines of at most 2 points are kept.

    Args:
      points: (K, 2).

    Returns:
      (K', 2), K' >= 2 whenever K >= 2.
    """
    points = np.asarray(points, np.float64)
    if len(points) <= 2:
        return points
    d = np.diff(points, axis=0)
    seg = np.hypot(d[:, 0], d[:, 1])
    if np.any(seg < MIN_POINT_SPACING):  # rare: the sequential rule depends on the kept point
        kept = [0]
        for i in range(1, len(points)):
            if np.hypot(*(points[i] - points[kept[-1]])) >= MIN_POINT_SPACING:
                kept.append(i)
        if len(kept) < 2:  # everything within 5 cm: keep the two ends
            kept = [0, len(points) - 1]
        points = points[kept]
        if len(points) <= 2:
            return points
        d = np.diff(points, axis=0)
    head = np.arctan2(d[:, 1], d[:, 0])
    turn = np.abs(np.mod(np.diff(head) + np.pi, 2.0 * np.pi) - np.pi)  # at interior point i+1
    if np.all(turn < np.pi / 2):
        return points
    keep = np.ones(len(points), bool)
    keep[1:-1] = turn < np.pi / 2
    return points[keep]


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
        return coef * t ** k * (1.0 - t) ** (degree - k)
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


def _lstsq_cps(b: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Ridge least squares ``(B^T B + 1e-8 I)^-1 B^T P``: (..., N, Q) basis, (..., N, 2) -> (..., Q, 2)."""
    q = b.shape[-1]
    bt = np.swapaxes(b, -1, -2)
    return np.linalg.solve(bt @ b + RIDGE * np.eye(q), bt @ pts)


def _tls_error(b: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Squared orthogonal-complement residual ``||(I - B B^+) P||^2`` (= ``||(I - Q Q^T) P||^2``).

    Computed through the normal equations, which is cheaper than a QR per evaluation and accurate
    here because ``tls_parameters`` centres the points first (residuals of ~1e-3 m on coordinates
    of ~10 m).

    Args:
      b: (..., N, Q) bases; pts: (..., N, 2).

    Returns:
      (...) errors.
    """
    bt = np.swapaxes(b, -1, -2)
    r = pts - b @ np.linalg.solve(bt @ b, bt @ pts)
    return np.sum(r * r, axis=(-2, -1))


def _gauss_newton_steps(t: np.ndarray, pts: np.ndarray, degree: int) -> np.ndarray:
    """Gauss-Newton steps for the interior parameters of the variable-projection problem.

    Residual r(t) = (I - B B^+) P (flattened, 2N). Its derivative with respect to t_i is
    (Golub-Pereyra) ``-(P_perp D_i C + (B^+)^T D_i^T r)`` with ``D_i = e_i B'(t_i)`` (only row i of
    the basis depends on t_i) and ``C = B^+ P``.

    Args:
      t: (L, N) parameters; pts: (L, N, 2) data.

    Returns:
      (L, N - 2) steps for t[:, 1:-1] (minimum-norm least-squares solutions).
    """
    num_l, n = t.shape
    b = bernstein(t, degree)
    db = bernstein(t, degree, deriv=1)
    q, rr = np.linalg.qr(b)  # (L, N, Q), (L, Q, Q)
    qt = np.swapaxes(q, -1, -2)
    pinv = np.linalg.solve(rr, qt)  # (L, Q, N) = B^+
    c = pinv @ pts  # (L, Q, 2)
    r = pts - b @ c  # (L, N, 2)
    perp = np.eye(n) - q @ qt  # (L, N, N)
    v = db @ c  # (L, N, 2): tangent at t_i (row i of dB/dt_i C)
    m = np.einsum("lkn,lik->lni", pinv, db)  # (B^+)^T B'(t_i), column i
    jac = -(perp[..., None] * v[:, None] + m[..., None] * r[:, None])  # (L, N_rows, N_i, 2)
    jac = jac[:, :, 1:-1, :].transpose(0, 1, 3, 2).reshape(num_l, 2 * n, n - 2)
    return np.einsum("lij,lj->li", np.linalg.pinv(jac), -r.reshape(num_l, 2 * n))


def _golden_section(fun, lo: np.ndarray, hi: np.ndarray, xatol: float = 1e-5) -> np.ndarray:
    """Batched golden-section minimisation of ``fun((L,) x) -> (L,)`` on [lo, hi] per row."""
    g = (np.sqrt(5.0) - 1.0) / 2.0
    a, b = lo.copy(), hi.copy()
    c, d = b - g * (b - a), a + g * (b - a)
    fc, fd = fun(c), fun(d)
    while np.max(b - a) > xatol:
        left = fc < fd  # minimum in [a, d]
        b = np.where(left, d, b)
        a = np.where(left, a, c)
        nc, nd = b - g * (b - a), a + g * (b - a)
        # Reuse one interior value per row (the classic update), recompute the other.
        c_new = np.where(left, nc, d)
        d_new = np.where(left, c, nd)
        f_eval = fun(np.where(left, nc, nd))
        fc, fd = np.where(left, f_eval, fd), np.where(left, fc, f_eval)
        c, d = c_new, d_new
    best = np.where(fc < fd, c, d)
    return best


def tls_parameters(pts: np.ndarray, cps0: np.ndarray, degree: int = MAP_DEGREE,
                   max_iter: int = TLS_MAX_ITER) -> np.ndarray:
    """Borges-Pastva parameter refinement of Bernstein fits, batched over polylines.

    Initial parameters are the nearest points of the initial fit (1001-point search), renormalised
    to [0, 1]. Gauss-Newton (variable projection: the control points are eliminated, the residual
    is the orthogonal complement of the basis' QR) on the interior parameters with the ends fixed at
    0 and 1; the step is shortened (x0.95 of the distance to the boundary) to keep the parameters
    inside (0, 1); if the error increases, a bounded line search over the step length in [0, 1]
    replaces it (and the iteration stops if even that does not improve). Stops after ``max_iter``
    iterations, when the relative error change is < 1e-8 or the error < 1e-5.

    Args:
      pts: (L, N, 2) or (N, 2) data points.
      cps0: (L, Q, 2) or (Q, 2) initial control points.

    Returns:
      (L, N) or (N,) parameters in [0, 1], first 0 and last 1.
    """
    single = pts.ndim == 2
    pts = pts[None] if single else pts
    cps0 = cps0[None] if single else cps0
    # Translation does not change the fit (the basis sums to 1); centring keeps the squared
    # distances and residuals well conditioned.
    cps0 = cps0 - pts.mean(axis=1, keepdims=True)
    pts = pts - pts.mean(axis=1, keepdims=True)
    n = pts.shape[1]
    grid = np.linspace(0.0, 1.0, TLS_SEARCH_POINTS)
    curve = _uniform_basis(TLS_SEARCH_POINTS, degree) @ cps0  # (L, G, 2)
    d2 = (np.sum(pts * pts, -1)[:, :, None] + np.sum(curve * curve, -1)[:, None, :]
          - 2.0 * pts @ np.swapaxes(curve, -1, -2))
    t = grid[np.argmin(d2, axis=-1)]  # (L, N)
    span = t[:, -1] - t[:, 0]
    ok = span > 0.0
    t = np.where(ok[:, None], (t - t[:, :1]) / np.where(ok, span, 1.0)[:, None],
                 np.linspace(0.0, 1.0, n))
    t[:, 0], t[:, -1] = 0.0, 1.0

    def error(tt, p):
        return _tls_error(bernstein(tt, degree), p)

    active = ok.copy()
    for _ in range(max_iter):
        idx = np.flatnonzero(active)
        if idx.size == 0:
            break
        pts_active = pts[idx]
        ti = t[idx]
        err = error(ti, pts_active)
        go = err >= TLS_ABS_TOL
        step = _gauss_newton_steps(ti, pts_active, degree)
        inner = ti[:, 1:-1]
        with np.errstate(divide="ignore", invalid="ignore"):
            room = np.where(step < 0, -inner / step, np.where(step > 0, (1.0 - inner) / step, np.inf))
        alpha_max = np.minimum(1.0, TLS_STEP_SHRINK * np.min(room, axis=1))
        # Full steps that stay inside (0, 1) are taken unchanged.
        alpha_max = np.where(np.min(room, axis=1) > 1.0, 1.0, alpha_max)
        step = step * alpha_max[:, None]

        def trial(alpha, ti=ti, step=step):
            tt = ti.copy()
            tt[:, 1:-1] = np.clip(ti[:, 1:-1] + alpha[:, None] * step, 0.0, 1.0)
            return tt

        t_new = trial(np.ones(idx.size))
        err_new = error(t_new, pts_active)
        worse = err_new > err
        if worse.any():
            w = np.flatnonzero(worse)
            pts_w, ti_w, step_w = pts_active[w], ti[w], step[w]
            alpha = _golden_section(lambda al: error(trial(al, ti_w, step_w), pts_w),
                                    np.zeros(w.size), np.ones(w.size))
            t_ls = trial(alpha, ti_w, step_w)
            t_new[w], err_new[w] = t_ls, error(t_ls, pts_w)
        improved = err_new <= err
        accept = go & improved
        t[idx[accept]] = t_new[accept]
        rel = np.abs(err - err_new) / np.maximum(err, 1e-300)
        active[idx] = accept & (rel >= TLS_REL_TOL) & (err_new >= TLS_ABS_TOL)
    return t[0] if single else t


def fit_lines(polylines, num_samples: int = NUM_SAMPLES, tls=False, clean=True,
              degree: int = MAP_DEGREE) -> np.ndarray:
    """Batched ``fit_line`` over L polylines (same ``num_samples``).

    Args:
      polylines: sequence of (K_l, 2) arrays.
      tls: bool or (L,) bools: which polylines get the TLS refinement.
      clean: bool or (L,) bools.

    Returns:
      (L, degree + 1, 2) control points.
    """
    num_l = len(polylines)
    if num_l == 0:
        return np.zeros((0, degree + 1, 2))
    tls = np.broadcast_to(np.asarray(tls, bool), (num_l,))
    clean = np.broadcast_to(np.asarray(clean, bool), (num_l,))
    pts = np.empty((num_l, num_samples, 2))
    for i, line in enumerate(polylines):
        line = np.asarray(line, np.float64)[:, :2]
        if len(line) < 2:
            raise ValueError(f"fit_line needs >= 2 points, got {len(line)}")
        if clean[i] and len(line) != 2:
            line = clean_polyline(line)
        pts[i] = resample(line, num_samples)
    cps = np.einsum("qn,lnc->lqc", _uniform_solver(num_samples, degree), pts)
    sel = np.flatnonzero(tls)
    if sel.size:
        t = tls_parameters(pts[sel], cps[sel], degree)
        cps[sel] = _lstsq_cps(bernstein(t, degree), pts[sel])
    return cps


def fit_line(points: np.ndarray, num_samples: int = NUM_SAMPLES, tls: bool = False,
             clean: bool = True, degree: int = MAP_DEGREE) -> np.ndarray:
    """Fits a polyline with a Bernstein curve (REFERENCE §2.7 ``fit_line``).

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

def fit_lanes(lanes, degree: int = MAP_DEGREE) -> np.ndarray:
    """[left, right, centreline] control points of lane segments, batched.

    TLS is used for a boundary iff it has > 6 raw points, for the centreline iff either boundary
    has; centrelines are never cleaned.

    Args:
      lanes: sequence of (left (K, 2), right (K', 2), centreline (K'', 2)).
      degree: curve degree (3).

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
    cps = fit_lines(lines, NUM_SAMPLES, np.array(tls), np.array(clean), degree)
    return cps.reshape(len(lanes), 3, degree + 1, 2)


def fit_lane(left: np.ndarray, right: np.ndarray, centerline: np.ndarray,
             degree: int = MAP_DEGREE) -> np.ndarray:
    """(3, Q, 2) [left, right, centreline] control points of one lane segment (see ``fit_lanes``)."""
    return fit_lanes([(left, right, centerline)], degree)[0]


def fit_crosswalks(crosswalks, degree: int = MAP_DEGREE) -> tuple[np.ndarray, np.ndarray]:
    """The two map elements of each crosswalk (both walking directions), batched.

    Each edge is fitted with 4 samples and no TLS. Direction = mean of the edge starts -> mean of the
    edge ends; the edge whose midpoint lies left of it (seen from the mean of the starts) is the
    left boundary.

    Args:
      crosswalks: sequence of (edge1 (K, 2), edge2 (K', 2)).
      degree: curve degree (3).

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
    fits = fit_lines(edges, NUM_CROSSWALK_SAMPLES, degree=degree).reshape(c, 2, degree + 1, 2)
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


def fit_crosswalk(edge1: np.ndarray, edge2: np.ndarray,
                  degree: int = MAP_DEGREE) -> tuple[np.ndarray, np.ndarray]:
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

    def fit_lanes(self, lanes, degree: int = MAP_DEGREE) -> np.ndarray:
        """Like module ``fit_lanes`` but fitting only the lanes not seen before (at ``degree``)."""
        degree = polynomials.check_degree(degree, "map degree")
        keys = [(degree, self.key(*lane)) for lane in lanes]
        missing = [i for i, k in enumerate(keys) if k not in self._fits]
        self.hits += len(keys) - len(missing)
        if missing:
            fits = fit_lanes([lanes[i] for i in missing], degree)
            for i, f in zip(missing, fits):
                self._fits[keys[i]] = f
        return np.array([self._fits[k] for k in keys]).reshape(len(keys), 3, degree + 1, 2)


@dataclasses.dataclass
class MapElements:
    """Fitted map elements, global frame, unpadded (M = lanes + 2 x crosswalks).

    Attributes:
      cps: (M, 3, Q, 2) float64 [left, right, centreline] control points (Q = 4 at degree 3).
      ids: (M,) int64 lane / crosswalk ids (a crosswalk id appears twice).
      type: (M,) int32 MAP_TYPES index.
      boundary_type: (M, 2) int32 BOUNDARY_TYPES index (left, right).
      is_intersection: (M,) int32 INTERSECTION_FLAGS index.
    """

    cps: np.ndarray
    ids: np.ndarray
    type: np.ndarray
    boundary_type: np.ndarray
    is_intersection: np.ndarray

    @property
    def num_elements(self) -> int:
        return len(self.ids)


def fit_map(raw_map: RawMap, cache: LaneFitCache | None = None,
            degree: int = MAP_DEGREE) -> MapElements:
    """Fits every lane segment and crosswalk of an A2 map (element order of REFERENCE §2.7).

    Args:
      raw_map: lanes with left/right boundaries and centrelines; crosswalks with edge1/edge2.
      cache: optional lane-fit memo.
      degree: curve degree (3; ``SceneSizes.map_degree``).

    Returns:
      MapElements (global frame): lanes, then crosswalks direction 1, then direction 2.
    """
    for lane in raw_map.lanes:
        if lane.left is None or lane.right is None:
            raise ValueError(f"lane {lane.id}: A2 map fitting needs both boundaries")
    lanes = [(lane.left, lane.right, lane.centerline) for lane in raw_map.lanes]
    lane_cps = cache.fit_lanes(lanes, degree) if cache is not None else fit_lanes(lanes, degree)
    dir1, dir2 = fit_crosswalks([(cw.edge1, cw.edge2) for cw in raw_map.crosswalks], degree)
    n_c = len(raw_map.crosswalks)
    cps = np.concatenate([lane_cps, dir1, dir2])
    cw_ids = [cw.id for cw in raw_map.crosswalks]
    ids = np.array([lane.id for lane in raw_map.lanes] + cw_ids + cw_ids, np.int64)
    mtype = np.array([lane.lane_type for lane in raw_map.lanes] + [PEDESTRIAN] * 2 * n_c, np.int32)
    btype = np.array([(lane.left_mark, lane.right_mark) for lane in raw_map.lanes]
                     + [(CROSSWALK_MARK, CROSSWALK_MARK)] * 2 * n_c, np.int32).reshape(-1, 2)
    inter = np.array([lane.is_intersection for lane in raw_map.lanes]
                     + [INTERSECTION_NONE] * 2 * n_c, np.int32)
    return MapElements(cps=cps, ids=ids, type=mtype, boundary_type=btype, is_intersection=inter)
