"""Load-time transform and network input features of one scene record (REFERENCE §1.3, §2.10, §4).

Every function takes the fields of ONE scene record (``epd_jax/schema.py``; padded, with masks) and
works in numpy or ``jax.numpy``, whichever its inputs are (``_xp.array_namespace``). Callers ``vmap``
over scenes.

Frames: the *agent frame* is the agent's measured pose at the current step (last history step),
``agent_x[:, -1, :3]`` in the scene frame; an agent not observed there has a zero state, so its frame is
the scene frame (REFERENCE §2.1). The *element frame* of a map element is its centreline point and
tangent at tau = 0.5 (``geometry.element_reference_pose``).
"""

from __future__ import annotations

from typing import Any, Mapping

from epd_jax import geometry, polynomials
from epd_jax._xp import array_namespace
from epd_jax.config import ModelConfig

CENTRELINE = 2  # index of the centreline in map_cps[:, 3, Q, 2] ([left, right, centre])


def _agent_pose(record: Mapping[str, Any]):
    """Measured current pose: (A, 2) position and (A,) heading in the scene frame."""
    cur = record["agent_x"][:, -1, :]
    return cur[:, :2], cur[:, 2]


def reference_pose(ctrl):
    """Element reference pose (centreline point and tangent at tau = 0.5), in the dtype of ``ctrl``.

    Same values as ``geometry.element_reference_pose`` but evaluated in the control points' own
    precision with a fixed left-to-right summation, like the float32 reference. This matters for
    coincident elements (a crosswalk and its reversed twin): their distance is float32 rounding
    noise, and the direction of that noise is what the reference feeds as ``phi`` of the edge.

    Args:
      ctrl: (..., Q, 2) centreline control points (scene frame).

    Returns:
      pos (..., 2), heading (...).
    """
    xp = array_namespace(ctrl)
    degree = ctrl.shape[-2] - 1
    tau = [polynomials.MAP_REFERENCE_TAU]
    b_pos = polynomials.basis(degree, tau)[0]
    b_tan = polynomials.basis(degree, tau, deriv=1)[0]
    pos = tan = None
    for k in range(degree + 1):
        c = ctrl[..., k, :]
        pk = c * xp.asarray(b_pos[k], dtype=ctrl.dtype)
        tk = c * xp.asarray(b_tan[k], dtype=ctrl.dtype)
        pos = pk if pos is None else pos + pk
        tan = tk if tan is None else tan + tk
    return pos, xp.arctan2(tan[..., 1], tan[..., 0])


def target_builder(record: Mapping[str, Any]) -> dict:
    """The reference's load-time ``TargetBuilder`` (REFERENCE §2.10).

    Args:
      record: a scene record (fields agent_x (A,TH,5), agent_y (A,TF,5), agent_cps_hist (A,PH,2),
        agent_cps_fut (A,PF,2), map_cps (M,3,Q,2)).

    Returns:
      dict with agent_origin (A,2), agent_theta (A,), agent_R (A,2,2) = R(theta),
      target (A,TF,3) future positions in the agent frame + wrapped heading difference,
      cps_hist_agent (A,PH,2), cps_fut_agent (A,PF,2) control points in the agent frame,
      map_ref_pos (M,2), map_ref_heading (M,) element reference poses (scene frame).
    """
    xp = array_namespace(record["agent_x"])
    origin, theta = _agent_pose(record)
    y = record["agent_y"]
    fut_pos = geometry.to_frame(y[..., :2], origin[:, None, :], theta[:, None])
    fut_head = geometry.wrap_angle(y[..., 2] - theta[:, None])
    ref_pos, ref_head = reference_pose(record["map_cps"][:, CENTRELINE])
    return {
        "agent_origin": origin,
        "agent_theta": theta,
        "agent_R": geometry.rotation_matrix(theta),
        "target": xp.concatenate([fut_pos, fut_head[..., None]], axis=-1),
        "cps_hist_agent": geometry.to_frame(record["agent_cps_hist"], origin[:, None, :],
                                            theta[:, None]),
        "cps_fut_agent": geometry.to_frame(record["agent_cps_fut"], origin[:, None, :],
                                           theta[:, None]),
        "map_ref_pos": ref_pos,
        "map_ref_heading": ref_head,
    }


