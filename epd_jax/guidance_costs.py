"""Guidance costs for controllable scene generation (issue 17, part 1): pure, differentiable JAX
functions of a batch of sampled futures, one scalar per sample, for a guided sampler to
differentiate (``jax.grad`` inside its ``lax.scan``).

Inputs:
  * ``futures``: a mapping with ``traj`` (S, A, T, 2) positions (m) and ``heading`` (S, A, T)
    (rad) in the **scene frame** (the sampler's ``traj_scene`` / ``heading_scene``: focal agent's
    current pose at the origin, x-axis along its heading; ``p_global = R(global_theta) p_scene +
    global_origin``), steps 1..T after the current one (0.1 s .. 6 s at 10 Hz); optionally ``vel``
    (S, A, T, 2) m/s (``vel_scene``) and ``heading_dir`` (S, A, T, 2), the unit vectors
    (cos, sin) of ``heading``, which the box costs then use in place of cos / sin of the angle
    (the guided sampler passes them: its headings come from the decoded velocities, and
    v / |v| is cheaper to compute and differentiate than cos / sin of atan2(v); the two must
    agree). ``scene_futures(outputs)`` picks these from a sampler output.
  * ``scene``: a ``GuidanceScene`` (below), built once per scene on the host by
    ``guidance_scene(record)``. Every field has a fixed, padded shape with a mask, so one compiled
    function serves every scene of the same sizes; it is a pytree (batch scenes with ``vmap``).

Costs (``COSTS[name](futures, scene, **params) -> (S,)``; each sums over agents and steps; masked
agents, i.e. padded / invalid ones or those outside the cost's ``agents`` selection, contribute
exactly nothing, with zero gradient, whatever their trajectories hold):
  * ``collision`` (m^2): every box (length L, width W) is covered by n = clip(ceil(L / W), 1,
    n_discs) discs centred on its long axis at offsets ((2k + 1) / n - 1) L / 2, each of radius
    r = sqrt((L / 2n)^2 + (W / 2)^2), the circumscribed circle of its 1/n slice of the box, so the
    union covers the box (overlapping boxes always cost > 0; boxes closer than the cover's
    overhang, up to r - W / 2 to the side, do too). Cost: the sum over disc pairs of different
    agents (each agent pair once), and steps, of max(r_i + r_j + margin - |c_i - c_j|, 0)^2.
  * ``offroad`` (m^2): sum over steps and the 4 box corners (or the centre) of
    max(d + margin, 0)^2, with d the signed distance to the road edge, **> 0 off-road**: the sign
    convention and geometry of the metric's ``metrics.features.distance_to_road_edge`` (road on
    the left of each road-edge polyline; sign from the nearest segment's side, with the convexity
    rule at segment ends; topology from ``metrics.features.road_edge_segments``), in 2D (see
    ``road_edge_signed_distance``). The metric takes the max over corners; the sum is smoother.
  * ``goal`` (m, or m^2 with ``squared``): |p_a(t) - xy| for agent(s) ``agent`` at step index ``t``
    (default: the last step).
  * ``speed`` ((m/s)^2): sum over steps of max(|v| - limit, 0)^2, with v = ``vel`` when given, else
    finite differences of the positions (below).
  * ``comfort`` ((m/s^2)^2 + jerk_weight (m/s^3)^2): squared excess of the longitudinal
    acceleration and jerk outside ``epd_jax.comfort.AGGRESSIVE_BANDS`` (nuPlan's comfort bounds),
    from finite differences as ``plots.kinematics`` defines them: v_k = (p_k - p_{k-1}) / dt with
    p_0 the current position, v_lon = v . (cos h_k, sin h_k), a = diff(v_lon) / dt,
    j = diff(a) / dt. Only the defined differences are penalised (a at steps 2..T, j at 3..T);
    the plot pads a = 0 at step 1, which would make any initial acceleration a jerk spike.
  * ``lane`` (m^2): sum over steps of max(d - tolerance, 0)^2, d the distance of the agent's
    centre to the nearest lane-centreline segment (polylines of the map elements' cubic
    centrelines, crosswalks excluded); a soft-min over segments with ``temperature > 0``.

``total_cost(futures, scene, weights, params)`` is the weighted sum of the named costs.

Smoothing: every penalty is a squared hinge max(x, 0)^2 of a violation x: exactly zero for samples
that satisfy the constraint (guidance leaves them alone, unlike softplus, which pushes every
sample everywhere), with a continuous gradient 2 max(x, 0) that grows with the violation. Norms
are "safe" (value sqrt(q) for q > 0, else 0, through a double ``where``), so coincident points
(disc centres, a point on a lane or road edge, a reached goal, zero speed) give finite (zero)
gradients instead of 0 / 0. Nearest segments are searched without gradient and the distance is
recomputed for the chosen segment only, so the backward pass costs O(points), not
O(points x segments). Hard minima (nearest segment) are continuous with gradients almost
everywhere; the metric's road-edge sign is discontinuous only beyond the free ends of open
polylines (WOMD road edges), where so is ``offroad``.

Work and memory: ``collision`` compares all disc pairs, O(S T (A K)^2) (K = 3: 35 M pairs for
S = 16, A = 64, T = 60), or each agent's N nearest (``neighbors``), O(S T A N K^2); ``offroad``
searches S A T x 4 corners against the candidate segments of the search tile each falls in
(``edge_search_tiles``: the same nearest segment as a search over every segment, a few dozen
candidates instead of hundreds or thousands of segments), against every segment in a scene built
with ``tiles=None``; ``lane`` searches every lane segment; ``step_stride`` (collision, offroad)
evaluates every k-th step only; ``query_batch`` bounds a search's memory with ``lax.map``
batches. ``road_edge_signed_distance`` and ``lane_distance`` are jitted (eager calls
compile once per shape; inside a caller's jit they are inlined).

Agent selection (``agents``): None = all valid agents, ``"vehicles"`` = valid agents whose type
is a WOMD vehicle in ``schema.A2_BOXES`` (vehicle, bus), or an (A,) bool mask (and-ed with
validity). Defaults: ``collision`` and ``speed`` all valid agents; ``offroad``, ``lane`` and
``comfort`` vehicles only (pedestrians legitimately leave the road and the lanes, and the comfort
bands are ego-vehicle bounds).

Dimension letters: S samples, A agents, T future steps, G road-edge segments (padded), M map
elements, N points per lane polyline, K discs per box.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Callable, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from epd_jax import geometry, polynomials
from epd_jax.comfort import AGGRESSIVE_BANDS
from epd_jax.features import CENTRELINE
from epd_jax.metrics.features import BIG, box_corners, road_edge_segments
from epd_jax.metrics.types import a2_road_edges
from epd_jax.schema import A2_BOXES, AGENT_TYPES, MAP_TYPES

DT = polynomials.FUT_HORIZON / polynomials.NUM_FUTURE_STEPS  # 0.1 s between future steps
DEFAULT_LANE_POINTS = 20  # points per centreline polyline (cubics: well under 0.1 m chord error)
SEGMENT_MULTIPLE = 128  # default padding of the road-edge segment axis
EDGE_TILES = 64  # road-edge search tiles per side (``edge_search_tiles``)
EDGE_TILE_REACH = 120.0  # m around the agents that the tiles cover (20 m/s for 6 s)
MIN_BOX = 1e-2  # m: floor on box sizes inside the costs (padded rows may hold zeros)
WOMD_VEHICLE = 1
PEDESTRIAN_MAP_TYPE = MAP_TYPES.index("PEDESTRIAN")  # crosswalk elements: not lanes

Futures = Mapping[str, Any]


def _register(cls):
    names = [f.name for f in dataclasses.fields(cls)]
    return jax.tree_util.register_dataclass(cls, data_fields=names, meta_fields=[])


@_register
@dataclasses.dataclass(frozen=True)
class GuidanceScene:
    """What the guidance costs read from a scene, scene frame, fixed shapes with masks.

    Attributes:
      agent_valid: (A,) bool real agents (the record's ``agent_valid``).
      agent_is_vehicle: (A,) bool valid agents of a WOMD vehicle type (``schema.A2_BOXES``).
      agent_size: (A, 2) float32 box length, width (m).
      agent_pos: (A, 2) float32 current positions (the sampler's ``agent_pos``: ``agent_x[:, -1]``).
      agent_heading: (A,) float32 current headings (rad).
      edge_start, edge_end: (G, 2) float32 road-edge segments (road on the left).
      edge_valid: (G,) bool.
      edge_prev, edge_next: (G,) int32 index of the neighbouring segment on the same polyline
        (closed rings wrap), -1 for none.
      edge_convex_prev, edge_convex_next: (G,) bool the corner with that neighbour turns left.
      lane_xy: (M, N, 2) float32 centreline points of the lane elements (0 at padding).
      lane_valid: (M, N) bool.
      edge_tile_origin: (2,) float32 lower-left corner of the road-edge search tiles.
      edge_tile_size: () float32 side of one (square) tile, m.
      edge_tile_cand: (NT, NT, K) int32 per tile [row = y, column = x] the segments that can be
        nearest to a point of the tile (ascending, -1 padding; ``edge_search_tiles``); K = 0:
        no tiles, every point searches every segment.
    """

    agent_valid: Any
    agent_is_vehicle: Any
    agent_size: Any
    agent_pos: Any
    agent_heading: Any
    edge_start: Any
    edge_end: Any
    edge_valid: Any
    edge_prev: Any
    edge_next: Any
    edge_convex_prev: Any
    edge_convex_next: Any
    lane_xy: Any
    lane_valid: Any
    edge_tile_origin: Any
    edge_tile_size: Any
    edge_tile_cand: Any


# --------------------------------------------------------------------------------------------
# Host side: scene record -> GuidanceScene
# --------------------------------------------------------------------------------------------

_TYPE_BOX = np.array([A2_BOXES[name][1:3] for name in AGENT_TYPES], np.float32)  # (types, 2)
_TYPE_IS_VEHICLE = np.array([A2_BOXES[name][0] == WOMD_VEHICLE for name in AGENT_TYPES], bool)


def _agent_boxes(record, atype, sizes) -> np.ndarray:
    """(A, 2) length, width: ``sizes`` if given, else the record's ``agent_size``, with the type
    table (``A2_BOXES``; "unknown" for padded rows) wherever a box is missing or not positive."""
    a = len(atype)
    known = atype >= 0
    table = np.where(
        known[:, None],
        _TYPE_BOX[np.clip(atype, 0, len(AGENT_TYPES) - 1)],
        np.asarray(A2_BOXES["unknown"][1:3], np.float32)[None, :],
    )
    if sizes is not None:
        box = np.asarray(sizes, np.float32)
        if box.ndim != 2 or box.shape[0] != a or box.shape[1] not in (2, 3):
            raise ValueError(f"guidance_scene: sizes of shape {box.shape}, expected ({a}, 2 or 3)")
        return np.ascontiguousarray(box[:, :2])
    if "agent_size" not in record:
        return table.astype(np.float32)
    box = np.asarray(record["agent_size"], np.float32)[:, :2].copy()
    bad = ~np.all(box > 0, axis=-1)
    box[bad] = table[bad]
    return box


def _global_road_edges(record) -> list[np.ndarray]:
    """The metric's road edges in the global frame, (k, 3) each (``metrics.scene``'s sources): A2
    (``source.dataset == "argoverse2"``, or no ``road_edge`` features) -> ``a2_road_edges`` of the
    ``drivable_area`` features (merged in the global frame, like the metric: the closing is not
    rotation invariant); WOMD -> the ``road_edge`` features with their z. None -> []."""
    feats = list(record.get("map_features") or [])
    origin = np.asarray(record["global_origin"], np.float64)
    theta = float(record["global_theta"])
    dataset = str(dict(record.get("source") or {}).get("dataset", ""))
    kinds = {f["kind"] for f in feats}
    a2 = dataset == "argoverse2" or (dataset != "waymo" and "road_edge" not in kinds)
    out = []
    for f in feats:
        if f["kind"] != ("drivable_area" if a2 else "road_edge"):
            continue
        xy = geometry.from_frame(np.asarray(f["xy"], np.float64).reshape(-1, 2), origin, theta)
        z = np.asarray(f.get("z") if f.get("z") is not None else [], np.float64).reshape(-1)
        if a2 or len(z) != len(xy):
            z = np.zeros(len(xy))
        out.append(np.concatenate([xy, z[:, None]], 1))
    if a2:
        return a2_road_edges(out) if out else []
    return out


def _edge_segments(record, n_segments: int | None) -> dict[str, np.ndarray]:
    """Road-edge segments in the scene frame, compacted to the valid ones and padded to G."""
    edges = [e for e in _global_road_edges(record) if len(e) >= 2]
    fields = ("start", "end", "valid", "prev", "next", "convex_prev", "convex_next")
    if edges:
        # The metric's padded (E, V, 3) float32 layout, so closedness and convexity match it.
        v = max(len(e) for e in edges)
        pad = np.zeros((len(edges), v, 3), np.float32)
        mask = np.zeros((len(edges), v), bool)
        for i, e in enumerate(edges):
            pad[i, : len(e)] = e
            mask[i, : len(e)] = True
        seg = {k: np.asarray(x) for k, x in road_edge_segments(pad, mask).items()}
        origin = np.asarray(record["global_origin"], np.float64)
        theta = float(record["global_theta"])
        scene_xy = np.zeros((len(edges), v, 2))
        for i, e in enumerate(edges):
            scene_xy[i, : len(e)] = geometry.to_frame(e[:, :2], origin, theta)
        seg["start"] = scene_xy[:, :-1].reshape(-1, 2)
        seg["end"] = scene_xy[:, 1:].reshape(-1, 2)
        keep = np.flatnonzero(seg["valid"])
        new = np.full(len(seg["valid"]), -1, np.int64)
        new[keep] = np.arange(len(keep))
        for k in ("prev", "next"):
            seg[k] = np.where(seg[k] >= 0, new[np.maximum(seg[k], 0)], -1)
        seg = {k: seg[k][keep] for k in fields}
    else:
        keep = np.zeros(0, np.int64)
        seg = {
            "start": np.zeros((0, 2)),
            "end": np.zeros((0, 2)),
            "valid": np.zeros(0, bool),
            "prev": np.zeros(0, np.int64),
            "next": np.zeros(0, np.int64),
            "convex_prev": np.zeros(0, bool),
            "convex_next": np.zeros(0, bool),
        }
    n = len(keep)
    g = (
        n_segments
        if n_segments is not None
        else max(1, -(-n // SEGMENT_MULTIPLE)) * SEGMENT_MULTIPLE
    )
    if g < n:
        raise ValueError(f"guidance_scene: {n} road-edge segments do not fit n_segments={g}")
    fill = {"prev": -1, "next": -1}
    dtypes = {"start": np.float32, "end": np.float32, "prev": np.int32, "next": np.int32}
    out = {}
    for k in fields:
        x = np.asarray(seg[k], dtypes.get(k, bool))
        widths = [(0, g - n)] + [(0, 0)] * (x.ndim - 1)
        out[k] = np.pad(x, widths, constant_values=fill.get(k, 0))
    return out


def _point_segment_np(q, s, e):
    """(Q, 2) points to (G, 2) segments: (Q, G) distances (float64, numpy)."""
    d = e - s
    den = np.sum(d * d, axis=-1)
    a = q[:, None, :] - s[None]
    tau = np.where(den > 0, np.sum(a * d[None], -1) / np.where(den > 0, den, 1.0), 0.0)
    r = a - np.clip(tau, 0.0, 1.0)[..., None] * d[None]
    return np.sqrt(np.sum(r * r, axis=-1))


def edge_search_tiles(
    start,
    end,
    valid,
    agent_pos,
    agent_valid,
    *,
    tiles: int = EDGE_TILES,
    reach: float = EDGE_TILE_REACH,
    slack: float = 0.05,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Candidate lists for the nearest road-edge segment search (host side, numpy).

    A square grid of ``tiles`` x ``tiles`` tiles covers the valid agents' current positions
    expanded by ``reach`` metres on every side (where 6 s futures can go: 120 m is 20 m/s for
    6 s). For a tile with centre c and half-diagonal r, let u be the distance from c to its
    nearest segment; any point p of the tile has its nearest segment within u + 2r of c
    (|c - n(p)| <= |p - n(p)| + r <= |p - s*| + r <= u + 2r), so the segments within
    u + 2r + ``slack`` of c (slack: float32 rounding on the device) hold the nearest segment of
    every point of the tile, ties included: they are kept in ascending order, so a search over
    them picks the same segment as the search over all (first on ties). Points outside the
    grid use the nearest border tile's list: exact only if that list holds their nearest
    segment (``road_edge_signed_distance``).

    Args:
      start, end: (G, 2) segments (scene frame); valid: (G,) bool (only valid ones are listed).
      agent_pos: (A, 2); agent_valid: (A,) bool.

    Returns:
      origin (2,) float32, size () float32, cand (tiles, tiles, K) int32 (-1 padding, K the
      longest list, >= 1); K = 0 (shape (tiles, tiles, 0)) when there is no valid segment.
    """
    start, end = np.asarray(start, np.float64), np.asarray(end, np.float64)
    seg_ok = np.flatnonzero(np.asarray(valid, bool))
    pos = np.asarray(agent_pos, np.float64)[np.asarray(agent_valid, bool)]
    if len(pos) == 0:
        pos = np.zeros((1, 2))
    lo, hi = pos.min(0) - reach, pos.max(0) + reach
    side = float(np.max(hi - lo))
    centre = (lo + hi) / 2
    origin = centre - side / 2
    size = side / tiles
    if len(seg_ok) == 0:
        return (
            origin.astype(np.float32),
            np.float32(size),
            np.zeros((tiles, tiles, 0), np.int32),
        )
    ij = (np.arange(tiles) + 0.5) * size
    cy, cx = np.meshgrid(origin[1] + ij, origin[0] + ij, indexing="ij")
    centres = np.stack([cx.ravel(), cy.ravel()], -1)  # (tiles^2, 2), row-major [y, x]
    s, e = start[seg_ok], end[seg_ok]
    tile_ids, seg_ids = [], []
    for k in range(0, len(centres), 512):  # bounds the (chunk, G) distance block
        d = _point_segment_np(centres[k : k + 512], s, e)
        near = d <= d.min(axis=1, keepdims=True) + 2 * (size * np.sqrt(0.5)) + slack
        r, c = np.nonzero(near)  # row-major: ascending segments within each tile
        tile_ids.append(r + k)
        seg_ids.append(seg_ok[c])
    tile_ids, seg_ids = np.concatenate(tile_ids), np.concatenate(seg_ids)
    counts = np.bincount(tile_ids, minlength=len(centres))
    slot = np.arange(len(tile_ids)) - np.repeat(np.cumsum(counts) - counts, counts)
    cand = np.full((len(centres), int(counts.max())), -1, np.int32)
    cand[tile_ids, slot] = seg_ids
    return origin.astype(np.float32), np.float32(size), cand.reshape(tiles, tiles, -1)


def _lane_polylines(record, lane_points: int):
    """(M, N, 2) centreline points of the non-crosswalk map elements, (M, N) validity."""
    ctrl = np.asarray(record["map_cps"], np.float64)[:, CENTRELINE]  # (M, Q, 2)
    m, q = ctrl.shape[:2]
    taus = np.linspace(0.0, 1.0, int(lane_points))
    pts = polynomials.evaluate(ctrl, polynomials.basis(q - 1, taus))  # (M, N, 2)
    valid = np.asarray(record.get("map_valid", np.ones(m, bool)), bool)
    mtype = np.asarray(record.get("map_type", np.zeros(m, np.int32)), np.int64)
    lane = valid & (mtype >= 0) & (mtype != PEDESTRIAN_MAP_TYPE)
    lane_valid = np.broadcast_to(lane[:, None], pts.shape[:2]).copy()
    return np.where(lane_valid[..., None], pts, 0.0).astype(np.float32), lane_valid


def guidance_scene(
    record: Mapping[str, Any],
    *,
    sizes=None,
    n_segments: int | None = None,
    lane_points: int = DEFAULT_LANE_POINTS,
    tiles: int | None = EDGE_TILES,
) -> GuidanceScene:
    """Builds the ``GuidanceScene`` of a scene record (numpy, on the host, outside jit).

    Args:
      record: scene record (``epd_jax.schema``): agent_valid, agent_x, map_cps, global_origin /
        global_theta; optional agent_type, agent_size, map_valid, map_type, map_features, source.
        Road edges come from ``map_features`` as the metric builds them (``_global_road_edges``);
        a record without them (e.g. the parity scenes) gets no road edge (``offroad`` is then 0).
      sizes: optional (A, 2|3) box length, width (, height) overriding the record's.
      n_segments: padded road-edge segment count G (default: the scene's, rounded up to a
        multiple of 128); pass one value for every scene that shares a compiled function.
      lane_points: N points per centreline polyline.
      tiles: road-edge search tiles per side (``edge_search_tiles``: each point then searches
        its tile's candidate segments, the same nearest segment as a search over all); None: no
        tiles (every point against every segment).

    Returns:
      GuidanceScene of numpy arrays.
    """
    valid = np.asarray(record["agent_valid"], bool)
    a = len(valid)
    atype = np.asarray(record.get("agent_type", np.full(a, -1)), np.int64)
    box = _agent_boxes(record, atype, sizes)
    is_vehicle = valid & (atype >= 0) & _TYPE_IS_VEHICLE[np.clip(atype, 0, len(AGENT_TYPES) - 1)]
    cur = np.asarray(record["agent_x"], np.float32)[:, -1]
    seg = _edge_segments(record, n_segments)
    lane_xy, lane_valid = _lane_polylines(record, lane_points)
    if tiles is None:
        t_origin, t_size, t_cand = np.zeros(2, np.float32), np.float32(1), np.zeros((1, 1, 0))
    else:
        t_origin, t_size, t_cand = edge_search_tiles(
            seg["start"], seg["end"], seg["valid"], cur[:, :2], valid, tiles=int(tiles)
        )
    return GuidanceScene(
        agent_valid=valid,
        agent_is_vehicle=is_vehicle,
        agent_size=box.astype(np.float32),
        agent_pos=np.ascontiguousarray(cur[:, :2]),
        agent_heading=np.ascontiguousarray(cur[:, 2]),
        edge_start=seg["start"],
        edge_end=seg["end"],
        edge_valid=seg["valid"],
        edge_prev=seg["prev"],
        edge_next=seg["next"],
        edge_convex_prev=seg["convex_prev"],
        edge_convex_next=seg["convex_next"],
        lane_xy=lane_xy,
        lane_valid=lane_valid,
        edge_tile_origin=t_origin,
        edge_tile_size=np.float32(t_size),
        edge_tile_cand=np.asarray(t_cand, np.int32),
    )


def scene_futures(outputs: Mapping[str, Any]) -> dict[str, Any]:
    """``traj`` / ``heading`` / ``vel`` of a sampler output (``SampleOutputs`` or a dict with
    ``traj_scene``, ``heading_scene`` and optionally ``vel_scene``), one scene: (S, A, T, ...)."""
    out = {"traj": outputs["traj_scene"], "heading": outputs["heading_scene"]}
    vel = outputs.get("vel_scene")
    if vel is not None:
        out["vel"] = vel
    return out


# --------------------------------------------------------------------------------------------
# Device side: shared pieces
# --------------------------------------------------------------------------------------------


def _safe_sqrt(sq):
    """sqrt(sq) for sq > 0, else 0, with a finite (zero) gradient at 0."""
    pos = sq > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)


