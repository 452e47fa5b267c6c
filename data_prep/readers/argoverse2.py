"""Argoverse 2 motion-forecasting reader: one scenario folder -> ``data_prep.raw.RawScene``.

A folder holds ``scenario_<id>.parquet`` (one row per observed (track, timestep)) and
``log_map_archive_<id>.json`` (the local vector map). Both are read with pyarrow / json only (no
av2, no pandas). Column and map schemas: ``shared/data/real/README.md``.

Agent selection and order follow reference-notes §2.1: every track with at least one observed row in
the history (timestep <= current index 49), in order of first appearance in the history rows; tracks
that only appear in the future are dropped. Lane centrelines are derived from the two boundaries
exactly as the av2 map API does (``get_lane_segment_centerline``: both boundaries resampled to 10
points equally spaced in 3-D chordal arc length, then averaged); the map's own ``centerline``
field is ignored.

Dimension letters: N agents, T = 110 time steps, K points of a polyline.
"""

from __future__ import annotations

import json
import pathlib

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from data_prep.raw import Crosswalk, LaneSegment, RawDataError, RawMap, RawScene, RawTracks
from epd_jax.schema import AGENT_TYPES, BOUNDARY_TYPES, MAP_TYPES

# The A2 scenario parquet schema, column order and dtypes as in the real files (what the SUMO and
# sensor-log converters write).
A2_PARQUET_SCHEMA = pa.schema(
    [
        ("observed", pa.bool_()),
        ("track_id", pa.string()),
        ("object_type", pa.string()),
        ("object_category", pa.int64()),
        ("timestep", pa.int64()),
        ("position_x", pa.float64()),
        ("position_y", pa.float64()),
        ("heading", pa.float64()),
        ("velocity_x", pa.float64()),
        ("velocity_y", pa.float64()),
        ("scenario_id", pa.string()),
        ("start_timestamp", pa.float64()),
        ("end_timestamp", pa.float64()),
        ("num_timestamps", pa.int64()),
        ("focal_track_id", pa.string()),
        ("city", pa.string()),
        ("map_id", pa.uint64()),
        ("slice_id", pa.string()),
    ]
)

CURRENT_INDEX = 49
NUM_CENTERLINE_POINTS = 10  # av2 NUM_CENTERLINE_INTERP_PTS
AV_ID = "AV"

# column -> predicate on its arrow type, and a readable name of what is expected.
_COLUMNS = {
    "observed": (pa.types.is_boolean, "bool"),
    "track_id": (lambda t: pa.types.is_string(t) or pa.types.is_large_string(t), "string"),
    "object_type": (lambda t: pa.types.is_string(t) or pa.types.is_large_string(t), "string"),
    "object_category": (pa.types.is_integer, "integer"),
    "timestep": (pa.types.is_integer, "integer"),
    "position_x": (pa.types.is_floating, "float"),
    "position_y": (pa.types.is_floating, "float"),
    "heading": (pa.types.is_floating, "float"),
    "velocity_x": (pa.types.is_floating, "float"),
    "velocity_y": (pa.types.is_floating, "float"),
    "scenario_id": (lambda t: pa.types.is_string(t) or pa.types.is_large_string(t), "string"),
    "focal_track_id": (lambda t: pa.types.is_string(t) or pa.types.is_large_string(t), "string"),
    "start_timestamp": (lambda t: pa.types.is_floating(t) or pa.types.is_integer(t), "number"),
    "end_timestamp": (lambda t: pa.types.is_floating(t) or pa.types.is_integer(t), "number"),
    "num_timestamps": (pa.types.is_integer, "integer"),
}
_LANE_TYPE_INDEX = {name: i for i, name in enumerate(MAP_TYPES)}
_MARK_INDEX = {name: i for i, name in enumerate(BOUNDARY_TYPES)}
_AGENT_TYPE_INDEX = {name: i for i, name in enumerate(AGENT_TYPES)}


