"""The scene record: the one format data prep writes, shards store and every later stage reads.

A *scene record* is a ``dict`` with the fields below, for one scenario, padded to fixed sizes with
validity masks. Geometry is in the **scene frame** (origin = focal agent's position at the current
step, x-axis = its heading; reference-notes §0) unless a field says otherwise; ``global_origin`` and
``global_theta`` map it back (``p_global = R(global_theta) p_scene + global_origin``).

Dimension letters: A agents (``max_agents``), M map elements (``max_map_elements``), TH history steps
(50), TF future steps (60 for A2, 41 for homogenized WOMD, 80 for native WOMD), T = TH + TF,
PH / PF / Q history / future / map control points (degree + 1).

Invalid (padded) slots hold zeros (``False`` for masks, ``-1`` for indices/types where stated) so a
masked computation never sees garbage.

Fixed-size fields are what training and sampling batch with ``vmap``; the variable-length fields
(ids, metric map geometry) serve post-processing and evaluation and are never batched on device.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping

import numpy as np

SCHEMA_VERSION = 1

# reference-notes §2.1: object_type index.
AGENT_TYPES = (
    "vehicle",
    "pedestrian",
    "motorcyclist",
    "cyclist",
    "bus",
    "static",
    "background",
    "construction",
    "riderless_bicycle",
    "unknown",
)
# A2 object_category / reference-notes §2.1 track_category.
TRACK_CATEGORIES = ("TRACK_FRAGMENT", "UNSCORED_TRACK", "SCORED_TRACK", "FOCAL_TRACK")
# reference-notes §2.7.
MAP_TYPES = ("VEHICLE", "BIKE", "BUS", "PEDESTRIAN")
BOUNDARY_TYPES = (
    "DASH_SOLID_YELLOW",
    "DASH_SOLID_WHITE",
    "DASHED_WHITE",
    "DASHED_YELLOW",
    "DOUBLE_SOLID_YELLOW",
    "DOUBLE_SOLID_WHITE",
    "DOUBLE_DASH_YELLOW",
    "DOUBLE_DASH_WHITE",
    "SOLID_YELLOW",
    "SOLID_WHITE",
    "SOLID_DASH_WHITE",
    "SOLID_DASH_YELLOW",
    "SOLID_BLUE",
    "NONE",
    "UNKNOWN",
    "CROSSWALK",
    "CENTERLINE",
)
INTERSECTION_FLAGS = ("TRUE", "FALSE", "NONE")  # mapel_is_intersection: 0 True, 1 False, 2 None

# Kinds of variable-length metric map features (field ``map_features``).
MAP_FEATURE_KINDS = (
    "drivable_area",
    "crosswalk",
    "road_edge",
    "road_line",
    "lane_center",
    "stop_sign",
    "speed_bump",
    "driveway",
)


@dataclasses.dataclass(frozen=True)
class SceneSizes:
    """Static sizes of a scene record; the shard manifest stores them and the loader checks them
    against the model config."""

    max_agents: int = 64
    max_map_elements: int = 160
    hist_steps: int = 50
    fut_steps: int = 60
    hist_degree: int = 5
    fut_degree: int = 6
    map_degree: int = 3

    @property
    def total_steps(self) -> int:
        return self.hist_steps + self.fut_steps

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "SceneSizes":
        return cls(**{f.name: int(d[f.name]) for f in dataclasses.fields(cls)})


def fixed_fields(sizes: SceneSizes) -> dict[str, tuple[np.dtype, tuple[int, ...]]]:
    """Name -> (dtype, shape) of every fixed-size field of a scene record."""
    a, m = sizes.max_agents, sizes.max_map_elements
    th, tf, t = sizes.hist_steps, sizes.fut_steps, sizes.total_steps
    ph, pf, q = sizes.hist_degree + 1, sizes.fut_degree + 1, sizes.map_degree + 1
    f32, i32, b = np.dtype(np.float32), np.dtype(np.int32), np.dtype(bool)
    return {
        # --- agents ---
        "agent_valid": (b, (a,)),  # slot holds a real agent
        "agent_type": (i32, (a,)),  # AGENT_TYPES index; -1 padded
        "agent_category": (i32, (a,)),  # TRACK_CATEGORIES index; -1 padded
        "av_index": (i32, ()),  # row of the AV ("AV" track / WOMD SDC)
        "focal_index": (i32, ()),  # row of the focal agent (scene-frame origin)
        "agent_x": (
            f32,
            (a, th, 5),
        ),  # [x, y, heading, vx, vy], 0 where unobserved; heading unwrapped
        "agent_y": (f32, (a, tf, 5)),  # same for the future steps
        "agent_x_mask": (b, (a, th)),  # observed per history step; [:, -1] = current-observed
        "agent_y_mask": (b, (a, tf)),
        "agent_time_window": (f32, (a, 2)),  # first/last observed history time (s from scene start)
        "agent_cps_hist": (f32, (a, ph, 2)),  # tracker control points, oldest -> current
        "agent_cps_fut": (f32, (a, pf, 2)),  # Bayesian future fit; zeros where has_future_fit False
        "agent_has_future_fit": (b, (a,)),
        "agent_size": (f32, (a, 3)),  # box length, width, height (m) at the current step
        "agent_z": (f32, (a, t)),  # elevation per step (0 for A2)
        # --- map elements (model input) ---
        "map_valid": (b, (m,)),
        "map_ids": (np.dtype(np.int64), (m,)),
        "map_cps": (f32, (m, 3, q, 2)),  # [left boundary, right boundary, centreline]
        "map_type": (i32, (m,)),  # MAP_TYPES index; -1 padded
        "map_boundary_type": (i32, (m, 2)),  # BOUNDARY_TYPES index (left, right)
        "map_is_intersection": (i32, (m,)),  # INTERSECTION_FLAGS index
        # --- scene ---
        "global_origin": (np.dtype(np.float64), (2,)),
        "global_theta": (np.dtype(np.float64), ()),
        "timestamps": (np.dtype(np.float64), (t,)),  # seconds from scenario start
        "num_agents_total": (i32, ()),  # before truncation to max_agents
        "num_map_elements_total": (i32, ()),
    }


# Variable-length fields (stored as pyarrow list/struct columns; never batched on device):
#   scenario_id: str
#   agent_ids: list[str] of length A ("" for padded slots; "AV" for the A2 AV)
#   map_features: list of {"kind": str in MAP_FEATURE_KINDS, "id": int, "xy": float32 (N, 2)
#                 scene frame, "z": float32 (N,) or empty}
#   traffic_signals: list of {"lane_id": int, "states": int8 (T,), "stop_xy": float32 (2,)}
#                    (WOMD only; empty for A2)
#   source: dict[str, str] (dataset, file name, layout, ...), JSON-serialisable
VARIABLE_FIELDS = ("scenario_id", "agent_ids", "map_features", "traffic_signals", "source")


class RecordError(ValueError):
    """A scene record does not match the schema."""


def validate_record(record: Mapping[str, Any], sizes: SceneSizes, where: str = "record") -> None:
    """Raises ``RecordError`` naming the field if the record does not match ``sizes``."""
    for name, (dtype, shape) in fixed_fields(sizes).items():
        if name not in record:
            raise RecordError(f"{where}: missing field {name!r}")
        arr = np.asarray(record[name])
        if arr.shape != shape:
            raise RecordError(f"{where}: field {name!r} has shape {arr.shape}, expected {shape}")
        if arr.dtype != dtype:
            raise RecordError(f"{where}: field {name!r} has dtype {arr.dtype}, expected {dtype}")
        if arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
            raise RecordError(f"{where}: field {name!r} has non-finite values")
    for name in VARIABLE_FIELDS:
        if name not in record:
            raise RecordError(f"{where}: missing field {name!r}")
    if len(record["agent_ids"]) != sizes.max_agents:
        raise RecordError(
            f"{where}: agent_ids has {len(record['agent_ids'])} entries, "
            f"expected {sizes.max_agents}"
        )


def empty_record(sizes: SceneSizes) -> dict[str, Any]:
    """A record with every field at its padded value (indices/types -1, everything else 0)."""
    rec: dict[str, Any] = {}
    for name, (dtype, shape) in fixed_fields(sizes).items():
        fill = -1 if name in ("agent_type", "agent_category", "map_type") else 0
        rec[name] = np.full(shape, fill, dtype=dtype)
    rec.update(
        scenario_id="",
        agent_ids=[""] * sizes.max_agents,
        map_features=[],
        traffic_signals=[],
        source={},
    )
    return rec


A2_BOXES = {
    # A2 type -> (WOMD object type, length, width, height), reference-notes §9.3: the boxes of
    # the metric scenes (epd_jax.metrics) and the default agent sizes of data prep.
    "vehicle": (1, 4.8, 2.0, 1.0),
    "bus": (1, 12.0, 2.5, 2.5),
    "pedestrian": (2, 0.6, 0.6, 1.7),
    "motorcyclist": (3, 2.0, 0.6, 1.7),
    "cyclist": (3, 2.0, 0.6, 1.7),
    "unknown": (0, 0.5, 0.5, 1.0),
    "static": (4, 0.5, 0.5, 1.0),
    "background": (4, 0.5, 0.5, 1.0),
    "construction": (4, 0.5, 0.5, 1.0),
    "riderless_bicycle": (4, 0.5, 0.5, 1.0),
}