def safe_norm(v):
    """(..., 2) -> (...) Euclidean norm with a finite gradient at 0."""
    return _safe_sqrt(v[..., 0] * v[..., 0] + v[..., 1] * v[..., 1])


def _hinge2(x):
    r = jnp.maximum(x, 0.0)
    return r * r


def _inputs(futures: Futures, scene: GuidanceScene):
    """(traj, heading) after shape checks (static)."""
    if "traj" not in futures or "heading" not in futures:
        raise ValueError(f"futures need 'traj' and 'heading', got {sorted(futures)}")
    traj, heading = jnp.asarray(futures["traj"]), jnp.asarray(futures["heading"])
    if not jnp.issubdtype(traj.dtype, jnp.floating):
        traj = traj.astype(jnp.float32)
    heading = heading.astype(traj.dtype)
    a = np.shape(scene.agent_valid)[-1]
    if traj.ndim != 4 or traj.shape[-1] != 2 or traj.shape[1] != a:
        raise ValueError(f"futures['traj'] has shape {traj.shape}, expected (S, {a}, T, 2)")
    if heading.shape != traj.shape[:3]:
        raise ValueError(f"futures['heading'] has shape {heading.shape}, expected {traj.shape[:3]}")
    return traj, heading


def _heading_dir(futures: Futures, heading, mask=None):
    """(cos, sin) of the headings, each (S, A, T), (1, 0) for the agents outside ``mask`` (A,;
    None: every agent kept): ``futures["heading_dir"]`` when given (checked against the
    headings' shape), else computed from ``heading``. Masked before cos / sin, so garbage in a
    masked row (inf) gives no NaN gradient."""
    hd = futures.get("heading_dir")
    if hd is not None:
        hd = jnp.asarray(hd).astype(heading.dtype)
        if hd.shape != heading.shape + (2,):
            raise ValueError(
                f"futures['heading_dir'] has shape {hd.shape}, expected {heading.shape + (2,)}"
            )
    if mask is None:
        return (jnp.cos(heading), jnp.sin(heading)) if hd is None else (hd[..., 0], hd[..., 1])
    m = mask[None, :, None]
    if hd is None:
        h = jnp.where(m, heading, 0.0)
        return jnp.cos(h), jnp.sin(h)
    return jnp.where(m, hd[..., 0], 1.0), jnp.where(m, hd[..., 1], 0.0)


