"""Per-step WOSAC features (metrics-and-formats-notes WOSAC §4), float32, pure jnp, any leading shape where noted.

All functions take full T-step trajectories (history + simulated), so finite differences reach into
the history, exactly like the reference; callers cut to the simulated steps afterwards.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

BIG = 1e10
CORNER_ROUNDING = 0.7
TTC_CAP = 5.0
TTC_MAX_HEADING = float(np.float32(np.radians(75.0)))
TTC_TIGHT_HEADING = float(np.float32(np.radians(10.0)))
TTC_SMALL_OVERLAP = 0.5
Z_STRETCH = 3.0
CYCLIC_TOLERANCE_SQ = 1.0
_PI = np.float32(np.pi)


def wrap(a):
    """``((a + pi) mod 2 pi) - pi`` with a floor-style mod: result in [-pi, pi)."""
    return jnp.mod(a + _PI, 2 * _PI) - _PI


def central_diff(f):
    """(f(t+1) - f(t-1)) / 2 along the last axis, NaN at both ends. f: (..., T) -> (..., T)."""
    nan = jnp.full(f.shape[:-1] + (1,), jnp.nan, f.dtype)
    return jnp.concatenate([nan, (f[..., 2:] - f[..., :-2]) / 2, nan], axis=-1)


def _wrapped_central_diff(h):
    nan = jnp.full(h.shape[:-1] + (1,), jnp.nan, h.dtype)
    return jnp.concatenate([nan, wrap(h[..., 2:] - h[..., :-2]) / 2, nan], axis=-1)


@jax.named_scope("wosac_kinematics")
def kinematics(xyzh, dt: float):
    """Linear / angular speed and acceleration (metrics-and-formats-notes WOSAC §4.1, 2024+ central differences).

    Args:
      xyzh: (..., T, 4) x, y, z, heading.
      dt: step length (s).

    Returns:
      speed, accel, ang_speed, ang_accel: each (..., T); NaN at t in {0, T-1} (speeds) and
      {0, 1, T-2, T-1} (accelerations). Linear speed is 3D.
    """
    dx, dy, dz = (central_diff(xyzh[..., i]) for i in range(3))
    speed = jnp.sqrt(dx * dx + dy * dy + dz * dz) / dt
    accel = central_diff(speed) / dt
    ws = _wrapped_central_diff(xyzh[..., 3])
    alpha_s = _wrapped_central_diff(ws)
    return speed, accel, ws / dt, alpha_s / (dt * dt)


def speed_2d(xyzh, dt: float):
    """(..., T, 4) -> (..., T) planar speed for TTC (z ignored), NaN at both ends."""
    dx, dy = central_diff(xyzh[..., 0]), central_diff(xyzh[..., 1])
    return jnp.sqrt(dx * dx + dy * dy) / dt


def kinematic_masks(valid_f):
    """Scoring masks from future-only validity (metrics-and-formats-notes WOSAC §4.1).

    Args:
      valid_f: (..., F) bool logged validity of the simulated steps.

    Returns:
      speed_mask S[j] = V[j-1] & V[j+1]; accel_mask A[j] = S[j-1] & S[j+1]; out of range = False.
    """

    def both_neighbours(v):
        f = jnp.zeros(v.shape[:-1] + (1,), bool)
        return jnp.concatenate([f, v[..., :-2] & v[..., 2:], f], axis=-1)

    s = both_neighbours(valid_f)
    return s, both_neighbours(s)


# --- boxes --------------------------------------------------------------------------------------


def box_corners(xy, heading, length, width, cos_sin=None):
    """Rectangle corners, CCW in the object frame (+L/2,+W/2), (-L/2,+W/2), (-L/2,-W/2), (+L/2,-W/2).

    Args:
      xy: (..., 2); heading, length, width: (...).
      cos_sin: optional (cos(heading), sin(heading)), each (...), used in place of computing them
        (``heading`` is then not read; the guidance costs pass the unit heading vectors).

    Returns:
      (..., 4, 2).
    """
    shape = (1,) * jnp.ndim(length) + (4,)
    sl = jnp.array([1.0, -1.0, -1.0, 1.0], jnp.float32).reshape(shape)
    sw = jnp.array([1.0, 1.0, -1.0, -1.0], jnp.float32).reshape(shape)
    lx = (length / 2)[..., None] * sl
    ly = (width / 2)[..., None] * sw
    c, s = (jnp.cos(heading), jnp.sin(heading)) if cos_sin is None else cos_sin
    c, s = c[..., None], s[..., None]
    x = c * lx - s * ly + xy[..., 0:1]
    y = s * lx + c * ly + xy[..., 1:2]
    return jnp.stack([x, y], axis=-1)


def rect_signed_distance(a_xy, a_h, a_half, b_xy, b_h, b_half):
    """Signed distance between two rectangles (metrics-and-formats-notes WOSAC §4.2), in closed form per pair.

    Disjoint: the smallest distance from a corner of one rectangle to the other (for convex
    polygons the minimum is always attained at a vertex), computed in the other's frame as
    ||max(|p| - half, 0)||. Overlapping or touching: minus the penetration depth, the minimum over
    the 4 edge normals of min(max_A - min_B, max_B - min_A) (separating axis theorem), which for
    rectangles is ``half_A + projected half_B - |centre offset|`` on each axis. Working in relative
    frames avoids per-pair trigonometry and the 32 point-segment tests of the generic method.

    Args:
      a_xy, b_xy: (..., 2) centres; a_h, b_h: (...) headings; a_half, b_half: (..., 2) half length
        and half width. All broadcast against each other with equal ranks.

    Returns:
      (...) signed distance (< 0 overlapping).
    """
    ca, sa = jnp.cos(a_h), jnp.sin(a_h)
    cb, sb = jnp.cos(b_h), jnp.sin(b_h)
    ddx, ddy = b_xy[..., 0] - a_xy[..., 0], b_xy[..., 1] - a_xy[..., 1]
    dxa, dya = ca * ddx + sa * ddy, -sa * ddx + ca * ddy  # B's centre in A's frame
    dxb, dyb = -(cb * ddx + sb * ddy), -(-sb * ddx + cb * ddy)  # A's centre in B's frame
    c = cb * ca + sb * sa  # cos(hb - ha)
    s = sb * ca - cb * sa  # sin(hb - ha)
    la, wa = a_half[..., 0], a_half[..., 1]
    lb, wb = b_half[..., 0], b_half[..., 1]
    ac, as_ = jnp.abs(c), jnp.abs(s)
    pen = jnp.minimum(
        jnp.minimum(la + ac * lb + as_ * wb - jnp.abs(dxa), wa + as_ * lb + ac * wb - jnp.abs(dya)),
        jnp.minimum(lb + ac * la + as_ * wa - jnp.abs(dxb), wb + as_ * la + ac * wa - jnp.abs(dyb)),
    )
    best = None
    for su, sv in ((1.0, 1.0), (-1.0, 1.0), (-1.0, -1.0), (1.0, -1.0)):
        # a corner of B in A's frame (rotation by hb - ha), and a corner of A in B's frame
        px, py = c * (su * lb) - s * (sv * wb) + dxa, s * (su * lb) + c * (sv * wb) + dya
        qx, qy = c * (su * la) + s * (sv * wa) + dxb, -s * (su * la) + c * (sv * wa) + dyb
        ex, ey = jnp.maximum(jnp.abs(px) - la, 0.0), jnp.maximum(jnp.abs(py) - wa, 0.0)
        fx, fy = jnp.maximum(jnp.abs(qx) - lb, 0.0), jnp.maximum(jnp.abs(qy) - wb, 0.0)
        d2 = jnp.minimum(ex * ex + ey * ey, fx * fx + fy * fy)
        best = d2 if best is None else jnp.minimum(best, d2)
    return jnp.where(pen >= 0, -pen, jnp.sqrt(best))


@jax.named_scope("wosac_nearest_object")
def distance_to_nearest_object(xyzh_e, box_e, self_idx, valid_e, xyzh_all, box_all, valid_all):
    """Distance from each evaluated object to the nearest other object (rounded rectangles).

    Each box is the set of points within r = 0.7 min(L, W) / 2 of its core rectangle
    (L - 2r) x (W - 2r), so d = sd(core_i, core_k) - r_i - r_k.

    Args:
      xyzh_e: (M, F, 4) evaluated objects; box_e: (M, 3); self_idx: (M,) their agent index;
      valid_e: (M, F) their validity.
      xyzh_all: (N, F, 4) all agents; box_all: (N, 3); valid_all: (N, F) (False for non-sim agents).

    Returns:
      (M, F) distance, BIG where no valid other object exists.
    """

    def rounded_core(box):
        r = CORNER_ROUNDING * jnp.minimum(box[:, 0], box[:, 1]) / 2
        return jnp.stack([box[:, 0] / 2 - r, box[:, 1] / 2 - r], -1), r

    half_e, re = rounded_core(box_e)
    half_a, ra = rounded_core(box_all)
    n = xyzh_all.shape[0]
    sd = rect_signed_distance(
        xyzh_e[:, None, :, :2],
        xyzh_e[:, None, :, 3],
        half_e[:, None, None, :],
        xyzh_all[None, :, :, :2],
        xyzh_all[None, :, :, 3],
        half_a[None, :, None, :],
    )  # (M, N, F)
    d = sd - re[:, None, None] - ra[None, :, None]
    ok = (
        valid_e[:, None, :]
        & valid_all[None, :, :]
        & (self_idx[:, None] != jnp.arange(n)[None, :])[..., None]
    )
    return jnp.min(jnp.where(ok, d, BIG), axis=1)


@jax.named_scope("wosac_ttc")
def time_to_collision(xyzh_e, box_e, speed_e, xyzh_all, box_all, speed_all, valid_all):
    """Time to collision with the closest object ahead (metrics-and-formats-notes WOSAC §4.3, with its quirks).

    Args:
      xyzh_e: (M, F, 4); box_e: (M, 3); speed_e: (M, F) 2D speed of the evaluated objects.
      xyzh_all: (N, F, 4); box_all: (N, 3); speed_all: (N, F); valid_all: (N, F) (only the
        candidate's validity is checked, never the ego's). The agent order decides exact ties.

    Returns:
      (M, F) TTC in seconds, capped at 5.
    """
    he = xyzh_e[:, None, :, 3]
    hk = xyzh_all[None, :, :, 3]
    dpsi = jnp.abs(hk - he)  # not wrapped (quirk)
    c, s = jnp.abs(jnp.cos(dpsi)), jnp.abs(jnp.sin(dpsi))
    lk = box_all[None, :, None, 0] / 2
    wk = box_all[None, :, None, 1] / 2
    lon_k = lk * c + wk * s
    lat_k = lk * s + wk * c
    ddx = xyzh_all[None, :, :, 0] - xyzh_e[:, None, :, 0]
    ddy = xyzh_all[None, :, :, 1] - xyzh_e[:, None, :, 1]
    ch, sh = jnp.cos(he), jnp.sin(he)
    dx = ch * ddx + sh * ddy
    dy = -sh * ddx + ch * ddy
    long_gap = dx - box_e[:, None, None, 0] / 2 - lon_k
    lat_gap = jnp.abs(dy) - box_e[:, None, None, 1] / 2 - lat_k
    cand = (
        valid_all[None]
        & (long_gap > 0)
        & (dpsi <= TTC_MAX_HEADING)
        & (lat_gap < 0)
        & ((lat_gap < -TTC_SMALL_OVERLAP) | (dpsi <= TTC_TIGHT_HEADING))
    )
    mk = long_gap + jnp.where(cand, jnp.float32(0.0), jnp.float32(BIG))
    k = jnp.argmin(mk, axis=1)  # (M, F), first on ties
    g = jnp.take_along_axis(mk, k[:, None], axis=1)[:, 0]
    s_k = jnp.take_along_axis(jnp.broadcast_to(speed_all[None], mk.shape), k[:, None], axis=1)[:, 0]
    rel = speed_e - s_k
    safe = jnp.where(rel > 0, rel, 1.0)
    return jnp.where(rel > 0, jnp.minimum(g / safe, TTC_CAP), TTC_CAP)


# --- road edges ---------------------------------------------------------------------------------


def road_edge_segments(road_edge, road_edge_valid):
    """Flattens padded polylines into segments with neighbour links (metrics-and-formats-notes WOSAC §4.4).

    Closed polylines (|first - last|^2 < 1 m^2 in 3D) wrap first <-> last segment, but only when
    they have as many points as the longest road-edge polyline (reference quirk 8).

    Args:
      road_edge: (E, V, 3); road_edge_valid: (E, V) prefix masks.

    Returns:
      dict of flat (S = E * (V - 1)) arrays: start (S, 3), end (S, 3), valid (S,), prev / next (S,)
      int32 flat indices (-1: none), convex_prev / convex_next (S,) bool.
    """
    e, v = road_edge_valid.shape
    npts = jnp.sum(road_edge_valid, axis=1)
    usable = npts >= 2
    max_n = jnp.max(jnp.where(usable, npts, 0))
    last = jnp.take_along_axis(road_edge, jnp.maximum(npts - 1, 0)[:, None, None], axis=1)[:, 0]
    gap = road_edge[:, 0] - last
    closed = usable & (jnp.sum(gap * gap, -1) < CYCLIC_TOLERANCE_SQ) & (npts == max_n)
    start, end = road_edge[:, :-1], road_edge[:, 1:]
    seg_valid = road_edge_valid[:, :-1] & road_edge_valid[:, 1:] & usable[:, None]
    k = jnp.arange(v - 1)[None, :]
    nseg = (npts - 1)[:, None]
    row = (jnp.arange(e) * (v - 1))[:, None]
    prev = jnp.where(k > 0, k - 1, jnp.where(closed[:, None], nseg - 1, -1))
    nxt = jnp.where(k < nseg - 1, k + 1, jnp.where(closed[:, None], 0, -1))
    prev = jnp.where((prev >= 0) & seg_valid, prev + row, -1).reshape(-1)
    nxt = jnp.where((nxt >= 0) & seg_valid, nxt + row, -1).reshape(-1)
    start, end = start.reshape(-1, 3), end.reshape(-1, 3)
    d = end - start

    def cross2(a, b):
        return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]

    convex_prev = cross2(d[jnp.maximum(prev, 0)], d) > 0
    convex_next = cross2(d, d[jnp.maximum(nxt, 0)]) > 0
    return dict(
        start=start,
        end=end,
        valid=seg_valid.reshape(-1),
        prev=prev,
        next=nxt,
        convex_prev=convex_prev,
        convex_next=convex_next,
    )


_STRETCH = np.array([1.0, 1.0, Z_STRETCH], np.float32)


def _segment_d3(q, s, e):
    """z-stretched squared distance from q to the segment s-e (tau from xy only). (..., 3) -> (...)."""
    d = e - s
    qs = q - s
    dxy2 = d[..., 0] ** 2 + d[..., 1] ** 2
    tau = (qs[..., 0] * d[..., 0] + qs[..., 1] * d[..., 1]) / jnp.where(dxy2 > 0, dxy2, 1.0)
    tc = jnp.where(dxy2 > 0, jnp.clip(tau, 0.0, 1.0), 0.0)
    diff = qs - tc[..., None] * d
    return diff[..., 0] ** 2 + diff[..., 1] ** 2 + (Z_STRETCH * diff[..., 2]) ** 2


def _nearest_brute(q, seg):
    """Index of the segment with the smallest z-stretched distance (first on ties). q: (Q, 3)."""
    d3 = _segment_d3(q[:, None, :], seg["start"][None], seg["end"][None])  # (Q, S)
    return jnp.argmin(jnp.where(seg["valid"][None], d3, jnp.inf), axis=1)


def _nearest_pruned(q, seg, chunk: int, k: int):
    """Nearest segment via chunk bounding boxes, with an exactness certificate.

    Segments are grouped into chunks of ``chunk`` consecutive segments with z-stretched AABBs.
    Each group of query points (one object's corners over a few steps) keeps its ``k`` chunks of
    smallest lower
    bound, in index order (so "first on ties" is preserved). A group's result is exact when the
    (k+1)-th smallest lower bound exceeds the largest distance found: no unselected segment can
    then be as close as the selected one.

    Args:
      q: (G, P, 3) query points in groups.

    Returns:
      best (G, P) flat segment index, certified (G,) bool per group.
    """
    s_n = seg["start"].shape[0]
    n_c = -(-s_n // chunk)
    pad = n_c * chunk - s_n

    def padded(x, fill):
        return jnp.concatenate([x, jnp.full((pad,) + x.shape[1:], fill, x.dtype)], 0)

    st, en, va = padded(seg["start"], 0.0), padded(seg["end"], 0.0), padded(seg["valid"], False)
    pts = jnp.stack([st, en], 1) * _STRETCH.reshape(1, 1, 3)  # (S', 2, 3)
    lo = jnp.min(jnp.where(va[:, None, None], pts, jnp.inf), 1).reshape(n_c, chunk, 3).min(1)
    hi = jnp.max(jnp.where(va[:, None, None], pts, -jnp.inf), 1).reshape(n_c, chunk, 3).max(1)
    qz = q * _STRETCH.reshape(1, 1, 3)
    glo, ghi = qz.min(1), qz.max(1)  # (G, 3)
    gap = jnp.maximum(jnp.maximum(lo[None] - ghi[:, None], glo[:, None] - hi[None]), 0.0)
    lb = jnp.sum(gap * gap, -1)  # (G, C)
    lb = jnp.where(jnp.isfinite(lo[:, 0])[None], lb, jnp.inf)
    kk = min(k, n_c)
    neg, idx = jax.lax.top_k(-lb, min(kk + 1, n_c))
    next_lb = -neg[:, kk] if kk < n_c else jnp.full(lb.shape[:1], jnp.inf)
    sel = jnp.sort(idx[:, :kk], axis=1)  # (G, kk)
    cand = (sel[:, :, None] * chunk + jnp.arange(chunk)[None, None]).reshape(sel.shape[0], -1)
    d3 = _segment_d3(q[:, :, None, :], st[cand][:, None], en[cand][:, None])  # (G, P, kk*chunk)
    d3 = jnp.where(va[cand][:, None], d3, jnp.inf)
    j = jnp.argmin(d3, axis=-1)
    best = jnp.take_along_axis(jnp.broadcast_to(cand[:, None], d3.shape), j[..., None], -1)[..., 0]
    dmin = jnp.take_along_axis(d3, j[..., None], -1)[..., 0].max(-1)  # (G,)
    return best, next_lb > dmin


def _signed_from_best(q, best, seg):
    """Signed 2D distance of q (Q, 3) given its nearest segment index best (Q,), with the
    convexity rule at segment ends (metrics-and-formats-notes WOSAC §4.4)."""
    s, d = seg["start"], seg["end"] - seg["start"]

    def side(k):
        a = q - s[k]
        return jnp.sign(a[:, 0] * d[k][:, 1] - a[:, 1] * d[k][:, 0])

    sk, dk = s[best], d[best]
    a = q - sk
    dxy2 = dk[:, 0] ** 2 + dk[:, 1] ** 2
    tau = jnp.where(
        dxy2 > 0, (a[:, 0] * dk[:, 0] + a[:, 1] * dk[:, 1]) / jnp.where(dxy2 > 0, dxy2, 1.0), 0.0
    )
    tc = jnp.clip(tau, 0.0, 1.0)
    dd = a[:, :2] - tc[:, None] * dk[:, :2]
    d2 = jnp.sqrt(jnp.sum(dd * dd, -1))
    sig = side(best)
    prev, nxt = seg["prev"][best], seg["next"][best]
    sig_p, sig_n = side(jnp.maximum(prev, 0)), side(jnp.maximum(nxt, 0))
    at_prev = jnp.where(seg["convex_prev"][best], jnp.maximum(sig, sig_p), jnp.minimum(sig, sig_p))
    at_next = jnp.where(seg["convex_next"][best], jnp.maximum(sig, sig_n), jnp.minimum(sig, sig_n))
    sign = jnp.where(
        (tau < 0) & (prev >= 0), at_prev, jnp.where((tau > 1) & (nxt >= 0), at_next, sig)
    )
    return sign * d2


def _bottom_corners(xyzh, box):
    """(..., F, 4) states and (..., 3) boxes -> (..., F, 4 corners, 3) bottom corners."""
    lead = xyzh.shape[:-1]
    length = jnp.broadcast_to(box[..., None, 0], lead)
    width = jnp.broadcast_to(box[..., None, 1], lead)
    corners = box_corners(xyzh[..., :2], xyzh[..., 3], length, width)
    z = xyzh[..., 2] - box[..., None, 2] / 2
    return jnp.concatenate([corners, jnp.broadcast_to(z[..., None, None], lead + (4, 1))], -1)


@jax.named_scope("wosac_road_edge")
def distance_to_road_edge(
    xyzh,
    box,
    valid,
    seg,
    chunk: int = 16,
    k_chunks: tuple = (16, 128),
    steps_per_group: int = 8,
    group_batch: int = 256,
    prune: bool = True,
    fallback_groups: int = 256,
):
    """Signed distance to the road edge, max over the 4 bottom corners (metrics-and-formats-notes WOSAC §4.4).

    The nearest segment of each corner is the one with the smallest z-stretched 3D distance over
    all segments (first on ties); the value is the signed 2D distance. With ``prune`` the search
    runs per group (one object, ``steps_per_group`` consecutive steps, 4 corners each) over the
    ``k_chunks[0]`` nearest chunks of ``chunk`` segments. Groups that fail the exactness
    certificate (a corner far from every road edge: the nearest segment may lie outside the
    chunks kept) get the exhaustive search, alone when there are at most ``fallback_groups`` of
    them (a scene's few far-away agents then cost about that many groups, not the whole
    search); with more, the search retries every group with ``k_chunks[1]`` chunks, then
    exhaustively (nested ``lax.switch``). The result is exact either way.

    Args:
      xyzh: (..., F, 4); box: (..., 3); valid: (..., F); seg: ``road_edge_segments`` output.
      chunk, k_chunks, steps_per_group: pruning granularity (k_chunks: increasing tuple).
      group_batch: groups per sequential batch (memory: group_batch x points x k_chunks x chunk).
      prune: use the certified pruned search.
      fallback_groups: most uncertified groups searched exhaustively on their own (in buffers of
        16, 64, ... groups up to this).

    Returns:
      (..., F) distance (> 0 off-road), -BIG where invalid.
    """
    lead = valid.shape
    f = lead[-1]
    # Invalid steps (log only; their value is -BIG anyway) are moved to a valid step of the same
    # object, or onto the first road-edge point, so they cannot break the pruning certificate
    # (WOMD stores them at (0, 0), kilometres from the map).
    first = jnp.argmax(valid, axis=-1)[..., None, None]
    anchor = jnp.take_along_axis(xyzh, jnp.broadcast_to(first, lead[:-1] + (1, 4)), axis=-2)
    edge_pt = jnp.concatenate([seg["start"][0], jnp.zeros((1,), xyzh.dtype)])
    anchor = jnp.where(
        jnp.any(valid, -1)[..., None, None], anchor, jnp.broadcast_to(edge_pt, anchor.shape)
    )
    xyzh = jnp.where(valid[..., None], xyzh, anchor)
    corners = _bottom_corners(xyzh, box).reshape((-1, f, 4, 3))  # (B, F, 4, 3)
    w = max(1, min(steps_per_group, f))
    n_w = -(-f // w)
    # pad the step axis by repeating the last step, so groups tile it exactly
    corners = jnp.concatenate([corners, jnp.repeat(corners[:, -1:], n_w * w - f, axis=1)], 1)
    q = corners.reshape(-1, w * 4, 3)  # (G, 4W, 3)
    g = q.shape[0]
    nb = -(-g // group_batch)
    qp = jnp.concatenate([q, jnp.broadcast_to(q[:1], (nb * group_batch - g,) + q.shape[1:])], 0)
    qb = qp.reshape((nb, group_batch) + q.shape[1:])

    def brute_of(batches):  # (b, group_batch, P, 3) -> (b * group_batch, P)
        b = jax.lax.map(
            lambda x: _nearest_brute(x.reshape(-1, 3), seg).reshape(x.shape[:2]), batches
        )
        return b.reshape(-1, q.shape[1])

    # buffers for the uncertified groups, 16, 64, ... up to fallback_groups: the exhaustive
    # search costs what the buffer holds, so a few failures get a small one
    tiers, t = [], 16
    while t < fallback_groups:
        tiers.append(t)
        t *= 4
    tiers = sorted({min(x, nb * group_batch) for x in [*tiers, max(1, fallback_groups)]})

    def patched(best, ok, size):
        # exhaustive search of the uncertified groups only; the unused slots repeat group 0,
        # whose exhaustive answer equals the certified one (no segment outside the kept chunks
        # can tie when the certificate holds), so writing it back changes nothing
        per = min(group_batch, size)
        size = -(-size // per) * per
        (fix,) = jnp.nonzero(~ok, size=size, fill_value=0)
        exact = brute_of(qp[fix].reshape((-1, per) + q.shape[1:]))
        return best.at[fix].set(exact)

    def pruned(level):
        if level == len(k_chunks):
            return brute_of(qb)
        best, ok = jax.lax.map(lambda x: _nearest_pruned(x, seg, chunk, k_chunks[level]), qb)
        best, ok = best.reshape(-1, q.shape[1]), ok.reshape(-1)
        n_bad = jnp.sum(~ok)
        # branch 0: all certified; 1..len(tiers): the smallest buffer that holds the failures;
        # last: more failures than the largest buffer -> the next level for every group
        branch = jnp.where(n_bad == 0, 0, 1 + jnp.sum(n_bad > jnp.asarray(tiers)))
        return jax.lax.switch(
            branch,
            [lambda: best]
            + [functools.partial(patched, best, ok, size) for size in tiers]
            + [lambda: pruned(level + 1)],
        )

    best = pruned(0) if prune else brute_of(qb)
    dist = _signed_from_best(qp.reshape(-1, 3), best.reshape(-1), seg)
    dist = dist[: g * q.shape[1]].reshape(-1, n_w * w, 4)[:, :f].max(-1)
    return jnp.where(valid, dist.reshape(lead), -BIG)


# --- traffic lights (2025) ----------------------------------------------------------------------


def _lane_segments(lane_xy, lane_valid):
    """Reference-style lane segments: zero-padded to the longest lane, a segment counts whenever its
    start point is real, so shorter lanes get a spurious last segment to (0, 0) (quirk 9).

    Returns:
      start (L, P-1, 2), end (L, P-1, 2), valid (L, P-1).
    """
    xy = jnp.where(lane_valid[..., None], lane_xy, 0.0)
    npts = jnp.sum(lane_valid, axis=1)
    max_n = jnp.max(npts)
    k = jnp.arange(xy.shape[1] - 1)[None, :]
    valid = lane_valid[:, :-1] & (k < max_n - 1) & (npts >= 2)[:, None]
    return xy[:, :-1], xy[:, 1:], valid


def _plus_rule_dist(q, s, e):
    """The reference's nearest-segment "distance" ||(q - s) + tau (e - s)|| (quirk 9). -> (...)

    Written per component: XLA:CPU fuses these far better than reductions over a size-2 axis.
    """
    wx, wy = e[..., 0] - s[..., 0], e[..., 1] - s[..., 1]
    ax, ay = q[..., 0] - s[..., 0], q[..., 1] - s[..., 1]
    den = wx * wx + wy * wy
    tau = jnp.where(
        den > 0, jnp.clip((ax * wx + ay * wy) / jnp.where(den > 0, den, 1.0), 0.0, 1.0), 0.0
    )
    vx, vy = ax + tau * wx, ay + tau * wy
    return jnp.sqrt(vx * vx + vy * vy)


def _current_lane(q, sf, ef, svf, p1):
    """Lane index of the nearest (plus-rule) segment for points q (K, 2) over flat segments."""
    d = _plus_rule_dist(q[:, None, :], sf[None], ef[None])  # (K, L*(P-1))
    return jnp.argmin(jnp.where(svf[None], d, jnp.inf), axis=-1) // p1


@jax.named_scope("wosac_traffic_light")
def traffic_light_violation(
    xy, valid, lane_xy, lane_valid, signal_lane, signal_state, signal_stop, max_events: int = 256
):
    """Red-light violations (metrics-and-formats-notes WOSAC §4.5, 2025), over all T steps.

    A violation needs a red signal u, a crossing of u's stop line and the object's current lane
    being u's lane. Crossings of red stop lines are cheap to find; the expensive current-lane search
    (nearest segment over all surface lanes) is done only at those candidate events, up to
    ``max_events`` of them, with an exact ``lax.cond`` fallback to the full search when there are
    more.

    Args:
      xy: (..., M, T, 2) object centres; valid: (..., M, T).
      lane_xy: (L, P, 2); lane_valid: (L, P); signal_lane: (U,) lane index or -1;
      signal_state: (T, U); signal_stop: (T, U, 2).
      max_events: candidate capacity of the sparse path.

    Returns:
      (..., M, T) bool violation (False at t = 0).
    """
    lead = valid.shape
    t = lead[-1]
    s, e, sv = _lane_segments(lane_xy, lane_valid)  # (L, P-1, 2)
    p1 = sv.shape[1]
    sf, ef, svf = s.reshape(-1, 2), e.reshape(-1, 2), sv.reshape(-1)
    has_lane = jnp.any(svf)
    # stop segment of each signal u at each step, searched within its own lane
    lu = jnp.maximum(signal_lane, 0)
    su, eu, svu = s[lu], e[lu], sv[lu]  # (U, P-1, 2)
    ds = _plus_rule_dist(signal_stop[:, :, None, :], su[None], eu[None])  # (T, U, P-1)
    ks = jnp.argmin(jnp.where(svu[None], ds, jnp.inf), axis=-1)  # (T, U)
    ss = jnp.take_along_axis(
        jnp.broadcast_to(su[None], ds.shape + (2,)), ks[..., None, None], axis=2
    )[:, :, 0]  # (T, U, 2)
    es = jnp.take_along_axis(
        jnp.broadcast_to(eu[None], ds.shape + (2,)), ks[..., None, None], axis=2
    )[:, :, 0]
    w = es - ss
    den = jnp.sum(w * w, -1)
    inv = jnp.where(den > 0, 1.0 / jnp.where(den > 0, den, 1.0), 0.0)
    tau_stop = jnp.sum((signal_stop - ss) * w, -1) * inv  # (T, U)
    q = xy.reshape(-1, t, 2)  # (B, T, 2)
    tau_obj = jnp.sum((q[:, :, None, :] - ss[None]) * w[None], -1) * inv[None]  # (B, T, U)
    cross = (tau_obj[:, :-1] < tau_stop[None, :-1]) & (tau_obj[:, 1:] > tau_stop[None, 1:])
    cross = jnp.concatenate([jnp.zeros_like(cross[:, :1]), cross], axis=1)  # (B, T, U)
    red = (signal_state == 1) | (signal_state == 4)  # (T, U)
    active = (signal_lane >= 0) & has_lane
    event = valid.reshape(-1, t)[..., None] & red[None] & cross & active[None, None]  # (B, T, U)
    ev_flat = event.reshape(-1, event.shape[-1])  # (B*T, U)
    cand = jnp.any(ev_flat, -1)
    q_flat = q.reshape(-1, 2)

    def full():
        cur = jax.lax.map(
            lambda x: _current_lane(x, sf, ef, svf, p1),
            _pad_rows_to(q_flat, 1024).reshape(-1, 1024, 2),
        ).reshape(-1)
        cur = cur[: q_flat.shape[0]]
        return jnp.any(ev_flat & (cur[:, None] == signal_lane[None]), -1)

    def sparse():
        k = min(max_events, q_flat.shape[0])
        idx = jnp.nonzero(cand, size=k, fill_value=0)[0]
        used = jnp.arange(k) < jnp.sum(cand)
        cur = _current_lane(q_flat[idx], sf, ef, svf, p1)
        hit = jnp.any(ev_flat[idx] & (cur[:, None] == signal_lane[None]), -1) & used
        return jnp.zeros(cand.shape, bool).at[idx].max(hit)

    viol = jax.lax.cond(jnp.sum(cand) <= max_events, sparse, full)
    return viol.reshape(lead)


def _pad_rows_to(x, multiple: int):
    """Pads axis 0 of x to a multiple of ``multiple`` by repeating row 0."""
    n = x.shape[0]
    pad = -(-n // multiple) * multiple - n
    return jnp.concatenate([x, jnp.broadcast_to(x[:1], (pad,) + x.shape[1:])], 0)