def find_files(folder) -> tuple[pathlib.Path, pathlib.Path]:
    """Locates the scenario parquet and the map JSON of an A2 scenario folder.

    Returns:
      (parquet path, map JSON path).

    Raises:
      RawDataError: the folder does not hold exactly one of each.
    """
    folder = pathlib.Path(folder)
    if not folder.is_dir():
        raise RawDataError(f"{folder}: not a directory")
    parquets = sorted(folder.glob("scenario_*.parquet"))
    maps = sorted(folder.glob("log_map_archive_*.json"))
    if len(parquets) != 1:
        raise RawDataError(f"{folder}: expected one scenario_*.parquet, found {len(parquets)}")
    if len(maps) != 1:
        raise RawDataError(f"{folder}: expected one log_map_archive_*.json, found {len(maps)}")
    return parquets[0], maps[0]


def read_scenario_folder(folder) -> RawScene:
    """Reads one A2 scenario folder into a ``RawScene`` (global frame, float64).

    Raises:
      RawDataError: naming the file and the problem (missing/mistyped column, non-finite values
        of the focal track or the AV, unreadable file, focal track not observed at the current
        step, empty map, ...). Non-finite rows of other tracks are dropped and listed in
        ``source["nonfinite_dropped"]`` (see ``_nonfinite_rows``).
    """
    parquet_path, map_path = find_files(folder)
    scene = read_scenario_parquet(parquet_path)
    scene.map = read_map_json(map_path)
    scene.source["map_file"] = str(map_path)
    return scene


# --------------------------------------------------------------------------------------------
# Tracks
# --------------------------------------------------------------------------------------------


def _read_table(path: pathlib.Path) -> pa.Table:
    try:
        return pq.read_table(path, columns=list(_COLUMNS))
    except (pa.ArrowInvalid, pa.ArrowException, OSError) as e:
        # A missing column also lands here; name it if we can still read the schema.
        try:
            names = set(pq.read_schema(path).names)
        except (pa.ArrowException, OSError):
            raise RawDataError(f"{path}: unreadable parquet ({e})") from e
        missing = [c for c in _COLUMNS if c not in names]
        if missing:
            raise RawDataError(f"{path}: missing column(s) {missing}") from e
        raise RawDataError(f"{path}: unreadable parquet ({e})") from e


def _np(table: pa.Table, name: str, dtype) -> np.ndarray:
    col = table.column(name)
    if col.null_count:
        raise RawDataError(f"column {name!r} has {col.null_count} null value(s)")
    return col.to_numpy().astype(dtype, copy=False)


def _single_value(table: pa.Table, name: str, path: pathlib.Path):
    values = pc.unique(table.column(name)).to_pylist()
    if len(values) != 1:
        raise RawDataError(f"{path}: column {name!r} must hold one value, found {len(values)}")
    return values[0]


def read_scenario_parquet(path) -> RawScene:
    """Reads ``scenario_<id>.parquet`` into a ``RawScene`` with an empty map.

    Returns:
      RawScene whose ``tracks`` are the selected agents (reference-notes §2.1), positions (N, T, 2),
      headings (N, T), velocities (N, T, 2), valid (N, T); ``size`` NaN (A2 has no box sizes);
      ``z`` zeros.
    """
    path = pathlib.Path(path)
    table = _read_table(path)
    for name, (pred, what) in _COLUMNS.items():
        if not pred(table.schema.field(name).type):
            raise RawDataError(
                f"{path}: column {name!r} has dtype {table.schema.field(name).type}, "
                f"expected {what}"
            )
    if table.num_rows == 0:
        raise RawDataError(f"{path}: no rows")
    try:
        return _tracks_from_table(table, path)
    except RawDataError as e:
        if str(e).startswith(str(path)):
            raise
        raise RawDataError(f"{path}: {e}") from e