def agent_mask(scene: GuidanceScene, agents=None):
    """(A,) bool: the agents a cost counts (module docstring, "Agent selection")."""
    valid = jnp.asarray(scene.agent_valid, bool)
    if agents is None:
        return valid
    if isinstance(agents, str):
        if agents == "vehicles":
            return valid & jnp.asarray(scene.agent_is_vehicle, bool)
        if agents == "all":
            return valid
        raise ValueError(f"agents={agents!r}: expected None, 'all', 'vehicles' or an (A,) mask")
    m = jnp.asarray(agents)
    if m.shape != valid.shape:
        raise ValueError(f"agents mask of shape {m.shape}, expected {valid.shape}")
    return valid & (m.astype(bool) if m.dtype != bool else m)


def _masked(x, mask):
    """Zeroes masked-out agents of (S, A, ...) values: their entries (even inf / NaN) reach
    nothing, forward or backward."""
    m = mask.reshape((1, -1) + (1,) * (x.ndim - 2))
    return jnp.where(m, x, jnp.zeros((), x.dtype))


def _sum_agents_steps(c, mask):
    """(S, A, T) per-agent-step costs -> (S,), masked agents excluded."""
    return jnp.sum(_masked(c, mask), axis=(1, 2))


def _map_points(fn, q, query_batch: int | None):
    """fn: (2,) -> () over points q (Q, 2), vectorised or in ``lax.map`` batches."""
    if query_batch is None or q.shape[0] <= query_batch:
        return jax.vmap(fn)(q)
    return jax.lax.map(fn, q, batch_size=int(query_batch))


