"""Scene records / WOMD protos -> WOSAC ``MetricScene``s, and sampled futures -> aligned rollouts.

Three sources (reference-notes §9.3-§9.4, metrics-and-formats-notes WOSAC §2-§4, §12):

* ``metric_scene_from_record`` on an **A2** record (``source["dataset"] == "argoverse2"``): tracks =
  the record's valid agents (the actors observed at least once in steps 0..49; agents dropped by the
  record's ``max_agents`` truncation are missing from the metric scene too), global x, y, heading
  from the scene frame via ``global_origin`` / ``global_theta``, z = 0, x = y = heading = 0 where
  not observed, valid = observed over the 110 steps; object id: AV -> 0, numeric ids ->
  int(track_id), any other string -> ``2**30 + crc32(id) mod 2**30`` (a stable mapping; A2 ids are
  numeric, so it only guards odd inputs; a collision raises); box = the record's ``agent_size`` (the
  §9.3 fixed sizes) and the WOMD object type of the A2 type (``metrics.A2_BOXES``); evaluated = AV +
  category >= 2; road edge = ``metrics.a2_road_edges`` of the record's ``drivable_area`` map
  features (in the global frame, where the reference merged them: the bounding-box closing is not
  rotation invariant), one CCW ring; no lanes, no signals. Steps ``StepConfig.a2()`` (49 / 60 /
  110).
* ``metric_scene_from_record`` on a **homogenized WOMD** record (``source["dataset"] == "waymo"``,
  41 future steps): tracks = the record's agents (tracks valid at least once in 0..49; a track
  never valid there cannot be a sim agent, so nothing the metric reads is lost), logged z from
  ``agent_z``, real boxes (``agent_size``, at step 49), WOMD ids (the record's ``agent_ids``),
  road edges = the ``road_edge`` map features (x, y, z), evaluated = SDC + category >= 2 (the
  tracks_to_predict), restricted to sim agents (valid at 49: WOSAC requires evaluated agents to be
  simulated; with the homogenized current step some tracks_to_predict are not). Surface lanes and
  signals for the 2025 traffic-light feature come from ``lane_center`` features (the record keeps
  no lane type, so every lane is a candidate; signals only reference surface lanes in practice)
  and ``traffic_signals`` (one stop point per signal, the first one logged). Logged states at
  invalid steps are 0, not "as stored" (the record does not keep them; the metric masks those
  steps). Steps ``StepConfig.womd_homogenized()`` (49 / 41 / 91).
* ``metric_scene_from_womd`` on a WOMD ``Scenario`` message (``data_prep.waymo``): the metrics
  builder ``metric_scene_from_scenario`` plus the native-layout evaluated-agent check.

``rollouts_from_futures`` turns global futures on the record's agent rows into ``(R, N, F, 4)``
rollouts on the metric scene's rows, matched **by object id**, never by position.

Dimension letters: S samples (= R rollouts), A record agents, N metric-scene tracks, T steps,
F simulated steps.
"""

from __future__ import annotations

import zlib
from typing import Any, Mapping

import numpy as np

from epd_jax import geometry
from epd_jax.metrics.config import StepConfig
from epd_jax.metrics.types import (
    A2_BOXES,
    MetricScene,
    MetricSceneError,
    SubmissionError,
    a2_road_edges,
    make_metric_scene,
)
from epd_jax.schema import AGENT_TYPES

SCORED_CATEGORY = 2
# AGENT_TYPES index -> WOMD object type (A2: via the A2 type name, reference-notes §9.3; WOMD records
# map unset/other to index 9 "unknown" -> 0 UNSET: only "vehicle" matters to the metrics).
WOMD_TYPE_OF_AGENT_TYPE = np.array([A2_BOXES[name][0] for name in AGENT_TYPES], np.int32)
_HASH_BASE = 1 << 30


class MetricSceneBuildError(MetricSceneError):
    """A record cannot be turned into a metric scene; the message names the scenario."""


# --------------------------------------------------------------------------------------------
# Record kinds and ids
# --------------------------------------------------------------------------------------------