def _tracks_from_table(table: pa.Table, path: pathlib.Path) -> RawScene:
    scenario_id = _single_value(table, "scenario_id", path)
    focal_id = _single_value(table, "focal_track_id", path)
    num_t = int(_single_value(table, "num_timestamps", path))
    start_ns = float(_single_value(table, "start_timestamp", path))
    end_ns = float(_single_value(table, "end_timestamp", path))
    if num_t <= CURRENT_INDEX:
        raise RawDataError(f"num_timestamps {num_t} leaves no current step {CURRENT_INDEX}")

    # Track ids in order of first appearance over all rows (dictionary_encode keeps that order).
    enc = pc.dictionary_encode(table.column("track_id")).combine_chunks()
    row_track = enc.indices.to_numpy().astype(np.int64)
    all_ids = enc.dictionary.to_pylist()
    step = _np(table, "timestep", np.int64)
    observed = _np(table, "observed", bool)
    if step.min() < 0 or step.max() >= num_t:
        raise RawDataError(f"timestep outside [0, {num_t})")
    pos = np.stack([_np(table, "position_x", np.float64), _np(table, "position_y", np.float64)], -1)
    vel = np.stack([_np(table, "velocity_x", np.float64), _np(table, "velocity_y", np.float64)], -1)
    head = _np(table, "heading", np.float64)
    good, dropped = _nonfinite_rows(row_track, all_ids, step, pos, vel, head, focal_id)

    # Agents: tracks with >= 1 observed history row, in order of first appearance in the history.
    hist_rows = np.flatnonzero((step <= CURRENT_INDEX) & observed & good)
    if hist_rows.size == 0:
        raise RawDataError("no observed rows in the history")
    first_tracks, first_pos = np.unique(row_track[hist_rows], return_index=True)
    order = first_tracks[np.argsort(first_pos, kind="stable")]
    agent_of_track = np.full(len(all_ids), -1, np.int64)
    agent_of_track[order] = np.arange(order.size)
    ids = [all_ids[i] for i in order]

    n = order.size
    keep = (agent_of_track[row_track] >= 0) & good
    a, t = agent_of_track[row_track[keep]], step[keep]
    valid = np.zeros((n, num_t), bool)
    if np.any(np.bincount(a * num_t + t, minlength=n * num_t) > 1):
        raise RawDataError("duplicate (track_id, timestep) rows")
    valid[a, t] = True
    position = np.zeros((n, num_t, 2))
    velocity = np.zeros((n, num_t, 2))
    heading = np.zeros((n, num_t))
    position[a, t] = pos[keep]
    velocity[a, t] = vel[keep]
    heading[a, t] = head[keep]

    # Per-track attributes from the first row of each agent.
    first_row = np.zeros(n, np.int64)
    rows_kept = np.flatnonzero(keep)
    first_row[a[::-1]] = rows_kept[::-1]
    type_names = table.column("object_type").take(pa.array(first_row)).to_pylist()
    unknown = sorted({s for s in type_names if s not in _AGENT_TYPE_INDEX})
    if unknown:
        raise RawDataError(f"unknown object_type(s) {unknown}")
    object_type = np.array([_AGENT_TYPE_INDEX[s] for s in type_names], np.int32)
    category = _np(table, "object_category", np.int64)[first_row].astype(np.int32)
    if category.min() < 0 or category.max() > 3:
        raise RawDataError("object_category outside 0..3")

    if focal_id not in ids:
        raise RawDataError(f"focal track {focal_id!r} has no history rows")
    focal_index = ids.index(focal_id)
    if not valid[focal_index, CURRENT_INDEX]:
        raise RawDataError(
            f"focal track {focal_id!r} is not observed at the current step {CURRENT_INDEX}"
        )
    if AV_ID not in ids:
        raise RawDataError(f"no {AV_ID!r} track in the history")

    # av2: timestamps_ns = linspace(start, end, num). reference-notes §2.1 converts to seconds *before*
    # subtracting the first (ns / 1e9 - first), which rounds by ~4e-8 s at 3e8 s epochs; we do the
    # same so the tracker and future fit see the original's exact times.
    seconds = np.linspace(start_ns, end_ns, num_t) / 1e9
    timestamps = seconds - seconds[0]
    tracks = RawTracks(
        ids=ids,
        object_type=object_type,
        category=category,
        position=position,
        heading=heading,
        velocity=velocity,
        valid=valid,
        size=np.full((n, 3), np.nan),
        z=np.zeros((n, num_t)),
    )
    source = {
        "dataset": "argoverse2",
        "scenario_file": str(path),
        "num_tracks_in_file": len(all_ids),
    }
    if dropped:  # only then: records of clean scenes stay as they were
        source["nonfinite_dropped"] = dropped
    return RawScene(
        scenario_id=str(scenario_id),
        dataset="argoverse2",
        timestamps=timestamps,
        current_index=CURRENT_INDEX,
        tracks=tracks,
        av_index=ids.index(AV_ID),
        focal_index=focal_index,
        map=RawMap(lanes=[], crosswalks=[]),
        source=source,
    )


