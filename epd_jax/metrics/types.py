"""Inputs and outputs of the WOSAC realism metrics: padded pytree dataclasses plus masks.

Dimension letters: N agents (tracks, padded), T scenario steps (91 WOMD, 110 A2), F simulated steps
(80 WOMD, 60 A2, 41 homogenized WOMD), R rollouts, E road-edge polylines, V points per polyline,
L surface-street lanes, P points per lane, U traffic signals, M evaluated agents (static, padded).

How to build a ``MetricScene``:

* From a WOMD ``Scenario`` (metrics-and-formats-notes WOSAC §2-§4): one row per track in proto order (pad N with
  ``valid = False`` rows). ``xyzh[n, t] = (center_x, center_y, center_z, heading)`` of
  ``tracks[n].states[t]`` cast to float32, **as stored even where invalid** (the log "rollout" copies
  invalid states verbatim, §3 and quirk 13); ``valid[n, t]`` = ``states[t].valid``;
  ``box[n]`` = (length, width, height) of ``states[current_index]``; ``object_type`` = the WOMD type
  (1 vehicle, 2 pedestrian, 3 cyclist, 4 other, 0 unset); ``object_id`` = ``tracks[n].id``;
  ``sim_mask = valid[:, current_index]``; ``eval_mask`` marks ``sdc_track_index`` and every
  ``tracks_to_predict[*].track_index``. ``road_edge``: every map feature with a ``road_edge`` (any
  type), in map_features order, its polyline points (x, y, z); drop polylines with < 2 points; pad
  with ``road_edge_valid = False``. ``lane_xy``: the (x, y) points of every ``lane`` feature of type
  SURFACE_STREET (2) with >= 2 points, map_features order; padding must be 0 (enforced).
  Signals: the union U of ``dynamic_map_states[t].lane_states[*].lane`` over all t (ordered by first
  appearance); ``signal_lane[u]`` = the index of that lane id among the surface lanes, -1 if it is
  not one; ``signal_state[t, u]`` = its ``state`` at t (0 if absent); ``signal_stop[t, u]`` = its
  ``stop_point`` (x, y) ((0, 0) if absent). With no signals use U = 1, ``signal_lane = [-1]``.
  Steps: ``StepConfig.womd()`` (10 / 80 / 91), or ``StepConfig.womd_homogenized()`` (49 / 41 / 91,
  reference-notes §9.4), in which case sim agents are the tracks valid at 49.
* From an A2 scene record (reference-notes §9.3, metrics-and-formats-notes WOSAC §12.1): tracks = actors observed at least once
  in steps 0..49, ``xyzh = (x, y, 0, heading)`` (x = y = heading = 0 where not observed),
  ``valid`` = observed, ``object_id`` = int(track_id) with the AV as 0, box and type from
  ``A2_BOXES`` (vehicle 4.8 x 2.0 x 1.0 etc.), ``eval_mask`` = AV + category >= 2 (SCORED, FOCAL),
  ``road_edge`` = ``a2_road_edges(drivable_area_polygons)`` (one CCW ring, z = 0), no lanes
  (``lane_valid`` all False) and ``signal_lane = [-1]``. Steps: ``StepConfig.a2()`` (49 / 60 / 110).
  Match rollout rows to tracks by id (``rollouts_from_joint_scenes``), never by position.

``make_metric_scene`` does the padding from unpadded numpy arrays for both cases.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Mapping, Sequence

import jax
import numpy as np

# The one box table lives with the scene record (data prep reads it without JAX); re-exported.
from epd_jax.schema import A2_BOXES  # noqa: F401


class SubmissionError(ValueError):
    """A rollout submission violates metrics-and-formats-notes WOSAC §7 (ids, counts or shapes); the message says which."""


class MetricSceneError(ValueError):
    """A MetricScene is inconsistent (shapes, masks, no road edges)."""


def _register(cls):
    """Registers a dataclass as a pytree whose fields are all array leaves."""
    names = [f.name for f in dataclasses.fields(cls)]
    return jax.tree_util.register_dataclass(cls, data_fields=names, meta_fields=[])


@_register
@dataclasses.dataclass(frozen=True)
class MetricScene:
    """Logged scenario data the WOSAC metrics need (global frame, float32).

    Attributes:
      xyzh: (..., N, T, 4) logged x, y, z, heading (as stored, also at invalid steps).
      valid: (..., N, T) bool logged validity.
      box: (..., N, 3) length, width, height at the current step.
      object_type: (..., N) int32 WOMD object type (1 = vehicle).
      object_id: (..., N) int32 track id.
      sim_mask: (..., N) bool simulated agents (valid at the current step).
      eval_mask: (..., N) bool evaluated agents (SDC + tracks_to_predict); subset of sim_mask.
      road_edge: (..., E, V, 3) road-edge polylines x, y, z, road on the left.
      road_edge_valid: (..., E, V) bool point mask (a prefix of each row).
      lane_xy: (..., L, P, 2) surface-street lane points (0 at padding).
      lane_valid: (..., L, P) bool point mask (a prefix of each row).
      signal_lane: (..., U) int32 index into the lanes, -1 = ignored signal.
      signal_state: (..., T, U) int32 signal state per step (0 unknown, 1 arrow stop, 4 stop, ...).
      signal_stop: (..., T, U, 2) stop point per step.
    """

    xyzh: Any
    valid: Any
    box: Any
    object_type: Any
    object_id: Any
    sim_mask: Any
    eval_mask: Any
    road_edge: Any
    road_edge_valid: Any
    lane_xy: Any
    lane_valid: Any
    signal_lane: Any
    signal_state: Any
    signal_stop: Any

    def validate(self, where: str = "MetricScene") -> None:
        """Checks shapes, dtypes-kinds and mask consistency (numpy, un-batched scenes)."""
        n, t = np.shape(self.valid)
        e, v = np.shape(self.road_edge_valid)
        l, p = np.shape(self.lane_valid)
        u = np.shape(self.signal_lane)[0]
        expect = {
            "xyzh": (n, t, 4),
            "box": (n, 3),
            "object_type": (n,),
            "object_id": (n,),
            "sim_mask": (n,),
            "eval_mask": (n,),
            "road_edge": (e, v, 3),
            "lane_xy": (l, p, 2),
            "signal_state": (t, u),
            "signal_stop": (t, u, 2),
        }
        for name, shape in expect.items():
            got = tuple(np.shape(getattr(self, name)))
            if got != shape:
                raise MetricSceneError(f"{where}: field {name} has shape {got}, expected {shape}")
        sim = np.asarray(self.sim_mask, bool)
        ev = np.asarray(self.eval_mask, bool)
        if np.any(ev & ~sim):
            raise MetricSceneError(
                f"{where}: evaluated agents must be sim agents "
                f"(ids {np.asarray(self.object_id)[ev & ~sim].tolist()})"
            )
        if not ev.any():
            raise MetricSceneError(f"{where}: no evaluated agent")
        ids = np.asarray(self.object_id)[sim]
        if len(np.unique(ids)) != len(ids):
            raise MetricSceneError(f"{where}: duplicate sim-agent object ids")
        npts = np.asarray(self.road_edge_valid, bool).sum(-1)
        if not np.any(npts >= 2):
            raise MetricSceneError(
                f"{where}: the scenario has no road edge (metrics-and-formats-notes WOSAC §4.4)"
            )


@_register
@dataclasses.dataclass(frozen=True)
class MetricResult:
    """A metric value with its validity (metrics-and-formats-notes style): ``value`` is meaningless where not ``valid``."""

    value: Any
    valid: Any


# --- metric registry (metrics-and-formats-notes style "metrics registered by name") -------------------------------------

_METRICS: dict[str, Callable[..., MetricResult]] = {}


def register_metric(name: str):
    """Decorator: registers ``fn(scene, rollouts, **kw) -> MetricResult`` under ``name``."""

    def deco(fn):
        if name in _METRICS:
            raise KeyError(f"metric {name!r} registered twice")
        _METRICS[name] = fn
        return fn

    return deco


def get_metric(name: str) -> Callable[..., MetricResult]:
    if name not in _METRICS:
        raise KeyError(f"unknown metric {name!r}; registered: {sorted(_METRICS)}")
    return _METRICS[name]


def metric_names() -> list[str]:
    return sorted(_METRICS)


# --- building scenes and rollouts (numpy, outside jit) -------------------------------------------


def _pad_rows(rows: Sequence[np.ndarray], width: int, n_rows: int, dim: int):
    out = np.zeros((n_rows, width, dim), np.float32)
    mask = np.zeros((n_rows, width), bool)
    for i, r in enumerate(rows):
        r = np.asarray(r, np.float32).reshape(-1, dim)
        out[i, : len(r)] = r
        mask[i, : len(r)] = True
    return out, mask


def make_metric_scene(
    *,
    xyzh: np.ndarray,
    valid: np.ndarray,
    box: np.ndarray,
    object_type: np.ndarray,
    object_id: np.ndarray,
    eval_mask: np.ndarray,
    current_index: int,
    road_edges: Sequence[np.ndarray],
    lanes: Sequence[np.ndarray] = (),
    lane_ids: Sequence[int] = (),
    signals: Sequence[Mapping[int, tuple[int, float, float]]] | None = None,
    n_agents: int | None = None,
    edge_points: int | None = None,
    n_edges: int | None = None,
    n_lanes: int | None = None,
    lane_points: int | None = None,
    n_signals: int | None = None,
) -> MetricScene:
    """Pads unpadded numpy scenario arrays into a ``MetricScene`` (see the module docstring).

    Args:
      xyzh: (n, T, 4) logged x, y, z, heading; valid: (n, T); box: (n, 3) at the current step;
        object_type, object_id: (n,); eval_mask: (n,) bool.
      current_index: c; sim agents are those valid at c.
      road_edges: list of (k, 3) (or (k, 2), z = 0) polylines, road on the left; < 2 points dropped.
      lanes: list of (k, 2) surface-street lane polylines with ``lane_ids``; < 2 points dropped.
      signals: per step t a dict lane_id -> (state, stop_x, stop_y), or None for no signals.
      n_agents, edge_points, n_edges, n_lanes, lane_points, n_signals: padded sizes (default:
        the data's own). Padding never changes the scores.

    Returns:
      MetricScene of numpy arrays.
    """
    xyzh = np.asarray(xyzh, np.float32)
    n, t = xyzh.shape[:2]
    n_pad = n if n_agents is None else n_agents
    if n_pad < n:
        raise MetricSceneError(f"make_metric_scene: {n} agents do not fit n_agents={n_pad}")

    def pad_agents(a, fill=0):
        a = np.asarray(a)
        out = np.full((n_pad,) + a.shape[1:], fill, a.dtype)
        out[:n] = a
        return out

    valid = pad_agents(np.asarray(valid, bool))
    edges = []
    for e in road_edges:
        e = np.asarray(e, np.float32)
        if e.ndim != 2 or e.shape[1] not in (2, 3):
            raise MetricSceneError(
                f"make_metric_scene: road edge of shape {e.shape}, expected (k, 2|3)"
            )
        if e.shape[1] == 2:
            e = np.concatenate([e, np.zeros((len(e), 1), np.float32)], 1)
        if len(e) >= 2:
            edges.append(e)
    if not edges:
        raise MetricSceneError(
            "make_metric_scene: the scenario has no road edge (metrics-and-formats-notes WOSAC §4.4)"
        )
    v = max(len(e) for e in edges) if edge_points is None else edge_points
    ne = len(edges) if n_edges is None else n_edges
    if v < max(len(e) for e in edges) or ne < len(edges):
        raise MetricSceneError(
            f"make_metric_scene: road edges need ({len(edges)}, "
            f"{max(len(e) for e in edges)}), padded sizes are ({ne}, {v})"
        )
    road_edge, road_edge_valid = _pad_rows(edges, v, ne, 3)

    lane_list, id_list = [], []
    for lane, lid in zip(lanes, lane_ids):
        lane = np.asarray(lane, np.float32)[:, :2]
        if len(lane) >= 2:
            lane_list.append(lane)
            id_list.append(int(lid))
    p = max([len(x) for x in lane_list], default=2)
    p = p if lane_points is None else lane_points
    nl = max(len(lane_list), 1) if n_lanes is None else n_lanes
    if p < max([len(x) for x in lane_list], default=2) or nl < len(lane_list):
        raise MetricSceneError(f"make_metric_scene: lanes do not fit ({nl}, {p})")
    lane_xy, lane_valid = _pad_rows(lane_list, p, nl, 2)
    lane_index = {lid: i for i, lid in enumerate(id_list)}
    union: list[int] = []
    for step in signals or ():
        for lid in step:
            if lid not in union:
                union.append(lid)
    if not union or not lane_list:
        signal_lane = np.full((1,), -1, np.int32)
        signal_state = np.zeros((t, 1), np.int32)
        signal_stop = np.zeros((t, 1, 2), np.float32)
    else:
        if len(signals) != t:
            raise MetricSceneError(f"make_metric_scene: {len(signals)} signal steps, expected {t}")
        signal_lane = np.array([lane_index.get(u, -1) for u in union], np.int32)
        signal_state = np.zeros((t, len(union)), np.int32)
        signal_stop = np.zeros((t, len(union), 2), np.float32)
        for ti, step in enumerate(signals):
            for ui, u in enumerate(union):
                if u in step:
                    s, sx, sy = step[u]
                    signal_state[ti, ui] = int(s)
                    signal_stop[ti, ui] = (sx, sy)
    if n_signals is not None:
        u = signal_lane.shape[0]
        if n_signals < u:
            raise MetricSceneError(
                f"make_metric_scene: {u} signals do not fit n_signals={n_signals}"
            )
        signal_lane = np.concatenate([signal_lane, np.full((n_signals - u,), -1, np.int32)])
        signal_state = np.concatenate([signal_state, np.zeros((t, n_signals - u), np.int32)], 1)
        signal_stop = np.concatenate([signal_stop, np.zeros((t, n_signals - u, 2), np.float32)], 1)
    scene = MetricScene(
        xyzh=pad_agents(xyzh),
        valid=valid,
        box=pad_agents(np.asarray(box, np.float32)),
        object_type=pad_agents(np.asarray(object_type, np.int32)),
        object_id=pad_agents(np.asarray(object_id, np.int32), fill=-1),
        sim_mask=valid[:, current_index].copy(),
        eval_mask=pad_agents(np.asarray(eval_mask, bool)),
        road_edge=road_edge,
        road_edge_valid=road_edge_valid,
        lane_xy=lane_xy,
        lane_valid=lane_valid,
        signal_lane=signal_lane,
        signal_state=signal_state,
        signal_stop=signal_stop,
    )
    scene.validate("make_metric_scene")
    return scene


def rollouts_from_joint_scenes(
    scene: MetricScene,
    scenario_id: str,
    joint_scenes: Sequence[Mapping[str, np.ndarray]],
    n_sim_steps: int,
    n_rollouts: int = 32,
) -> np.ndarray:
    """Validates a submission (metrics-and-formats-notes WOSAC §7) and aligns it by object id with the scene's agent axis.

    Args:
      scene: the (un-batched) MetricScene.
      scenario_id: must be non-empty.
      joint_scenes: R mappings with ``object_id`` (n,) and ``center_x``, ``center_y``, ``center_z``,
        ``heading`` each (n, F) (or (n,) lists of F values).
      n_sim_steps: F.
      n_rollouts: required R (32 for WOSAC).

    Returns:
      (R, N, F, 4) float32 x, y, z, heading; rows of non-sim agents are 0.

    Raises:
      SubmissionError naming the problem: missing scenario id, wrong rollout count, missing, extra or
      duplicate object ids, wrong number of steps.
    """
    if not scenario_id:
        raise SubmissionError("submission: scenario_id is not set")
    if len(joint_scenes) != n_rollouts:
        raise SubmissionError(
            f"submission {scenario_id}: {len(joint_scenes)} joint scenes, "
            f"expected exactly {n_rollouts}"
        )
    ids = np.asarray(scene.object_id)
    sim = np.asarray(scene.sim_mask, bool)
    row_of = {int(i): k for k, i in enumerate(ids) if sim[k]}
    out = np.zeros((n_rollouts, len(ids), n_sim_steps, 4), np.float32)
    for r, js in enumerate(joint_scenes):
        got = [int(x) for x in np.asarray(js["object_id"]).reshape(-1)]
        if len(set(got)) != len(got):
            raise SubmissionError(
                f"submission {scenario_id}, joint scene {r}: duplicate object ids"
            )
        missing = sorted(set(row_of) - set(got))
        extra = sorted(set(got) - set(row_of))
        if missing:
            raise SubmissionError(
                f"submission {scenario_id}, joint scene {r}: sim agents missing: {missing}"
            )
        if extra:
            raise SubmissionError(
                f"submission {scenario_id}, joint scene {r}: object ids that are "
                f"not sim agents: {extra}"
            )
        for c, key in enumerate(("center_x", "center_y", "center_z", "heading")):
            vals = np.asarray(js[key], np.float32)
            if vals.shape != (len(got), n_sim_steps):
                raise SubmissionError(
                    f"submission {scenario_id}, joint scene {r}: {key} has shape "
                    f"{vals.shape}, expected ({len(got)}, {n_sim_steps})"
                )
            for k, oid in enumerate(got):
                out[r, row_of[oid], :, c] = vals[k]
    return out


def _scale_bbox(g, delta: float):
    """Scales ``g`` about its centroid so its bounding box grows by ``delta`` metres per side."""
    from shapely import affinity

    minx, miny, maxx, maxy = g.bounds
    w, h = max(maxx - minx, 1e-6), max(maxy - miny, 1e-6)
    fx, fy = max(w + 2 * delta, 1e-6) / w, max(h + 2 * delta, 1e-6) / h
    return affinity.scale(g, fx, fy, origin="centroid")


def a2_road_edges(drivable_polygons: Sequence[np.ndarray], grow: float = 1.0) -> list[np.ndarray]:
    """Argoverse 2 road edge as WOSAC sees it (reference-notes §9.3, metrics-and-formats-notes WOSAC §12.1), outside jit.

    Drivable areas are merged pairwise: ``merged = shrink(union(expand(merged), expand(area)))``,
    where expand / shrink scale about the centroid so the bounding box grows / shrinks by ``grow``
    metres per side (a cheap closing that joins touching areas, not a true buffer). If the result is
    a MultiPolygon only the largest-area piece is kept; holes are dropped. The exterior ring is
    oriented explicitly counter-clockwise (road on the left); the reference relied on GEOS output
    order and reversal, which fails for a single area.

    Args:
      drivable_polygons: list of (k, 2) or (k, 3) area boundaries (xy used).

    Returns:
      A list with one (k, 3) float64 closed ring (first point repeated last), z = 0, CCW.
    """
    from shapely import geometry
    from shapely.geometry.polygon import orient

    if len(drivable_polygons) == 0:
        raise MetricSceneError("a2_road_edges: no drivable areas")
    merged = None
    for poly in drivable_polygons:
        xy = np.asarray(poly, np.float64)[:, :2]
        if len(xy) < 3:
            raise MetricSceneError(f"a2_road_edges: drivable area with {len(xy)} points")
        g = geometry.Polygon(xy)
        if not g.is_valid:
            g = g.buffer(0)
        if merged is None:
            merged = g
        else:
            merged = _scale_bbox(_scale_bbox(merged, grow).union(_scale_bbox(g, grow)), -grow)
    if isinstance(merged, geometry.MultiPolygon):
        merged = max(merged.geoms, key=lambda p: p.area)
    if not isinstance(merged, geometry.Polygon) or merged.is_empty:
        raise MetricSceneError(f"a2_road_edges: merged area is {merged.geom_type}, not a polygon")
    ring = orient(geometry.Polygon(merged.exterior), sign=1.0).exterior
    xy = np.asarray(ring.coords, np.float64)
    return [np.concatenate([xy, np.zeros((len(xy), 1))], 1)]


def stack_scenes(scenes: Sequence[MetricScene]) -> MetricScene:
    """Stacks equally padded scenes along a new leading axis (for vmap over scenarios)."""
    return jax.tree_util.tree_map(lambda *xs: np.stack(xs), *scenes)
