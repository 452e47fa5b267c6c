"""Traffic demand and one SUMO run per seed: vehicle and person FCD at 0.1 s as numpy arrays.

Demand is drawn directly with numpy (deterministic per seed): Poisson departures of trips between
random edges that allow the class, within a disc around a random junction (keeps city networks
cheap). Classes and sizes (A2 ``object_type`` in brackets): small / medium / large passenger cars,
delivery vans and trucks (vehicle), buses (bus), motorcycles (motorcyclist), bicycles (cyclist),
pedestrians (pedestrian). Every vehicle type uses the EIDM car-following model; the run uses the
sublane model (``--lateral-resolution 0.8``). SUMO routes the trips itself (``<trip>`` /
``<personTrip>``); unroutable ones are dropped (``--ignore-route-errors``).

FCD conventions of SUMO (converted later in ``scenes``): vehicle x, y are the FRONT BUMPER centre,
``angle`` is navigational (degrees, 0 = north, clockwise).

Dimension letters: O objects, S simulation steps.
"""

from __future__ import annotations

import dataclasses
import pathlib
import xml.sax.saxutils as su

import numpy as np

from data_prep.sumo.network import SumoError, binary, run_tool

STEP = 0.1  # seconds, FCD period = simulation step


@dataclasses.dataclass(frozen=True)
class VehicleClass:
    """A SUMO vehicle type and how it shows up in A2."""

    type_id: str
    vclass: str
    length: float
    width: float
    a2_type: str
    share: float  # share of vehicle departures
    extra: str = ""


VEHICLE_CLASSES = (
    VehicleClass("car_small", "passenger", 3.9, 1.7, "vehicle", 0.22),
    VehicleClass("car", "passenger", 4.6, 1.8, "vehicle", 0.32),
    VehicleClass("car_large", "passenger", 5.1, 1.95, "vehicle", 0.14),
    VehicleClass("van", "delivery", 6.2, 2.1, "vehicle", 0.06),
    VehicleClass("truck", "truck", 9.5, 2.5, "vehicle", 0.04),
    VehicleClass("bus", "bus", 12.0, 2.5, "bus", 0.03),
    VehicleClass(
        "motorcycle",
        "motorcycle",
        2.2,
        0.9,
        "motorcyclist",
        0.06,
        'latAlignment="arbitrary" lcSublane="2"',
    ),
    VehicleClass("bicycle", "bicycle", 1.8, 0.65, "cyclist", 0.13, 'latAlignment="right"'),
)
PEDESTRIAN = VehicleClass("ped", "pedestrian", 0.3, 0.5, "pedestrian", 0.0)
TYPE_BY_ID = {c.type_id: c for c in VEHICLE_CLASSES + (PEDESTRIAN,)}


@dataclasses.dataclass(frozen=True)
class DemandSettings:
    """Demand intensity: departures per second per km of road (edge length) in the demand region."""

    vehicle_rate: float = 0.4
    pedestrian_rate: float = 0.2
    region_radius: float = 450.0  # m around a random junction


