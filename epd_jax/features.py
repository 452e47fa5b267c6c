"""Load-time transform and network input features of one scene record (reference-notes §1.3, §2.10, §4).

Every function takes the fields of ONE scene record (``epd_jax/schema.py``; padded, with masks) and
works in numpy or ``jax.numpy``, whichever its inputs are (``_xp.array_namespace``). Callers ``vmap``
over scenes.

Frames: the *agent frame* is the agent's measured pose at the current step (last history step),
``agent_x[:, -1, :3]`` in the scene frame; an agent not observed there has a zero state, so its frame is
the scene frame (reference-notes §2.1). The *element frame* of a map element is its centreline point and
tangent at tau = 0.5 (``geometry.element_reference_pose``).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Mapping

import jax
import numpy as np

from epd_jax import containers, geometry, polynomials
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
    """The reference's load-time ``TargetBuilder`` (reference-notes §2.10).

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
    if "map_ref_pos" in record:  # computed on the host by ``stack_fields`` (see there)
        ref_pos, ref_head = record["map_ref_pos"], record["map_ref_heading"]
    else:
        ref_pos, ref_head = reference_pose(record["map_cps"][:, CENTRELINE])
    return {
        "agent_origin": origin,
        "agent_theta": theta,
        "agent_R": geometry.rotation_matrix(theta),
        "target": xp.concatenate([fut_pos, fut_head[..., None]], axis=-1),
        "cps_hist_agent": geometry.to_frame(
            record["agent_cps_hist"], origin[:, None, :], theta[:, None]
        ),
        "cps_fut_agent": geometry.to_frame(
            record["agent_cps_fut"], origin[:, None, :], theta[:, None]
        ),
        "map_ref_pos": ref_pos,
        "map_ref_heading": ref_head,
    }