def _point_segment(q, s, e):
    """Point (..., 2) to segments (..., 2): squared distance and the unclipped projection tau."""
    dx, dy = e[..., 0] - s[..., 0], e[..., 1] - s[..., 1]
    ax, ay = q[..., 0] - s[..., 0], q[..., 1] - s[..., 1]
    den = dx * dx + dy * dy
    tau = jnp.where(den > 0, (ax * dx + ay * dy) / jnp.where(den > 0, den, 1.0), 0.0)
    tc = jnp.clip(tau, 0.0, 1.0)
    rx, ry = ax - tc * dx, ay - tc * dy
    return rx * rx + ry * ry, tau


def _nearest(q, s, e, valid):
    """Index of the nearest valid segment (first on ties), searched without gradient."""
    d2, _ = _point_segment(jax.lax.stop_gradient(q)[None, :], s, e)
    return jnp.argmin(jnp.where(valid, d2, jnp.inf))


# --------------------------------------------------------------------------------------------
# Road-edge signed distance
# --------------------------------------------------------------------------------------------


@functools.partial(jax.jit, static_argnames=("query_batch",))
def road_edge_signed_distance(points, scene: GuidanceScene, query_batch: int | None = None):
    """Signed 2D distance of points to the road edge, > 0 off-road (``distance_to_road_edge``'s
    convention: road on the left of each segment; at a segment end the side test combines the
    nearest segment's and its neighbour's with max at convex corners, min at concave ones).

    The nearest segment is the one with the smallest planar distance (first on ties), searched
    among the point's tile's candidates when the scene has search tiles (``edge_search_tiles``:
    the same segment as the search over all, for points inside the tiled square); the metric
    uses a z-stretched 3D distance, identical for A2 (z = 0) and for WOMD wherever road levels do
    not overlap. The sign carries no gradient; the distance is a safe norm.

    Args:
      points: (..., 2) scene frame.
      scene: GuidanceScene.
      query_batch: evaluate the points in ``lax.map`` batches of this size (memory: batch x G).

    Returns:
      (...) distance; -BIG everywhere if the scene has no road edge.
    """
    points = jnp.asarray(points)
    dt = points.dtype
    s = jnp.asarray(scene.edge_start, dt)
    e = jnp.asarray(scene.edge_end, dt)
    valid = jnp.asarray(scene.edge_valid, bool)
    prev_all = jnp.asarray(scene.edge_prev, jnp.int32)
    next_all = jnp.asarray(scene.edge_next, jnp.int32)
    cvx_prev = jnp.asarray(scene.edge_convex_prev, bool)
    cvx_next = jnp.asarray(scene.edge_convex_next, bool)
    if s.shape[0] == 0:
        return jnp.full(points.shape[:-1], -BIG, dt)
    cand_all = jnp.asarray(scene.edge_tile_cand, jnp.int32)  # (NT, NT, K)
    n_tiles = cand_all.shape[0]
    t_org = jnp.asarray(scene.edge_tile_origin, dt)
    t_size = jnp.asarray(scene.edge_tile_size, dt)

    if cand_all.shape[-1] > 0:
        # Each tile's candidates' end points, gathered once per call: a point then reads one
        # contiguous (K, 4) row instead of gathering K segments one by one (4x the speed).
        c_all = jnp.maximum(cand_all, 0)
        tile_seg = jnp.concatenate([s[c_all], e[c_all]], axis=-1)  # (NT, NT, K, 4)
        tile_ok = (cand_all >= 0) & valid[c_all]

    def nearest(q):
        if cand_all.shape[-1] == 0:  # no tiles: every segment
            return _nearest(q, s, e, valid)
        qn = jax.lax.stop_gradient(q)
        ij = jnp.clip(jnp.floor((qn - t_org) / t_size), 0, n_tiles - 1).astype(jnp.int32)
        row = tile_seg[ij[1], ij[0]]  # (K, 4), candidates ascending
        j = _nearest(qn, row[:, :2], row[:, 2:], tile_ok[ij[1], ij[0]])
        return c_all[ij[1], ij[0], j]

    def side(q, k):
        d = e[k] - s[k]
        a = q - s[k]
        return jnp.sign(a[0] * d[1] - a[1] * d[0])

    def one(q):
        k = nearest(q)
        d2, tau = _point_segment(q, s[k], e[k])
        qn = jax.lax.stop_gradient(q)
        tau = jax.lax.stop_gradient(tau)
        prev, nxt = prev_all[k], next_all[k]
        sig = side(qn, k)
        sig_p, sig_n = side(qn, jnp.maximum(prev, 0)), side(qn, jnp.maximum(nxt, 0))
        at_prev = jnp.where(cvx_prev[k], jnp.maximum(sig, sig_p), jnp.minimum(sig, sig_p))
        at_next = jnp.where(cvx_next[k], jnp.maximum(sig, sig_n), jnp.minimum(sig, sig_n))
        sign = jnp.where(
            (tau < 0) & (prev >= 0), at_prev, jnp.where((tau > 1) & (nxt >= 0), at_next, sig)
        )
        return sign * _safe_sqrt(d2)

    flat = points.reshape(-1, 2)
    d = _map_points(one, flat, query_batch).reshape(points.shape[:-1])
    return jnp.where(jnp.any(valid), d, jnp.asarray(-BIG, dt))


