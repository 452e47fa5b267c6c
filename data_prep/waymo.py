"""Waymo Open Motion (WOMD) to the A2 task: homogenization, map elements, records, the CLI.

Reading and decoding are ``data_prep.readers.womd`` (``read_scenarios``, ``decode_scenario``,
``WomdExtras``; imported here for the pipeline). Then:

3. ``homogenize(raw, extras, layout)``: reference-notes §2.8 -> a RawScene laid out like A2
   (agents, focal agent, categories, current row 49) ready for the scene builder; the map elements
   of §2.8 (split lane centres + crosswalks) come from ``womd_map_elements``.

Layouts (``T`` rows of the returned RawScene, current row always 49):
  * ``"homogenized"`` (EP-Diffuser's OoD protocol): rows = WOMD steps 0..90, history 0..49,
    future 50..90 (41 steps), T = 91.
  * ``"native"`` (WOMD's own protocol): current = WOMD step 10, future = 11..90 (80 steps); the
    history is front-padded with 39 never-valid rows so it still has 50 rows, T = 130
    (``source["step_offset"] = -39``: WOMD step = row + step_offset).

Dimension letters: N tracks, T steps, K polyline points.
"""

from __future__ import annotations

import os
import time
from typing import Iterator

import numpy as np

from data_prep import map_fit
from data_prep import scene as scene_mod
from data_prep.raw import Crosswalk, RawDataError, RawMap, RawScene, RawTracks
from data_prep.readers import tfrecord
from data_prep.readers.womd import (
    WomdExtras,
    decode_scenario,
    parse_scenario,
    read_scenarios,
    sizes_at,
)

CURRENT_ROW = 49  # current row of every homogenized / native RawScene
DEFAULT_MAX_AGENTS = 256  # CLI caps: nothing dropped on the real WOMD scenes (see add_cli)
DEFAULT_MAX_MAP_ELEMENTS = 256
HIST_STEPS = 50
LAYOUTS = ("homogenized", "native")
PED_MAP_TYPE = 3  # MAP_TYPES "PEDESTRIAN"
CROSSWALK_BOUNDARY = 15  # BOUNDARY_TYPES "CROSSWALK"


# WomdExtras.states columns the scene uses per step (x, y, z, heading, vx, vy; not the box).
_KINEMATIC_FIELDS = (0, 1, 2, 6, 7, 8)


class SkipScenario(RawDataError):
    """A well-formed scenario that the homogenization cannot use (e.g. no valid focal agent)."""


# ----------------------------------------------------------------------------------------------
# 3. Homogenization (reference-notes §2.8)
# ----------------------------------------------------------------------------------------------


def _layout_rows(layout: str, t_steps: int, cur: int) -> tuple[int, int]:
    """(first WOMD step of row 0, number of rows) of a layout; row 49 is the current step."""
    if layout == "homogenized":
        if t_steps <= CURRENT_ROW + 1:
            raise SkipScenario(f"{t_steps} steps: the homogenized layout needs > {CURRENT_ROW + 1}")
        return 0, t_steps
    if layout == "native":
        if cur + 1 > HIST_STEPS or cur + 1 >= t_steps:
            raise SkipScenario(f"native current index {cur} with {t_steps} steps")
        first = cur - CURRENT_ROW
        return first, t_steps - first
    raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")


def _take_rows(arr: np.ndarray, first: int, rows: int) -> np.ndarray:
    """Rows ``first .. first+rows-1`` of axis 1 (WOMD steps), zero-padded for negative steps."""
    pad = max(0, -first)
    out = np.zeros((arr.shape[0], rows) + arr.shape[2:], dtype=arr.dtype)
    out[:, pad:] = arr[:, first + pad : first + rows]
    return out


