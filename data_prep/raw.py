"""The raw-scene type every dataset reader produces (global frame, float64, unpadded).

Readers (``argoverse2``, ``waymo``, ``sumo`` via the A2 format, ``av2_sensor``) turn their files into
one ``RawScene``; ``data_prep.scene`` fits it and turns it into a padded scene record
(``epd_jax.schema``). Nothing here is padded or fitted.

Dimension letters: N tracks, T time steps of the scenario (110 for A2, 91 for WOMD), K points of a
polyline.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np


class RawDataError(ValueError):
    """Malformed or unusable raw input; the message names the file and the problem."""


@dataclasses.dataclass
class RawTracks:
    """All tracks of a scenario, global frame.

    Attributes:
      ids: N track ids as strings (A2: "AV" for the ego vehicle; WOMD: str(int id)).
      object_type: (N,) int32 index into ``epd_jax.schema.AGENT_TYPES``.
      category: (N,) int32 index into ``epd_jax.schema.TRACK_CATEGORIES``.
      position: (N, T, 2) float64 box centre, 0 where not valid.
      heading: (N, T) float64 yaw (rad), 0 where not valid.
      velocity: (N, T, 2) float64 m/s, 0 where not valid.
      valid: (N, T) bool observed / valid.
      size: (N, 3) float64 length, width, height at the current step (NaN if the dataset has none,
        e.g. A2; the scene builder then uses the per-type boxes of reference-notes §9.3).
      z: (N, T) float64 elevation (0 for A2).
    """

    ids: list[str]
    object_type: np.ndarray
    category: np.ndarray
    position: np.ndarray
    heading: np.ndarray
    velocity: np.ndarray
    valid: np.ndarray
    size: np.ndarray
    z: np.ndarray

    @property
    def num_tracks(self) -> int:
        return len(self.ids)


@dataclasses.dataclass
class LaneSegment:
    """A lane segment (A2) or lane (WOMD), global frame.

    Attributes:
      id: element id.
      lane_type: index into ``epd_jax.schema.MAP_TYPES``.
      left, right: (K, 2) boundaries (None for WOMD, which has centre polylines only).
      centerline: (K, 2) centre polyline (A2: derived from the boundaries by the reader).
      left_mark, right_mark: index into ``epd_jax.schema.BOUNDARY_TYPES``.
      is_intersection: index into ``epd_jax.schema.INTERSECTION_FLAGS``.
      extra: dataset-specific attributes (neighbours, predecessors, WOMD speed limit, ...).
    """

    id: int
    lane_type: int
    centerline: np.ndarray
    left: np.ndarray | None = None
    right: np.ndarray | None = None
    left_mark: int = 14  # UNKNOWN
    right_mark: int = 14
    is_intersection: int = 2  # NONE
    extra: dict[str, Any] = dataclasses.field(default_factory=dict)


@dataclasses.dataclass
class Crosswalk:
    """A pedestrian crossing: two edges of 2+ points along the walking direction (A2), or the
    polygon (WOMD; ``edge1``/``edge2`` then derived by the homogenization)."""

    id: int
    edge1: np.ndarray | None = None  # (K, 2)
    edge2: np.ndarray | None = None  # (K, 2)
    polygon: np.ndarray | None = None  # (K, 2)


@dataclasses.dataclass
class RawMap:
    """Map of a scenario, global frame.

    ``features`` holds metric geometry not used as model input, as
    ``{"kind": one of epd_jax.schema.MAP_FEATURE_KINDS, "id": int, "xy": (K, 2), "z": (K,) or None}``
    (drivable-area polygons for A2; road edges, road lines, stop signs, ... for WOMD).
    ``signals`` (WOMD) holds ``{"lane_id": int, "states": (T,) int8, "stop_xy": (2,)}``.
    """

    lanes: list[LaneSegment]
    crosswalks: list[Crosswalk]
    features: list[dict[str, Any]] = dataclasses.field(default_factory=list)
    signals: list[dict[str, Any]] = dataclasses.field(default_factory=list)


@dataclasses.dataclass
class RawScene:
    """One scenario as read from disk.

    Attributes:
      scenario_id: dataset scenario id.
      dataset: "argoverse2" | "waymo" (selects the prior files).
      timestamps: (T,) float64 seconds from the scenario start.
      current_index: index of the current step (49 for A2 and homogenized WOMD).
      tracks: all tracks.
      av_index: row of the AV / SDC in ``tracks``.
      focal_index: row of the focal track in ``tracks`` (A2: ``focal_track_id``; WOMD: chosen by
        the homogenization).
      map: the map.
      source: provenance (file paths, record index, city, ...), JSON-serialisable.
    """

    scenario_id: str
    dataset: str
    timestamps: np.ndarray
    current_index: int
    tracks: RawTracks
    av_index: int
    focal_index: int
    map: RawMap
    source: dict[str, Any] = dataclasses.field(default_factory=dict)