def model_inputs(record: Mapping[str, Any]) -> dict:
    """Per-node network inputs and diffusion targets of one scene (REFERENCE §1.3, §4, §6.3).

    Args:
      record: a scene record (schema fields agent_x, agent_x_mask, agent_y_mask, agent_cps_hist,
        agent_cps_fut, agent_time_window, agent_type, agent_valid, map_cps, map_type, map_valid).

    Returns:
      dict of arrays:
        agent_pos (A,2), agent_heading (A,): measured current pose (scene frame);
        agent_valid (A,) bool; agent_current (A,) bool = valid and observed at the current step
          (only these send/receive pl2a and a2a messages);
        agent_type (A,) int32 (padded slots -> 0); time_window (A,2);
        hist_input (A, 2*(PH-1)): differences of the agent-frame history cps, interleaved;
        map_pos (M,2), map_heading (M,): element reference poses; map_valid (M,) bool;
        map_type (M,) int32 (padded -> 0); map_input (M, 2*(Q-1)): differences of the element-frame
          centreline cps, interleaved;
        x0 (A, 2*(PF-1)): differences of the agent-frame future cps (the diffused variable);
        loss_mask (A,) bool = current-observed and observed at every future step and valid.
    """
    xp = array_namespace(record["agent_x"])
    tb = target_builder(record)
    valid = record["agent_valid"].astype(bool)
    current = valid & record["agent_x_mask"][:, -1].astype(bool)
    full_future = xp.all(record["agent_y_mask"].astype(bool), axis=-1)
    centre = record["map_cps"][:, CENTRELINE]
    map_local = geometry.to_frame(centre, tb["map_ref_pos"][:, None, :], tb["map_ref_heading"][:, None])
    return {
        "agent_pos": tb["agent_origin"],
        "agent_heading": tb["agent_theta"],
        "agent_valid": valid,
        "agent_current": current,
        "agent_type": xp.maximum(record["agent_type"], 0).astype(xp.int32),
        "time_window": record["agent_time_window"],
        "hist_input": polynomials.flatten_interleaved(polynomials.ctrl_to_deltas(tb["cps_hist_agent"])),
        "map_pos": tb["map_ref_pos"],
        "map_heading": tb["map_ref_heading"],
        "map_valid": record["map_valid"].astype(bool),
        "map_type": xp.maximum(record["map_type"], 0).astype(xp.int32),
        "map_input": polynomials.flatten_interleaved(polynomials.ctrl_to_deltas(map_local)),
        "x0": polynomials.flatten_interleaved(polynomials.ctrl_to_deltas(tb["cps_fut_agent"])),
        "loss_mask": current & full_future,
    }


def _within(pos_dst, pos_src, radius: float):
    """(Nd, Ns) bool: |pos_src_j - pos_dst_i| < radius."""
    d = pos_src[None, :, :] - pos_dst[:, None, :]
    return d[..., 0] ** 2 + d[..., 1] ** 2 < radius * radius


def relative_features(pos_dst, head_dst, pos_src, head_src):
    """``geometry.relative_pose_features`` with the reference's answer for coincident nodes.

    When ``d = 0`` (a crosswalk and its reversed twin share their reference point) ``phi =
    atan2(±0, ±0)`` depends on the signs of zeros. The reference's dot product is a ``sum`` that
    starts from +0, so it always gets ``phi = 0``: ``cos phi = 1, sin phi = 0``. Pinned explicitly.

    Args/Returns: as ``geometry.relative_pose_features`` ((..., 5)).
    """
    xp = array_namespace(pos_dst, head_dst, pos_src, head_src)
    feat = geometry.relative_pose_features(pos_dst, head_dst, pos_src, head_src)
    same = (feat[..., 0] == 0)[..., None]
    pinned = xp.asarray([0.0, 1.0, 0.0, 0.0, 0.0], dtype=feat.dtype)
    keep = xp.asarray([True, False, False, True, True])
    fix = xp.where(_expand(keep, feat.ndim), feat, _expand(pinned, feat.ndim))
    return xp.where(same, fix, feat)