def _edges_in_region(net, rng: np.random.Generator, radius: float):
    """Edges (normal function, with at least one lane) whose midpoint is within ``radius`` of a
    random junction; the whole net when it is smaller."""
    nodes = [n for n in net.getNodes() if n.getType() != "dead_end"] or list(net.getNodes())
    centre = np.asarray(nodes[int(rng.integers(len(nodes)))].getCoord(), dtype=np.float64)
    out = []
    for e in net.getEdges(withInternal=False):
        if e.getFunction() not in ("", "normal"):
            continue
        shape = np.asarray(e.getShape(), dtype=np.float64)
        mid = shape[len(shape) // 2]
        if np.hypot(*(mid - centre)) <= radius:
            out.append(e)
    return out, centre


def _allows(edge, vclass: str) -> bool:
    return any(lane.allows(vclass) for lane in edge.getLanes())


def write_demand(
    net,
    path: pathlib.Path,
    rng: np.random.Generator,
    duration: float,
    settings: DemandSettings = DemandSettings(),
) -> dict:
    """Writes a SUMO routes file with vehicle types, vehicle trips and pedestrian trips.

    Returns:
      {"centre": (2,) demand centre, "vehicles": count, "persons": count}.
    """
    edges, centre = _edges_in_region(net, rng, settings.region_radius)
    if len(edges) < 2:
        raise SumoError(f"network has < 2 usable edges near {centre.tolist()}")
    lines = ["<routes>"]
    for c in VEHICLE_CLASSES:
        lines.append(
            f'  <vType id="{c.type_id}" vClass="{c.vclass}" length="{c.length}" '
            f'width="{c.width}" carFollowModel="EIDM" speedFactor="normc(1,0.1,0.6,1.4)" '
            f"{c.extra}/>"
        )
    lines.append(
        f'  <vType id="{PEDESTRIAN.type_id}" vClass="pedestrian" '
        f'length="{PEDESTRIAN.length}" width="{PEDESTRIAN.width}" '
        'speedFactor="normc(1,0.15,0.5,1.5)"/>'
    )
    per_class = {c.type_id: [e for e in edges if _allows(e, c.vclass)] for c in VEHICLE_CLASSES}
    ped_edges = [e for e in edges if _allows(e, "pedestrian")]
    shares = np.array([c.share if len(per_class[c.type_id]) >= 2 else 0.0 for c in VEHICLE_CLASSES])
    if shares.sum() == 0:
        raise SumoError("no vehicle class has two edges to travel between")
    shares = shares / shares.sum()
    scale = sum(e.getLength() for e in edges) / 1000.0
    trips = []  # (depart, xml)
    n_veh = int(rng.poisson(settings.vehicle_rate * scale * duration))
    for k in range(n_veh):
        c = VEHICLE_CLASSES[int(rng.choice(len(shares), p=shares))]
        cand = per_class[c.type_id]
        a, b = rng.choice(len(cand), size=2, replace=False)
        dep = float(rng.uniform(0, duration))
        trips.append(
            (
                dep,
                f'  <trip id="v{k}" type="{c.type_id}" depart="{dep:.1f}" '
                f'from="{su.escape(cand[a].getID())}" to="{su.escape(cand[b].getID())}" '
                'departLane="best" departPos="random_free" departSpeed="max"/>',
            )
        )
    n_ped = (
        int(rng.poisson(settings.pedestrian_rate * scale * duration)) if len(ped_edges) >= 2 else 0
    )
    for k in range(n_ped):
        a, b = rng.choice(len(ped_edges), size=2, replace=False)
        dep = float(rng.uniform(0, duration))
        trips.append(
            (
                dep,
                f'  <person id="p{k}" type="{PEDESTRIAN.type_id}" depart="{dep:.1f}" '
                f'departPos="random"><personTrip from="{su.escape(ped_edges[a].getID())}" '
                f'to="{su.escape(ped_edges[b].getID())}" arrivalPos="random"/></person>',
            )
        )
    trips.sort(key=lambda t: t[0])  # SUMO wants departures sorted
    lines += [t[1] for t in trips] + ["</routes>"]
    path.write_text("\n".join(lines) + "\n")
    return {"centre": centre, "vehicles": n_veh, "persons": n_ped}


@dataclasses.dataclass
class Fcd:
    """FCD of one run, one row per object (SUMO conventions, not yet converted).

    Attributes:
      ids: O object ids ("v12" vehicles, "p3" persons).
      type_ids: O vType ids (keys of ``TYPE_BY_ID``).
      x, y, angle, speed: (O, S) float64, NaN where the object is not in the simulation.
      lane: (O, S) object array of lane / edge ids ("" where absent).
    """

    ids: list[str]
    type_ids: list[str]
    x: np.ndarray
    y: np.ndarray
    angle: np.ndarray
    speed: np.ndarray
    lane: np.ndarray


def run_sumo(
    net_file: pathlib.Path, routes: pathlib.Path, work: pathlib.Path, end: float, seed: int
) -> tuple[pathlib.Path, pathlib.Path]:
    """Runs SUMO headless; returns the (vehicle, person) FCD CSV paths."""
    veh, per = work / "fcd.csv", work / "person_fcd.csv"
    run_tool(
        [
            binary("sumo"),
            "-n",
            str(net_file),
            "-r",
            str(routes),
            "--begin",
            "0",
            "--end",
            f"{end:.1f}",
            "--step-length",
            f"{STEP}",
            "--seed",
            str(seed),
            "--lateral-resolution",
            "0.8",
            "--fcd-output",
            str(veh),
            "--person-fcd-output",
            str(per),
            "--precision",
            "3",
            "--ignore-route-errors",
            "--no-step-log",
            "--no-warnings",
            "--duration-log.disable",
            "--time-to-teleport",
            "120",
            "--collision.action",
            "warn",
        ],
        "sumo",
    )
    return veh, per


def read_fcd(veh_csv: pathlib.Path, person_csv: pathlib.Path, num_steps: int) -> Fcd:
    """Reads the two FCD CSVs into dense per-object arrays of ``num_steps`` steps."""
    import pyarrow as pa
    import pyarrow.compute as pc
    import pyarrow.csv as pacsv

    parts = []
    for path, prefix in ((veh_csv, "vehicle"), (person_csv, "person")):
        if not path.exists() or path.stat().st_size == 0:
            continue
        cols = {
            "timestep_time": pa.float64(),
            f"{prefix}_id": pa.string(),
            f"{prefix}_x": pa.float64(),
            f"{prefix}_y": pa.float64(),
            f"{prefix}_angle": pa.float64(),
            f"{prefix}_type": pa.string(),
            f"{prefix}_speed": pa.float64(),
            f"{prefix}_lane": pa.string(),
            f"{prefix}_edge": pa.string(),
        }
        try:
            t = pacsv.read_csv(
                path,
                parse_options=pacsv.ParseOptions(delimiter=";"),
                convert_options=pacsv.ConvertOptions(
                    column_types=cols, include_columns=list(cols), include_missing_columns=True
                ),
            )
        except pa.ArrowInvalid as e:
            raise SumoError(f"{path}: unreadable FCD CSV ({e})") from e
        # Steps without objects are written as rows with an empty id.
        ids_col = t.column(f"{prefix}_id")
        t = t.filter(pc.and_(pc.is_valid(ids_col), pc.not_equal(ids_col, "")))
        if t.num_rows:
            parts.append((t, prefix))
    ids, types, rows = [], [], []
    index = {}
    for t, prefix in parts:
        oid = t.column(f"{prefix}_id").to_pylist()
        typ = t.column(f"{prefix}_type").to_pylist()
        step = np.rint(t.column("timestep_time").to_numpy() / STEP).astype(np.int64)
        lane = np.asarray(t.column(f"{prefix}_lane").fill_null("").to_pylist(), dtype=object)
        edge = np.asarray(t.column(f"{prefix}_edge").fill_null("").to_pylist(), dtype=object)
        lane = np.where(lane == "", edge, lane)
        obj = np.empty(len(oid), np.int64)
        for k, (o, ty) in enumerate(zip(oid, typ)):
            if o not in index:
                if ty not in TYPE_BY_ID:
                    raise SumoError(f"{veh_csv.parent}: FCD object {o} has unknown type {ty!r}")
                index[o] = len(ids)
                ids.append(o)
                types.append(ty)
            obj[k] = index[o]
        rows.append(
            (
                obj,
                step,
                t.column(f"{prefix}_x").to_numpy(),
                t.column(f"{prefix}_y").to_numpy(),
                t.column(f"{prefix}_angle").to_numpy(),
                t.column(f"{prefix}_speed").to_numpy(),
                lane,
            )
        )
    n = len(ids)
    x, y, ang, spd = (np.full((n, num_steps), np.nan) for _ in range(4))
    lanes = np.full((n, num_steps), "", dtype=object)
    for obj, step, px, py, pa_, sp, ln in rows:
        ok = (step >= 0) & (step < num_steps)
        x[obj[ok], step[ok]] = px[ok]
        y[obj[ok], step[ok]] = py[ok]
        ang[obj[ok], step[ok]] = pa_[ok]
        spd[obj[ok], step[ok]] = sp[ok]
        lanes[obj[ok], step[ok]] = ln[ok]
    return Fcd(ids=ids, type_ids=types, x=x, y=y, angle=ang, speed=spd, lane=lanes)
