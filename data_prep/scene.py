"""RawScene -> padded scene record (``epd_jax.schema``): fits, scene frame, truncation, padding.

``build_record`` runs the history tracker (reference-notes §2.5), the future fit (§2.6) and the map fit
(§2.7) on a ``RawScene`` (global frame, float64), expresses everything in the scene frame (§0:
origin = focal position at the current step, x-axis = focal heading), truncates scenes larger than
the record's caps and pads to ``SceneSizes``. ``prepare_scenario`` does this for one A2 folder.

Truncation (only when a scene exceeds a cap): agents keep focal, AV and scored (category >= 2)
first, then the agents nearest the focal agent (distance of their last observed history position
to the focal's current position); map elements are kept by distance of their reference point
(centreline at tau = 0.5) to the focal agent. Kept rows stay in their original relative order.

Dimension letters: N raw tracks, A agents (kept), T steps, M map elements.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import numpy as np

from data_prep import future_fit, map_fit, tracking
from data_prep import priors as priors_mod
from data_prep.raw import RawDataError, RawScene
from data_prep.readers import argoverse2
from epd_jax import geometry, polynomials
from epd_jax.schema import A2_BOXES, AGENT_TYPES, SceneSizes, empty_record

SCORED_CATEGORY = 2
# reference-notes §9.3 boxes (length, width, height) by A2 type: the one table, schema.A2_BOXES.
TYPE_BOX_SIZES = np.array([A2_BOXES[name][1:] for name in AGENT_TYPES], np.float64)  # (10, 3)


# --------------------------------------------------------------------------------------------
# Non-finite states
# --------------------------------------------------------------------------------------------

NONFINITE_KEY = "nonfinite_dropped"  # raw.source: [{"track", "steps", "fields"}] dropped steps


def _where(raw: RawScene) -> str:
    """The scene's file for messages (A2 parquet, or WOMD file and record), else its id."""
    src = raw.source or {}
    if src.get("path"):
        return f"{src['path']}: record {src.get('record', '?')} (scenario {raw.scenario_id})"
    return str(src.get("scenario_file") or raw.scenario_id)


def _map_states(tr, f, valid):
    """``tr`` with ``f`` applied to every per-step state array (position, heading, velocity, z)."""
    return dataclasses.replace(
        tr,
        position=f(tr.position),
        heading=f(tr.heading),
        velocity=f(tr.velocity),
        z=f(tr.z),
        valid=valid,
    )


def drop_nonfinite_steps(raw: RawScene) -> RawScene:
    """Drops the valid steps of non-focal, non-AV tracks whose state is not finite.

    A NaN / inf position, heading, velocity or z at a valid step of any other track makes that
    step unobserved (its values 0, as at every invalid step) and is listed in
    ``raw.source["nonfinite_dropped"]`` as ``{"track", "steps" (rows of the scene), "fields"}``
    (appended to what a reader recorded there; ``build_record`` reports the count as
    ``stats["nonfinite_steps_dropped"]``). Non-finite values at invalid steps are zeroed silently
    (they are not observations). The focal track and the AV are needed wherever they are valid
    (scene frame, ego-relative noise model), so a non-finite value there refuses the scene.

    Returns:
      ``raw`` itself when every value is finite, else a cleaned copy.
    Raises:
      RawDataError: naming the file, the focal track / AV, the fields and the steps.
    """
    tr = raw.tracks
    fields = {
        "position": ~np.all(np.isfinite(tr.position), axis=-1),
        "heading": ~np.isfinite(tr.heading),
        "velocity": ~np.all(np.isfinite(tr.velocity), axis=-1),
        "z": ~np.isfinite(tr.z),
    }
    bad = fields["position"] | fields["heading"] | fields["velocity"] | fields["z"]  # (N, T)
    if not bad.any():
        return raw
    at_valid = bad & tr.valid
    dropped = []
    for k in np.flatnonzero(at_valid.any(axis=1)).tolist():
        steps = np.flatnonzero(at_valid[k]).tolist()
        what = [name for name, b in fields.items() if b[k, steps].any()]
        role = "focal" if k == raw.focal_index else "AV" if k == raw.av_index else None
        if role:
            raise RawDataError(
                f"{_where(raw)}: {role} track {tr.ids[k]!r} has non-finite {'/'.join(what)} "
                f"at step(s) {steps[:10]}{' ...' if len(steps) > 10 else ''}"
            )
        dropped.append({"track": str(tr.ids[k]), "steps": steps, "fields": what})

    def clean(a):
        return np.where(bad.reshape(bad.shape + (1,) * (a.ndim - 2)), 0.0, a)

    tracks = _map_states(tr, clean, valid=tr.valid & ~at_valid)
    source = dict(raw.source)
    if dropped:
        source[NONFINITE_KEY] = list(source.get(NONFINITE_KEY, [])) + dropped
    return dataclasses.replace(raw, tracks=tracks, source=source)