def homogenize(raw: RawScene, extras: WomdExtras, layout: str = "homogenized") -> RawScene:
    """reference-notes §2.8: agents, focal agent, categories and step layout of a decoded scenario.

    * rows: see the module docstring; current row 49, history rows 0..49.
    * agents: tracks with >= 1 valid state in the history rows, in scenario track order.
    * focal: the first ``tracks_to_predict`` entry that is not the SDC and is valid at every step
      from the current one to the end (42 steps homogenized, 81 native).
    * categories: focal 3; other non-SDC tracks_to_predict 2; tracks valid at every (real)
      history step 1; the rest 0.
    * map: lanes and crosswalks as decoded (lane boundary marks 0, intersection flag 2); the model
      elements are built by ``womd_map_elements``. ``features`` / ``signals`` keep everything for
      the metrics (signal states cut to the rows like the tracks, padded with 0 UNKNOWN).

    Raises:
      SkipScenario: no focal agent, or the SDC is not valid wherever another agent is (the
        tracker's ego-relative noise model needs the SDC pose), or too few steps for the layout.
    """
    where = (
        f"{raw.source.get('path', '?')}: record {raw.source.get('record', '?')} "
        f"(scenario {raw.scenario_id})"
    )
    t_steps = raw.timestamps.shape[0]
    cur = extras.current_time_index if layout == "native" else CURRENT_ROW
    try:
        first, rows = _layout_rows(layout, t_steps, extras.current_time_index)
    except SkipScenario as e:
        raise SkipScenario(f"{where}: {e}") from None
    valid = extras.valid
    hist_lo = max(0, first)
    agents = np.nonzero(valid[:, hist_lo : cur + 1].any(axis=1))[0]
    sdc = extras.sdc_track_index

    focal = -1
    for k in extras.tracks_to_predict.tolist():
        if k != sdc and valid[k, cur:].all():
            focal = int(k)
            break
    if focal < 0:
        raise SkipScenario(
            f"{where}: no tracks_to_predict entry (other than the SDC) is valid at "
            f"all steps {cur}..{t_steps - 1}"
        )
    if sdc not in agents:
        raise SkipScenario(f"{where}: the SDC (track {sdc}) has no valid history step")
    others = agents[agents != sdc]
    if np.any(valid[others][:, hist_lo:].any(axis=0) & ~valid[sdc, hist_lo:]):
        raise SkipScenario(f"{where}: the SDC is invalid at a step where another agent is valid")

    scored = {int(k) for k in extras.tracks_to_predict.tolist() if k != sdc and k != focal}
    # A non-finite state is no observation: the scene builder drops such steps of other tracks
    # (data_prep.scene.drop_nonfinite_steps) and refuses them for the focal track and the SDC.
    finite = np.all(np.isfinite(extras.states[..., list(_KINEMATIC_FIELDS)]), axis=-1)
    full_hist = (valid & finite)[:, hist_lo : cur + 1].all(axis=1)
    category = np.where(full_hist, 1, 0).astype(np.int32)
    for k in scored:
        category[k] = 2
    category[focal] = 3

    tr = raw.tracks
    sel = agents
    tracks = RawTracks(
        ids=[tr.ids[i] for i in sel],
        object_type=tr.object_type[sel].copy(),
        category=category[sel],
        position=_take_rows(tr.position[sel], first, rows),
        heading=_take_rows(tr.heading[sel], first, rows),
        velocity=_take_rows(tr.velocity[sel], first, rows),
        valid=_take_rows(tr.valid[sel], first, rows),
        size=sizes_at(extras.states[sel], valid[sel], cur),
        z=_take_rows(tr.z[sel], first, rows),
    )
    row_of = {int(k): r for r, k in enumerate(sel.tolist())}
    ts = raw.timestamps
    # Seconds from row 0 (homogenized: timestamps_seconds as stored, from the scenario start);
    # padded native rows continue the first real step backwards at the median step.
    dt = float(np.median(np.diff(ts)))
    t_rows = np.concatenate([ts[0] - dt * np.arange(max(0, -first), 0, -1), ts[hist_lo:]])
    t_rows = t_rows - t_rows[0]

    signals = [
        dict(s, states=_take_rows(s["states"][None], first, rows)[0]) for s in raw.map.signals
    ]
    crosswalks, dropped = [], []
    for cw in raw.map.crosswalks:
        try:
            e1, e2 = crosswalk_edges(cw.polygon)
        except RawDataError as e:  # one unusable polygon must not cost the scene
            dropped.append({"id": int(cw.id), "reason": str(e)})
            continue
        crosswalks.append(Crosswalk(id=cw.id, edge1=e1, edge2=e2, polygon=cw.polygon))
    rmap = RawMap(
        lanes=raw.map.lanes, crosswalks=crosswalks, features=raw.map.features, signals=signals
    )
    source = dict(
        raw.source,
        layout=layout,
        step_offset=int(first),
        dropped_crosswalks=dropped,
        track_indices=sel.tolist(),
        tracks_to_predict_rows=[
            row_of[k] for k in extras.tracks_to_predict.tolist() if k in row_of
        ],
    )
    return RawScene(
        scenario_id=raw.scenario_id,
        dataset="waymo",
        timestamps=t_rows,
        current_index=CURRENT_ROW,
        tracks=tracks,
        av_index=row_of[sdc],
        focal_index=row_of[focal],
        map=rmap,
        source=source,
    )