@functools.partial(jax.jit, static_argnames=("temperature", "query_batch"))
def lane_distance(points, scene: GuidanceScene, temperature: float = 0.0, query_batch=None):
    """Distance of points (..., 2) to the nearest lane-centreline segment (scene frame), or the
    soft-min -temperature * log sum exp(-d / temperature) over all segments if temperature > 0
    (<= the minimum; costs points x segments in the backward pass too). 0 where there is no lane.
    """
    points = jnp.asarray(points)
    dt = points.dtype
    xy = jnp.asarray(scene.lane_xy, dt)
    lv = jnp.asarray(scene.lane_valid, bool)
    s = xy[:, :-1].reshape(-1, 2)
    e = xy[:, 1:].reshape(-1, 2)
    valid = (lv[:, :-1] & lv[:, 1:]).reshape(-1)
    any_valid = jnp.any(valid)

    def hard(q):
        k = _nearest(q, s, e, valid)
        d2, _ = _point_segment(q, s[k], e[k])
        return _safe_sqrt(d2)

    def soft(q):
        d2, _ = _point_segment(q[None, :], s, e)
        z = jnp.where(valid, -_safe_sqrt(d2) / temperature, jnp.asarray(-BIG, dt))
        return -temperature * jax.nn.logsumexp(z)

    fn = soft if temperature > 0 else hard
    d = _map_points(fn, points.reshape(-1, 2), query_batch).reshape(points.shape[:-1])
    return jnp.where(any_valid, d, jnp.zeros((), dt))


# --------------------------------------------------------------------------------------------
# Kinematics
# --------------------------------------------------------------------------------------------


