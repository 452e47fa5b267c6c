"""AV2 sensor logs -> A2 scenario folders: city-frame geometry (scipy rotations as the independent
reference), the 0.1 s resampling, the AV from the ego pose, the type/category rules, the A2 schema
and the round trip through the A2 reader and the scene builder."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pyarrow as pa
import pyarrow.feather as feather
import pyarrow.parquet as pq
import pytest
from conftest import shared_path
from scipy.spatial.transform import Rotation

from data_prep import scene
from data_prep.__main__ import main as prep_main
from data_prep.priors import load_priors
from data_prep.raw import RawDataError
from data_prep.readers import argoverse2, av2_sensor
from epd_jax.schema import AGENT_TYPES, SceneSizes, validate_record

LOG = "7fab2350-7eaf-3b7e-a39d-6937a4c1bede"  # Pittsburgh, 16 pedestrians, bicycles, bollards
A2_ID = "0a1e6f0a-1817-4a98-b02e-db8c9327d151"
STRIDE = 40


def _log_dir(log=LOG):
    return shared_path("data", "real", "argoverse2", "sensor_logs", log)


@pytest.fixture(scope="module")
def converted(tmp_path_factory):
    out = tmp_path_factory.mktemp("scenarios")
    summary = av2_sensor.convert_log(_log_dir(), out, stride=STRIDE)
    return out, summary


@pytest.fixture(scope="module")
def raws(converted):
    return [argoverse2.read_scenario_folder(f) for f in converted[1].folders]


def _columns(path, order_by=None):
    d = {k: np.asarray(v) for k, v in feather.read_table(path).to_pydict().items()}
    if order_by is not None:
        o = np.argsort(d[order_by], kind="stable")
        d = {k: v[o] for k, v in d.items()}
    return d


@pytest.fixture(scope="module")
def ann():
    return _columns(_log_dir() / "annotations.feather")


@pytest.fixture(scope="module")
def poses():
    return _columns(_log_dir() / "city_SE3_egovehicle.feather", "timestamp_ns")


def _rows(d, mask):
    return {k: v[mask] for k, v in d.items()}


def _stack(d, names):
    return np.stack([d[n] for n in names], -1)


def _info(folder):
    return json.loads((folder / f"sensor_source_{folder.name}.json").read_text())


def _ref_city(ann_rows, poses):
    """Independent city-frame positions/yaws of annotation rows (scipy, exact pose lookup)."""
    idx = np.array(
        [np.flatnonzero(poses["timestamp_ns"] == t)[0] for t in ann_rows["timestamp_ns"]]
    )
    p = _rows(poses, idx)
    r_ego = Rotation.from_quat(_stack(p, ["qx", "qy", "qz", "qw"]))  # scipy: scalar last
    xyz = r_ego.apply(_stack(ann_rows, ["tx_m", "ty_m", "tz_m"])) + _stack(
        p, ["tx_m", "ty_m", "tz_m"]
    )
    r_box = Rotation.from_quat(_stack(ann_rows, ["qx", "qy", "qz", "qw"]))
    m = (r_ego * r_box).as_matrix()
    return xyz[:, :2], np.arctan2(m[:, 1, 0], m[:, 0, 0])


def test_windows_and_grid(converted, raws):
    out, summary = converted
    log = av2_sensor.read_log(_log_dir())
    assert np.all(np.diff(log.grid_ns) == 100_000_000)
    assert 0.0995 <= log.sweep_dt[0] and log.sweep_dt[1] <= 0.1003
    starts = list(range(0, log.grid_ns.size - 110 + 1, STRIDE))
    assert [_info(f)["window_start"] for f in summary.folders] == starts
    assert not summary.skipped
    for raw in raws:
        # (the reader converts ns to s before subtracting: ~1e-7 s rounding at 1.6e9 s epochs)
        np.testing.assert_allclose(raw.timestamps, np.arange(110) * 0.1, atol=1e-6)
        assert raw.current_index == 49


def test_static_objects_stay_put(raws):
    static = AGENT_TYPES.index("static")
    n = 0
    for raw in raws:
        tr = raw.tracks
        for k in np.flatnonzero(tr.object_type == static):
            pts = tr.position[k, tr.valid[k]]
            assert np.max(np.hypot(*(pts - pts.mean(0)).T)) < 0.5, (raw.scenario_id, tr.ids[k])
            n += 1
    assert n >= 10


def test_positions_match_independent_transform(converted, ann, poses):
    """Grid step 0 of window 0 is the first sweep: positions equal the scipy SE(3) transform; a
    mid-window step equals the linear interpolation of the two bracketing sweeps."""
    folder = converted[1].folders[0]
    info = _info(folder)
    table = {
        k: np.asarray(v)
        for k, v in pq.read_table(next(folder.glob("scenario_*.parquet"))).to_pydict().items()
    }
    sweeps = np.unique(ann["timestamp_ns"])
    assert info["start_timestamp_ns"] == sweeps[0]
    uuid_of = info["track_uuids"]
    checked = 0
    for step in (0, 77):
        t = sweeps[0] + step * 100_000_000
        i = np.searchsorted(sweeps, t, side="right") - 1
        w = (t - sweeps[i]) / (sweeps[i + 1] - sweeps[i])
        for r in np.flatnonzero((table["timestep"] == step) & (table["track_id"] != "AV")):
            a = _rows(ann, ann["track_uuid"] == uuid_of[table["track_id"][r]])
            lo = _rows(a, a["timestamp_ns"] == sweeps[i])
            hi = _rows(a, a["timestamp_ns"] == sweeps[i + 1])
            xy0, yaw0 = _ref_city(lo, poses)
            if w > 0:
                xy1, yaw1 = _ref_city(hi, poses)
                xy = xy0 + w * (xy1 - xy0)
                yaw = yaw0 + w * np.angle(np.exp(1j * (yaw1 - yaw0)))
            else:
                xy, yaw = xy0, yaw0
            np.testing.assert_allclose(
                [table["position_x"][r], table["position_y"][r]], xy[0], atol=1e-6
            )
            assert abs(np.angle(np.exp(1j * (table["heading"][r] - yaw[0])))) < 1e-6
            checked += 1
    assert checked > 40


def test_av_matches_ego_pose(converted, raws, poses):
    ts = poses["timestamp_ns"]
    yaw = Rotation.from_quat(_stack(poses, ["qx", "qy", "qz", "qw"])).as_euler("ZYX")[:, 0]
    for folder, raw in zip(converted[1].folders, raws):
        t = _info(folder)["start_timestamp_ns"] + np.arange(110) * 100_000_000
        av = raw.av_index
        assert raw.tracks.ids[av] == "AV" and raw.tracks.valid[av].all()
        assert raw.tracks.category[av] == 1 and AGENT_TYPES[raw.tracks.object_type[av]] == "vehicle"
        ref = np.stack([np.interp(t, ts, poses["tx_m"]), np.interp(t, ts, poses["ty_m"])], -1)
        np.testing.assert_allclose(raw.tracks.position[av], ref, atol=1e-6)
        ref_yaw = np.interp(t, ts, np.unwrap(yaw))
        assert np.max(np.abs(np.angle(np.exp(1j * (raw.tracks.heading[av] - ref_yaw))))) < 1e-6
        # Velocity: backward differences of the grid positions (forward at the first step).
        pos = raw.tracks.position[av]
        fd = np.diff(pos, axis=0) / 0.1
        np.testing.assert_allclose(raw.tracks.velocity[av, 1:], fd, atol=1e-9)
        if _info(folder)["window_start"] == 0:
            np.testing.assert_allclose(raw.tracks.velocity[av, 0], fd[0], atol=1e-9)
        speed = np.hypot(*raw.tracks.velocity[av].T)
        assert speed.max() < 30.0


def test_categories_and_focal(raws):
    for raw in raws:
        tr = raw.tracks
        cat = tr.category
        assert np.sum(cat == 3) == 1 and cat[raw.focal_index] == 3
        f = raw.focal_index
        assert AGENT_TYPES[tr.object_type[f]] in ("vehicle", "bus") and tr.valid[f].all()
        path = tr.position[f]
        assert np.max(np.hypot(*(path - path[0]).T)) >= 5.0
        # Scored: dynamic, fully observed, within 30 m of the AV at the current step.
        d = np.hypot(*(tr.position[:, 49] - tr.position[raw.av_index, 49]).T)
        dyn = np.isin(np.array(AGENT_TYPES)[tr.object_type], av2_sensor.DYNAMIC_TYPES)
        expect = tr.valid.all(1) & dyn & (d <= 30.0)
        expect[[f, raw.av_index]] = False
        np.testing.assert_array_equal(cat == 2, expect)
        assert np.all(cat[~tr.valid[:, :50].all(1)] <= 0)  # (history-only agents: fragments)


def test_type_table():
    p = np.zeros((4, 110, 2))
    p[1, :, 0] = np.linspace(0, 3, 110)  # a bicycle moving 3 m
    p[3, :, 1] = np.linspace(0, 0.5, 110)
    v = np.ones((4, 110), bool)
    types = av2_sensor.object_types(["BICYCLE", "BICYCLE", "BOLLARD", "MOTORCYCLE"], p, v)
    assert types == ["riderless_bicycle", "unknown", "static", "riderless_bicycle"]
    assert av2_sensor.object_types(["REGULAR_VEHICLE", "BUS", "PEDESTRIAN", "BICYCLIST"], p, v) == [
        "vehicle",
        "bus",
        "pedestrian",
        "cyclist",
    ]
    assert set(av2_sensor.SENSOR_TO_A2) >= {"MOTORCYCLIST", "CONSTRUCTION_CONE", "SIGN", "STROLLER"}
    for rule in av2_sensor.SENSOR_TO_A2.values():
        for t in rule if isinstance(rule, tuple) else (rule,):
            assert t in AGENT_TYPES


def test_finite_difference_velocity():
    pos = np.zeros((1, 6, 2))
    pos[0, :, 0] = [0, 1, 3, 6, 0, 0]
    valid = np.array([[False, True, True, True, False, True]])
    v = av2_sensor.finite_difference_velocity(pos, valid)
    np.testing.assert_allclose(v[0, :, 0], [0, 20, 20, 30, 0, 0])


def test_schema_matches_real_a2(converted):
    real = pq.read_schema(
        shared_path(
            "data", "real", "argoverse2", "motion_forecasting", A2_ID, f"scenario_{A2_ID}.parquet"
        )
    )
    folder = converted[1].folders[0]
    ours = pq.read_schema(next(folder.glob("scenario_*.parquet")))
    assert ours.names == real.names
    assert [f.type for f in ours] == [f.type for f in real]
    m = json.loads(next(folder.glob("log_map_archive_*.json")).read_text())
    real_m = json.loads(
        shared_path(
            "data",
            "real",
            "argoverse2",
            "motion_forecasting",
            A2_ID,
            f"log_map_archive_{A2_ID}.json",
        ).read_text()
    )
    assert list(m) == list(real_m)
    lane = next(iter(m["lane_segments"].values()))
    real_lane = next(iter(real_m["lane_segments"].values()))
    assert list(lane) == list(real_lane)


def test_round_trip_scene_builder(converted):
    priors = load_priors(shared_path("data", "priors"), "argoverse2")
    sizes = SceneSizes()
    folder = converted[1].folders[0]
    rec, stats = scene.prepare_scenario(folder, priors, sizes)
    validate_record(rec, sizes)
    f = int(rec["focal_index"])
    np.testing.assert_allclose(rec["agent_x"][f, -1, :3], 0.0, atol=1e-5)
    assert rec["agent_ids"][int(rec["av_index"])] == "AV"
    assert stats["hist_end_error_max"] < 0.1 and stats["future_rms"] < 0.2
    assert stats["num_lanes"] > 50


def test_map_crop(converted):
    folder = converted[1].folders[0]
    full = json.loads(next((_log_dir() / "map").glob("*.json")).read_text())
    ours = json.loads(next(folder.glob("log_map_archive_*.json")).read_text())
    raw = argoverse2.read_scenario_folder(folder)
    av = raw.tracks.position[raw.av_index]
    for eid, el in full["lane_segments"].items():
        pts = np.array(
            [[p["x"], p["y"]] for p in el["left_lane_boundary"] + el["right_lane_boundary"]]
        )
        near = np.min(np.hypot(*(pts[:, None] - av[None]).transpose(2, 0, 1))) <= 100.0
        assert (eid in ours["lane_segments"]) == near
        if near:
            assert ours["lane_segments"][eid]["left_lane_boundary"] == el["left_lane_boundary"]


def test_cli_resume_and_bad_input(tmp_path):
    out = tmp_path / "out"
    args = ["av2-sensor", "--logs", str(_log_dir()), "--out", str(out), "--stride", "100"]
    assert prep_main(args) == 0
    first = sorted(p.name for p in out.iterdir())
    assert len(first) == 1
    mtime = next(out.iterdir()).stat().st_mtime_ns
    assert prep_main(args) == 0
    assert next(out.iterdir()).stat().st_mtime_ns == mtime  # kept, not rewritten
    # A category outside the table is an error naming the file.
    bad = tmp_path / "bad"
    shutil.copytree(_log_dir(), bad)
    t = feather.read_table(bad / "annotations.feather")
    cats = t.column("category").to_pylist()
    cats[0] = "SPACESHIP"
    t = t.set_column(t.column_names.index("category"), "category", pa.array(cats))
    feather.write_feather(t, bad / "annotations.feather")
    with pytest.raises(RawDataError, match="annotations.feather.*SPACESHIP"):
        av2_sensor.read_log(bad)
    (bad / "city_SE3_egovehicle.feather").unlink()
    with pytest.raises(RawDataError, match="city_SE3_egovehicle"):
        av2_sensor.read_log(bad)
