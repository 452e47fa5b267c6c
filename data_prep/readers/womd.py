"""Waymo Open Motion (WOMD) reader: ``Scenario`` TFRecords -> ``(RawScene, WomdExtras)``.

1. ``read_scenarios(path)``: TFRecord framing (``readers.tfrecord``, CRC32C checked) + our own
   protobuf schema (``readers.womd_proto``), no TensorFlow.
2. ``decode_scenario(msg)``: the whole scenario as read (all tracks, all 91 steps, native current
   index 10, every map feature) -> ``(RawScene, WomdExtras)``; ``WomdExtras`` keeps what the WOSAC
   metrics need beyond ``RawScene`` (per-step boxes as stored, ids, tracks_to_predict, ...).

The homogenization to the A2 task, the WOMD map elements and the records are ``data_prep.waymo``.

Dimension letters: N tracks, T steps, K polyline points.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any, Iterator

import numpy as np

from data_prep.raw import Crosswalk, LaneSegment, RawDataError, RawMap, RawScene, RawTracks
from data_prep.readers import tfrecord
from data_prep.readers.womd_proto import Scenario

# reference-notes §2.8: WOMD Track.ObjectType -> AGENT_TYPES index (unset 9, vehicle 0, pedestrian 1,
# cyclist 3, other 9).
AGENT_TYPE_FROM_WOMD = {0: 9, 1: 0, 2: 1, 3: 3, 4: 9}
# LaneCenter.LaneType -> MAP_TYPES index: undefined / freeway / surface street -> VEHICLE,
# bike lane -> BIKE.
LANE_TYPE_FROM_WOMD = {0: 0, 1: 0, 2: 0, 3: 1}
# MapFeature oneof name -> epd_jax.schema.MAP_FEATURE_KINDS name.
FEATURE_KIND = {
    "lane": "lane_center",
    "road_line": "road_line",
    "road_edge": "road_edge",
    "stop_sign": "stop_sign",
    "crosswalk": "crosswalk",
    "speed_bump": "speed_bump",
    "driveway": "driveway",
}
# Order of the per-step values in WomdExtras.states.
STATE_FIELDS = (
    "center_x",
    "center_y",
    "center_z",
    "length",
    "width",
    "height",
    "heading",
    "velocity_x",
    "velocity_y",
)


@dataclasses.dataclass
class WomdExtras:
    """WOMD facts that ``RawScene`` does not carry (native step indexing, N tracks, T steps).

    Attributes:
      track_ids: (N,) int64 Track.id.
      womd_object_type: (N,) int32 Track.object_type (0 UNSET .. 4 OTHER).
      states: (N, T, 9) float64 ObjectState values **as stored** (invalid steps included), in the
        order of ``STATE_FIELDS``; the log rollout of WOSAC copies these.
      valid: (N, T) bool.
      tracks_to_predict: (K,) int32 track indices.
      difficulty: (K,) int32 RequiredPrediction.difficulty.
      objects_of_interest: (L,) int64 track ids.
      sdc_track_index: index of the SDC in the tracks.
      current_time_index: native current step (10).
    """

    track_ids: np.ndarray
    womd_object_type: np.ndarray
    states: np.ndarray
    valid: np.ndarray
    tracks_to_predict: np.ndarray
    difficulty: np.ndarray
    objects_of_interest: np.ndarray
    sdc_track_index: int
    current_time_index: int


# ----------------------------------------------------------------------------------------------
# 1. Reading
# ----------------------------------------------------------------------------------------------


def parse_scenario(payload: bytes, where: str = "record"):
    """Parses one serialized ``Scenario``; a protobuf error -> ``RawDataError`` naming ``where``."""
    try:
        return Scenario.FromString(payload)
    except Exception as e:  # google.protobuf.message.DecodeError and upb variants
        raise RawDataError(f"{where}: not a valid Scenario protobuf ({e})") from e


def read_scenarios(
    path: str | os.PathLike,
    *,
    check_crc: bool = True,
    skip_bad: bool = False,
    bad: list | None = None,
) -> Iterator[tuple[int, Any]]:
    """Yields ``(record index, Scenario message)`` of a WOMD scenario TFRecord file.

    Args:
      path: ``*.tfrecord*`` file of serialized ``Scenario`` messages.
      check_crc: verify the TFRecord CRCs.
      skip_bad: batch mode: skip (and append to ``bad``) records with a bad CRC or an unparsable
        payload instead of raising.
      bad: receives ``tfrecord.BadRecord`` entries in batch mode.
    """
    path = os.fspath(path)
    for index, payload in tfrecord.read_records(
        path, check_crc=check_crc, skip_bad=skip_bad, bad=bad
    ):
        try:
            yield index, parse_scenario(payload, f"{path}: record {index}")
        except RawDataError as e:
            if not skip_bad:
                raise
            if bad is not None:
                bad.append(tfrecord.BadRecord(path, index, str(e)))


# ----------------------------------------------------------------------------------------------
# 2. Decoding
# ----------------------------------------------------------------------------------------------


def _points(polyline) -> np.ndarray:
    """Repeated MapPoint -> (K, 3) float64."""
    return np.asarray([(p.x, p.y, p.z) for p in polyline], dtype=np.float64).reshape(-1, 3)


def _decode_map(msg, num_steps: int, where: str) -> RawMap:
    lanes: list[LaneSegment] = []
    crosswalks: list[Crosswalk] = []
    features: list[dict[str, Any]] = []
    for f in msg.map_features:
        kind = f.WhichOneof("feature_data")
        if kind is None:  # a feature without geometry: nothing to keep
            continue
        fid = int(f.id)
        if kind == "lane":
            lane = f.lane
            pts = _points(lane.polyline)
            features.append(
                {
                    "kind": "lane_center",
                    "id": fid,
                    "xy": pts[:, :2],
                    "z": pts[:, 2],
                    "type": int(lane.type),
                }
            )
            lanes.append(
                LaneSegment(
                    id=fid,
                    lane_type=LANE_TYPE_FROM_WOMD.get(int(lane.type), 0),
                    centerline=pts[:, :2],
                    left_mark=0,
                    right_mark=0,
                    is_intersection=2,
                    extra={
                        "womd_type": int(lane.type),
                        "z": pts[:, 2],
                        "speed_limit_mph": float(lane.speed_limit_mph),
                        "interpolating": bool(lane.interpolating),
                        "entry_lanes": [int(x) for x in lane.entry_lanes],
                        "exit_lanes": [int(x) for x in lane.exit_lanes],
                        "left_neighbors": [int(n.feature_id) for n in lane.left_neighbors],
                        "right_neighbors": [int(n.feature_id) for n in lane.right_neighbors],
                    },
                )
            )
        elif kind in ("road_line", "road_edge"):
            sub = getattr(f, kind)
            pts = _points(sub.polyline)
            features.append(
                {"kind": kind, "id": fid, "xy": pts[:, :2], "z": pts[:, 2], "type": int(sub.type)}
            )
        elif kind == "stop_sign":
            s = f.stop_sign
            p = s.position
            features.append(
                {
                    "kind": "stop_sign",
                    "id": fid,
                    "xy": np.asarray([[p.x, p.y]], dtype=np.float64),
                    "z": np.asarray([p.z], dtype=np.float64),
                    "lanes": [int(x) for x in s.lane],
                }
            )
        else:  # crosswalk, speed_bump, driveway: polygons
            pts = _points(getattr(f, kind).polygon)
            features.append(
                {"kind": FEATURE_KIND[kind], "id": fid, "xy": pts[:, :2], "z": pts[:, 2]}
            )
            if kind == "crosswalk":
                crosswalks.append(Crosswalk(id=fid, polygon=pts[:, :2]))

    # Dynamic map states: one per step; regroup per controlled lane (state 0 UNKNOWN where absent).
    signals: dict[int, dict[str, Any]] = {}
    if len(msg.dynamic_map_states) not in (0, num_steps):
        raise RawDataError(
            f"{where}: {len(msg.dynamic_map_states)} dynamic_map_states for {num_steps} timestamps"
        )
    for t, dms in enumerate(msg.dynamic_map_states):
        for ls in dms.lane_states:
            lane_id = int(ls.lane)
            sig = signals.get(lane_id)
            if sig is None:
                sig = signals[lane_id] = {
                    "lane_id": lane_id,
                    "states": np.zeros(num_steps, dtype=np.int8),
                    "stop_xy": np.asarray([ls.stop_point.x, ls.stop_point.y], dtype=np.float64),
                    "stop_z": float(ls.stop_point.z),
                }
            sig["states"][t] = int(ls.state)
    return RawMap(
        lanes=lanes, crosswalks=crosswalks, features=features, signals=list(signals.values())
    )


def decode_scenario(msg, *, path: str = "", record: int = 0) -> tuple[RawScene, WomdExtras]:
    """Turns a ``Scenario`` message into a native ``RawScene`` plus ``WomdExtras``.

    The RawScene holds every track and every step as stored (``current_index`` = the native
    ``current_time_index``, ``focal_index`` = -1 and all categories 0: both are chosen by
    ``homogenize``). Positions, headings, velocities and z are zeroed at invalid steps (non-finite
    values at valid steps are kept, see ``data_prep.scene.drop_nonfinite_steps``); ``size`` is the
    box at the current step (or at the track's last valid step before it, 0 if none).

    Args:
      msg: a parsed ``womd_proto.Scenario``.
      path, record: provenance, used in error messages and ``source``.
    Raises:
      RawDataError: inconsistent scenario (naming file, record and the problem).
    """
    where = f"{path or '<bytes>'}: record {record} (scenario {msg.scenario_id or '?'})"
    ts = np.asarray(msg.timestamps_seconds, dtype=np.float64)
    t_steps, n = ts.shape[0], len(msg.tracks)
    if t_steps < 2:
        raise RawDataError(f"{where}: {t_steps} timestamps")
    if n == 0:
        raise RawDataError(f"{where}: no tracks")
    cur = int(msg.current_time_index)
    if not 0 <= cur < t_steps:
        raise RawDataError(f"{where}: current_time_index {cur} outside 0..{t_steps - 1}")
    sdc = int(msg.sdc_track_index)
    if not 0 <= sdc < n:
        raise RawDataError(f"{where}: sdc_track_index {sdc} outside 0..{n - 1}")

    states = np.zeros((n, t_steps, len(STATE_FIELDS)), dtype=np.float64)
    valid = np.zeros((n, t_steps), dtype=bool)
    ids = np.zeros(n, dtype=np.int64)
    otype = np.zeros(n, dtype=np.int32)
    for i, track in enumerate(msg.tracks):
        st = track.states
        if len(st) != t_steps:
            raise RawDataError(
                f"{where}: track {i} (id {track.id}) has {len(st)} states for {t_steps} timestamps"
            )
        states[i] = [
            (
                s.center_x,
                s.center_y,
                s.center_z,
                s.length,
                s.width,
                s.height,
                s.heading,
                s.velocity_x,
                s.velocity_y,
            )
            for s in st
        ]
        valid[i] = [s.valid for s in st]
        ids[i] = track.id
        otype[i] = track.object_type
    if len(set(ids.tolist())) != n:
        raise RawDataError(f"{where}: duplicate track ids")

    ttp = np.asarray([r.track_index for r in msg.tracks_to_predict], dtype=np.int32)
    diff = np.asarray([r.difficulty for r in msg.tracks_to_predict], dtype=np.int32)
    if ttp.size and (ttp.min() < 0 or ttp.max() >= n):
        raise RawDataError(f"{where}: tracks_to_predict index outside 0..{n - 1}: {ttp.tolist()}")
    extras = WomdExtras(
        track_ids=ids,
        womd_object_type=otype,
        states=states,
        valid=valid,
        tracks_to_predict=ttp,
        difficulty=diff,
        objects_of_interest=np.asarray(list(msg.objects_of_interest), dtype=np.int64),
        sdc_track_index=sdc,
        current_time_index=cur,
    )

    tracks = RawTracks(
        ids=[str(int(x)) for x in ids],
        object_type=np.asarray([AGENT_TYPE_FROM_WOMD.get(int(x), 9) for x in otype], np.int32),
        category=np.zeros(n, dtype=np.int32),
        position=_zero_invalid(states[:, :, 0:2], valid),
        heading=_zero_invalid(states[:, :, 6], valid),
        velocity=_zero_invalid(states[:, :, 7:9], valid),
        valid=valid.copy(),
        size=sizes_at(states, valid, cur),
        z=_zero_invalid(states[:, :, 2], valid),
    )
    raw = RawScene(
        scenario_id=str(msg.scenario_id),
        dataset="waymo",
        timestamps=ts - ts[0],
        current_index=cur,
        tracks=tracks,
        av_index=sdc,
        focal_index=-1,
        map=_decode_map(msg, t_steps, where),
        source={
            "dataset": "waymo",
            "file_name": os.path.basename(path),
            "path": str(path),
            "record": int(record),
            "layout": "decoded",
            "current_time_index": cur,
            "sdc_track_index": sdc,
            "step_offset": 0,
            "tracks_to_predict": ttp.tolist(),
            "objects_of_interest": extras.objects_of_interest.tolist(),
        },
    )
    return raw, extras


def _zero_invalid(values: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """``values`` (N, T[, D]) times the validity mask, with 0 (not NaN = NaN * 0) where a
    non-finite value sits at an invalid step. Non-finite values at valid steps are kept: the scene
    builder drops those steps (other tracks) or refuses the scene (focal track, SDC)."""
    m = valid.reshape(valid.shape + (1,) * (values.ndim - 2))
    out = values * m
    out[~np.isfinite(out) & ~m] = 0.0
    return out


def sizes_at(states: np.ndarray, valid: np.ndarray, step: int) -> np.ndarray:
    """(N, 3) box (length, width, height) at ``step``, else at the last valid step before it."""
    n = states.shape[0]
    seen = valid[:, : step + 1]
    last = np.where(seen.any(axis=1), step - np.argmax(seen[:, ::-1], axis=1), -1)
    out = np.zeros((n, 3), dtype=np.float64)
    has = last >= 0
    out[has] = states[np.nonzero(has)[0], last[has], 3:6]
    return out