def record_kind(record: Mapping[str, Any]) -> str:
    """``"a2"`` or ``"womd_homogenized"`` (raises for anything else, e.g. native-layout WOMD)."""
    sid = record.get("scenario_id", "?")
    dataset = str(dict(record.get("source") or {}).get("dataset", ""))
    th = np.shape(record["agent_x"])[1]
    tf = np.shape(record["agent_y"])[1]
    if dataset == "argoverse2":
        if (th, tf) != (50, 60):
            raise MetricSceneBuildError(
                f"scenario {sid}: A2 record with {th} + {tf} steps, expected 50 + 60"
            )
        return "a2"
    if dataset == "waymo":
        layout = str(dict(record["source"]).get("layout", "homogenized"))
        if layout != "homogenized" or (th, tf) != (50, 41):
            raise MetricSceneBuildError(
                f"scenario {sid}: WOMD record with layout {layout!r} and {th} + {tf} steps; only "
                f"the homogenized layout (50 + 41 steps) is evaluated (the model predicts 6 s, "
                f"WOSAC's native protocol needs 8 s)"
            )
        return "womd_homogenized"
    raise MetricSceneBuildError(
        f"scenario {sid}: source.dataset is {dataset!r}, expected 'argoverse2' or 'waymo'"
    )


def steps_for_record(record: Mapping[str, Any]) -> StepConfig:
    """The WOSAC time layout of a record: A2 49 / 60 / 110, homogenized WOMD 49 / 41 / 91."""
    return StepConfig.a2() if record_kind(record) == "a2" else StepConfig.womd_homogenized()


def _numeric_id(s: str) -> int | None:
    if s.isdigit():
        v = int(s)
        if 0 < v < _HASH_BASE:
            return v
    return None


def agent_object_ids(record: Mapping[str, Any]) -> np.ndarray:
    """Metric object id of every record row (padded rows -1).

    A2: AV -> 0, numeric ids -> int(id), other strings -> ``2**30 + crc32(id) mod 2**30``.
    WOMD: int(id) (the Track.id).

    Returns:
      (A,) int64. Raises ``MetricSceneBuildError`` on duplicates among valid rows.
    """
    sid = record.get("scenario_id", "?")
    valid = np.asarray(record["agent_valid"], bool)
    ids = list(record["agent_ids"])
    kind = record_kind(record)
    out = np.full(len(ids), -1, np.int64)
    av = int(record["av_index"])
    for k, (s, ok) in enumerate(zip(ids, valid)):
        if not ok:
            continue
        s = str(s)
        if kind == "womd_homogenized":
            try:
                out[k] = int(s)
            except ValueError:
                raise MetricSceneBuildError(
                    f"scenario {sid}: WOMD agent id {s!r} is not an integer"
                ) from None
        elif k == av:
            out[k] = 0
        else:
            v = _numeric_id(s)
            out[k] = v if v is not None else _HASH_BASE + (zlib.crc32(s.encode()) % _HASH_BASE)
    v = out[valid]
    if len(np.unique(v)) != len(v):
        vals, counts = np.unique(v, return_counts=True)
        raise MetricSceneBuildError(
            f"scenario {sid}: duplicate metric object ids {vals[counts > 1].tolist()}"
        )
    if np.any(v > np.iinfo(np.int32).max):
        raise MetricSceneBuildError(f"scenario {sid}: object ids exceed int32")
    return out


# --------------------------------------------------------------------------------------------
# Record -> MetricScene
# --------------------------------------------------------------------------------------------


def _global_features(record, kind: str, with_z: bool) -> list[np.ndarray]:
    """Map features of ``kind`` in the global frame: (k, 3) (z = 0 if absent/unwanted) each."""
    origin = np.asarray(record["global_origin"], np.float64)
    theta = float(record["global_theta"])
    out = []
    for f in record["map_features"]:
        if f["kind"] != kind:
            continue
        xy = geometry.from_frame(np.asarray(f["xy"], np.float64).reshape(-1, 2), origin, theta)
        z = np.asarray(f.get("z") if f.get("z") is not None else [], np.float64).reshape(-1)
        if not with_z or len(z) != len(xy):
            z = np.zeros(len(xy))
        out.append(np.concatenate([xy, z[:, None]], 1))
    return out


