"""Planar geometry: angle wrapping, SE(2) frames and relative pose features, for any leading shape.

Conventions (reference-notes §0):
  * ``R(theta) = [[cos, -sin], [sin, cos]]``.
  * Expressing a point p in the frame (o, theta): ``p' = R(theta)^T (p - o)``; inverse
    ``p = R(theta) p' + o``.
  * Frames: global (dataset) -> scene (focal agent's current pose) -> agent (each agent's *measured*
    current pose in the scene frame) / element (map centreline point and tangent at tau = 0.5).

Every function works in numpy or jnp, whichever its inputs are, and broadcasts leading dimensions:
``points (..., 2)`` with ``origin (..., 2)`` and ``theta (...)`` broadcast against each other.
"""

from __future__ import annotations

import numpy as np

from epd_jax import polynomials
from epd_jax._xp import array_namespace


def _lead(x, ndim: int):
    """Prepends unit axes so ``x`` has ``ndim`` dimensions (explicit broadcasting: the test suite
    runs with ``jax_numpy_rank_promotion='raise'``)."""
    x_ndim = getattr(x, "ndim", 0)
    if x_ndim >= ndim:
        return x
    return x.reshape((1,) * (ndim - x_ndim) + tuple(getattr(x, "shape", ())))


def _bcast(*arrays):
    """Gives every array the largest rank among them by prepending unit axes."""
    n = max(getattr(a, "ndim", 0) for a in arrays)
    return [_lead(a, n) if hasattr(a, "ndim") else a for a in arrays]


def wrap_angle(angle):
    """Maps angles to [-pi, pi) as ``-pi + (a + pi) mod 2 pi``."""
    xp = array_namespace(angle)
    return -np.pi + xp.mod(angle + np.pi, 2.0 * np.pi)


def rotation_matrix(theta):
    """(...,) angles -> (..., 2, 2) rotation matrices ``[[c, -s], [s, c]]``."""
    xp = array_namespace(theta)
    c, s = xp.cos(theta), xp.sin(theta)
    return xp.stack([xp.stack([c, -s], axis=-1), xp.stack([s, c], axis=-1)], axis=-2)


def rotate(vec, theta):
    """``R(theta) v`` for vectors (..., 2) and angles broadcasting against ``vec[..., 0]``."""
    xp = array_namespace(vec, theta)
    x, y, theta = _bcast(vec[..., 0], vec[..., 1], xp.asarray(theta))
    c, s = xp.cos(theta), xp.sin(theta)
    return xp.stack([c * x - s * y, s * x + c * y], axis=-1)


def unrotate(vec, theta):
    """``R(theta)^T v`` (express a direction in a frame rotated by theta)."""
    xp = array_namespace(vec, theta)
    x, y, theta = _bcast(vec[..., 0], vec[..., 1], xp.asarray(theta))
    c, s = xp.cos(theta), xp.sin(theta)
    return xp.stack([c * x + s * y, -s * x + c * y], axis=-1)


def to_frame(points, origin, theta):
    """Expresses points in the frame (origin, theta): ``R(theta)^T (p - o)``.

    Args:
      points: (..., 2).
      origin: (..., 2), broadcasting against ``points``.
      theta: (...), broadcasting against ``points[..., 0]``.

    Returns:
      (..., 2) points in the frame.
    """
    points, origin = _bcast(points, origin)
    return unrotate(points - origin, theta)


def from_frame(points, origin, theta):
    """Inverse of ``to_frame``: ``R(theta) p' + o``."""
    out = rotate(points, theta)
    out, origin = _bcast(out, origin)
    return out + origin


def relative_pose_features(pos_dst, head_dst, pos_src, head_src):
    """Edge features ``[|d|, cos phi, sin phi, cos dpsi, sin dpsi]`` of a source seen from a destination.

    ``d = pos_src - pos_dst``; ``phi`` is the signed angle from the destination's heading vector to
    ``d`` (``atan2(cross, dot)``); ``dpsi = wrap(head_src - head_dst)`` (reference-notes §4 items 3-5).
    For dense graphs pass ``pos_dst[:, None]`` and ``pos_src[None, :]``.

    Args:
      pos_dst: (..., 2), head_dst: (...): receiving node pose.
      pos_src: (..., 2), head_src: (...): sending node pose (broadcasting against the destination).

    Returns:
      (..., 5) features.
    """
    xp = array_namespace(pos_dst, head_dst, pos_src, head_src)
    pos_src, pos_dst = _bcast(xp.asarray(pos_src), xp.asarray(pos_dst))
    d = pos_src - pos_dst
    dx, dy, head_dst, head_src = _bcast(
        d[..., 0], d[..., 1], xp.asarray(head_dst), xp.asarray(head_src)
    )
    hx, hy = xp.cos(head_dst), xp.sin(head_dst)
    dot = hx * dx + hy * dy
    cross = hx * dy - hy * dx
    dist = xp.sqrt(dx**2 + dy**2)
    phi = xp.arctan2(cross, dot)
    dpsi = wrap_angle(head_src - head_dst)
    dist, phi, dpsi = xp.broadcast_arrays(dist, phi, dpsi)
    return xp.stack([dist, xp.cos(phi), xp.sin(phi), xp.cos(dpsi), xp.sin(dpsi)], axis=-1)


def element_reference_pose(ctrl, tau: float = polynomials.MAP_REFERENCE_TAU):
    """Reference pose of a map element from its centreline control points (reference-notes §2.10).

    For the cubic of the released model this is ``pos = (c0 + 3 c1 + 3 c2 + c3) / 8`` and
    ``heading = atan2`` of ``c2 + c3 - c0 - c1``.

    Args:
      ctrl: (..., Q, 2) centreline control points (scene frame).
      tau: where on the curve the reference sits (0.5).

    Returns:
      pos (..., 2), heading (...).
    """
    xp = array_namespace(ctrl)
    degree = ctrl.shape[-2] - 1
    pos = polynomials.evaluate(ctrl, polynomials.basis(degree, [tau]))[..., 0, :]
    tangent = polynomials.evaluate(ctrl, polynomials.basis(degree, [tau], deriv=1))[..., 0, :]
    return pos, xp.arctan2(tangent[..., 1], tangent[..., 0])