def nonfinite_steps_dropped(raw: RawScene) -> int:
    """Number of (track, step) states dropped for non-finite values (reader and scene builder)."""
    return int(sum(len(d["steps"]) for d in (raw.source or {}).get(NONFINITE_KEY, [])))


# --------------------------------------------------------------------------------------------
# Selection
# --------------------------------------------------------------------------------------------


def select_agents(raw: RawScene, max_agents: int) -> np.ndarray:
    """Rows of ``raw.tracks`` that become agents, in their original order.

    Agents are tracks with >= 1 valid history step (reference-notes §2.1). If more than ``max_agents``,
    keeps focal, AV, scored tracks (in that priority, nearest first within scored), then the
    tracks nearest the focal agent.

    Returns:
      (A,) int64 sorted row indices.
    """
    tr, cur = raw.tracks, raw.current_index
    hist_valid = tr.valid[:, : cur + 1]
    rows = np.flatnonzero(hist_valid.any(axis=1))
    for name, idx in (("focal", raw.focal_index), ("AV", raw.av_index)):
        if idx not in rows:
            raise ValueError(f"{raw.scenario_id}: {name} track {tr.ids[idx]!r} has no history")
    if rows.size <= max_agents:
        return rows
    # Last observed history position of every candidate.
    last = cur - np.argmax(hist_valid[rows, ::-1], axis=1)
    dist = np.hypot(*(tr.position[rows, last] - tr.position[raw.focal_index, cur]).T)
    rank = np.where(
        rows == raw.focal_index,
        0,
        np.where(rows == raw.av_index, 1, np.where(tr.category[rows] >= SCORED_CATEGORY, 2, 3)),
    )
    order = np.lexsort((dist, rank))
    return np.sort(rows[order[:max_agents]])


def select_map_elements(ref_pos_scene: np.ndarray, max_elements: int) -> np.ndarray:
    """Indices of the ``max_elements`` elements nearest the scene origin, original order.

    Args:
      ref_pos_scene: (M, 2) reference points in the scene frame (focal agent at the origin).

    Returns:
      (M',) int64 sorted indices.
    """
    m = len(ref_pos_scene)
    if m <= max_elements:
        return np.arange(m)
    dist = np.hypot(ref_pos_scene[:, 0], ref_pos_scene[:, 1])
    return np.sort(np.argsort(dist, kind="stable")[:max_elements])


# --------------------------------------------------------------------------------------------
# Fit-error statistics
# --------------------------------------------------------------------------------------------


def future_horizon(timestamps: np.ndarray, current_index: int) -> float:
    """Seconds of the future polynomial: 6 s (reference-notes §1.2: A2, and homogenized WOMD whose 4.1 s of
    ground truth still use the 6 s horizon), or the logged span when it is longer (native WOMD:
    8 s), so the fit never extrapolates past tau = 1."""
    span = float(timestamps[-1] - timestamps[current_index])
    return polynomials.FUT_HORIZON if span <= polynomials.FUT_HORIZON + 0.05 else round(span, 1)


def _future_rms(
    cps_fut: np.ndarray,
    has_fit: np.ndarray,
    pos: np.ndarray,
    valid: np.ndarray,
    ts: np.ndarray,
    horizon: float = polynomials.FUT_HORIZON,
) -> float:
    """RMS (m) of the fitted future curves at the observed steps current..end (tau from time)."""
    if not has_fit.any():
        return 0.0
    tau = np.clip((ts - ts[0]) / horizon, 0.0, 1.0)
    curve = polynomials.trajectory(cps_fut, tau)  # (A, T', 2)
    w = valid & has_fit[:, None]
    d2 = np.sum((curve - pos) ** 2, axis=-1)
    return float(np.sqrt(np.sum(d2 * w) / max(w.sum(), 1)))