def model_inputs(
    record: Mapping[str, Any], representation: str = "polynomial", *, seq_map_points: int = 10
) -> dict:
    """Per-node network inputs and diffusion targets of one scene (reference-notes §1.3, §4, §6.3).

    ``representation="sequence"`` gives the Seq-Diffuser inputs instead (``sequence_inputs``,
    reference-notes §11; same keys, other sizes and map reference poses).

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
    # The representation object chooses (imported here: it imports this module).
    from epd_jax import representation as rep

    return rep.of(ModelConfig(representation=representation, seq_map_points=seq_map_points)).inputs(
        record
    )


def polynomial_inputs(record: Mapping[str, Any]) -> dict:
    """``model_inputs`` of the polynomial representation (its docstring lists the keys)."""
    xp = array_namespace(record["agent_x"])
    tb = target_builder(record)
    valid = record["agent_valid"].astype(bool)
    current = valid & record["agent_x_mask"][:, -1].astype(bool)
    full_future = xp.all(record["agent_y_mask"].astype(bool), axis=-1)
    centre = record["map_cps"][:, CENTRELINE]
    map_local = geometry.to_frame(
        centre, tb["map_ref_pos"][:, None, :], tb["map_ref_heading"][:, None]
    )
    return {
        "agent_pos": tb["agent_origin"],
        "agent_heading": tb["agent_theta"],
        "agent_valid": valid,
        "agent_current": current,
        "agent_type": xp.maximum(record["agent_type"], 0).astype(xp.int32),
        "time_window": record["agent_time_window"],
        "hist_input": polynomials.flatten_interleaved(
            polynomials.ctrl_to_deltas(tb["cps_hist_agent"])
        ),
        "map_pos": tb["map_ref_pos"],
        "map_heading": tb["map_ref_heading"],
        "map_valid": record["map_valid"].astype(bool),
        "map_type": xp.maximum(record["map_type"], 0).astype(xp.int32),
        "map_input": polynomials.flatten_interleaved(polynomials.ctrl_to_deltas(map_local)),
        "x0": polynomials.flatten_interleaved(polynomials.ctrl_to_deltas(tb["cps_fut_agent"])),
        "loss_mask": current & full_future,
    }


# ----------------------------------------------------------------------------------------------
# Sequence representation (Seq-Diffuser ablation, reference-notes §11)
# ----------------------------------------------------------------------------------------------

ARC_DENSE = 257  # dense tau samples of a map cubic for the arc-length resampling


def masked_displacements(points, mask):
    """Per-step displacement vectors of a sequence, zero where a step pair is not both observed.

    Args:
      points: (..., T, 2) positions; mask: (..., T) bool observed.

    Returns:
      (..., T - 1, 2): ``p_k - p_{k-1}`` for k = 1..T-1, 0 where step k or k-1 is unobserved.
    """
    xp = array_namespace(points)
    d = points[..., 1:, :] - points[..., :-1, :]
    both = (mask[..., 1:] & mask[..., :-1])[..., None]
    return xp.where(both, d, xp.zeros_like(d))


def _interp_along(s, values, u):
    """Linear interpolation of ``values`` (M, N, 2) given at abscissae ``s`` (M, N) (non-decreasing)
    at ``u`` (M, K); also returns the (M, K) segment index used. Zero-length segments give their
    left end."""
    xp = array_namespace(s, values, u)
    n = s.shape[-1]
    idx = xp.sum((s[:, None, :] <= u[:, :, None]).astype(xp.int32), axis=-1) - 1
    idx = xp.clip(idx, 0, n - 2)
    s0 = xp.take_along_axis(s, idx, axis=-1)
    s1 = xp.take_along_axis(s, idx + 1, axis=-1)
    span = s1 - s0
    w = xp.where(span > 0, (u - s0) / xp.where(span > 0, span, xp.ones_like(span)), 0.0 * span)
    v0 = xp.take_along_axis(values, idx[..., None], axis=-2)
    v1 = xp.take_along_axis(values, (idx + 1)[..., None], axis=-2)
    return v0 + w[..., None] * (v1 - v0), idx


def resample_centreline(ctrl, num_points: int = 10, dense: int = ARC_DENSE):
    """Resamples Bernstein centrelines at arc-length-equidistant points.

    The scene record stores only the fitted cubic control points (``map_cps``), not the raw
    polylines, so the curve is evaluated densely (``dense`` uniform tau values), its arc length
    accumulated along that polyline and the ``num_points`` points interpolated at equal arc length
    (first and last points are the curve's ends). The reference pose is the curve's point and
    tangent at half arc length (reference-notes §11): the point on the dense polyline, the tangent the
    curve's exact derivative at the tau interpolated on the dense grid.

    Args:
      ctrl: (M, Q, 2) centreline control points (scene frame).
      num_points: K points per element.
      dense: evaluation points of the dense polyline.

    Returns:
      points (M, K, 2), ref_pos (M, 2), ref_heading (M,) (scene frame).
    """
    xp = array_namespace(ctrl)
    degree = ctrl.shape[-2] - 1
    p = polynomials.evaluate(ctrl, polynomials.basis(degree, np.linspace(0.0, 1.0, dense)))
    seg = xp.sqrt(xp.sum((p[:, 1:] - p[:, :-1]) ** 2, axis=-1))  # (M, N-1)
    s = xp.concatenate([xp.zeros_like(seg[:, :1]), xp.cumsum(seg, axis=-1)], axis=-1)
    length = s[:, -1:]
    frac = xp.asarray(np.linspace(0.0, 1.0, num_points), dtype=s.dtype)
    pts, _ = _interp_along(s, p, length * frac[None, :])
    # tau of the half-arc-length point (interpolated on the dense grid), then the exact tangent of
    # the curve there: d/dtau = n sum_k (c_{k+1} - c_k) B_{k, n-1}(tau).
    taus = xp.broadcast_to(xp.asarray(np.linspace(0.0, 1.0, dense), dtype=s.dtype), s.shape)
    tau_grid = xp.stack([taus, taus], axis=-1)
    mid_tau, _ = _interp_along(s, tau_grid, 0.5 * length)
    mid, _ = _interp_along(s, p, 0.5 * length)  # on the same polyline as the resampled points
    tan = polynomials_point(polynomials.ctrl_to_deltas(ctrl), mid_tau[:, 0, 0])
    return pts, mid[:, 0], xp.arctan2(tan[..., 1], tan[..., 0])


def polynomials_point(ctrl, tau):
    """Bernstein curves (M, P, 2) evaluated at one tau per curve (M,) -> (M, 2) (xp-generic)."""
    xp = array_namespace(ctrl, tau)
    n = ctrl.shape[-2] - 1
    coef = [math.comb(n, k) for k in range(n + 1)]
    rows = xp.stack([coef[k] * tau**k * (1.0 - tau) ** (n - k) for k in range(n + 1)], axis=-1)
    return xp.sum(rows[..., None] * ctrl, axis=-2)


def sequence_inputs(
    record: Mapping[str, Any], seq_map_points: int = 10, fut_steps: int | None = None
) -> dict:
    """Seq-Diffuser inputs of one scene (reference-notes §11): ``model_inputs`` keys, sequence sizes.

    * hist_input (A, 2 (TH-1)): agent-frame measured positions at steps 0..TH-1, the TH-1
      per-step displacements (interleaved), 0 where either step is unobserved (98-d for TH = 50).
    * x0 (A, 2 TF): the TF per-step displacements of the raw future (``agent_y`` in the agent
      frame), ``p_0 = 0`` (measured current position), 0 where either step is unobserved (120-d).
    * map_input (M, 2 (K-1)): the centreline resampled at K arc-length-equidistant points
      (``resample_centreline``) in the element frame, K-1 displacements (18-d for K = 10);
      map_pos / map_heading: the half-arc-length reference pose (used by the edge features).
    * all other keys (poses, masks, types, time window, loss_mask) as in ``model_inputs``.

    Args:
      record: a scene record.
      seq_map_points: K.
      fut_steps: the model's TF; a record that logs fewer future steps (homogenized WOMD: 41 of
        60; scored, never trained on) gets x0 zero-padded to it (unobserved steps are 0 anyway),
        so the sampler's input shapes are the model's. None: the record's own length.

    Returns:
      dict like ``model_inputs``.
    """
    xp = array_namespace(record["agent_x"])
    origin, theta = _agent_pose(record)
    valid = record["agent_valid"].astype(bool)
    x_mask = record["agent_x_mask"].astype(bool)
    y_mask = record["agent_y_mask"].astype(bool)
    current = valid & x_mask[:, -1]
    hist = geometry.to_frame(record["agent_x"][..., :2], origin[:, None, :], theta[:, None])
    fut = geometry.to_frame(record["agent_y"][..., :2], origin[:, None, :], theta[:, None])
    fut = xp.concatenate([xp.zeros_like(fut[:, :1]), fut], axis=1)  # p_0 = 0 (current position)
    fut_mask = xp.concatenate([x_mask[:, -1:], y_mask], axis=1)
    disp = masked_displacements(fut, fut_mask)  # (A, TF_logged, 2)
    short = 0 if fut_steps is None else int(fut_steps) - disp.shape[1]
    if short < 0:
        raise ValueError(f"the record logs {disp.shape[1]} future steps, more than {fut_steps}")
    if short > 0:
        disp = xp.concatenate([disp, xp.zeros((disp.shape[0], short, 2), disp.dtype)], axis=1)
    pts, ref_pos, ref_head = resample_centreline(record["map_cps"][:, CENTRELINE], seq_map_points)
    map_local = geometry.to_frame(pts, ref_pos[:, None, :], ref_head[:, None])
    return {
        "agent_pos": origin,
        "agent_heading": theta,
        "agent_valid": valid,
        "agent_current": current,
        "agent_type": xp.maximum(record["agent_type"], 0).astype(xp.int32),
        "time_window": record["agent_time_window"],
        "hist_input": polynomials.flatten_interleaved(masked_displacements(hist, x_mask)),
        "map_pos": ref_pos,
        "map_heading": ref_head,
        "map_valid": record["map_valid"].astype(bool),
        "map_type": xp.maximum(record["map_type"], 0).astype(xp.int32),
        "map_input": polynomials.flatten_interleaved(polynomials.ctrl_to_deltas(map_local)),
        "x0": polynomials.flatten_interleaved(disp),
        "loss_mask": current & xp.all(y_mask, axis=-1),
    }


def _within(pos_dst, pos_src, radius: float):
    """(Nd, Ns) bool: |pos_src_j - pos_dst_i| < radius."""
    d = pos_src[None, :, :] - pos_dst[:, None, :]
    return d[..., 0] ** 2 + d[..., 1] ** 2 < radius * radius


# Dimensions of the relative-pose features that do not change when destination and source swap:
# |d| and cos dpsi (sin dpsi changes sign; phi is measured from the destination's heading).
SYMMETRIC_EDGE_DIMS = (0, 3)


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
    """Neighbour cap of the map-map graph (reference-notes §4 item 5), dense form.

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
    raise ValueError(
        f"features.pl2pl_cap_mask: unknown pl2pl_cap_mode {mode!r} (expected 'original' or 'fixed')"
    )


