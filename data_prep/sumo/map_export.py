"""SUMO network -> A2 map elements (``log_map_archive_<id>.json`` schema, shared/data/real/README.md).

* Lane segments: every lane that allows passenger cars (VEHICLE), only buses (BUS) or bicycles
  (BIKE); sidewalks and walking areas are not lane segments (A2 has no pedestrian lanes). Normal
  lanes are cut into pieces of about 40 m (``round(edge length / 40)`` pieces, so 27-53 m; shorter
  lanes stay whole; all lanes of an edge are cut at the same fractions so neighbours line up).
  Junction-internal lanes are one segment each, ``is_intersection`` True.
  Boundaries: the piece's centre polyline offset by +-width/2 (left = +). Marks: between lanes of one
  direction DASHED_WHITE; the leftmost lane of a two-way road DOUBLE_SOLID_YELLOW; road edges and
  bike-lane borders SOLID_WHITE; junction-internal lanes NONE.
  Neighbours: the adjacent non-sidewalk lane of the same edge and piece. Predecessors/successors:
  the adjacent pieces of a lane, and across junctions SUMO's connections (lane -> internal lane ->
  lane).
* Pedestrian crossings: SUMO crossing edges; edge1 / edge2 are the crossing centreline offset by
  +-width/2 (2 points each, along the walking direction).
* Drivable areas: union of the VEHICLE/BUS lane surfaces and of the junction shapes; bike lanes and
  sidewalks are excluded. Holes are dropped (A2 polygons have none).

All coordinates are SUMO network coordinates (metres); z = 0.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import shapely
from shapely.geometry import LineString, Polygon, box

PIECE_LENGTH = 40.0


@dataclasses.dataclass
class Segment:
    """One A2 lane segment in global coordinates."""

    id: int
    lane_type: str
    centre: np.ndarray  # (K, 2)
    left: np.ndarray
    right: np.ndarray
    left_mark: str
    right_mark: str
    is_intersection: bool
    left_neighbor: int | None = None
    right_neighbor: int | None = None
    predecessors: list[int] = dataclasses.field(default_factory=list)
    successors: list[int] = dataclasses.field(default_factory=list)


@dataclasses.dataclass
class NetMap:
    """All map elements of a network (cropped per scene by ``crop``)."""

    segments: list[Segment]
    crossings: list[tuple[int, np.ndarray, np.ndarray]]  # (id, edge1 (2,2), edge2 (2,2))
    drivable: shapely.Geometry


def lane_type_of(lane) -> str | None:
    """A2 lane type of a SUMO lane, or None when it is not an A2 lane segment."""
    if lane.allows("passenger"):
        return "VEHICLE"
    if lane.allows("bus"):
        return "BUS"
    if lane.allows("bicycle") and not lane.allows("pedestrian"):
        return "BIKE"
    return None


def _offset(line: LineString, dist: float) -> np.ndarray:
    """Polyline offset to the left (dist > 0) or right, same direction as ``line``."""
    off = line.offset_curve(dist, join_style="mitre", mitre_limit=4.0)
    if off.is_empty or off.geom_type != "LineString" or len(off.coords) < 2:
        # Degenerate (very short / folded) piece: shift the end points along the mean normal.
        xy = np.asarray(line.coords)
        d = xy[-1] - xy[0]
        n = np.array([-d[1], d[0]]) / max(np.hypot(*d), 1e-9)
        return xy[[0, -1]] + dist * n
    return np.asarray(off.coords)


def _clean(shape: np.ndarray) -> np.ndarray:
    """Drops consecutive duplicate points (SUMO shapes may repeat a point, 3-D nets lose z)."""
    keep = np.concatenate([[True], np.hypot(*np.diff(shape, axis=0).T) > 1e-6])
    return shape[keep]


def _pieces(shape: np.ndarray, n: int) -> list[np.ndarray]:
    """Cuts a polyline into ``n`` pieces of equal arc length (each with >= 2 points)."""
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(shape, axis=0).T))])
    out = []
    for k in range(n):
        a, b = s[-1] * k / n, s[-1] * (k + 1) / n
        inner = (s > a + 1e-9) & (s < b - 1e-9)
        ends = np.stack([np.interp([a, b], s, shape[:, 0]), np.interp([a, b], s, shape[:, 1])], -1)
        out.append(np.concatenate([ends[:1], shape[inner], ends[1:]]))
    return out


def _has_opposite(edge) -> bool:
    a, b = edge.getFromNode(), edge.getToNode()
    return any(e.getToNode() is a for e in b.getOutgoing())


def build_net_map(net) -> NetMap:
    """All lane segments, crossings and the drivable-area union of a sumolib net (read with
    ``withInternal=True``)."""
    segments: list[Segment] = []
    seg_of: dict[tuple[str, int], int] = {}  # (lane id, piece) -> index into segments
    pieces_of: dict[str, int] = {}
    surfaces = []
    next_id = 100000
    for edge in net.getEdges(withInternal=True):
        func = edge.getFunction()
        if func in ("crossing", "walkingarea"):
            continue
        internal = func == "internal"
        lanes = edge.getLanes()
        n = 1 if internal else max(1, int(round(edge.getLength() / PIECE_LENGTH)))
        types = [lane_type_of(l) for l in lanes]
        two_way = (not internal) and _has_opposite(edge)
        for i, lane in enumerate(lanes):
            lt = types[i]
            if lt is None or len(lane.getShape()) < 2:
                continue
            shape = _clean(np.asarray(lane.getShape(), dtype=np.float64)[:, :2])
            if len(shape) < 2 or np.hypot(*(shape[-1] - shape[0])) + 0.0 < 1e-3 and len(shape) < 3:
                continue
            w = float(lane.getWidth())
            if lt != "BIKE":
                surfaces.append(LineString(shape).buffer(w / 2, cap_style="flat"))
            left_type = types[i + 1] if i + 1 < len(lanes) else None
            right_type = types[i - 1] if i > 0 else None
            if internal:
                lm = rm = "NONE"
            else:
                if left_type is not None:
                    lm = "DASHED_WHITE" if (left_type == lt) else "SOLID_WHITE"
                else:
                    lm = "DOUBLE_SOLID_YELLOW" if two_way and lt != "BIKE" else "SOLID_WHITE"
                rm = "DASHED_WHITE" if (right_type == lt) else "SOLID_WHITE"
            pieces_of[lane.getID()] = n
            for k, piece in enumerate(_pieces(shape, n)):
                line = LineString(piece)
                seg_of[(lane.getID(), k)] = len(segments)
                segments.append(
                    Segment(
                        id=next_id,
                        lane_type=lt,
                        centre=piece,
                        left=_offset(line, w / 2),
                        right=_offset(line, -w / 2),
                        left_mark=lm,
                        right_mark=rm,
                        is_intersection=internal,
                    )
                )
                next_id += 1
        # Neighbours (same edge, same piece).
        for i, lane in enumerate(lanes):
            for k in range(n):
                s = seg_of.get((lane.getID(), k))
                if s is None:
                    continue
                if i + 1 < len(lanes) and (lanes[i + 1].getID(), k) in seg_of:
                    segments[s].left_neighbor = segments[seg_of[(lanes[i + 1].getID(), k)]].id
                if i > 0 and (lanes[i - 1].getID(), k) in seg_of:
                    segments[s].right_neighbor = segments[seg_of[(lanes[i - 1].getID(), k)]].id

    def link(a: int | None, b: int | None) -> None:
        if a is None or b is None:
            return
        if segments[b].id not in segments[a].successors:
            segments[a].successors.append(segments[b].id)
        if segments[a].id not in segments[b].predecessors:
            segments[b].predecessors.append(segments[a].id)

    for lane_id, n in pieces_of.items():
        for k in range(n - 1):
            link(seg_of[(lane_id, k)], seg_of[(lane_id, k + 1)])
    # Across junctions: lane -> internal lane(s) -> lane. SUMO splits some internal lanes in two;
    # each internal lane's own connection then points at the next internal lane (its "via").
    for edge in net.getEdges(withInternal=True):
        for lane in edge.getLanes():
            if lane.getID() not in pieces_of:
                continue
            last = seg_of[(lane.getID(), pieces_of[lane.getID()] - 1)]
            for conn in lane.getOutgoing():
                via = conn.getViaLaneID()
                target = via if via and via in pieces_of else conn.getToLane().getID()
                if target in pieces_of and target != lane.getID():
                    link(last, seg_of[(target, 0)])

    crossings = []
    for k, edge in enumerate(
        e for e in net.getEdges(withInternal=True) if e.getFunction() == "crossing"
    ):
        lane = edge.getLanes()[0]
        shape = np.asarray(lane.getShape(), dtype=np.float64)[:, :2]
        if len(shape) < 2:
            continue
        line = LineString(shape[[0, -1]])
        w = float(lane.getWidth())
        crossings.append(
            (900000 + k, _offset(line, w / 2)[[0, -1]], _offset(line, -w / 2)[[0, -1]])
        )
    for node in net.getNodes():
        shape = node.getShape()
        if len(shape) >= 3 and any(
            lane_type_of(c.getFromLane()) in ("VEHICLE", "BUS") for c in node.getConnections()
        ):
            poly = Polygon(np.asarray(shape, dtype=np.float64)[:, :2]).buffer(0)
            if not poly.is_empty:
                surfaces.append(poly)
    drivable = shapely.union_all(surfaces) if surfaces else shapely.GeometryCollection()
    return NetMap(segments=segments, crossings=crossings, drivable=drivable)


def _pts(xy: np.ndarray) -> list[dict]:
    return [{"x": round(float(x), 3), "y": round(float(y), 3), "z": 0.0} for x, y in xy]


def crop(net_map: NetMap, bounds: tuple[float, float, float, float]) -> dict:
    """A2 map JSON (dict) of the elements touching ``bounds`` = (xmin, ymin, xmax, ymax)."""
    x0, y0, x1, y1 = bounds

    def inside(xy: np.ndarray) -> bool:
        return bool(
            np.any((xy[:, 0] >= x0) & (xy[:, 0] <= x1) & (xy[:, 1] >= y0) & (xy[:, 1] <= y1))
        )

    keep = [s for s in net_map.segments if inside(s.centre)]
    ids = {s.id for s in keep}
    lanes = {}
    for s in keep:
        lanes[str(s.id)] = {
            "id": s.id,
            "is_intersection": s.is_intersection,
            "lane_type": s.lane_type,
            "left_lane_boundary": _pts(s.left),
            "right_lane_boundary": _pts(s.right),
            "left_lane_mark_type": s.left_mark,
            "right_lane_mark_type": s.right_mark,
            "left_neighbor_id": s.left_neighbor if s.left_neighbor in ids else None,
            "right_neighbor_id": s.right_neighbor if s.right_neighbor in ids else None,
            "predecessors": [p for p in s.predecessors if p in ids],
            "successors": [q for q in s.successors if q in ids],
            "centerline": _pts(s.centre),
        }
    crossings = {}
    for cid, e1, e2 in net_map.crossings:
        if inside(np.concatenate([e1, e2])):
            crossings[str(cid)] = {"id": cid, "edge1": _pts(e1), "edge2": _pts(e2)}
    areas = {}
    # Clip the drivable area to the box grown to cover every kept element, so that no kept lane
    # sticks out of it.
    pts = [x for s in keep for x in (s.left, s.right)] + [np.array([[x0, y0], [x1, y1]])]
    allp = np.concatenate(pts)
    lo, hi = allp.min(0) - 1.0, allp.max(0) + 1.0
    clipped = net_map.drivable.intersection(box(lo[0], lo[1], hi[0], hi[1]))
    polys = [g for g in getattr(clipped, "geoms", [clipped]) if g.geom_type == "Polygon"]
    for k, poly in enumerate(p for p in polys if not p.is_empty and p.area > 1.0):
        ring = np.asarray(poly.exterior.coords)[:-1]  # open ring, as A2 stores it
        areas[str(800000 + k)] = {"id": 800000 + k, "area_boundary": _pts(ring)}
    return {"drivable_areas": areas, "lane_segments": lanes, "pedestrian_crossings": crossings}