def _map_fit_rms(raw_map, cps: np.ndarray) -> float:
    """RMS (m) of the distance of every raw lane-boundary/centreline vertex to its fitted curve.

    Args:
      raw_map: the lanes that were fitted.
      cps: (L, 3, Q, 2) their [left, right, centreline] control points (Q = map degree + 1).
    """
    if not raw_map.lanes:
        return 0.0
    degree = cps.shape[-2] - 1
    grid = polynomials.basis(degree, np.linspace(0.0, 1.0, 201))
    curves = np.einsum("gq,lqc->lgc", grid, cps.reshape(-1, degree + 1, 2))
    lines = [p for lane in raw_map.lanes for p in (lane.left, lane.right, lane.centerline)]
    owner = np.repeat(np.arange(len(lines)), [len(p) for p in lines])
    verts = np.concatenate([np.asarray(p)[:, :2] for p in lines])  # (V, 2)
    d2 = np.min(np.sum((curves[owner] - verts[:, None, :]) ** 2, axis=-1), axis=1)
    return float(np.sqrt(d2.mean()))


# --------------------------------------------------------------------------------------------
# Record
# --------------------------------------------------------------------------------------------


def _pad_to_future(raw: RawScene, total_steps: int, dt: float = 0.1) -> RawScene:
    """Extends a history-only scene (the A2 ``test`` split has no future rows) to ``total_steps``
    with never-valid steps, so records of every split have the same fixed sizes."""
    tr = raw.tracks
    n, t = tr.valid.shape
    extra = total_steps - t

    def pad(a):
        return np.concatenate([a, np.zeros((n, extra) + a.shape[2:], a.dtype)], axis=1)

    ts = np.concatenate([raw.timestamps, raw.timestamps[-1] + dt * np.arange(1, extra + 1)])
    tracks = _map_states(tr, pad, valid=pad(tr.valid))
    return dataclasses.replace(raw, timestamps=ts, tracks=tracks)