def _logged_tracks(record, kind: str):
    """Global (n, T, 4) xyzh, (n, T) valid of the record's valid agents, zero where unobserved."""
    valid_rows = np.asarray(record["agent_valid"], bool)
    x = np.concatenate(
        [np.asarray(record["agent_x"], np.float64), np.asarray(record["agent_y"], np.float64)],
        axis=1,
    )[valid_rows]
    valid = np.concatenate(
        [np.asarray(record["agent_x_mask"], bool), np.asarray(record["agent_y_mask"], bool)], axis=1
    )[valid_rows]
    origin = np.asarray(record["global_origin"], np.float64)
    theta = float(record["global_theta"])
    xy = geometry.from_frame(x[..., :2], origin, theta)
    head = geometry.wrap_angle(x[..., 2] + theta)
    if kind == "womd_homogenized":
        z = np.asarray(record["agent_z"], np.float64)[valid_rows]
    else:
        z = np.zeros(valid.shape)
    xyzh = np.concatenate([xy, z[..., None], head[..., None]], axis=-1) * valid[..., None]
    return xyzh, valid


def metric_scene_from_record(
    record: Mapping[str, Any],
    *,
    n_agents: int | None = None,
    edge_points: int | None = None,
    n_edges: int | None = None,
) -> MetricScene:
    """The WOSAC metric scene of an A2 or homogenized-WOMD scene record (module docstring).

    Args:
      record: scene record (``epd_jax.schema``) with its variable fields.
      n_agents, edge_points, n_edges: padded sizes (default: the data's own; ``pad_scene`` pads
        further for batching).

    Returns:
      MetricScene (numpy); its track rows are the record's valid agent rows in record order.
    """
    sid = record.get("scenario_id", "?")
    kind = record_kind(record)
    steps = steps_for_record(record)
    valid_rows = np.asarray(record["agent_valid"], bool)
    xyzh, valid = _logged_tracks(record, kind)
    ids = agent_object_ids(record)[valid_rows]
    atype = np.asarray(record["agent_type"], np.int64)[valid_rows]
    box = np.asarray(record["agent_size"], np.float32)[valid_rows]
    cat = np.asarray(record["agent_category"], np.int64)[valid_rows]
    av = int(record["av_index"])
    is_av = np.zeros(len(valid_rows), bool)
    is_av[av] = True
    eval_mask = (is_av[valid_rows] | (cat >= SCORED_CATEGORY)) & valid[:, steps.current_index]
    if not (valid_rows[av] and np.asarray(record["agent_x_mask"], bool)[av, -1]):
        raise MetricSceneBuildError(
            f"scenario {sid}: the AV/SDC row {av} is not a sim agent "
            f"(not valid at step {steps.current_index})"
        )
    lanes, lane_ids, signals = (), (), None
    try:
        if kind == "a2":
            areas = _global_features(record, "drivable_area", with_z=False)
            if not areas:
                raise MetricSceneBuildError(
                    f"scenario {sid}: no drivable_area map features "
                    f"(the A2 road edge is built from them)"
                )
            edges = a2_road_edges(areas)
        else:
            edges = _global_features(record, "road_edge", with_z=True)
            lanes, lane_ids, signals = _record_signals(record, steps.n_total)
        return make_metric_scene(
            xyzh=xyzh,
            valid=valid,
            box=box,
            object_type=WOMD_TYPE_OF_AGENT_TYPE[atype],
            object_id=ids,
            eval_mask=eval_mask,
            current_index=steps.current_index,
            road_edges=edges,
            lanes=lanes,
            lane_ids=lane_ids,
            signals=signals,
            n_agents=n_agents,
            edge_points=edge_points,
            n_edges=n_edges,
        )
    except MetricSceneBuildError:
        raise
    except MetricSceneError as e:
        raise MetricSceneBuildError(f"scenario {sid}: {e}") from e