def _fd_velocity(traj, scene: GuidanceScene, dt: float):
    """(S, A, T, 2) finite-difference velocity, step 1 against the current position."""
    s = traj.shape[0]
    p0 = jnp.asarray(scene.agent_pos, traj.dtype)[None, :, None, :]
    p = jnp.concatenate([jnp.broadcast_to(p0, (s,) + p0.shape[1:]), traj], axis=2)
    return (p[:, :, 1:] - p[:, :, :-1]) / dt


def longitudinal_kinematics(futures: Futures, scene: GuidanceScene, dt: float = DT):
    """``plots.kinematics``' longitudinal speed, acceleration and jerk, without its padding.

    Returns:
      lon_speed (S, A, T), lon_accel (S, A, T - 1) at steps 2..T, lon_jerk (S, A, T - 2) at 3..T.
    """
    traj, heading = _inputs(futures, scene)
    v = _fd_velocity(traj, scene, dt)
    c, sn = _heading_dir(futures, heading)
    lon = v[..., 0] * c + v[..., 1] * sn
    acc = (lon[..., 1:] - lon[..., :-1]) / dt
    jerk = (acc[..., 1:] - acc[..., :-1]) / dt
    return lon, acc, jerk


def _comfort_bands():
    return AGGRESSIVE_BANDS["lon_accel"], AGGRESSIVE_BANDS["lon_jerk"]


# --------------------------------------------------------------------------------------------
# Costs
# --------------------------------------------------------------------------------------------


def collision(
    futures: Futures,
    scene: GuidanceScene,
    *,
    n_discs: int = 3,
    margin: float = 0.0,
    agents=None,
    neighbors: int | None = None,
    step_stride: int = 1,
):
    """Disc-cover overlap penalty between different agents (module docstring), (S,) in m^2.

    Args:
      n_discs: K, the most discs per box (static).
      margin: extra clearance (m) added to every pair of radii.
      agents: agent selection (default: all valid agents).
      neighbors: None (default): every agent pair, O(S T (A K)^2). N: each agent's disc pairs
        with its N nearest other agents only (nearest by the smallest centre distance over the
        steps, chosen without gradient), O(S T A N K^2), each unordered pair counted once (a
        pair in both agents' lists weighs 1/2 per list). Exactly the dense cost whenever every
        overlapping pair is among the neighbours (always for N >= A - 1).
      step_stride: penalise every k-th step only (steps k-1, 2k-1, ..., the last included).
    """
    traj, heading = _inputs(futures, scene)
    mask = agent_mask(scene, agents)
    hc, hs = _heading_dir(futures, heading, mask)  # (1, 0) for masked agents
    if int(step_stride) > 1:
        k = int(step_stride)
        traj, hc, hs = _strided(traj, k), _strided(hc, k), _strided(hs, k)
    # Masked after splitting x / y: the same where on the (..., 2) array made the neighbour form
    # 3x slower in a scan with traced masks, the guided sampler's case (in a one-hot form of the
    # neighbour cost; session 11).
    m3 = mask[None, :, None]
    x = jnp.where(m3, traj[..., 0], 0.0)  # (S, A, T)
    y = jnp.where(m3, traj[..., 1], 0.0)
    s, a, t, _ = traj.shape
    dt = traj.dtype
    size = jnp.maximum(jnp.asarray(scene.agent_size, dt), MIN_BOX)
    length, width = size[:, 0], size[:, 1]
    n = jnp.clip(jnp.ceil(length / width), 1, n_discs)  # (A,)
    k = jnp.arange(n_discs, dtype=dt)[None, :]  # (1, K)
    offset = ((2 * k + 1) / n[:, None] - 1) * (length[:, None] / 2)  # (A, K)
    used = k < n[:, None]
    radius = jnp.sqrt((length / (2 * n)) ** 2 + (width / 2) ** 2)  # (A,)
    if neighbors is not None and int(neighbors) < a - 1:
        return _collision_neighbors(
            x, y, hc, hs, offset, mask, used, radius, margin, int(neighbors)
        )
    c, sn = hc[..., None], hs[..., None]  # (S, A, T, 1)
    off = offset[None, :, None, :]
    cx = x[..., None] + c * off  # (S, A, T, K)
    cy = y[..., None] + sn * off
    cx = jnp.moveaxis(cx, 2, 1).reshape(s, t, a * n_discs)
    cy = jnp.moveaxis(cy, 2, 1).reshape(s, t, a * n_discs)
    disc_ok = (mask[:, None] & used).reshape(-1)
    owner = jnp.repeat(jnp.arange(a), n_discs)
    rr = jnp.repeat(radius, n_discs)
    pair = disc_ok[:, None] & disc_ok[None, :] & (owner[:, None] < owner[None, :])
    dx = cx[..., :, None] - cx[..., None, :]
    dy = cy[..., :, None] - cy[..., None, :]
    reach = (rr[:, None] + rr[None, :] + margin)[None, None]
    pen = _hinge2(reach - _safe_sqrt(dx * dx + dy * dy))
    return jnp.sum(jnp.where(pair[None, None], pen, 0.0), axis=(1, 2, 3))


