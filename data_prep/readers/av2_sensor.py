"""Argoverse 2 *sensor-dataset* logs -> Argoverse 2 motion-forecasting scenario folders.

A sensor log (``<log>/annotations*.feather`` 3-D cuboid labels in the EGO frame of each sweep,
``city_SE3_egovehicle.feather`` ego poses in the city frame at ~200 Hz,
``map/log_map_archive_*.json``; schemas in ``shared/data/real/README.md``) becomes 110-step
scenario windows written in the exact A2 layout (``<id>/scenario_<id>.parquet`` +
``<id>/log_map_archive_<id>.json``), so ``data_prep.readers.argoverse2.read_scenario_folder`` and
``data_prep.scene.prepare_scenario`` read them like real A2 scenarios. Conversion rules:

Time grid. Sweeps come at a nominal 10 Hz with dt 0.0964-0.1033 s. The log is resampled onto an
exact 0.1 s grid ``t_k = t_first_sweep + k * 0.1 s`` (k = 0 .. floor((t_last - t_first) / 0.1 s)):
box centres are first moved to the city frame at their own sweep time (exact ego pose, every
annotation timestamp is in the pose table), then linearly interpolated between the two sweeps that
bracket ``t_k`` (heading: shortest-arc interpolation). A track is valid at ``t_k`` only if it is labelled in both
bracketing sweeps (or in the sweep exactly at ``t_k``), so label gaps stay gaps. The AV comes from
the ego poses interpolated at ``t_k`` the same way. Windows are ``[s, s + 110)`` for
``s = 0, stride, 2 stride, ...``; ``start_timestamp`` is ``t_s`` (ns) and ``end_timestamp`` =
``t_s + 10.9 s``, so the A2 reader's ``linspace`` timestamps are exactly the grid.

Frames. ``p_city = R_ego p_ego + t_ego`` with the full ego rotation (roll/pitch included) and
``heading_city = yaw(R_ego R_box)`` (boxes are yaw-only).

Velocities. Backward finite differences on the grid, ``v_k = (p_k - p_{k-1}) / 0.1 s``, using the
log's step before the window when the track is valid there; at the first valid step of a track
(no predecessor) the forward difference. Causal except at a track's first step, so the current-step
velocity almost never uses a future position.

Types (``SENSOR_TO_A2``; a category outside the table raises ``RawDataError``)::

    REGULAR_VEHICLE LARGE_VEHICLE BOX_TRUCK TRUCK TRUCK_CAB VEHICULAR_TRAILER
      RAILED_VEHICLE                                                         -> vehicle
    BUS SCHOOL_BUS ARTICULATED_BUS                                           -> bus
    PEDESTRIAN OFFICIAL_SIGNALER WHEELCHAIR                                  -> pedestrian
    BICYCLIST WHEELED_RIDER -> cyclist;  MOTORCYCLIST -> motorcyclist
    BICYCLE MOTORCYCLE      -> riderless_bicycle if parked in the window, else unknown
    WHEELED_DEVICE STROLLER -> static            if parked in the window, else unknown
    BOLLARD CONSTRUCTION_CONE CONSTRUCTION_BARREL SIGN STOP_SIGN             -> static
    MESSAGE_BOARD_TRAILER TRAFFIC_LIGHT_TRAILER MOBILE_PEDESTRIAN_CROSSING_SIGN -> construction
    DOG ANIMAL -> unknown;   EGO_VEHICLE rows -> dropped (the AV comes from the poses)

"Parked" = every valid position of the window within ``PARKED_RADIUS`` (1 m) of its first one. A
moving bicycle/motorcycle is *not* a cyclist: AV2 labels the rider separately (BICYCLIST /
MOTORCYCLIST), so the vehicle itself becomes ``unknown`` (context, never scored) instead of a
duplicate agent.

Categories (A2 ``object_category``), per window:
  3 FOCAL: among non-AV ``vehicle``/``bus`` tracks valid at all 110 steps that move (some position
    at least ``FOCAL_MIN_MOTION`` = 5 m from the first), the one nearest the AV at the current step
    (step 49; ties by track id). A window without one is skipped and reported.
  2 SCORED: other non-AV tracks of a dynamic type (vehicle, bus, pedestrian, cyclist, motorcyclist)
    valid at all 110 steps and within ``SCORED_RADIUS`` (30 m) of the AV at the current step (the
    labels reach ~150 m; A2 scores the tracks around the AV).
  1 UNSCORED: the AV, and every other track valid at all 50 history steps.
  0 TRACK_FRAGMENT: the rest.
Track ids: ``"AV"``, and numeric strings numbering the log's track uuids in order of first
appearance (A2 ids are numeric strings); ``sensor_source_<id>.json`` maps them back to the uuids.

Map. The log's map JSON, cropped to the elements (lane segments, crosswalks, drivable areas) with a
vertex within ``map_radius`` (100 m) of the AV's path in the window, element order and fields kept;
each lane gets the A2 ``centerline`` (av2 ``compute_midpoint_line`` of the boundaries, z = 0), which
the sensor maps lack.

Dimension letters: N tracks, S sweeps, G grid steps of the log, T = 110 window steps.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import re
import shutil
import sys

import numpy as np
import pyarrow as pa
import pyarrow.feather as feather
import pyarrow.parquet as pq

from data_prep.raw import RawDataError
from data_prep.readers import argoverse2
from data_prep.readers.argoverse2 import A2_PARQUET_SCHEMA

NUM_STEPS = 110
CURRENT_INDEX = argoverse2.CURRENT_INDEX  # 49
DT_NS = 100_000_000  # the A2 0.1 s grid
DEFAULT_STRIDE = 10
DEFAULT_MAP_RADIUS = 100.0
PARKED_RADIUS = 1.0
FOCAL_MIN_MOTION = 5.0
SCORED_RADIUS = 30.0
EGO_CATEGORY = "EGO_VEHICLE"

_VEHICLE = (
    "REGULAR_VEHICLE",
    "LARGE_VEHICLE",
    "BOX_TRUCK",
    "TRUCK",
    "TRUCK_CAB",
    "VEHICULAR_TRAILER",
    "RAILED_VEHICLE",
)
# Sensor category -> A2 object_type; tuples are (if parked, if moving).
SENSOR_TO_A2: dict[str, str | tuple[str, str]] = {
    **{c: "vehicle" for c in _VEHICLE},
    **{c: "bus" for c in ("BUS", "SCHOOL_BUS", "ARTICULATED_BUS")},
    **{c: "pedestrian" for c in ("PEDESTRIAN", "OFFICIAL_SIGNALER", "WHEELCHAIR")},
    "BICYCLIST": "cyclist",
    "WHEELED_RIDER": "cyclist",
    "MOTORCYCLIST": "motorcyclist",
    "BICYCLE": ("riderless_bicycle", "unknown"),
    "MOTORCYCLE": ("riderless_bicycle", "unknown"),
    "WHEELED_DEVICE": ("static", "unknown"),
    "STROLLER": ("static", "unknown"),
    **{
        c: "static"
        for c in ("BOLLARD", "CONSTRUCTION_CONE", "CONSTRUCTION_BARREL", "SIGN", "STOP_SIGN")
    },
    **{
        c: "construction"
        for c in (
            "MESSAGE_BOARD_TRAILER",
            "TRAFFIC_LIGHT_TRAILER",
            "MOBILE_PEDESTRIAN_CROSSING_SIGN",
        )
    },
    "DOG": "unknown",
    "ANIMAL": "unknown",
}
DYNAMIC_TYPES = ("vehicle", "bus", "pedestrian", "cyclist", "motorcyclist")
FOCAL_TYPES = ("vehicle", "bus")
# Map-file city codes -> A2 ``city`` values.
CITY_NAMES = {
    "PIT": "pittsburgh",
    "MIA": "miami",
    "ATX": "austin",
    "WDC": "washington-dc",
    "PAO": "palo-alto",
    "DTW": "dearborn",
}
_MAP_NAME = re.compile(
    r"log_map_archive_(?P<log>.+?)____(?P<city>[A-Z]+)_city_(?P<map_id>\d+)\.json$"
)

A2_SCHEMA = A2_PARQUET_SCHEMA
_ANNOTATION_COLUMNS = (
    "timestamp_ns",
    "track_uuid",
    "category",
    "qw",
    "qx",
    "qy",
    "qz",
    "tx_m",
    "ty_m",
    "tz_m",
)
_POSE_COLUMNS = ("timestamp_ns", "qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m")


class NoFocalError(RawDataError):
    """A window has no track that can be the focal agent (see the module rules)."""


# --------------------------------------------------------------------------------------------
# Reading a log
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass
class SensorLog:
    """One sensor log on the 0.1 s grid, city frame, float64.

    Attributes:
      log_id: the log folder name.
      city: A2 city name; map_id: the number in the map file name; map_path: the map JSON.
      grid_ns: (G,) int64 grid times (ns).
      uuids: N track uuids (first-appearance order); categories: N sensor categories.
      position: (N, G, 2) box centres, 0 where not valid; heading: (N, G); valid: (N, G) bool.
      velocity: (N, G, 2) finite differences (module rules).
      av_position: (G, 2), av_heading: (G,), av_velocity: (G, 2) from the ego poses.
      sweep_dt: (min, max) seconds between sweeps.
    """

    log_id: str
    city: str
    map_id: int
    map_path: pathlib.Path
    grid_ns: np.ndarray
    uuids: list[str]
    categories: list[str]
    position: np.ndarray
    heading: np.ndarray
    valid: np.ndarray
    velocity: np.ndarray
    av_position: np.ndarray
    av_heading: np.ndarray
    av_velocity: np.ndarray
    sweep_dt: tuple[float, float]


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions (w, x, y, z) -> (..., 3, 3) rotation matrices (normalised first)."""
    q = np.asarray(q, np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def _yaw(rot: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (...,) yaw: the heading of the rotated x-axis in the xy-plane."""
    return np.arctan2(rot[..., 1, 0], rot[..., 0, 0])


def _read_feather(path: pathlib.Path, columns) -> dict[str, np.ndarray]:
    try:
        table = feather.read_table(path)
    except (pa.ArrowException, OSError) as e:
        raise RawDataError(f"{path}: unreadable feather file ({e})") from e
    missing = [c for c in columns if c not in table.column_names]
    if missing:
        raise RawDataError(f"{path}: missing column(s) {missing}")
    out = {}
    for c in columns:
        col = table.column(c)
        if col.null_count:
            raise RawDataError(f"{path}: column {c!r} has {col.null_count} null value(s)")
        out[c] = (
            col.to_numpy()
            if c not in ("track_uuid", "category")
            else np.array(col.to_pylist(), dtype=object)
        )
    for c in columns:
        if out[c].dtype.kind == "f" and not np.all(np.isfinite(out[c])):
            raise RawDataError(f"{path}: column {c!r} has non-finite values")
    return out


def find_log_files(log_dir) -> tuple[pathlib.Path, pathlib.Path, pathlib.Path]:
    """(annotations feather, ego-pose feather, map JSON) of a sensor-log folder.

    ``annotations.feather`` is preferred over ``annotations_with_ego.feather`` (same labels plus
    EGO_VEHICLE rows) when both exist.
    """
    log_dir = pathlib.Path(log_dir)
    if not log_dir.is_dir():
        raise RawDataError(f"{log_dir}: not a directory")
    ann = [
        p
        for p in (log_dir / "annotations.feather", log_dir / "annotations_with_ego.feather")
        if p.is_file()
    ]
    if not ann:
        raise RawDataError(f"{log_dir}: no annotations.feather or annotations_with_ego.feather")
    poses = log_dir / "city_SE3_egovehicle.feather"
    if not poses.is_file():
        raise RawDataError(f"{log_dir}: missing city_SE3_egovehicle.feather")
    maps = sorted((log_dir / "map").glob("log_map_archive_*.json"))
    if len(maps) != 1:
        raise RawDataError(
            f"{log_dir / 'map'}: expected one log_map_archive_*.json, found {len(maps)}"
        )
    return ann[0], poses, maps[0]


def _interp_angle(a0: np.ndarray, a1: np.ndarray, w: np.ndarray) -> np.ndarray:
    d = np.arctan2(np.sin(a1 - a0), np.cos(a1 - a0))
    return np.arctan2(np.sin(a0 + w * d), np.cos(a0 + w * d))


def _bracket(times: np.ndarray, grid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index i with times[i] <= grid < times[i+1] (i = len-2 at the last time) and weight in [0, 1].

    Args:
      times: (S,) increasing int64; grid: (G,) int64 within [times[0], times[-1]].
    """
    i = np.clip(np.searchsorted(times, grid, side="right") - 1, 0, len(times) - 2)
    w = (grid - times[i]).astype(np.float64) / (times[i + 1] - times[i]).astype(np.float64)
    return i, w


def finite_difference_velocity(
    position: np.ndarray, valid: np.ndarray, dt: float = DT_NS / 1e9
) -> np.ndarray:
    """Backward differences where the previous step is valid, else forward, else zero.

    Args:
      position: (..., G, 2); valid: (..., G) bool.

    Returns:
      (..., G, 2) m/s, zero where not valid.
    """
    vel = np.zeros_like(position)
    back = valid[..., 1:] & valid[..., :-1]
    diff = (position[..., 1:, :] - position[..., :-1, :]) / dt  # (..., G-1, 2): step k-1 -> k
    vel[..., 1:, :] = np.where(back[..., None], diff, 0.0)
    # A track's first valid step (no valid predecessor): the forward difference if there is one.
    first = valid.copy()
    first[..., 1:] &= ~valid[..., :-1]
    fwd = np.zeros_like(first)
    fwd[..., :-1] = first[..., :-1] & valid[..., 1:]
    vel[..., :-1, :] = np.where(fwd[..., :-1, None], diff, vel[..., :-1, :])
    return vel


def read_log(log_dir) -> SensorLog:
    """Reads a sensor log and resamples it onto the 0.1 s grid (module rules).

    Raises:
      RawDataError: naming the file (missing files/columns, an annotation sweep without an exact
        ego pose, an unknown category, fewer than 2 sweeps, unreadable map name).
    """
    ann_path, pose_path, map_path = find_log_files(log_dir)
    log_dir = pathlib.Path(log_dir)
    m = _MAP_NAME.search(map_path.name)
    if m is None or m["city"] not in CITY_NAMES:
        raise RawDataError(
            f"{map_path}: map file name does not match "
            f"log_map_archive_<log>____<CITY>_city_<n>.json with a known city code "
            f"{sorted(CITY_NAMES)}"
        )
    ann = _read_feather(ann_path, _ANNOTATION_COLUMNS)
    pose = _read_feather(pose_path, _POSE_COLUMNS)

    keep = ann["category"] != EGO_CATEGORY
    ann = {k: v[keep] for k, v in ann.items()}
    unknown = sorted(set(ann["category"].tolist()) - set(SENSOR_TO_A2))
    if unknown:
        raise RawDataError(
            f"{ann_path}: category(ies) {unknown} not in the sensor -> A2 type "
            f"table (data_prep.readers.av2_sensor.SENSOR_TO_A2)"
        )

    p_order = np.argsort(pose["timestamp_ns"], kind="stable")
    pose = {k: v[p_order] for k, v in pose.items()}
    p_ts = pose["timestamp_ns"].astype(np.int64)
    if np.any(np.diff(p_ts) <= 0):
        raise RawDataError(f"{pose_path}: duplicate timestamps")
    p_rot = quat_to_matrix(np.stack([pose[c] for c in ("qw", "qx", "qy", "qz")], -1))
    p_t = np.stack([pose[c] for c in ("tx_m", "ty_m", "tz_m")], -1)

    sweeps = np.unique(ann["timestamp_ns"].astype(np.int64))
    if sweeps.size < 2:
        raise RawDataError(f"{ann_path}: fewer than 2 sweeps")
    pose_of_sweep = np.searchsorted(p_ts, sweeps)
    bad = (pose_of_sweep >= p_ts.size) | (p_ts[np.minimum(pose_of_sweep, p_ts.size - 1)] != sweeps)
    if bad.any():
        raise RawDataError(
            f"{pose_path}: no ego pose at {int(bad.sum())} annotation timestamp(s), "
            f"e.g. {int(sweeps[bad][0])}"
        )

    # Boxes -> city frame at their own sweep time.
    row_sweep = np.searchsorted(sweeps, ann["timestamp_ns"].astype(np.int64))
    row_pose = pose_of_sweep[row_sweep]
    r_ego = p_rot[row_pose]  # (R, 3, 3)
    local = np.stack([ann[c] for c in ("tx_m", "ty_m", "tz_m")], -1)
    city_xyz = np.einsum("rij,rj->ri", r_ego, local) + p_t[row_pose]
    r_box = quat_to_matrix(np.stack([ann[c] for c in ("qw", "qx", "qy", "qz")], -1))
    city_yaw = _yaw(r_ego @ r_box)

    uuids, first_row, row_track = np.unique(
        ann["track_uuid"], return_index=True, return_inverse=True
    )
    order = np.argsort(first_row, kind="stable")  # first-appearance order
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    row_track = rank[row_track.reshape(-1)]
    uuids = [str(uuids[i]) for i in order]
    n, s = len(uuids), sweeps.size
    categories = [str(ann["category"][first_row[i]]) for i in order]
    for i in range(n):
        cats = set(ann["category"][row_track == i].tolist())
        if len(cats) != 1:
            raise RawDataError(
                f"{ann_path}: track {uuids[i]} has several categories {sorted(cats)}"
            )

    sv = np.zeros((n, s), bool)
    if np.any(np.bincount(row_track * s + row_sweep, minlength=n * s) > 1):
        raise RawDataError(f"{ann_path}: duplicate (track_uuid, timestamp_ns) rows")
    sv[row_track, row_sweep] = True
    sxy = np.zeros((n, s, 2))
    syaw = np.zeros((n, s))
    sxy[row_track, row_sweep] = city_xyz[:, :2]
    syaw[row_track, row_sweep] = city_yaw

    # The 0.1 s grid and interpolation between the bracketing sweeps.
    g = int((sweeps[-1] - sweeps[0]) // DT_NS) + 1
    grid = sweeps[0] + DT_NS * np.arange(g, dtype=np.int64)
    i, w = _bracket(sweeps, grid)
    exact_lo, exact_hi = w == 0.0, w == 1.0
    valid = (sv[:, i] & sv[:, i + 1]) | (sv[:, i] & exact_lo) | (sv[:, i + 1] & exact_hi)
    position = sxy[:, i] + w[:, None] * (sxy[:, i + 1] - sxy[:, i])
    heading = _interp_angle(syaw[:, i], syaw[:, i + 1], np.broadcast_to(w, (n, g)))
    # A grid time exactly on a sweep where only that sweep is labelled: take it as is.
    only_lo = valid & exact_lo & ~sv[:, i + 1]
    only_hi = valid & exact_hi & ~sv[:, i]
    position = np.where(only_lo[..., None], sxy[:, i], position)
    position = np.where(only_hi[..., None], sxy[:, i + 1], position)
    heading = np.where(only_lo, syaw[:, i], np.where(only_hi, syaw[:, i + 1], heading))
    position = position * valid[..., None]
    heading = heading * valid

    # AV from the ego poses (~200 Hz) interpolated at the grid times.
    j, wj = _bracket(p_ts, grid)
    av_xy = p_t[j, :2] + wj[:, None] * (p_t[j + 1, :2] - p_t[j, :2])
    p_yaw = _yaw(p_rot)
    av_heading = _interp_angle(p_yaw[j], p_yaw[j + 1], wj)
    av_valid = np.ones(g, bool)

    dts = np.diff(sweeps) / 1e9
    return SensorLog(
        log_id=log_dir.name,
        city=CITY_NAMES[m["city"]],
        map_id=int(m["map_id"]),
        map_path=map_path,
        grid_ns=grid,
        uuids=uuids,
        categories=categories,
        position=position,
        heading=heading,
        valid=valid,
        velocity=finite_difference_velocity(position, valid),
        av_position=av_xy,
        av_heading=av_heading,
        av_velocity=finite_difference_velocity(av_xy, av_valid),
        sweep_dt=(float(dts.min()), float(dts.max())),
    )


# --------------------------------------------------------------------------------------------
# Windows -> A2 tables
# --------------------------------------------------------------------------------------------


def window_starts(num_grid_steps: int, stride: int = DEFAULT_STRIDE) -> list[int]:
    """Start indices of the 110-step windows of a log with ``num_grid_steps`` grid steps."""
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    return list(range(0, num_grid_steps - NUM_STEPS + 1, stride))


def object_types(categories, position: np.ndarray, valid: np.ndarray) -> list[str]:
    """A2 object types of the tracks of one window (``SENSOR_TO_A2``, parked test per window).

    Args:
      categories: N sensor categories; position: (N, T, 2); valid: (N, T).
    """
    out = []
    for cat, p, v in zip(categories, position, valid):
        rule = SENSOR_TO_A2[cat]
        if isinstance(rule, tuple):
            pts = p[v]
            parked = pts.size == 0 or np.max(np.hypot(*(pts - pts[0]).T)) <= PARKED_RADIUS
            rule = rule[0] if parked else rule[1]
        out.append(rule)
    return out


def assign_categories(
    types, position: np.ndarray, valid: np.ndarray, av_position: np.ndarray, ids
) -> tuple[np.ndarray, int]:
    """A2 object categories of the non-AV tracks of one window (module rules).

    Args:
      types: N A2 types; position: (N, T, 2); valid: (N, T); av_position: (T, 2); ids: N ids.

    Returns:
      (N,) int64 categories and the row of the focal track.

    Raises:
      NoFocalError: no vehicle/bus valid at all steps moves ``FOCAL_MIN_MOTION``.
    """
    types = np.asarray(types, dtype=object)
    full = valid.all(axis=1)
    motion = np.max(np.hypot(*np.moveaxis(position - position[:, :1], -1, 0)), axis=1)
    cand = np.flatnonzero(full & np.isin(types, FOCAL_TYPES) & (motion >= FOCAL_MIN_MOTION))
    if cand.size == 0:
        raise NoFocalError(
            f"no {'/'.join(FOCAL_TYPES)} track valid at all {valid.shape[1]} steps "
            f"moves >= {FOCAL_MIN_MOTION} m"
        )
    dist = np.hypot(*(position[cand, CURRENT_INDEX] - av_position[CURRENT_INDEX]).T)
    focal = int(cand[np.lexsort((np.array([ids[c] for c in cand]), dist))[0]])
    cat = np.zeros(len(types), np.int64)
    cat[valid[:, : CURRENT_INDEX + 1].all(axis=1)] = 1
    near = np.hypot(*(position[:, CURRENT_INDEX] - av_position[CURRENT_INDEX]).T) <= SCORED_RADIUS
    cat[full & near & np.isin(types, DYNAMIC_TYPES)] = 2
    cat[focal] = 3
    return cat, focal


def scenario_id_of(log_id: str, start: int) -> str:
    """Scenario id of the window of ``log_id`` starting at grid step ``start``."""
    return f"{log_id}_w{start:03d}"


def window_table(log: SensorLog, start: int) -> tuple[pa.Table, dict]:
    """The A2 scenario table of the window ``[start, start + 110)``.

    Returns:
      table with ``A2_SCHEMA`` (rows grouped by track in first-appearance order, the AV last,
        timesteps ascending; only valid steps), and info: scenario_id, focal uuid, counts per type
        and category, the uuid of every numeric track id.

    Raises:
      NoFocalError: no focal candidate (see ``assign_categories``).
    """
    sl = slice(start, start + NUM_STEPS)
    if start < 0 or start + NUM_STEPS > log.grid_ns.size:
        raise ValueError(f"{log.log_id}: window {start} exceeds the {log.grid_ns.size} grid steps")
    valid = log.valid[:, sl]
    rows = np.flatnonzero(valid.any(axis=1))
    # First appearance within the window, then log order.
    rows = rows[np.argsort(np.argmax(valid[rows], axis=1), kind="stable")]
    pos, head, vel, valid = (
        log.position[rows, sl],
        log.heading[rows, sl],
        log.velocity[rows, sl],
        valid[rows],
    )
    ids = [str(r) for r in rows]  # numeric strings: the uuid's rank in the log
    cats = [log.categories[r] for r in rows]
    types = object_types(cats, pos, valid)
    av_pos = log.av_position[sl]
    category, focal = assign_categories(types, pos, valid, av_pos, ids)

    sid = scenario_id_of(log.log_id, start)
    n = len(rows)
    t_all = np.arange(NUM_STEPS)
    tr, ts = np.nonzero(valid)
    cols = {
        "track_id": [ids[k] for k in tr] + ["AV"] * NUM_STEPS,
        "object_type": [types[k] for k in tr] + ["vehicle"] * NUM_STEPS,
        "object_category": np.concatenate([category[tr], np.ones(NUM_STEPS, np.int64)]),
        "timestep": np.concatenate([ts, t_all]).astype(np.int64),
        "position_x": np.concatenate([pos[tr, ts, 0], av_pos[:, 0]]),
        "position_y": np.concatenate([pos[tr, ts, 1], av_pos[:, 1]]),
        "heading": np.concatenate([head[tr, ts], log.av_heading[sl]]),
        "velocity_x": np.concatenate([vel[tr, ts, 0], log.av_velocity[sl, 0]]),
        "velocity_y": np.concatenate([vel[tr, ts, 1], log.av_velocity[sl, 1]]),
    }
    num_rows = len(cols["track_id"])
    start_ns = float(log.grid_ns[start])
    cols["observed"] = cols["timestep"] <= CURRENT_INDEX
    const = {
        "scenario_id": sid,
        "start_timestamp": start_ns,
        "end_timestamp": start_ns + (NUM_STEPS - 1) * DT_NS,
        "num_timestamps": NUM_STEPS,
        "focal_track_id": ids[focal],
        "city": log.city,
        "map_id": log.map_id,
        "slice_id": log.log_id,
    }
    arrays = []
    for field in A2_SCHEMA:
        value = cols[field.name] if field.name in cols else [const[field.name]] * num_rows
        arrays.append(pa.array(value, type=field.type))
    table = pa.Table.from_arrays(arrays, schema=A2_SCHEMA)
    info = {
        "scenario_id": sid,
        "log_id": log.log_id,
        "window_start": int(start),
        "start_timestamp_ns": int(log.grid_ns[start]),
        "focal_track_id": ids[focal],
        "focal_uuid": log.uuids[rows[focal]],
        "num_tracks": n + 1,
        "types": {t: types.count(t) for t in sorted(set(types))},
        "categories": {str(c): int(np.sum(category == c)) for c in range(4)},
        "track_uuids": {ids[k]: log.uuids[r] for k, r in enumerate(rows)},
        "sensor_categories": {ids[k]: cats[k] for k in range(n)},
    }
    return table, info


# --------------------------------------------------------------------------------------------
# Map
# --------------------------------------------------------------------------------------------


def _xy(points) -> np.ndarray:
    return np.array([[p["x"], p["y"]] for p in points], np.float64).reshape(-1, 2)


def crop_map(map_json: dict, centres: np.ndarray, radius: float, where: str = "map") -> dict:
    """The A2 map of a window: elements with a vertex within ``radius`` of any of ``centres``.

    Args:
      map_json: the sensor log's map (``lane_segments``, ``pedestrian_crossings``,
        ``drivable_areas``, keyed by id strings).
      centres: (P, 2) city-frame points (the AV path).
      radius: metres.

    Returns:
      New dict in the A2 layout (keys sorted as in A2 files); lanes gain ``centerline`` (midpoint
      line, 10 points, z = 0) when missing. Element order is kept.

    Raises:
      RawDataError: a section is missing, or no lane segment is left.
    """
    centres = np.asarray(centres, np.float64).reshape(-1, 2)
    sections = {
        "lane_segments": ("left_lane_boundary", "right_lane_boundary"),
        "pedestrian_crossings": ("edge1", "edge2"),
        "drivable_areas": ("area_boundary",),
    }
    out = {}
    for name, keys in sections.items():
        if not isinstance(map_json.get(name), dict):
            raise RawDataError(f"{where}: missing or malformed {name!r}")
        kept = {}
        for eid, el in map_json[name].items():
            try:
                pts = np.concatenate([_xy(el[k]) for k in keys])
            except (KeyError, TypeError) as e:
                raise RawDataError(f"{where}: {name} {eid}: malformed geometry ({e!r})") from e
            d2 = np.min(np.sum((pts[:, None] - centres[None]) ** 2, axis=-1))
            if d2 > radius * radius:
                continue
            el = dict(el)
            if name == "lane_segments" and "centerline" not in el:
                left = np.array([[p["x"], p["y"], p.get("z", 0.0)] for p in el[keys[0]]])
                right = np.array([[p["x"], p["y"], p.get("z", 0.0)] for p in el[keys[1]]])
                c = argoverse2.lane_centerline(left, right)
                el["centerline"] = [{"x": float(x), "y": float(y), "z": 0.0} for x, y in c]
            kept[eid] = {k: el[k] for k in sorted(el)}
        out[name] = kept
    if not out["lane_segments"]:
        raise RawDataError(f"{where}: no lane segment within {radius} m of the AV path")
    return {k: out[k] for k in sorted(out)}


# --------------------------------------------------------------------------------------------
# Writing scenario folders
# --------------------------------------------------------------------------------------------


def scenario_files(folder: pathlib.Path, sid: str) -> tuple[pathlib.Path, pathlib.Path]:
    return folder / f"scenario_{sid}.parquet", folder / f"log_map_archive_{sid}.json"


def is_complete(folder: pathlib.Path, sid: str) -> bool:
    """Whether a scenario folder written by ``write_scenario`` is complete (both A2 files)."""
    return all(p.is_file() for p in scenario_files(folder, sid))


def write_scenario(
    out_dir: pathlib.Path, table: pa.Table, map_json: dict, info: dict
) -> pathlib.Path:
    """Writes ``out_dir/<id>/`` (parquet, map JSON, ``sensor_source_<id>.json``) atomically: into a
    hidden temporary folder first, renamed when complete."""
    sid = info["scenario_id"]
    final = out_dir / sid
    tmp = out_dir / f".{sid}.tmp"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    parquet_path, map_path = scenario_files(tmp, sid)
    pq.write_table(table, parquet_path)
    map_path.write_text(json.dumps(map_json))
    (tmp / f"sensor_source_{sid}.json").write_text(json.dumps(info, indent=1, sort_keys=True))
    if final.exists():
        shutil.rmtree(final)
    tmp.rename(final)
    return final


@dataclasses.dataclass
class ConvertSummary:
    """What ``convert_log(s)`` did: written / kept folders and skipped windows (with reasons)."""

    written: list[pathlib.Path] = dataclasses.field(default_factory=list)
    kept: list[pathlib.Path] = dataclasses.field(default_factory=list)
    skipped: list[dict] = dataclasses.field(default_factory=list)
    sweep_dt: dict[str, tuple[float, float]] = dataclasses.field(default_factory=dict)

    @property
    def folders(self) -> list[pathlib.Path]:
        return sorted(self.written + self.kept)


def convert_log(
    log_dir,
    out_dir,
    stride: int = DEFAULT_STRIDE,
    map_radius: float = DEFAULT_MAP_RADIUS,
    overwrite: bool = False,
    summary: ConvertSummary | None = None,
) -> ConvertSummary:
    """Converts every window of one sensor log into A2 scenario folders under ``out_dir``.

    Complete folders of an earlier run are kept (unless ``overwrite``), so reruns resume. Windows
    without a focal candidate are recorded in ``summary.skipped``.
    """
    summary = ConvertSummary() if summary is None else summary
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    log_dir = pathlib.Path(log_dir)
    # The log is read even on a rerun: the number of windows depends on it.
    log = read_log(log_dir)
    summary.sweep_dt[log.log_id] = log.sweep_dt
    starts = window_starts(log.grid_ns.size, stride)
    try:
        with open(log.map_path, "rb") as f:
            full_map = json.load(f)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise RawDataError(f"{log.map_path}: unreadable map JSON ({e})") from e
    for s in starts:
        sid = scenario_id_of(log.log_id, s)
        if not overwrite and is_complete(out_dir / sid, sid):
            summary.kept.append(out_dir / sid)
            continue
        try:
            table, info = window_table(log, s)
        except NoFocalError as e:
            summary.skipped.append({"scenario_id": sid, "reason": str(e)})
            continue
        av_path = log.av_position[s : s + NUM_STEPS]
        map_json = crop_map(full_map, av_path, map_radius, where=str(log.map_path))
        info["map_source"] = log.map_path.name
        info["map_radius_m"] = map_radius
        summary.written.append(write_scenario(out_dir, table, map_json, info))
    return summary


def find_logs(logs_dir) -> list[pathlib.Path]:
    """Sensor-log folders under ``logs_dir`` (a log folder itself, or a folder of logs), sorted."""
    logs_dir = pathlib.Path(logs_dir)
    if not logs_dir.is_dir():
        raise RawDataError(f"{logs_dir}: not a directory")
    if (logs_dir / "city_SE3_egovehicle.feather").is_file():
        return [logs_dir]
    logs = sorted(
        p
        for p in logs_dir.iterdir()
        if p.is_dir() and (p / "city_SE3_egovehicle.feather").is_file()
    )
    if not logs:
        raise RawDataError(f"{logs_dir}: no sensor-log folders (with city_SE3_egovehicle.feather)")
    return logs


def convert_logs(
    logs_dir,
    out_dir,
    stride: int = DEFAULT_STRIDE,
    map_radius: float = DEFAULT_MAP_RADIUS,
    overwrite: bool = False,
    limit: int | None = None,
) -> ConvertSummary:
    """``convert_log`` for every log of ``logs_dir`` (first ``limit`` logs, sorted by id)."""
    summary = ConvertSummary()
    for log_dir in find_logs(logs_dir)[:limit]:
        convert_log(log_dir, out_dir, stride, map_radius, overwrite, summary)
    return summary


# --------------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------------


def add_cli(subparsers) -> None:
    p = subparsers.add_parser(
        "av2-sensor",
        help="Argoverse 2 sensor-dataset logs -> A2 scenario folders",
        description="Convert AV2 sensor logs (annotations*.feather, city_SE3_egovehicle.feather, "
        "map/) into 110-step Argoverse 2 motion-forecasting scenario folders on the "
        "0.1 s grid (rules: data_prep/readers/av2_sensor.py). Prepare them afterwards with "
        "`python -m data_prep av2 --raw OUT ...`.",
    )
    p.add_argument(
        "--logs", required=True, type=pathlib.Path, help="a sensor-log folder or a folder of them"
    )
    p.add_argument("--out", required=True, type=pathlib.Path, help="output folder of scenarios")
    p.add_argument(
        "--stride",
        type=int,
        default=DEFAULT_STRIDE,
        help="grid steps (0.1 s) between window starts (default %(default)s)",
    )
    p.add_argument(
        "--map-radius",
        type=float,
        default=DEFAULT_MAP_RADIUS,
        help="keep map elements within this many metres of the AV path (%(default)s)",
    )
    p.add_argument("--limit", type=int, default=None, help="first N logs (sorted by id)")
    p.add_argument("--overwrite", action="store_true", help="rewrite complete scenario folders")
    p.set_defaults(func=_run_cli)


def _run_cli(args: argparse.Namespace) -> int:
    if args.stride < 1:
        print(f"error: --stride must be >= 1, got {args.stride}", file=sys.stderr)
        return 2
    try:
        s = convert_logs(
            args.logs, args.out, args.stride, args.map_radius, args.overwrite, args.limit
        )
    except RawDataError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    for log_id, (lo, hi) in s.sweep_dt.items():
        print(f"  {log_id}: sweep dt {lo:.4f}-{hi:.4f} s resampled to the 0.1 s grid")
    print(
        f"av2-sensor: {len(s.written)} scenarios written, {len(s.kept)} kept from an earlier "
        f"run, {len(s.skipped)} windows skipped -> {args.out}"
    )
    for sk in s.skipped:
        print(f"  skipped {sk['scenario_id']}: {sk['reason']}")
    if not s.folders:
        print("error: no scenario written", file=sys.stderr)
        return 1
    return 0