def _expand(x, ndim: int):
    """Prepends singleton axes (explicit broadcasting; tests forbid implicit rank promotion)."""
    return x.reshape((1,) * (ndim - x.ndim) + x.shape)


def pl2pl_cap_mask(in_radius, mode: str = "original", max_neighbors: int = 151):
    """Neighbour cap of the map-map graph (REFERENCE §4 item 5), dense form.

    Args:
      in_radius: (M, M) bool [dst i, src j], self pairs included (True for valid i == j).
      mode: "original": the first ``max_neighbors`` in-radius sources in index order *including
        self*, then self dropped (so 150 or 151 sources); "fixed": exactly the first
        ``max_neighbors - 1`` non-self sources (the later fix of the graph library).
      max_neighbors: the cap incl. self (151 in the released model).

    Returns:
      (M, M) bool edge mask without self loops.
    """
    xp = array_namespace(in_radius)
    m = in_radius.shape[0]
    not_self = ~xp.eye(m, dtype=bool)
    if mode == "original":
        rank = xp.cumsum(in_radius.astype(xp.int32), axis=1)
        return in_radius & (rank <= max_neighbors) & not_self
    if mode == "fixed":
        cand = in_radius & not_self
        rank = xp.cumsum(cand.astype(xp.int32), axis=1)
        return cand & (rank <= max_neighbors - 1)
    raise ValueError(f"features.pl2pl_cap_mask: unknown pl2pl_cap_mode {mode!r} "
                     "(expected 'original' or 'fixed')")


def edge_features(inputs: Mapping[str, Any], cfg: ModelConfig) -> dict:
    """Dense relative-pose edge features and masks of the three graphs (REFERENCE §4 items 3-5).

    Features are ``[|d|, cos phi, sin phi, cos dpsi, sin dpsi]`` of the source seen from the
    destination (``geometry.relative_pose_features``). Masks: distance < radius, both ends exist;
    pl2a/a2a only between current-observed agents; a2a/pl2pl without self loops; pl2pl capped.

    Args:
      inputs: ``model_inputs`` output (agent_pos, agent_heading, agent_current, map_pos,
        map_heading, map_valid).
      cfg: model config (radius, pl2pl_cap_mode, pl2pl_max_neighbors).

    Returns:
      dict: pl2a_feat (A,M,5), pl2a_mask (A,M) [dst agent, src map element];
      a2a_feat (A,A,5), a2a_mask (A,A) [dst, src]; pl2pl_feat (M,M,5), pl2pl_mask (M,M) [dst, src].
    """
    xp = array_namespace(inputs["agent_pos"])
    a_pos, a_head, a_cur = inputs["agent_pos"], inputs["agent_heading"], inputs["agent_current"]
    m_pos, m_head, m_valid = inputs["map_pos"], inputs["map_heading"], inputs["map_valid"]
    na = a_pos.shape[0]
    r = float(cfg.radius)

    pl2a_mask = _within(a_pos, m_pos, r) & a_cur[:, None] & m_valid[None, :]
    a2a_mask = (_within(a_pos, a_pos, r) & a_cur[:, None] & a_cur[None, :]
                & ~xp.eye(na, dtype=bool))
    in_radius = _within(m_pos, m_pos, r) & m_valid[:, None] & m_valid[None, :]
    pl2pl_mask = pl2pl_cap_mask(in_radius, cfg.pl2pl_cap_mode, cfg.pl2pl_max_neighbors)
    return {
        "pl2a_feat": relative_features(a_pos[:, None, :], a_head[:, None],
                                        m_pos[None, :, :], m_head[None, :]),
        "pl2a_mask": pl2a_mask,
        "a2a_feat": relative_features(a_pos[:, None, :], a_head[:, None],
                                       a_pos[None, :, :], a_head[None, :]),
        "a2a_mask": a2a_mask,
        "pl2pl_feat": relative_features(m_pos[:, None, :], m_head[:, None],
                                         m_pos[None, :, :], m_head[None, :]),
        "pl2pl_mask": pl2pl_mask,
    }