def _nonfinite_rows(
    row_track: np.ndarray,
    all_ids: list,
    step: np.ndarray,
    pos: np.ndarray,
    vel: np.ndarray,
    head: np.ndarray,
    focal_id: str,
) -> tuple[np.ndarray, list[dict]]:
    """Rows with a non-finite position, velocity or heading.

    One bad row must not cost the scene: the rows of other tracks are dropped (as if absent from
    the file: the track is unobserved there, and a track left without history rows is no agent).
    The focal track and the AV (the scene frame and the tracker's ego-relative noise model need
    them at every step they are observed) refuse the scene.

    Returns:
      good: (rows,) bool, False for the dropped rows.
      dropped: ``[{"track", "steps", "fields"}]`` per track with dropped rows (``source
        ["nonfinite_dropped"]``; ``data_prep.scene`` counts them into the record stats).
    Raises:
      RawDataError: naming the focal track / the AV, the fields and the time steps.
    """
    fields = {
        "position": ~np.all(np.isfinite(pos), axis=-1),
        "velocity": ~np.all(np.isfinite(vel), axis=-1),
        "heading": ~np.isfinite(head),
    }
    bad = fields["position"] | fields["velocity"] | fields["heading"]
    if not bad.any():
        return np.ones(len(bad), bool), []
    dropped = []
    for k in np.unique(row_track[bad]).tolist():
        rows = np.flatnonzero(bad & (row_track == k))
        what = [name for name, b in fields.items() if b[rows].any()]
        steps = sorted(int(t) for t in step[rows])
        tid = str(all_ids[k])
        role = "focal track" if tid == focal_id else "AV track" if tid == AV_ID else None
        if role:
            raise RawDataError(
                f"{role} {tid!r} has non-finite {'/'.join(what)} at timestep(s) "
                f"{steps[:10]}{' ...' if len(steps) > 10 else ''}"
            )
        dropped.append({"track": tid, "steps": steps, "fields": what})
    return ~bad, dropped


# --------------------------------------------------------------------------------------------
# Map
# --------------------------------------------------------------------------------------------


def interp_arc(num: int, points: np.ndarray) -> np.ndarray:
    """Resamples a polyline to ``num`` points equally spaced in chordal arc length (av2 semantics).

    Args:
      num: number of output points (>= 2).
      points: (K, D) polyline, K >= 2, any dimension D (av2 uses 3-D for centrelines).

    Returns:
      (num, D) float64; first and last points equal the polyline's ends.
    """
    points = np.asarray(points, np.float64)
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    total = cum[-1]
    if total <= 0.0:
        return np.repeat(points[:1], num, axis=0)
    s = np.linspace(0.0, 1.0, num) * total
    # Segment index j with cum[j] <= s < cum[j+1]; zero-length segments are never selected.
    j = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1)
    frac = np.divide(s - cum[j], seg[j], out=np.zeros_like(s), where=seg[j] > 0)
    out = points[j] + (points[j + 1] - points[j]) * frac[:, None]
    out[-1] = points[-1]
    return out


def lane_centerline(
    left_xyz: np.ndarray, right_xyz: np.ndarray, num: int = NUM_CENTERLINE_POINTS
) -> np.ndarray:
    """av2's ``compute_midpoint_line``: mean of both boundaries resampled to ``num`` points.

    Args:
      left_xyz, right_xyz: (K, 3) boundaries (the arc length includes z, as in av2).

    Returns:
      (num, 2) centreline.
    """
    return 0.5 * (interp_arc(num, left_xyz) + interp_arc(num, right_xyz))[:, :2]


