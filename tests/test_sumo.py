"""SUMO -> A2 scene generation (data_prep.sumo): reader round trip, conversions, determinism.

Skipped (with the reason) only when the [sumo] extra (eclipse-sumo, sumolib) is not installed.
"""

from __future__ import annotations

import numpy as np
import pytest

sumo = pytest.importorskip("sumo", reason="SUMO not installed: pip install 'epd-jax[sumo]'")
sumolib = pytest.importorskip(
    "sumolib", reason="sumolib not installed: pip install 'epd-jax[sumo]'"
)

from shapely.geometry import Point, Polygon  # noqa: E402

from data_prep.readers.argoverse2 import read_scenario_folder  # noqa: E402
from data_prep.sumo import generate, network, scenes, simulate  # noqa: E402
from epd_jax.schema import AGENT_TYPES, MAP_TYPES  # noqa: E402

TINY = generate.JobSettings(network="grid", warmup_s=40.0, windows_per_run=3)


@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    """The same tiny scene set generated twice with one seed (1 simulation each)."""
    outs = []
    for k in range(2):
        out = tmp_path_factory.mktemp(f"sumo{k}")
        res = generate.generate(out, 2, seed=7, workers=1, settings=TINY, progress=False)
        outs.append((out, res))
    return outs


def test_scenes_round_trip_through_a2_reader(generated):
    out, res = generated[0]
    assert len(res["scenarios"]) == 2
    # scenario folders, and the hidden job markers (which data_prep av2 does not read as scenes)
    folders = sorted(p for p in out.iterdir() if p.is_dir() and not p.name.startswith("."))
    assert [f.name for f in folders] == sorted(res["scenarios"])
    assert (out / generate.JOBS_DIR).is_dir()
    # the set names what it depends on: the installed SUMO packages, seed, settings, its ids
    import json
    from importlib import metadata

    gen = json.loads((out / generate.GENERATION_FILE).read_text())
    assert gen["versions"]["eclipse-sumo"] == metadata.version("eclipse-sumo")
    assert gen["versions"]["sumolib"] == metadata.version("sumolib")
    assert gen["seed"] == 7 and gen["scenarios"] == res["scenarios"]
    assert gen["settings"]["network"] == TINY.network
    for folder in folders:
        raw = read_scenario_folder(folder)  # the A2 reader's validation
        tr = raw.tracks
        assert raw.timestamps.shape == (110,)
        np.testing.assert_allclose(np.diff(raw.timestamps), 0.1, atol=1e-6)
        assert tr.ids[raw.av_index] == "AV" and tr.valid[raw.av_index].all()
        assert tr.valid[raw.focal_index].all() and tr.category[raw.focal_index] == 3
        assert AGENT_TYPES[tr.object_type[raw.focal_index]] in ("vehicle", "bus")
        assert (tr.category == 3).sum() == 1 and tr.category[raw.av_index] == 1
        full = tr.valid.all(axis=1)
        assert np.all(tr.category[~full] == 0)  # partial tracks are fragments
        assert tr.num_tracks >= 10
        # Perception range: every observed object within 100 m (+ noise) of the AV.
        av = tr.position[raw.av_index]
        dist = np.linalg.norm(tr.position - av[None], axis=-1)[tr.valid]
        assert dist.max() < 101.0
        # Observed speeds are physical (no SUMO pedestrian jumps survive).
        for a in range(tr.num_tracks):
            v = np.flatnonzero(tr.valid[a])
            steps = np.diff(tr.position[a, v], axis=0)
            assert np.all(np.linalg.norm(steps, axis=-1) < 3.5), tr.ids[a]  # < 35 m/s
        # Map: lane segments of ~30-50 m with left boundary on the left, crossings, drivable area.
        lanes = raw.map.lanes
        assert len(lanes) > 20 and len(raw.map.crosswalks) > 0
        assert {MAP_TYPES[l.lane_type] for l in lanes} == {"VEHICLE", "BIKE"}
        normal = [l for l in lanes if l.is_intersection == 1]
        lengths = np.array(
            [np.linalg.norm(np.diff(l.centerline, axis=0), axis=-1).sum() for l in normal]
        )
        assert np.median(lengths) > 30 and lengths.max() < 60
        for l in lanes:
            d = l.centerline[-1] - l.centerline[0]
            to_left = l.left.mean(0) - l.right.mean(0)
            assert d[0] * to_left[1] - d[1] * to_left[0] > 0, l.id
        ids = {l.id for l in lanes}
        assert any(l.extra["successors"] for l in lanes)
        for l in lanes:
            assert set(l.extra["successors"]) <= ids and set(l.extra["predecessors"]) <= ids
        areas = [Polygon(f["xy"]) for f in raw.map.features if f["kind"] == "drivable_area"]
        assert areas
        inside = lambda l: any(
            a.buffer(0.01).contains(Point(l.centerline[len(l.centerline) // 2])) for a in areas
        )
        veh = [inside(l) for l in lanes if MAP_TYPES[l.lane_type] == "VEHICLE"]
        bike = [inside(l) for l in normal if MAP_TYPES[l.lane_type] == "BIKE"]
        assert np.mean(veh) > 0.95 and np.mean(bike) < 0.05


def test_scenes_prepare_with_published_priors(generated):
    """The full A2 preparation (tracker, future fit, map fit) accepts the generated scenes."""
    from conftest import shared_path

    from data_prep.priors import load_priors
    from data_prep.scene import prepare_scenario
    from epd_jax.schema import SceneSizes

    priors = load_priors(shared_path("data", "priors"), "argoverse2")
    out, res = generated[0]
    folder = out / res["scenarios"][0]
    _, stats = prepare_scenario(folder, priors, SceneSizes())
    assert stats["num_agents"] > 0 and stats["future_rms"] < 0.5


def test_generation_deterministic_per_seed(generated):
    (a, ra), (b, rb) = generated
    assert ra["scenarios"] == rb["scenarios"]
    for sid in ra["scenarios"]:
        for fa in sorted((a / sid).iterdir()):
            assert fa.read_bytes() == (b / sid / fa.name).read_bytes(), fa.name
    # Scenes of one run differ (different windows / AVs).
    t = [read_scenario_folder(a / sid).tracks.position[0, 0] for sid in ra["scenarios"]]
    assert not np.allclose(t[0], t[1])


def test_rerun_keeps_finished_jobs(tmp_path, monkeypatch):
    """A rerun into the same folder (same seed, settings, SUMO) simulates only the jobs without a
    marker and returns the same scenes; another seed simulates again."""
    out = tmp_path / "s"
    first = generate.generate(out, 5, seed=3, workers=1, settings=TINY, progress=False)
    jobs = [j["job"] for j in first["jobs"]]
    assert len(jobs) >= 2 and sorted(p.name for p in (out / generate.JOBS_DIR).iterdir()) == [
        f"j{j:05d}.json" for j in jobs
    ]
    calls = []
    real = generate.run_job

    def counting(seed, job, out_dir, settings):
        calls.append((seed, job))
        return real(seed, job, out_dir, settings)

    monkeypatch.setattr(generate, "run_job", counting)
    again = generate.generate(out, 5, seed=3, workers=1, settings=TINY, progress=False)
    assert calls == [] and again["scenarios"] == first["scenarios"]
    (out / generate.JOBS_DIR / f"j{jobs[1]:05d}.json").unlink()  # as if killed during job 1
    before = {
        sid: (out / sid / f"scenario_{sid}.parquet").read_bytes() for sid in first["scenarios"]
    }
    resumed = generate.generate(out, 5, seed=3, workers=1, settings=TINY, progress=False)
    assert calls == [(3, jobs[1])] and resumed["scenarios"] == first["scenarios"]
    for sid, data in before.items():
        assert (out / sid / f"scenario_{sid}.parquet").read_bytes() == data
    calls.clear()
    generate.generate(out, 1, seed=4, workers=1, settings=TINY, progress=False)
    assert calls and calls[0] == (4, 0)  # another seed's markers do not match


def test_pose_conversion_formula():
    # East (navigational 90 deg) -> heading 0; north (0 deg) -> pi/2; south-west (225) -> -3pi/4.
    cx, cy, h = scenes.sumo_to_a2_pose(
        np.array([10.0, 0.0, 0.0]),
        np.array([0.0, 10.0, 0.0]),
        np.array([90.0, 0.0, 225.0]),
        np.array([4.0, 4.0, 2.0]),
    )
    np.testing.assert_allclose(h, [0.0, np.pi / 2, -3 * np.pi / 4], atol=1e-12)
    np.testing.assert_allclose(cx, [8.0, 0.0, np.sqrt(0.5)], atol=1e-12)
    np.testing.assert_allclose(cy, [0.0, 8.0, np.sqrt(0.5)], atol=1e-12)


def test_vehicle_driving_north_has_heading_pi_2_and_centre_behind_bumper(tmp_path):
    """A real SUMO run on a straight northbound road: heading pi/2, centre = bumper - L/2 in y,
    and the bumper is where SUMO's lane position says (independent of the FCD x, y)."""
    (tmp_path / "n.nod.xml").write_text(
        '<nodes><node id="a" x="5" y="0"/><node id="b" x="5" y="400"/></nodes>'
    )
    (tmp_path / "e.edg.xml").write_text(
        '<edges><edge id="e" from="a" to="b" numLanes="1" speed="15"/></edges>'
    )
    net = tmp_path / "n.net.xml"
    network.run_tool(
        [
            network.binary("netconvert"),
            "-n",
            str(tmp_path / "n.nod.xml"),
            "-e",
            str(tmp_path / "e.edg.xml"),
            "-o",
            str(net),
        ],
        "netconvert",
    )
    car = simulate.TYPE_BY_ID["car"]
    (tmp_path / "r.rou.xml").write_text(
        f'<routes><vType id="car" length="{car.length}" carFollowModel="EIDM"/>'
        '<trip id="v0" type="car" depart="0" from="e" to="e" departPos="10" departSpeed="5"/>'
        "</routes>"
    )
    veh, per = simulate.run_sumo(net, tmp_path / "r.rou.xml", tmp_path, 15.0, 1)
    fcd = simulate.read_fcd(veh, per, 151)
    tr = scenes.convert_window(fcd, 20)  # steps 20..129 (2-13 s: car on the lane throughout)
    assert tr.present[0].all()
    np.testing.assert_allclose(tr.heading[0], np.pi / 2, atol=1e-6)
    np.testing.assert_allclose(tr.pos[0, :, 1], fcd.y[0, 20:130] - car.length / 2, atol=1e-6)
    np.testing.assert_allclose(tr.pos[0, :, 0], fcd.x[0, 20:130], atol=1e-6)
    # SUMO's own lane position (front bumper distance from the lane start at y = 0).
    import pyarrow.csv as pacsv

    t = pacsv.read_csv(veh, parse_options=pacsv.ParseOptions(delimiter=";"))
    ids = np.asarray(t.column("vehicle_id").to_pylist(), dtype=object)
    sel = ids == "v0"
    lane_start_y = sumolib.net.readNet(str(net)).getEdge("e").getLanes()[0].getShape()[0][1]
    time = t.column("timestep_time").to_numpy()[sel]
    lane_pos = t.column("vehicle_pos").to_numpy()[sel]
    steps = np.rint(time / 0.1).astype(int)
    m = (steps >= 20) & (steps < 130)
    np.testing.assert_allclose(
        tr.pos[0, steps[m] - 20, 1], lane_start_y + lane_pos[m] - car.length / 2, atol=2e-3
    )
    v = tr.vel[0]
    assert np.all(np.abs(v[:, 0]) < 1e-6) and np.all(v[:, 1] > 0)


def test_pedestrian_jumps_removed():
    t = np.arange(100) * 0.1
    xy = np.stack([1.3 * t, np.zeros_like(t)], -1)
    xy[60:] += [0.0, 2.0]  # a SUMO walking-area jump of 2 m
    out = scenes.smooth_pedestrian(xy)
    step = np.linalg.norm(np.diff(out, axis=0), axis=-1)
    assert step.max() < 0.3  # < 3 m/s
    np.testing.assert_allclose(out[5:40, 0], xy[5:40, 0], atol=1e-9)  # far from the jump: as is
    np.testing.assert_allclose(out[-5:, 1], 2.0, atol=0.05)  # the path ends where SUMO has it