def _record_signals(record, n_steps: int):
    """Lanes (global xy), their ids and per-step signal dicts from a WOMD record."""
    origin = np.asarray(record["global_origin"], np.float64)
    theta = float(record["global_theta"])
    lanes, lane_ids = [], []
    for f in record["map_features"]:
        if f["kind"] == "lane_center":
            lanes.append(
                geometry.from_frame(np.asarray(f["xy"], np.float64).reshape(-1, 2), origin, theta)
            )
            lane_ids.append(int(f["id"]))
    sigs = list(record.get("traffic_signals") or [])
    if not sigs:
        return lanes, lane_ids, None
    steps: list[dict] = [dict() for _ in range(n_steps)]
    for s in sigs:
        states = np.asarray(s["states"], np.int64).reshape(-1)
        if len(states) != n_steps:
            raise MetricSceneBuildError(
                f"scenario {record.get('scenario_id', '?')}: signal of "
                f"lane {s['lane_id']} has {len(states)} states, expected "
                f"{n_steps}"
            )
        stop = geometry.from_frame(np.asarray(s["stop_xy"], np.float64).reshape(2), origin, theta)
        for t in range(n_steps):
            if states[t] != 0:
                steps[t][int(s["lane_id"])] = (int(states[t]), float(stop[0]), float(stop[1]))
    return lanes, lane_ids, steps


# --------------------------------------------------------------------------------------------
# WOMD Scenario proto -> MetricScene
# --------------------------------------------------------------------------------------------

SURFACE_STREET = 2


def metric_scene_from_scenario(
    msg,
    steps: StepConfig = StepConfig.womd(),
    *,
    n_agents: int | None = None,
    where: str = "scenario",
) -> MetricScene:
    """Builds the MetricScene of a WOMD scenario.

    Args:
      msg: a ``Scenario`` message (91 steps).
      steps: ``StepConfig.womd()`` (native) or ``StepConfig.womd_homogenized()`` (c = 49); in the
        latter evaluated agents not valid at step 49 are dropped (they cannot be sim agents).
      n_agents: pad the agent axis.
      where: name used in error messages.

    Returns:
      MetricScene (numpy).
    """
    n = len(msg.tracks)
    t = len(msg.tracks[0].states) if n else 0
    if t != steps.n_total:
        raise MetricSceneError(f"{where}: {t} steps per track, expected {steps.n_total}")
    st = np.zeros((n, t, 8), np.float32)
    valid = np.zeros((n, t), bool)
    for i, tr in enumerate(msg.tracks):
        for k, s in enumerate(tr.states):
            st[i, k] = (
                s.center_x,
                s.center_y,
                s.center_z,
                s.heading,
                s.length,
                s.width,
                s.height,
                0,
            )
            valid[i, k] = s.valid
    c = steps.current_index
    eval_mask = np.zeros(n, bool)
    eval_mask[msg.sdc_track_index] = True
    for ttp in msg.tracks_to_predict:
        eval_mask[ttp.track_index] = True
    eval_mask &= valid[:, c]
    edges, lanes, lane_ids = [], [], []
    for f in msg.map_features:
        kind = f.WhichOneof("feature_data")
        if kind == "road_edge":
            edges.append(
                np.asarray([(p.x, p.y, p.z) for p in f.road_edge.polyline], np.float32).reshape(
                    -1, 3
                )
            )
        elif kind == "lane" and f.lane.type == SURFACE_STREET:
            lanes.append(
                np.asarray([(p.x, p.y) for p in f.lane.polyline], np.float32).reshape(-1, 2)
            )
            lane_ids.append(f.id)
    signals = [
        {ls.lane: (ls.state, ls.stop_point.x, ls.stop_point.y) for ls in dms.lane_states}
        for dms in msg.dynamic_map_states
    ]
    if signals and len(signals) != t:
        raise MetricSceneError(f"{where}: {len(signals)} dynamic map states, expected {t}")
    return make_metric_scene(
        xyzh=st[..., :4],
        valid=valid,
        box=st[:, c, 4:7],
        object_type=np.array([tr.object_type for tr in msg.tracks], np.int32),
        object_id=np.array([tr.id for tr in msg.tracks], np.int32),
        eval_mask=eval_mask,
        current_index=c,
        road_edges=edges,
        lanes=lanes,
        lane_ids=lane_ids,
        signals=signals or None,
        n_agents=n_agents,
    )