def _collision_neighbors(x, y, hc, hs, offset, mask, used, radius, margin, n_nb: int):
    """``collision`` over each agent's ``n_nb`` nearest agents (its docstring); x, y (S, A, T)
    (zero for masked agents), hc, hs (S, A, T) cos / sin of the headings ((1, 0) for masked
    agents), offset (A, K), mask (A,), used (A, K), radius (A,).

    The neighbour search's distances are computed time-leading, (S, T, A, A) with the agents
    minor (XLA on CPU vectorises along the minor axis; the (S, A, A, T, 2) form was 7x slower
    alone). One-hot batched matmuls in place of the gathers were 2x faster in isolation but 1.5x
    slower inside the guided sampler (bench_guidance, session 11), so the gathers stay; the
    isolated benchmarks held the headings fixed, which hides the recomputation described below.
    The pair sum's gradient is written out (``_disc_pairs``)."""
    s, a, t = x.shape
    # Steps minor, (S, A, K, T) and below (S, A, N, K, K, T): the longest axis (20 strided
    # steps) last, where XLA on CPU vectorises, not the discs (K = 3).
    c, sn = hc[:, :, None, :], hs[:, :, None, :]  # (S, A, 1, T)
    off = offset[None, :, :, None]
    cx = x[:, :, None, :] + c * off  # (S, A, K, T)
    cy = y[:, :, None, :] + sn * off
    px = jnp.swapaxes(jax.lax.stop_gradient(x), 1, 2)  # (S, T, A)
    py = jnp.swapaxes(jax.lax.stop_gradient(y), 1, 2)
    ddx, ddy = px[..., :, None] - px[..., None, :], py[..., :, None] - py[..., None, :]
    d2 = jnp.min(ddx * ddx + ddy * ddy, axis=1)  # (S, A, A)
    ok = mask[:, None] & mask[None, :] & ~jnp.eye(a, dtype=bool)
    d2 = jnp.where(ok[None], d2, jnp.inf)
    neg, nb = jax.lax.top_k(-d2, n_nb)  # (S, A, N) nearest first
    nb_ok = jnp.isfinite(neg)
    # How often each unordered pair is listed (1 or 2): its entries share a weight of 1.
    listed = jnp.zeros((s, a, a), jnp.int32)
    rows = jnp.broadcast_to(jnp.arange(a)[None, :, None], nb.shape)
    samp = jnp.broadcast_to(jnp.arange(s)[:, None, None], nb.shape)
    listed = listed.at[samp, rows, nb].add(nb_ok.astype(jnp.int32))
    count = listed + jnp.swapaxes(listed, 1, 2)
    weight = jnp.where(nb_ok, 1.0 / jnp.maximum(jnp.take_along_axis(count, nb, axis=2), 1), 0.0)

    # Each agent's own disc centres are gathered with its neighbours' (row 0 of ``ids``): read
    # from a gather's output, they are computed once. Used directly, XLA fused their producers
    # (the decoded heading's atan2, its cos and sin) into every element of the (S, A, N, K, K, T)
    # pair arrays, recomputing them N K = 18 times per centre (an optimisation barrier did not
    # stop it under the sampler's vmap and grad): 74 -> 24 ms per cost gradient of S1's
    # sampled futures (S = 32, A = 50), and invisible in a benchmark whose headings are fixed
    # inputs (session 15, BENCHMARKS "The collision cost's disc centres").
    ids = jnp.concatenate([jnp.broadcast_to(jnp.arange(a)[None, :, None], (s, a, 1)), nb], axis=2)

    def gather(v):  # (S, A, K, T) -> (S, A, 1 + N, K, T): own, then the neighbours' values
        return jax.vmap(lambda xs, i: xs[i])(v, ids)

    gx, gy = gather(cx), gather(cy)
    cx, cy, cxj, cyj = gx[:, :, 0], gy[:, :, 0], gx[:, :, 1:], gy[:, :, 1:]
    reach = radius[None, :, None] + radius[nb] + margin  # (S, A, N)
    disc = used[None, :, None, :, None] & used[nb][:, :, :, None, :]  # (S, A, N, K, K)
    w = jnp.where(disc, weight[..., None, None], 0.0).astype(cx.dtype)
    return _disc_pairs(cx, cy, cxj, cyj, reach.astype(cx.dtype), w)


def _pair_terms(cx, cy, cxj, cyj, reach):
    """(S, A, N, K, K, T) centre offsets dx, dy, distance and hinge max(reach - distance, 0)."""
    dx = cx[:, :, None, :, None, :] - cxj[:, :, :, None, :, :]
    dy = cy[:, :, None, :, None, :] - cyj[:, :, :, None, :, :]
    dist = _safe_sqrt(dx * dx + dy * dy)
    return dx, dy, dist, jnp.maximum(reach[..., None, None, None] - dist, 0.0)


@jax.custom_vjp
def _disc_pairs(cx, cy, cxj, cyj, reach, w):
    """(S,) sum over (A, N, K, K', T) of w max(reach - |c_i - c_j|, 0)^2 for disc centres cx, cy
    (S, A, K, T) and their neighbours' cxj, cyj (S, A, N, K', T); reach (S, A, N), pair weights
    w (S, A, N, K, K') (no gradient to either).

    Its gradient is written out (``_disc_pairs_fwd``: the pair terms once, reduced to the
    centres' gradients in the forward pass) where the automatic one passes over the
    (S, A, N, K, K', T) offsets, distances and their cotangents several times: about 8 % of the
    cost gradient's time on S1's sampled futures in a scratch timing (session 15); only first
    derivatives are defined."""
    _, _, _, h = _pair_terms(cx, cy, cxj, cyj, reach)
    return jnp.einsum("sankl,sanklt->s", w, h * h)


def _disc_pairs_fwd(cx, cy, cxj, cyj, reach, w):
    dx, dy, dist, h = _pair_terms(cx, cy, cxj, cyj, reach)
    value = jnp.einsum("sankl,sanklt->s", w, h * h)
    # d/d dx of w h^2 = -2 w h dx / |d| (0 where the discs coincide: the safe norm's gradient)
    f = jnp.where(dist > 0, -2.0 * w[..., None] * h / jnp.where(dist > 0, dist, 1.0), 0.0)
    fx, fy = f * dx, f * dy
    grads = (
        jnp.sum(fx, axis=(2, 4)),
        jnp.sum(fy, axis=(2, 4)),
        -jnp.sum(fx, axis=3),
        -jnp.sum(fy, axis=3),
    )
    return value, (grads, reach, w)


def _disc_pairs_bwd(res, ct):
    (gcx, gcy, gcxj, gcyj), reach, w = res
    c4 = ct[:, None, None, None]
    c5 = ct[:, None, None, None, None]
    return gcx * c4, gcy * c4, gcxj * c5, gcyj * c5, jnp.zeros_like(reach), jnp.zeros_like(w)


_disc_pairs.defvjp(_disc_pairs_fwd, _disc_pairs_bwd)


def stride_steps(num_steps: int, stride: int, first: bool = False) -> np.ndarray:
    """Static indices of steps ``stride - 1, 2 stride - 1, ...`` (< ``num_steps``), and step 0
    before them with ``first`` (the steps ``_strided`` keeps)."""
    steps = np.arange(stride - 1, num_steps, stride)
    return np.concatenate([[0], steps]) if first and stride > 1 else steps


def _strided(x, stride: int, first: bool = False):
    """``x[:, :, stride_steps(T, stride, first)]`` for (S, A, T, ...) arrays, as slices (a
    slice's gradient is a pad; an index array's would be a scatter)."""
    picked = x[:, :, stride - 1 :: stride]
    return jnp.concatenate([x[:, :, :1], picked], axis=2) if first and stride > 1 else picked


def offroad(
    futures: Futures,
    scene: GuidanceScene,
    *,
    margin: float = 0.0,
    points: str = "corners",
    agents="vehicles",
    query_batch: int | None = None,
    step_stride: int = 1,
):
    """Squared hinge on the signed road-edge distance (> 0 off-road), (S,) in m^2.

    Args:
      margin: penalise from ``d > -margin`` on (keep ``margin`` metres inside the road).
      points: ``"corners"`` (the 4 box corners, like the metric) or ``"centre"``.
      agents: agent selection (default: vehicles).
      query_batch: see ``road_edge_signed_distance``.
      step_stride: penalise the first step and every k-th step only (steps 0, k-1, 2k-1, ...,
        the last included). The first step is kept because that is where guided vehicles still
        leave the road: a sampled future that sets off sideways swings the box's corners over the
        edge at once (``experiments.tools.offroad_onsets``; BENCHMARKS, "Guidance that halves both
        vehicle rates").
    """
    traj, heading = _inputs(futures, scene)
    if np.shape(scene.edge_valid)[-1] == 0:  # no road edge in any scene of the batch
        return jnp.zeros(traj.shape[:1], traj.dtype)
    mask = agent_mask(scene, agents)
    hc, hs = _heading_dir(futures, heading, mask)  # (1, 0) for masked agents
    traj = _masked(traj, mask)
    if int(step_stride) > 1:
        k0 = int(step_stride)
        traj = _strided(traj, k0, first=True)
        hc, hs = _strided(hc, k0, first=True), _strided(hs, k0, first=True)
    if points == "corners":
        size = jnp.asarray(scene.agent_size, traj.dtype)
        shape = hc.shape
        length = jnp.broadcast_to(size[None, :, None, 0], shape)
        width = jnp.broadcast_to(size[None, :, None, 1], shape)
        q = box_corners(traj, None, length, width, cos_sin=(hc, hs))  # (S, A, T, 4, 2)
    elif points == "centre":
        q = traj[..., None, :]
    else:
        raise ValueError(f"offroad: points={points!r}, expected 'corners' or 'centre'")
    d = road_edge_signed_distance(q, scene, query_batch)
    return _sum_agents_steps(jnp.sum(_hinge2(d + margin), axis=-1), mask)