def build_record(
    raw: RawScene,
    priors,
    sizes: SceneSizes,
    map_cache: map_fit.LaneFitCache | None = None,
    split: str = "train",
    elements: map_fit.MapElements | None = None,
) -> tuple[dict[str, Any], dict]:
    """Fits a raw scene and assembles its padded scene record.

    Args:
      raw: scene from a reader (global frame). T must equal ``sizes.total_steps`` and the current
        step ``sizes.hist_steps - 1``.
      priors: ``data_prep.priors.Priors`` of ``raw.dataset``, loaded at the sizes' degrees
        (``load_priors(dir, dataset, sizes.hist_degree, sizes.fut_degree)``; a mismatch is an error).
      sizes: record caps and the polynomial degrees of the fits (``hist_degree`` for the tracker,
        ``fut_degree`` for the future fit, ``map_degree`` for the map elements).
      map_cache: optional lane-fit memo shared across scenarios.
      split: "train" | "val" | "test". The test split has no ground-truth future: a history-only
        scene is padded with never-valid future steps and no future is fitted.
      elements: map elements fitted by the caller (global frame; WOMD: ``waymo.womd_map_elements``);
        None fits the A2 map of ``raw`` (``map_fit.fit_map``). With given elements the caller
        times the fit and sets ``stats["map_fit_rms"]`` (None here).

    Returns:
      record: dict of the fields of ``epd_jax.schema`` (validated shapes/dtypes).
      stats: JSON-able dict: counts before/after truncation, fit errors (m), the number of states
        dropped for non-finite values (``drop_nonfinite_steps``) and per-stage timings (s).

    Raises:
      RawDataError: e.g. a non-finite state of the focal track or the AV (naming the file).
    """
    t_start = time.perf_counter()
    if split not in ("train", "val", "test"):
        raise ValueError(f"unknown split {split!r} (train, val or test)")
    if split == "test" and len(raw.timestamps) < sizes.total_steps:
        raw = _pad_to_future(raw, sizes.total_steps)
    raw = drop_nonfinite_steps(raw)
    tr, cur = raw.tracks, raw.current_index
    num_t = len(raw.timestamps)
    if num_t != sizes.total_steps or cur != sizes.hist_steps - 1:
        raise ValueError(
            f"{raw.scenario_id}: scene has {num_t} steps with current index {cur}; "
            f"sizes expect {sizes.total_steps} steps, current {sizes.hist_steps - 1}"
        )
    if not tr.valid[raw.focal_index, cur]:
        raise RawDataError(f"{raw.scenario_id}: focal track not valid at the current step")

    rows = select_agents(raw, sizes.max_agents)
    n_agents = len(rows)
    focal = int(np.flatnonzero(rows == raw.focal_index)[0])
    av = int(np.flatnonzero(rows == raw.av_index)[0])
    pos, vel, head = tr.position[rows], tr.velocity[rows], tr.heading[rows]
    valid, otype, cat = tr.valid[rows], tr.object_type[rows], tr.category[rows]
    families = priors_mod.families_of(otype, av)

    origin = tr.position[raw.focal_index, cur].copy()
    theta = float(tr.heading[raw.focal_index, cur])
    t_rest = time.perf_counter() - t_start

    t0 = time.perf_counter()
    cps_hist_g = tracking.track_histories(
        pos[:, : cur + 1],
        vel[:, : cur + 1],
        head[:, : cur + 1],
        valid[:, : cur + 1],
        raw.timestamps[: cur + 1],
        families,
        av,
        priors,
        degree=sizes.hist_degree,
    )
    t_track = time.perf_counter() - t0
    t0 = time.perf_counter()
    fut_horizon = future_horizon(raw.timestamps, cur)
    if split == "test":
        cps_fut_g, has_fut = np.zeros((n_agents, sizes.fut_degree + 1, 2)), np.zeros(n_agents, bool)
    else:
        cps_fut_g, has_fut = future_fit.fit_futures(
            pos,
            vel,
            head,
            valid,
            raw.timestamps,
            cur,
            families,
            av,
            priors,
            horizon=fut_horizon,
            degree=sizes.fut_degree,
        )
    t_fut = time.perf_counter() - t0
    t0 = time.perf_counter()
    fitted_here = elements is None
    if fitted_here:
        elements = map_fit.fit_map(
            raw.map, map_cache, degree=sizes.map_degree, where=raw.scenario_id
        )
    t_map = time.perf_counter() - t0

    t0 = time.perf_counter()
    rec = empty_record(sizes)
    a = n_agents
    # Scene-frame agent states; zeros where unobserved (reference-notes §2.1).
    xy = geometry.to_frame(pos, origin, theta)
    v_s = geometry.unrotate(vel, theta)
    states = np.concatenate([xy, (head - theta)[..., None], v_s], axis=-1) * valid[..., None]
    th = sizes.hist_steps
    rec["agent_valid"][:a] = True
    rec["agent_type"][:a] = otype
    rec["agent_category"][:a] = cat
    rec["av_index"][...] = av
    rec["focal_index"][...] = focal
    rec["agent_x"][:a] = states[:, :th]
    rec["agent_y"][:a] = states[:, th:]
    rec["agent_x_mask"][:a] = valid[:, :th]
    rec["agent_y_mask"][:a] = valid[:, th:]
    ts_hist = raw.timestamps[:th]
    first = np.argmax(valid[:, :th], axis=1)
    last = th - 1 - np.argmax(valid[:, :th][:, ::-1], axis=1)
    rec["agent_time_window"][:a] = np.stack([ts_hist[first], ts_hist[last]], axis=-1)
    cps_hist = geometry.to_frame(cps_hist_g, origin, theta)
    cps_fut = np.where(has_fut[:, None, None], geometry.to_frame(cps_fut_g, origin, theta), 0.0)
    rec["agent_cps_hist"][:a] = cps_hist
    rec["agent_cps_fut"][:a] = cps_fut
    rec["agent_has_future_fit"][:a] = has_fut
    size = tr.size[rows]
    rec["agent_size"][:a] = np.where(np.isfinite(size), size, TYPE_BOX_SIZES[otype])
    rec["agent_z"][:a] = tr.z[rows]

    # Map elements, scene frame, truncated by distance of the reference point.
    mcps = geometry.to_frame(elements.cps, origin, theta)  # (M, 3, Q, 2)
    if not elements.has_boundaries:  # zero-filled dummies (WOMD) stay zero in the scene frame
        mcps[:, :2] = 0.0
    ref_pos, _ = geometry.element_reference_pose(mcps[:, 2])
    keep_m = select_map_elements(ref_pos, sizes.max_map_elements)
    m = len(keep_m)
    rec["map_valid"][:m] = True
    rec["map_ids"][:m] = elements.ids[keep_m]
    rec["map_cps"][:m] = mcps[keep_m]
    rec["map_type"][:m] = elements.type[keep_m]
    rec["map_boundary_type"][:m] = elements.boundary_type[keep_m]
    rec["map_is_intersection"][:m] = elements.is_intersection[keep_m]

    rec["global_origin"][...] = origin
    rec["global_theta"][...] = theta
    rec["timestamps"][...] = raw.timestamps
    rec["num_agents_total"][...] = int(np.sum(tr.valid[:, : cur + 1].any(axis=1)))
    rec["num_map_elements_total"][...] = elements.num_elements
    rec["scenario_id"] = raw.scenario_id
    rec["agent_ids"] = [tr.ids[i] for i in rows] + [""] * (sizes.max_agents - a)
    rec["map_features"] = [
        {
            "kind": f["kind"],
            "id": int(f["id"]),
            "xy": geometry.to_frame(np.asarray(f["xy"], np.float64)[:, :2], origin, theta).astype(
                np.float32
            ),
            "z": (
                np.zeros(0, np.float32) if f.get("z") is None else np.asarray(f["z"], np.float32)
            ),
        }
        for f in raw.map.features
    ]
    rec["traffic_signals"] = [
        {
            "lane_id": int(s["lane_id"]),
            "states": np.asarray(s["states"], np.int8),
            "stop_xy": geometry.to_frame(
                np.asarray(s["stop_xy"], np.float64), origin, theta
            ).astype(np.float32),
        }
        for s in raw.map.signals
    ]
    rec["source"] = {str(k): str(v) for k, v in raw.source.items()}
    if fut_horizon != polynomials.FUT_HORIZON:  # only the native WOMD layout; the model assumes 6 s
        rec["source"]["fut_horizon"] = str(fut_horizon)

    # Fit errors (m): tracker end point vs the current measurement, future curve RMS, map RMS.
    cur_obs = valid[:, cur]
    end_err = np.hypot(*(cps_hist[:, -1] - xy[:, cur]).T)[cur_obs]
    fut_rms = _future_rms(
        cps_fut_g, has_fut, pos[:, cur:], valid[:, cur:], raw.timestamps[cur:], fut_horizon
    )
    n_lanes = len(raw.map.lanes)
    stats = {
        "scenario_id": raw.scenario_id,
        "num_agents_total": int(rec["num_agents_total"]),
        "num_agents": a,
        "agents_truncated": int(rec["num_agents_total"]) - a,
        "num_map_elements_total": elements.num_elements,
        "num_map_elements": m,
        "map_elements_truncated": elements.num_elements - m,
        "num_lanes": n_lanes,
        "num_crosswalks": len(raw.map.crosswalks),
        "hist_end_error_max": float(end_err.max()) if end_err.size else 0.0,
        "hist_end_error_mean": float(end_err.mean()) if end_err.size else 0.0,
        "future_rms": fut_rms,
        "map_fit_rms": _map_fit_rms(raw.map, elements.cps[:n_lanes]) if fitted_here else None,
        "nonfinite_steps_dropped": nonfinite_steps_dropped(raw),
    }
    t_rest += time.perf_counter() - t0
    stats["timings"] = {"tracking": t_track, "future_fit": t_fut, "map_fit": t_map, "rest": t_rest}
    return rec, stats


def prepare_scenario(
    folder,
    priors,
    sizes: SceneSizes,
    map_cache: map_fit.LaneFitCache | None = None,
    split: str = "train",
) -> tuple[dict[str, Any], dict]:
    """Reads an A2 scenario folder and builds its record (see ``build_record``).

    ``stats["timings"]["read"]`` is the reader's time; ``rest`` excludes it.
    """
    t0 = time.perf_counter()
    raw = argoverse2.read_scenario_folder(folder)
    t_read = time.perf_counter() - t0
    rec, stats = build_record(raw, priors, sizes, map_cache, split=split)
    stats["timings"]["read"] = t_read
    return rec, stats