def metric_scene_from_womd(
    msg, steps: StepConfig = StepConfig.womd(), *, where: str = "scenario"
) -> MetricScene:
    """The WOSAC metric scene of a WOMD ``Scenario`` message.

    ``metric_scene_from_scenario`` (the ``metrics.types`` recipe: all tracks,
    states as stored, per-step stop points, surface lanes) plus one check: with the native layout
    every evaluated track (SDC + tracks_to_predict) must be valid at the current step (WOSAC
    requires evaluated agents to be simulated; the metrics module would drop them silently). With
    ``StepConfig.womd_homogenized()`` (c = 49) tracks_to_predict not valid at 49 are not
    evaluated, which is the homogenized protocol.

    Args:
      msg: a parsed ``data_prep.readers.womd_proto.Scenario``.
      steps: ``StepConfig.womd()`` (10 / 80 / 91) or ``.womd_homogenized()`` (49 / 41 / 91).
      where: provenance for error messages (file and record).

    Returns:
      MetricScene (numpy) with one row per track in proto order.
    """
    c = steps.current_index
    if steps == StepConfig.womd():
        rows = {int(msg.sdc_track_index)} | {int(r.track_index) for r in msg.tracks_to_predict}
        bad = [
            int(msg.tracks[k].id)
            for k in sorted(rows)
            if k < len(msg.tracks)
            and len(msg.tracks[k].states) > c
            and not msg.tracks[k].states[c].valid
        ]
        if bad:
            raise MetricSceneBuildError(
                f"{where}: evaluated tracks {bad} are not valid at the current step {c}"
            )
    try:
        return metric_scene_from_scenario(msg, steps, where=where)
    except MetricSceneBuildError:
        raise
    except MetricSceneError as e:
        raise MetricSceneBuildError(f"{where}: {e}") from e


# --------------------------------------------------------------------------------------------
# Padding for batching / compile reuse
# --------------------------------------------------------------------------------------------


def bucket(n: int, minimum: int = 8) -> int:
    """Next power of two >= max(n, minimum): padded sizes that keep recompiles rare."""
    return max(minimum, 1 << max(int(n) - 1, 0).bit_length())