def _polyline(obj, key: str, where: str) -> np.ndarray:
    pts = obj.get(key)
    if not isinstance(pts, list) or len(pts) < 2:
        raise RawDataError(f"{where}: {key!r} must be a list of >= 2 points")
    try:
        arr = np.array([[p["x"], p["y"], p.get("z", 0.0)] for p in pts], np.float64)
    except (KeyError, TypeError, ValueError) as e:
        raise RawDataError(f"{where}: malformed point in {key!r} ({e})") from e
    if not np.all(np.isfinite(arr)):
        raise RawDataError(f"{where}: non-finite coordinates in {key!r}")
    return arr


def read_map_json(path) -> RawMap:
    """Reads ``log_map_archive_<id>.json``.

    Returns:
      RawMap with lanes (JSON order = av2 ``get_scenario_lane_segment_ids``), crosswalks (JSON order)
      and ``features``: drivable-area polygons (kind "drivable_area", open ring as stored) and the
      crosswalk polygons (kind "crosswalk", 5-point closed ring edge1 + reversed edge2 + first
      point, as av2 ``PedestrianCrossing.polygon``). Feature ``z`` is None: A2 agents carry no
      elevation, so the metric geometry stays planar.
    """
    path = pathlib.Path(path)
    try:
        with open(path, "rb") as f:
            data = json.load(f)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise RawDataError(f"{path}: unreadable map JSON ({e})") from e
    if not isinstance(data, dict):
        raise RawDataError(f"{path}: top level is not an object")
    for key in ("lane_segments", "pedestrian_crossings", "drivable_areas"):
        if not isinstance(data.get(key), dict):
            raise RawDataError(f"{path}: missing or malformed {key!r}")
    if not data["lane_segments"]:
        raise RawDataError(f"{path}: map has no lane segments")

    lanes = []
    for key, ls in data["lane_segments"].items():
        where = f"{path}: lane segment {key}"
        try:
            lane_id = int(ls["id"])
            lane_type = _LANE_TYPE_INDEX[ls["lane_type"]]
            left_mark = _MARK_INDEX[ls["left_lane_mark_type"]]
            right_mark = _MARK_INDEX[ls["right_lane_mark_type"]]
            inter = ls.get("is_intersection")
        except (KeyError, TypeError, ValueError) as e:
            raise RawDataError(f"{where}: missing or invalid attribute ({e!r})") from e
        left = _polyline(ls, "left_lane_boundary", where)
        right = _polyline(ls, "right_lane_boundary", where)
        lanes.append(
            LaneSegment(
                id=lane_id,
                lane_type=lane_type,
                centerline=lane_centerline(left, right),
                left=left[:, :2],
                right=right[:, :2],
                left_mark=left_mark,
                right_mark=right_mark,
                is_intersection=2 if inter is None else (0 if inter else 1),
                extra={
                    "left_z": left[:, 2],
                    "right_z": right[:, 2],
                    "predecessors": list(ls.get("predecessors") or []),
                    "successors": list(ls.get("successors") or []),
                    "left_neighbor_id": ls.get("left_neighbor_id"),
                    "right_neighbor_id": ls.get("right_neighbor_id"),
                },
            )
        )

    crosswalks, features = [], []
    for key, pc_ in data["pedestrian_crossings"].items():
        where = f"{path}: pedestrian crossing {key}"
        try:
            cw_id = int(pc_["id"])
        except (KeyError, TypeError, ValueError) as e:
            raise RawDataError(f"{where}: missing or invalid id ({e!r})") from e
        e1, e2 = _polyline(pc_, "edge1", where)[:, :2], _polyline(pc_, "edge2", where)[:, :2]
        crosswalks.append(Crosswalk(id=cw_id, edge1=e1, edge2=e2))
        ring = np.concatenate([e1, e2[::-1], e1[:1]], axis=0)
        features.append({"kind": "crosswalk", "id": cw_id, "xy": ring, "z": None})
    for key, da in data["drivable_areas"].items():
        where = f"{path}: drivable area {key}"
        try:
            da_id = int(da["id"])
        except (KeyError, TypeError, ValueError) as e:
            raise RawDataError(f"{where}: missing or invalid id ({e!r})") from e
        poly = _polyline(da, "area_boundary", where)
        features.append({"kind": "drivable_area", "id": da_id, "xy": poly[:, :2], "z": None})
    return RawMap(lanes=lanes, crosswalks=crosswalks, features=features)