def goal(futures: Futures, scene: GuidanceScene, *, agent, xy, t=None, squared: bool = False):
    """Distance of agent(s) to goal point(s), (S,) in m (m^2 with ``squared``), summed over goals.

    Args:
      agent: agent row, or (G,) rows.
      xy: (2,) or (G, 2) goal points, scene frame.
      t: future step index (0 = 0.1 s; negative from the end), or (G,); None = the last step.
      squared: squared distance instead.
    Invalid agents contribute 0.
    """
    traj, _ = _inputs(futures, scene)
    dt = traj.dtype
    idx = jnp.atleast_1d(jnp.asarray(agent, jnp.int32))
    g = idx.shape[0]
    target = jnp.broadcast_to(jnp.asarray(xy, dt).reshape(-1, 2), (g, 2))
    step = jnp.full((g,), traj.shape[2] - 1, jnp.int32) if t is None else jnp.asarray(t)
    step = jnp.broadcast_to(jnp.atleast_1d(step.astype(jnp.int32)), (g,))
    ok = jnp.asarray(scene.agent_valid, bool)[idx]
    p = traj[:, idx, step]  # (S, G, 2)
    diff = jnp.where(ok[None, :, None], p - target[None], jnp.zeros((), dt))
    dist = jnp.sum(diff * diff, -1) if squared else safe_norm(diff)
    return jnp.sum(dist, axis=-1)


def speed(futures: Futures, scene: GuidanceScene, *, limit, agents=None, dt: float = DT):
    """Squared excess of the speed over ``limit`` (m/s; scalar or (A,)), (S,) in (m/s)^2.

    The speed is |vel| when the futures carry ``vel``, else the finite-difference speed.
    """
    traj, _ = _inputs(futures, scene)
    mask = agent_mask(scene, agents)
    if "vel" in futures and futures["vel"] is not None:
        v = jnp.asarray(futures["vel"]).astype(traj.dtype)
        if v.shape != traj.shape:
            raise ValueError(f"futures['vel'] has shape {v.shape}, expected {traj.shape}")
    else:
        v = _fd_velocity(traj, scene, dt)
    v = _masked(v, mask)
    lim = jnp.asarray(limit, traj.dtype)
    lim = lim.reshape((1, -1, 1)) if lim.ndim == 1 else lim.reshape((1, 1, 1))
    return _sum_agents_steps(_hinge2(safe_norm(v) - lim), mask)


def comfort(
    futures: Futures,
    scene: GuidanceScene,
    *,
    agents="vehicles",
    jerk_weight: float = 1.0,
    dt: float = DT,
):
    """Squared excess of longitudinal acceleration / jerk outside ``comfort.AGGRESSIVE_BANDS``,
    (S,) in (m/s^2)^2 + jerk_weight (m/s^3)^2 (``longitudinal_kinematics``)."""
    traj, heading = _inputs(futures, scene)
    mask = agent_mask(scene, agents)
    masked = {"traj": _masked(traj, mask), "heading": _masked(heading, mask)}
    masked["heading_dir"] = jnp.stack(_heading_dir(futures, heading, mask), axis=-1)
    _, acc, jerk = longitudinal_kinematics(masked, scene, dt)
    (a_lo, a_hi), (j_lo, j_hi) = _comfort_bands()
    c_acc = _hinge2(acc - a_hi) + _hinge2(a_lo - acc)
    c_jerk = _hinge2(jerk - j_hi) + _hinge2(j_lo - jerk)
    return _sum_agents_steps(c_acc, mask) + jerk_weight * _sum_agents_steps(c_jerk, mask)


def lane(
    futures: Futures,
    scene: GuidanceScene,
    *,
    tolerance: float = 0.0,
    temperature: float = 0.0,
    agents="vehicles",
    query_batch: int | None = None,
):
    """Squared distance beyond ``tolerance`` (m) of each agent's centre to the nearest lane
    centreline, summed over steps, (S,) in m^2 (``lane_distance``; soft-min with temperature)."""
    traj, _ = _inputs(futures, scene)
    mask = agent_mask(scene, agents)
    d = lane_distance(_masked(traj, mask), scene, temperature, query_batch)
    return _sum_agents_steps(_hinge2(d - tolerance), mask)


COSTS: dict[str, Callable[..., Any]] = {
    "collision": collision,
    "offroad": offroad,
    "goal": goal,
    "speed": speed,
    "comfort": comfort,
    "lane": lane,
}


def total_cost(
    futures: Futures,
    scene: GuidanceScene,
    weights: Mapping[str, Any],
    params: Mapping[str, Mapping[str, Any]] | None = None,
):
    """Weighted sum of registered costs, (S,).

    Args:
      futures: ``traj`` (S, A, T, 2), ``heading`` (S, A, T), optional ``vel`` (scene frame).
      scene: GuidanceScene (numpy or device arrays; a jit argument or a closed-over constant).
      weights: cost name -> weight (Python number or array; Python zeros skip the cost).
      params: cost name -> keyword arguments of that cost (e.g. ``{"goal": {"agent": 0, "xy":
        (20.0, 0.0)}, "speed": {"limit": 15.0}}``); keep static ones (``points``, ``agents``
        strings, ``n_discs``, ``temperature``, ``t=None``) as Python values, i.e. close over them.

    Raises:
      ValueError naming any cost in ``weights`` or ``params`` that is not in ``COSTS``.
    """
    params = {} if params is None else dict(params)
    unknown = sorted((set(weights) | set(params)) - set(COSTS))
    if unknown:
        raise ValueError(f"unknown guidance cost(s) {unknown}; registered: {sorted(COSTS)}")
    traj, _ = _inputs(futures, scene)
    total = jnp.zeros(traj.shape[:1], traj.dtype)
    for name, w in weights.items():
        if isinstance(w, (int, float)) and w == 0:
            continue
        c = COSTS[name](futures, scene, **dict(params.get(name) or {}))
        total = total + jnp.asarray(w, traj.dtype) * c
    return total