# ----------------------------------------------------------------------------------------------
# 4. Map elements of the homogenized model input (reference-notes §2.8)
# ----------------------------------------------------------------------------------------------


def crosswalk_edges(polygon: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The two long opposite sides of a crosswalk polygon, oriented the same way (reference-notes §2.8).

    A polygon of other than 4 points is replaced by its minimum rotated rectangle. Of the two pairs
    of opposite sides (0-1 with 2-3, 1-2 with 3-0) the pair with the larger total length is taken,
    each long side with the OPPOSITE one (the original's adjacent-side pairing is a bug).

    Args:
      polygon: (K, 2) vertices (a repeated closing vertex is ignored).
    Returns:
      edge1, edge2: (2, 2) each; edge2 reversed so both run in the same direction.
    """
    p = np.asarray(polygon, np.float64)[:, :2]
    if len(p) > 1 and np.allclose(p[0], p[-1]):
        p = p[:-1]
    if len(p) != 4:
        import shapely

        if len(p) < 3:
            raise RawDataError(f"crosswalk polygon with {len(p)} distinct points")
        rect = shapely.minimum_rotated_rectangle(shapely.MultiPoint(p))
        if rect.geom_type != "Polygon":
            raise RawDataError(
                f"degenerate crosswalk polygon ({rect.geom_type}) from {len(p)} points"
            )
        p = np.asarray(rect.exterior.coords, np.float64)[:4]
    side = np.hypot(*(np.roll(p, -1, axis=0) - p).T)  # side i runs p[i] -> p[i+1]
    if side[0] + side[2] >= side[1] + side[3]:
        e1, e2 = p[[0, 1]], p[[3, 2]]
    else:
        e1, e2 = p[[1, 2]], p[[0, 3]]
    return e1, e2


def womd_map_elements(
    raw_map: RawMap,
    cache: map_fit.LaneSplitCache | None = None,
    degree: int = 3,
    where: str = "map",
):
    """The homogenized map elements: split lane centres, then 2 elements per crosswalk.

    Lanes (>= 2 points) -> ``split_fit_lane`` sub-elements, type VEHICLE/BIKE, boundaries zero,
    boundary type 0, intersection flag 2. Crosswalks -> centre line = mean of the two long
    edges, fitted with 4 samples and no TLS; forward and reversed element stored interleaved
    (cw1, cw1 reversed, cw2, ...), boundary type 15 (CROSSWALK), type PEDESTRIAN; ids stay with
    their rows. ``degree``: curve degree (3; ``SceneSizes.map_degree``). Lanes are fitted in the
    global frame, as in the original (the TLS refinement depends on the frame's orientation).

    Returns:
      ``map_fit.MapElements`` (global frame).

    Raises:
      RawDataError: non-finite coordinates, naming ``where`` (the scenario) and the element.
    """

    cents, ids, types, btype = [], [], [], []
    lanes = [lane for lane in raw_map.lanes if len(lane.centerline) >= 2]
    for lane in lanes:
        if not np.all(np.isfinite(np.asarray(lane.centerline, np.float64)[:, :2])):
            raise RawDataError(f"{where}: lane {lane.id}: non-finite coordinates")
    for cw in raw_map.crosswalks:
        parts = [p for p in (cw.edge1, cw.edge2, cw.polygon) if p is not None]
        if not all(np.all(np.isfinite(np.asarray(p, np.float64))) for p in parts):
            raise RawDataError(f"{where}: crosswalk {cw.id}: non-finite coordinates")
    polylines = [lane.centerline for lane in lanes]
    fitted = (
        cache.fit_many(polylines, degree)
        if cache is not None
        else map_fit.split_fit_lanes(polylines, degree=degree)
    )
    for lane, subs in zip(lanes, fitted):
        cents += subs
        ids += [lane.id] * len(subs)
        types += [lane.lane_type] * len(subs)
        btype += [0] * len(subs)
    for cw in raw_map.crosswalks:
        if cw.edge1 is not None and cw.edge2 is not None:
            e1, e2 = cw.edge1, cw.edge2
        else:
            e1, e2 = crosswalk_edges(cw.polygon)
        c = map_fit.fit_line(
            0.5 * (np.asarray(e1)[:, :2] + np.asarray(e2)[:, :2]),
            map_fit.NUM_CROSSWALK_SAMPLES,
            tls=False,
            degree=degree,
        )
        cents += [c, c[::-1]]
        ids += [cw.id, cw.id]
        types += [PED_MAP_TYPE, PED_MAP_TYPE]
        btype += [CROSSWALK_BOUNDARY, CROSSWALK_BOUNDARY]
    m = len(cents)
    cps = np.zeros((m, 3, degree + 1, 2), np.float64)
    if m:
        cps[:, 2] = np.stack(cents)
    return map_fit.MapElements(
        cps=cps,
        ids=np.asarray(ids, np.int64),
        type=np.asarray(types, np.int32),
        boundary_type=np.repeat(np.asarray(btype, np.int32)[:, None], 2, axis=1),
        is_intersection=np.full(m, 2, np.int32),
        has_boundaries=False,
    )


# ----------------------------------------------------------------------------------------------
# 5. Scene records
# ----------------------------------------------------------------------------------------------


def sizes_for_layout(layout: str, base=None):
    """``SceneSizes`` of a layout: 41 future steps homogenized, 80 native (caps from ``base``)."""
    import dataclasses as dc

    from epd_jax.schema import SceneSizes

    base = base or SceneSizes()
    fut = {"homogenized": 41, "native": 80}.get(layout)
    if fut is None:
        raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")
    return dc.replace(base, hist_steps=HIST_STEPS, fut_steps=fut)


def _lane_fit_rms(raw_map: RawMap, elements) -> float:
    """RMS (m) distance of every raw lane vertex to the nearest of its lane's fitted sub-curves."""
    from epd_jax import polynomials

    grid = polynomials.basis(elements.cps.shape[-2] - 1, np.linspace(0.0, 1.0, 201))
    sq, count = 0.0, 0
    for lane in raw_map.lanes:
        rows = np.flatnonzero((elements.ids == lane.id) & (elements.type != PED_MAP_TYPE))
        if rows.size == 0:
            continue
        curve = np.einsum("gq,mqd->mgd", grid, elements.cps[rows, 2]).reshape(-1, 2)
        d2 = np.min(np.sum((lane.centerline[:, None] - curve[None]) ** 2, axis=-1), axis=1)
        sq += float(d2.sum())
        count += len(d2)
    return float(np.sqrt(sq / max(count, 1)))


def build_womd_record(scene: RawScene, priors, sizes, cache: map_fit.LaneSplitCache | None = None):
    """Fits a homogenized (or native-layout) scene into a padded scene record.

    ``data_prep.scene.build_record`` (tracker, future fit, scene frame, truncation) with the WOMD
    map elements of ``womd_map_elements`` (centrelines only), put in the scene frame and truncated
    exactly as the A2 elements are.

    Args:
      scene: ``homogenize`` output.
      priors: ``load_priors(dir, "waymo")``.
      sizes: ``sizes_for_layout(layout)``.
      cache: lane-split fit memo shared across scenarios.
    Returns:
      (record, stats) as ``scene.build_record``.
    """
    t0 = time.perf_counter()
    elements = womd_map_elements(scene.map, cache, sizes.map_degree, where=scene.scenario_id)
    t_map = time.perf_counter() - t0
    rec, stats = scene_mod.build_record(scene, priors, sizes, elements=elements)
    # The absolute input path would make the shard bytes depend on where the raw data lives.
    rec["source"] = {k: v for k, v in rec["source"].items() if k != "path"}
    stats["map_fit_rms"] = _lane_fit_rms(scene.map, elements)
    stats["timings"]["map_fit"] = t_map
    return rec, stats


def prepare_file(
    path: str | os.PathLike,
    priors,
    sizes,
    layout: str = "homogenized",
    cache: map_fit.LaneSplitCache | None = None,
    skipped: list | None = None,
) -> Iterator[tuple[dict, dict]]:
    """Reads, decodes, homogenizes and fits every scenario of one TFRecord file (batch mode).

    Bad records (CRC, protobuf) and unusable scenarios (no focal agent, ...) are skipped and
    appended to ``skipped`` as ``{"path", "record", "scenario_id", "reason"}``; they never cost
    the rest of the file (reference-notes §2.8's file-level loss is a reference bug).

    Yields:
      (record, stats) per usable scenario; stats has ``timings`` incl. ``read`` (decode +
      homogenize) and ``source`` keys ``path``/``record``.
    """
    import time

    path = os.fspath(path)
    skipped = skipped if skipped is not None else []
    cache = cache if cache is not None else map_fit.LaneSplitCache()
    bad: list[tfrecord.BadRecord] = []
    it = read_scenarios(path, skip_bad=True, bad=bad)
    while True:
        t0 = time.perf_counter()
        try:
            index, msg = next(it)
        except StopIteration:
            break
        finally:
            for b in bad:
                skipped.append(
                    {"path": b.path, "record": b.index, "scenario_id": "", "reason": b.reason}
                )
            bad.clear()
        try:
            raw, extras = decode_scenario(msg, path=path, record=index)
            scene = homogenize(raw, extras, layout)
            t_read = time.perf_counter() - t0
            rec, stats = build_womd_record(scene, priors, sizes, cache)
        except (RawDataError, ValueError) as e:
            skipped.append(
                {
                    "path": path,
                    "record": index,
                    "scenario_id": str(msg.scenario_id),
                    "reason": str(e),
                }
            )
            continue
        stats["timings"]["read"] = t_read
        stats["source"] = {"path": path, "record": index}
        yield rec, stats


# ----------------------------------------------------------------------------------------------
# 6. Sharded runs: one input per scenario (``python -m data_prep waymo``)
# ----------------------------------------------------------------------------------------------
# The shard writer (data_prep.shards) takes one input string per scenario whose last path
# component is the scenario id. A WOMD input is "<tfrecord path>#<record index>@<byte offset>/<id>",
# found by an indexing pass that parses only the scenario id of every record.

_WORKER_CACHE = (
    map_fit.LaneSplitCache()
)  # per worker process; fits are deterministic, so only speed
_WORKER_CACHE_MAX = 200_000


def input_spec(path: str, record: int, offset: int, scenario_id: str) -> str:
    return f"{path}#{record}@{offset}/{scenario_id}"


def parse_input_spec(spec: str) -> tuple[str, int, int, str]:
    """Inverse of ``input_spec``: (path, record index, byte offset, scenario id)."""
    try:
        head, sid = spec.rsplit("/", 1)
        path, rest = head.rsplit("#", 1)
        record, offset = rest.split("@")
        return path, int(record), int(offset), sid
    except ValueError:
        raise ValueError(
            f"not a WOMD input spec '<file>#<record>@<offset>/<scenario id>': {spec!r}"
        ) from None


def index_files(paths, skipped: list | None = None) -> list[str]:
    """Input specs of every scenario in ``paths`` (TFRecord files), in file and record order.

    Reads every record but parses only its ``scenario_id`` (no CRC check here: ``prepare_input``
    checks the record it reads). Unreadable framing is appended to ``skipped``.
    """
    from data_prep.readers.womd_proto import ScenarioHeader

    specs = []
    for path in paths:
        path = os.fspath(path)
        bad: list[tfrecord.BadRecord] = []
        for index, offset, payload in tfrecord.iter_records(
            path, check_crc=False, skip_bad=True, bad=bad
        ):
            try:
                sid = ScenarioHeader.FromString(payload).scenario_id
            except Exception as e:  # noqa: BLE001 - recorded, the record is skipped
                bad.append(tfrecord.BadRecord(path, index, f"not a Scenario ({e})"))
                continue
            if not sid or "/" in sid:
                bad.append(tfrecord.BadRecord(path, index, f"unusable scenario_id {sid!r}"))
                continue
            specs.append(input_spec(path, index, offset, sid))
        if skipped is not None:
            skipped += [
                {"scenario_id": "", "path": b.path, "record": b.index, "reason": b.reason}
                for b in bad
            ]
    return specs


def duplicate_scenarios(specs, limit: int = 5) -> str | None:
    """None, or the one-line refusal of input specs that hold the same scenario id more than once
    (the same scenario in two files, or twice in one), naming the ids and every file and record."""
    where: dict[str, list[str]] = {}
    for spec in specs:
        path, record, _, sid = parse_input_spec(spec)
        where.setdefault(sid, []).append(f"{path} (record {record})")
    dup = sorted((sid, ws) for sid, ws in where.items() if len(ws) > 1)
    if not dup:
        return None
    shown = "; ".join(f"scenario {sid} in {' and '.join(ws)}" for sid, ws in dup[:limit])
    more = f"; and {len(dup) - limit} more" if len(dup) > limit else ""
    return (
        f"{len(dup)} scenario id(s) occur more than once among the inputs "
        f"(each scenario may be given once): {shown}{more}"
    )


def prepare_input(spec: str, priors, sizes, split: str = "val", layout: str | None = None):
    """``data_prep.shards`` prepare function: one WOMD scenario -> (record, stats).

    The layout follows ``sizes.fut_steps`` (41 homogenized, 80 native) unless given.
    Raises ``RawDataError`` / ``SkipScenario`` (recorded as a skip by the shard writer).
    """
    import time

    if split == "test":
        raise ValueError("WOMD test scenarios have no future; only train/val are supported")
    if layout is None:
        layout = {41: "homogenized", 80: "native"}.get(sizes.fut_steps)
        if layout is None:
            raise ValueError(
                f"sizes.fut_steps = {sizes.fut_steps}: expected 41 (homogenized) or 80 (native)"
            )
    path, record, offset, sid = parse_input_spec(spec)
    t0 = time.perf_counter()
    payload = tfrecord.read_record_at(path, offset, record)
    msg = parse_scenario(payload, f"{path}: record {record}")
    if msg.scenario_id != sid:
        raise RawDataError(
            f"{path}: record {record} holds scenario {msg.scenario_id!r}, the index said {sid!r}"
        )
    raw, extras = decode_scenario(msg, path=path, record=record)
    scene = homogenize(raw, extras, layout)
    t_read = time.perf_counter() - t0
    if len(_WORKER_CACHE) > _WORKER_CACHE_MAX:
        _WORKER_CACHE._fits.clear()
    rec, stats = build_womd_record(scene, priors, sizes, _WORKER_CACHE)
    from data_prep.shards import TIMING_KEY  # wall times: reported, kept out of the shard files

    timing = dict(stats.pop("timings", {}))
    timing["read"] = t_read
    stats[TIMING_KEY] = timing
    return rec, stats


def _find_tfrecords(raw_paths) -> list[str]:
    """Files named by ``--raw`` (files, or folders searched for ``*tfrecord*``), sorted."""
    import pathlib

    files = []
    for p in map(pathlib.Path, raw_paths):
        if p.is_dir():
            found = sorted(q for q in p.rglob("*tfrecord*") if q.is_file())
            if not found:
                raise FileNotFoundError(f"--raw {p}: no *tfrecord* files")
            files += found
        elif p.is_file():
            files.append(p)
        else:
            raise FileNotFoundError(f"--raw {p}: no such file or folder")
    return [str(f) for f in sorted(set(files))]


def add_cli(subparsers) -> None:
    """Registers ``python -m data_prep waymo``."""
    import pathlib

    p = subparsers.add_parser(
        "waymo",
        help="WOMD Scenario TFRecords -> shards (reference-notes §2.8 homogenization)",
        description="Prepare Waymo Open Motion scenario TFRecords (no TensorFlow needed) into "
        "Arrow shards with a manifest. Reruns resume: complete shards are kept.",
    )
    p.add_argument(
        "--raw",
        required=True,
        nargs="+",
        type=pathlib.Path,
        help="TFRecord files or folders of them (*tfrecord*)",
    )
    p.add_argument("--out", required=True, type=pathlib.Path, help="output shard folder")
    p.add_argument(
        "--priors",
        type=pathlib.Path,
        default=None,
        help="priors root holding waymo/<family>/<family>_<k>s.json",
    )
    p.add_argument(
        "--layout",
        choices=LAYOUTS,
        default="homogenized",
        help="homogenized: current 49, 41 future steps (EP-Diffuser OoD protocol); "
        "native: current 10, 80 future steps, history front-padded to 50",
    )
    p.add_argument("--split", choices=("train", "val"), default="val")
    p.add_argument(
        "--workers",
        type=int,
        default=None,
        help="worker processes (default: all CPUs; 1 = in this process)",
    )
    p.add_argument("--limit", type=int, default=None, help="first N scenarios (sorted by id)")
    # WOMD scenes are scored, not trained on (the scoring path takes any padding), and larger
    # than A2's: the two real ones hold 71 / 189 agents and 212 / 125 map elements, which the
    # A2 caps (64 / 160) cut by 132 agents and 52 elements. The defaults drop nothing there, and
    # zstd keeps the padding off the disk (0.85 -> 0.25 MB per scene at these caps).
    p.add_argument("--max-agents", type=int, default=DEFAULT_MAX_AGENTS)
    p.add_argument("--max-map-elements", type=int, default=DEFAULT_MAX_MAP_ELEMENTS)
    p.add_argument("--shard-size", type=int, default=1000, help="scenarios per shard")
    p.add_argument("--strict", action="store_true", help="stop at the first failing scenario")
    p.add_argument(
        "--compression",
        choices=("none", "zstd", "lz4"),
        default="zstd",
        help="Arrow IPC buffer compression (default zstd: the padding compresses away; none: "
        "memory-mapped zero-copy reads, 3.4x the disk)",
    )
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="delete shards of another run in --out instead of refusing",
    )
    p.add_argument("--executor", choices=("local", "ray"), default="local")
    p.add_argument("--address", default=None, help="Ray cluster address (--executor ray)")
    p.add_argument("--no-progress", action="store_true")
    from data_prep.__main__ import add_degree_args

    add_degree_args(p)
    p.set_defaults(func=_run_cli)


def _run_cli(args) -> int:
    import sys

    from data_prep import executor as executor_mod
    from data_prep import shards
    from data_prep.__main__ import degree_kwargs, truncation_note
    from data_prep.priors import PriorsError, load_priors
    from epd_jax.schema import SceneSizes

    if args.priors is None:
        print(
            "error: --priors DIR is required (the published EP-Diffuser Waymo priors are "
            "shared/data/priors, holding waymo/<family>/<family>_<k>s.json; or estimate them "
            "with python -m data_prep priors)",
            file=sys.stderr,
        )
        return 2
    try:
        files = _find_tfrecords(args.raw)
        priors = load_priors(
            args.priors, "waymo", hist_degree=args.hist_degree, fut_degree=args.fut_degree
        )
    except (FileNotFoundError, PriorsError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    index_skipped: list[dict] = []
    specs = index_files(files, index_skipped)
    clash = duplicate_scenarios(specs)  # all inputs, --limit or not: the inputs are inconsistent
    if clash:
        print(f"error: {clash}", file=sys.stderr)
        return 2
    specs.sort(key=lambda s: parse_input_spec(s)[3])
    if args.limit is not None:
        specs = specs[: args.limit]
    if not specs:
        print(f"error: no scenario records in {len(files)} file(s)", file=sys.stderr)
        return 1
    sizes = sizes_for_layout(
        args.layout,
        SceneSizes(
            max_agents=args.max_agents,
            max_map_elements=args.max_map_elements,
            **degree_kwargs(args),
        ),
    )
    ex = executor_mod.make_executor(args.executor, args.workers, args.address)
    bar = None
    if not args.no_progress:
        from tqdm import tqdm

        bar = tqdm(total=len(specs), unit="scene", desc=f"waymo {args.layout}", file=sys.stderr)

    def progress(item) -> None:
        meta = item.meta if isinstance(item, shards.ShardResult) else item
        if bar is not None:
            bar.update(len(meta["inputs"]))

    source = {
        "raw": [os.path.abspath(f) for f in files],
        "layout": args.layout,
        "limit": args.limit,
        "index_skipped": index_skipped,
    }
    try:
        summary = shards.build_dataset(
            specs,
            args.out,
            sizes=sizes,
            dataset="waymo",
            split=args.split,
            priors=priors,
            priors_identity=priors.identity(),
            prepare="data_prep.waymo:prepare_input",
            executor=ex,
            shard_size=args.shard_size,
            strict=args.strict,
            compression=None if args.compression == "none" else args.compression,
            overwrite=args.overwrite,
            source=source,
            progress=progress,
        )
    except (shards.PrepError, executor_mod.ExecutorError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    finally:
        if bar is not None:
            bar.close()
    m = summary.manifest
    print(
        f"waymo {args.layout}: {m['num_scenes']} scenes in {m['num_shards']} shards -> "
        f"{args.out} ({len(summary.resumed)} shards kept, {m['num_skipped']} scenarios skipped, "
        f"{len(index_skipped)} unreadable records)"
    )
    for s in (index_skipped + m["skipped"])[:10]:
        print(f"  skipped {s.get('scenario_id') or s.get('path', '')}: {s['reason']}")
    note = truncation_note(m, sizes)
    if note:
        print(note, file=sys.stderr)
    if m["num_scenes"] == 0:
        print("error: no scenario could be prepared", file=sys.stderr)
        return 1
    return 0