def edge_features(inputs: Mapping[str, Any], cfg: ModelConfig) -> dict:
    """Dense relative-pose edge features and masks of the three graphs (reference-notes §4 items 3-5).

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
    a2a_mask = _within(a_pos, a_pos, r) & a_cur[:, None] & a_cur[None, :] & ~xp.eye(na, dtype=bool)
    in_radius = _within(m_pos, m_pos, r) & m_valid[:, None] & m_valid[None, :]
    pl2pl_mask = pl2pl_cap_mask(in_radius, cfg.pl2pl_cap_mode, cfg.pl2pl_max_neighbors)
    return {
        "pl2a_feat": relative_features(
            a_pos[:, None, :], a_head[:, None], m_pos[None, :, :], m_head[None, :]
        ),
        "pl2a_mask": pl2a_mask,
        "a2a_feat": relative_features(
            a_pos[:, None, :], a_head[:, None], a_pos[None, :, :], a_head[None, :]
        ),
        "a2a_mask": a2a_mask,
        "pl2pl_feat": relative_features(
            m_pos[:, None, :], m_head[:, None], m_pos[None, :, :], m_head[None, :]
        ),
        "pl2pl_mask": pl2pl_mask,
    }


# --------------------------------------------------------------------------------------------
# Batches: record fields on the host, model inputs inside the compiled functions
# --------------------------------------------------------------------------------------------

# Record fields the network inputs are built from (``polynomial_inputs`` / ``sequence_inputs``).
INPUT_FIELDS = (
    "agent_valid",
    "agent_type",
    "agent_x",
    "agent_y",
    "agent_x_mask",
    "agent_y_mask",
    "agent_time_window",
    "agent_cps_hist",
    "agent_cps_fut",
    "map_valid",
    "map_cps",
    "map_type",
)
MONITOR_FIELDS = ("agent_category",)  # the validation monitor's focal agents
FRAME_FIELDS = ("global_origin", "global_theta")  # scene -> global, for the sampler's outputs
HOST_FIELDS = ("map_ref_pos", "map_ref_heading")  # computed by ``stack_fields`` on the host
FOCAL_CATEGORY = 3  # schema.TRACK_CATEGORIES index of FOCAL_TRACK


def stack_fields(records, *, monitor: bool = False, frames: bool = True) -> dict:
    """The host batch the compiled builders take: the record fields they read, stacked.

    Args:
      records: a sequence of scene records, or loader arrays (``data.Batch.arrays``: the fields
        already stacked over B).
      monitor: include ``MONITOR_FIELDS`` (the eval step then adds the one-step monitor).
      frames: include ``FRAME_FIELDS``.

    Returns:
      dict of (B, ...) numpy arrays; float64 fields (the frames) cast to float32, the device's
      precision (the float64 step to the global frame is ``evaluate.futures_of``, on the host);
      plus ``HOST_FIELDS``, the map elements' reference poses (B, M, 2) / (B, M).
    """
    names = INPUT_FIELDS + (MONITOR_FIELDS if monitor else ()) + (FRAME_FIELDS if frames else ())
    if isinstance(records, Mapping):
        out = {k: np.asarray(records[k]) for k in names}
    else:
        out = {k: np.stack([np.asarray(r[k]) for r in records]) for k in names}
    out = {k: v.astype(np.float32) if v.dtype == np.float64 else v for k, v in out.items()}
    # Element reference poses on the host, in numpy float32 with the fixed summation order of the
    # original: for coincident elements (a crosswalk and its reversed twin) the direction between
    # them is float32 rounding noise that the edge features see, and XLA's fused arithmetic gives
    # different noise (DDIM parity moved by 2.6e-2 m with them computed on the device).
    out["map_ref_pos"], out["map_ref_heading"] = reference_pose(
        out["map_cps"][..., CENTRELINE, :, :]
    )
    return out


def batch_inputs(fields: Mapping[str, Any], model_cfg: ModelConfig) -> dict:
    """Model inputs of a stacked batch of record fields, vmapped over scenes (run inside jit).

    Args:
      fields: ``stack_fields`` output (device arrays inside the compiled functions).
      model_cfg: chooses the representation (``epd_jax.representation``).

    Returns:
      ``containers.ModelInputs`` (B, ...), checked; with ``agent_category`` also fut_target
      (B, A, TF, 2) agent-frame future positions, fut_mask (B, A, TF) and is_focal (B, A) for the
      one-step monitor; global_origin / global_theta passed through when present.
    """
    from epd_jax import representation  # here, not at the top: it imports this module

    rep = representation.of(model_cfg)
    scene_fields = {k: fields[k] for k in INPUT_FIELDS + HOST_FIELDS if k in fields}

    def one(rec, category):
        out = dict(rep.inputs(rec))
        if category is not None:
            out["fut_target"] = target_builder(rec)["target"][..., :2]
            out["fut_mask"] = (
                rec["agent_y_mask"].astype(bool) & rec["agent_valid"].astype(bool)[:, None]
            )
            out["is_focal"] = category == FOCAL_CATEGORY
        return out

    category = fields.get("agent_category")
    if category is None:
        out = jax.vmap(lambda r: one(r, None))(scene_fields)
    else:
        out = jax.vmap(one)(scene_fields, category)
    for k in FRAME_FIELDS:
        if k in fields:
            out[k] = fields[k]
    return check_inputs(out, model_cfg)


def check_inputs(inputs: Mapping[str, Any], model_cfg: ModelConfig) -> containers.ModelInputs:
    """The typed ``containers.ModelInputs`` of a batch of model inputs, its shapes and dtypes
    checked against the model (chex, at trace time inside jit: free at run time).

    Raises:
      KeyError: a missing input, named; AssertionError: a shape or dtype mismatch, naming the key.
    """
    if not isinstance(inputs, containers.ModelInputs):
        missing = [
            f.name
            for f in dataclasses.fields(containers.ModelInputs)
            if f.default is dataclasses.MISSING and f.name not in inputs
        ]
        if missing:
            raise KeyError(f"model inputs: missing {missing[0]!r}")
        names = set(containers.ModelInputs.names())
        inputs = containers.ModelInputs(**{k: v for k, v in inputs.items() if k in names})
    inputs.check(model_cfg)
    return inputs


_batch_inputs_jit = jax.jit(batch_inputs, static_argnums=(1,))


def host_inputs(fields: Mapping[str, Any], model_cfg: ModelConfig) -> dict:
    """``batch_inputs`` compiled and fetched to the host as numpy (diagnostics and tests that
    inspect the model inputs the compiled functions build)."""
    return jax.device_get(_batch_inputs_jit(dict(fields), model_cfg))