def round_up(n: int, step: int, minimum: int = 1) -> int:
    """Smallest multiple of ``step`` >= max(n, minimum)."""
    return max(minimum, -(-int(n) // step) * step)


def pad_scene(
    scene: MetricScene,
    *,
    n_agents: int | None = None,
    n_edges: int | None = None,
    edge_points: int | None = None,
    n_lanes: int | None = None,
    lane_points: int | None = None,
    n_signals: int | None = None,
) -> MetricScene:
    """Pads every variable axis of a MetricScene with masked entries (results unchanged).

    Sizes left None are rounded up from the scene's own: agents, lanes and signals to powers of
    two (``bucket``), road edges to multiples of 8 polylines x 64 points (``round_up``: the
    road-edge distance costs E x V per query point, so padding there is paid in run time, while
    each new shape costs one compile). Agents pad with invalid, non-sim rows (id -1), edges / lanes
    with invalid points (lanes 0), signals with lane -1.
    """
    n, t = np.shape(scene.valid)
    e, v = np.shape(scene.road_edge_valid)
    l, p = np.shape(scene.lane_valid)
    u = np.shape(scene.signal_lane)[0]
    sizes = dict(
        n=n_agents or bucket(n),
        e=n_edges or round_up(e, 8),
        v=edge_points or round_up(v, 64),
        l=n_lanes or bucket(l, 1),
        p=lane_points or bucket(p, 2),
        u=n_signals or bucket(u, 1),
    )
    have = dict(n=n, e=e, v=v, l=l, p=p, u=u)
    for k in sizes:
        if sizes[k] < have[k]:
            raise MetricSceneError(f"pad_scene: size {k}={sizes[k]} < the scene's {have[k]}")

    def pad(a, widths, fill=0):
        a = np.asarray(a)
        return np.pad(a, [(0, w - s) for s, w in zip(a.shape, widths)], constant_values=fill)

    N, E, V, L, P, U = (sizes[k] for k in "nevlpu")
    return MetricScene(
        xyzh=pad(scene.xyzh, (N, t, 4)),
        valid=pad(scene.valid, (N, t)),
        box=pad(scene.box, (N, 3)),
        object_type=pad(scene.object_type, (N,)),
        object_id=pad(scene.object_id, (N,), -1),
        sim_mask=pad(scene.sim_mask, (N,)),
        eval_mask=pad(scene.eval_mask, (N,)),
        road_edge=pad(scene.road_edge, (E, V, 3)),
        road_edge_valid=pad(scene.road_edge_valid, (E, V)),
        lane_xy=pad(scene.lane_xy, (L, P, 2)),
        lane_valid=pad(scene.lane_valid, (L, P)),
        signal_lane=pad(scene.signal_lane, (U,), -1),
        signal_state=pad(scene.signal_state, (t, U)),
        signal_stop=pad(scene.signal_stop, (t, U, 2)),
    )


# --------------------------------------------------------------------------------------------
# Futures -> rollouts
# --------------------------------------------------------------------------------------------


def rollouts_from_futures(
    record: Mapping[str, Any],
    global_xy,
    global_heading,
    z=None,
    *,
    scene: MetricScene | None = None,
) -> np.ndarray:
    """Aligns global futures on the record's agent rows with a metric scene's track rows, by id.

    Args:
      record: the scene record the futures belong to.
      global_xy: (S, A, T', 2) global positions of steps 1..T' after the current one (T' >= F; the
        first F are kept: 41 of the model's 60 for homogenized WOMD).
      global_heading: (S, A, T') global headings.
      z: (S, A, T') or (A, T') elevations, or None: A2 -> 0, homogenized WOMD -> the logged future
        z of the record (``agent_z`` steps 50..90; reference-notes §9.2 item 5: z is not predicted).
      scene: target metric scene (default: ``metric_scene_from_record(record)``'s row order).

    Returns:
      (S, N, F, 4) float32 x, y, z, heading; rows that are not sim agents are 0.

    Raises:
      SubmissionError if a sim agent of the scene has no row in the record, or shapes are off.
    """
    sid = record.get("scenario_id", "?")
    steps = steps_for_record(record)
    f = steps.n_sim
    gxy = np.asarray(global_xy, np.float64)
    gh = np.asarray(global_heading, np.float64)
    if gxy.ndim != 4 or gxy.shape[-1] != 2 or gh.shape != gxy.shape[:3]:
        raise SubmissionError(
            f"scenario {sid}: futures of shape {gxy.shape} / {gh.shape}, "
            f"expected (S, A, T, 2) / (S, A, T)"
        )
    s_dim, a_dim, t_dim = gh.shape
    if a_dim != len(record["agent_ids"]) or t_dim < f:
        raise SubmissionError(
            f"scenario {sid}: futures cover {a_dim} agents x {t_dim} steps; the "
            f"record has {len(record['agent_ids'])} agent rows and the metric "
            f"needs {f} steps"
        )
    if z is None:
        if record_kind(record) == "a2":
            z = np.zeros((a_dim, f))
        else:
            z = np.asarray(record["agent_z"], np.float64)[:, -f:]
    z = np.broadcast_to(np.asarray(z, np.float64)[..., :f], (s_dim, a_dim, f))
    ours = np.concatenate([gxy[:, :, :f], z[..., None], gh[:, :, :f, None]], axis=-1)
    ids = agent_object_ids(record)
    if scene is None:
        scene = metric_scene_from_record(record)
    scene_ids = np.asarray(scene.object_id, np.int64)
    sim = np.asarray(scene.sim_mask, bool)
    row_of = {int(i): k for k, i in enumerate(ids) if i >= 0}
    missing = [int(i) for i in scene_ids[sim] if int(i) not in row_of]
    if missing:
        raise SubmissionError(
            f"scenario {sid}: sim agents missing from the record's agents: {missing}"
        )
    out = np.zeros((s_dim, len(scene_ids), f, 4), np.float32)
    dst = np.flatnonzero(sim)
    src = np.array([row_of[int(scene_ids[k])] for k in dst], np.int64)
    out[:, dst] = ours[:, src]
    if not np.all(np.isfinite(out[:, dst])):
        raise SubmissionError(f"scenario {sid}: non-finite futures for sim agents")
    return out
