"""Argoverse 2 reader: agent selection/order against the original preprocessing, av2 centrelines,
map attributes and clear errors on bad input."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest
from conftest import shared_path

from data_prep.raw import RawDataError
from data_prep.readers import argoverse2

SCENARIO = "0a1e6f0a-1817-4a98-b02e-db8c9327d151"


def _folder():
    return shared_path("data", "real", "argoverse2", "motion_forecasting", SCENARIO)


@pytest.fixture(scope="module")
def raw():
    return argoverse2.read_scenario_folder(_folder())


@pytest.fixture(scope="module")
def fixture():
    return np.load(shared_path("data", "parity", "prep_a2_0a1e6f0a.npz"))


def test_agents_match_original(raw, fixture):
    tr = raw.tracks
    assert tr.num_tracks == 38
    assert tr.ids == fixture["agent_ids"].tolist()
    np.testing.assert_array_equal(tr.object_type, fixture["object_type"])
    np.testing.assert_array_equal(tr.category, fixture["track_category"])
    assert raw.av_index == int(fixture["av_index"]) == 37
    assert raw.focal_index == int(fixture["agent_index"]) == 1
    valid = np.concatenate([fixture["timestep_x_mask"], fixture["timestep_y_mask"]], axis=1)
    np.testing.assert_array_equal(tr.valid, valid)
    np.testing.assert_array_equal(raw.timestamps, fixture["timestamps_seconds_f64"])
    assert raw.current_index == 49 and raw.dataset == "argoverse2"
    assert np.all(np.isnan(tr.size)) and np.all(tr.z == 0)


def test_agent_states_match_original(raw, fixture):
    """Global states rotated into the fixture's scene frame give its f64 x/y arrays."""
    tr = raw.tracks
    o, rot = fixture["global_origin"], fixture["global_R"]
    theta = float(fixture["global_theta"])
    xy = (tr.position - o) @ rot
    vel = tr.velocity @ rot
    states = np.concatenate([xy, (tr.heading - theta)[..., None], vel], -1) * tr.valid[..., None]
    ref = np.concatenate([fixture["x_f64"], fixture["y_f64"]], axis=1)
    np.testing.assert_allclose(states, ref, atol=1e-9)
    np.testing.assert_allclose(tr.position[raw.focal_index, 49], o, atol=1e-12)


def test_agent_order_is_first_appearance_in_history(raw):
    """Independent re-derivation from the raw rows (python loop, no dictionary encoding)."""
    table = pq.read_table(next(_folder().glob("*.parquet")), columns=["track_id", "timestep"])
    seen = []
    for tid, step in zip(
        table.column("track_id").to_pylist(), table.column("timestep").to_pylist()
    ):
        if step < 50 and tid not in seen:
            seen.append(tid)
    assert raw.tracks.ids == seen
    all_ids = set(table.column("track_id").to_pylist())
    assert len(all_ids) == 58 and len(seen) == 38  # 20 future-only tracks dropped


def test_interp_arc_and_centerline_hand_cases():
    pts = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 3.0, 0.0]])  # length 4
    out = argoverse2.interp_arc(5, pts)
    np.testing.assert_allclose(
        out, [[0, 0, 0], [1, 0, 0], [1, 1, 0], [1, 2, 0], [1, 3, 0]], atol=1e-12
    )
    left = np.array([[0.0, 1.0, 0.0], [10.0, 1.0, 0.0]])
    right = np.array([[0.0, -1.0, 0.0], [4.0, -1.0, 0.0], [10.0, -1.0, 0.0]])
    cl = argoverse2.lane_centerline(left, right)
    np.testing.assert_allclose(cl, np.stack([np.linspace(0, 10, 10), np.zeros(10)], -1), atol=1e-12)
    # Arc length includes z (av2 resamples the 3-D boundaries).
    up = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 3.0], [2.0, 0.0, 3.0]])  # 3-D lengths sqrt10, 1
    mid = argoverse2.interp_arc(3, up)[1]
    half = (np.sqrt(10.0) + 1.0) / 2.0
    np.testing.assert_allclose(mid, np.array([1.0, 0.0, 3.0]) * half / np.sqrt(10.0), atol=1e-12)


def test_map_attributes(raw, fixture):
    m = raw.map
    assert len(m.lanes) == 71 and len(m.crosswalks) == 6
    ids = [lane.id for lane in m.lanes] + [c.id for c in m.crosswalks] * 2
    np.testing.assert_array_equal(ids, fixture["mapel_ids"])
    np.testing.assert_array_equal([lane.lane_type for lane in m.lanes], fixture["mapel_type"][:71])
    np.testing.assert_array_equal(
        [(lane.left_mark, lane.right_mark) for lane in m.lanes], fixture["mapel_boundary_type"][:71]
    )
    np.testing.assert_array_equal(
        [lane.is_intersection for lane in m.lanes], fixture["mapel_is_intersection"][:71]
    )
    assert sum(lane.lane_type == 1 for lane in m.lanes) == 37  # README: 34 vehicle, 37 bike
    kinds = [f["kind"] for f in m.features]
    assert kinds.count("drivable_area") == 2 and kinds.count("crosswalk") == 6
    rings = np.array([f["xy"] for f in m.features if f["kind"] == "crosswalk"])
    np.testing.assert_allclose(rings, fixture["sim_crosswalk_polygons"][:, :, :2], atol=1e-9)


def test_centerline_ignores_map_field(raw):
    """The reader derives centrelines from the boundaries, not the JSON ``centerline`` field."""
    data = json.loads(next(_folder().glob("*.json")).read_text())
    ls = next(iter(data["lane_segments"].values()))
    stored = np.array([[p["x"], p["y"]] for p in ls["centerline"]])
    derived = raw.map.lanes[0].centerline
    assert derived.shape == (10, 2) and stored.shape[0] != 10
    left = np.array([[p["x"], p["y"], p["z"]] for p in ls["left_lane_boundary"]])
    right = np.array([[p["x"], p["y"], p["z"]] for p in ls["right_lane_boundary"]])
    np.testing.assert_allclose(derived[0], (left[0, :2] + right[0, :2]) / 2, atol=1e-12)
    np.testing.assert_allclose(derived[-1], (left[-1, :2] + right[-1, :2]) / 2, atol=1e-12)


# ------------------------------------------------------------------------------------------
# Bad input
# ------------------------------------------------------------------------------------------


def _copy(tmp_path):
    dst = tmp_path / SCENARIO
    dst.mkdir()
    for f in _folder().iterdir():
        shutil.copy(f, dst / f.name)
    return dst, next(dst.glob("*.parquet")), next(dst.glob("*.json"))


def _expect(folder, path, *words):
    with pytest.raises(RawDataError) as e:
        argoverse2.read_scenario_folder(folder)
    msg = str(e.value)
    assert str(path) in msg, msg
    for w in words:
        assert w in msg, msg


def test_truncated_parquet(tmp_path):
    folder, pq_path, _ = _copy(tmp_path)
    data = pq_path.read_bytes()
    pq_path.write_bytes(data[: len(data) // 2])
    _expect(folder, pq_path, "unreadable parquet")


def test_missing_column(tmp_path):
    folder, pq_path, _ = _copy(tmp_path)
    table = pq.read_table(pq_path)
    pq.write_table(table.drop(["heading"]), pq_path)
    _expect(folder, pq_path, "missing column", "heading")


def test_wrong_dtype(tmp_path):
    folder, pq_path, _ = _copy(tmp_path)
    table = pq.read_table(pq_path)
    i = table.schema.get_field_index("position_x")
    table = table.set_column(i, "position_x", pc.cast(table.column(i), pa.string()))
    pq.write_table(table, pq_path)
    _expect(folder, pq_path, "position_x", "dtype")


def _set_values(pq_path, column, rows, value):
    table = pq.read_table(pq_path)
    i = table.schema.get_field_index(column)
    col = table.column(i).to_numpy().copy()
    col[rows] = value
    pq.write_table(table.set_column(i, column, pa.array(col)), pq_path)
    return table


def test_nan_in_other_tracks_drops_only_their_rows(tmp_path, raw):
    """A NaN / inf in a non-focal, non-AV track's row drops that row only (the track is unobserved
    there), recorded in source["nonfinite_dropped"]; everything else reads as the clean file."""
    folder, pq_path, _ = _copy(tmp_path)
    table = _set_values(pq_path, "position_y", [7], np.nan)
    _set_values(pq_path, "velocity_x", [8, 9], np.inf)
    _set_values(pq_path, "heading", [9], -np.inf)
    track, step = table.column("track_id").to_pylist(), table.column("timestep").to_numpy()
    assert track[7] == track[8] == track[9] == "138902" and "138902" in raw.tracks.ids
    got = argoverse2.read_scenario_folder(folder)
    assert got.source["nonfinite_dropped"] == [
        {
            "track": "138902",
            "steps": [int(step[7]), int(step[8]), int(step[9])],
            "fields": ["position", "velocity", "heading"],
        }
    ]
    assert "nonfinite_dropped" not in raw.source  # the clean file records nothing
    a = raw.tracks.ids.index("138902")
    gone = np.zeros_like(raw.tracks.valid)
    gone[a, step[7:10]] = True
    assert got.tracks.ids == raw.tracks.ids
    np.testing.assert_array_equal(got.tracks.valid, raw.tracks.valid & ~gone)
    for name in ("position", "velocity", "heading"):
        want = getattr(raw.tracks, name).copy()
        want[gone] = 0.0
        np.testing.assert_array_equal(getattr(got.tracks, name), want, err_msg=name)
    assert (got.focal_index, got.av_index) == (raw.focal_index, raw.av_index)


def test_nan_in_focal_or_av_refuses_the_scene(tmp_path):
    folder, pq_path, _ = _copy(tmp_path)
    table = pq.read_table(pq_path)
    track = np.asarray(table.column("track_id").to_pylist())
    focal_row = int(np.flatnonzero(track == "138951")[3])
    av_row = int(np.flatnonzero(track == "AV")[0])
    original = pq_path.read_bytes()
    _set_values(pq_path, "heading", [focal_row], np.nan)
    _expect(folder, pq_path, "focal track '138951'", "non-finite heading", "timestep(s) [3]")
    pq_path.write_bytes(original)
    _set_values(pq_path, "position_x", [av_row], np.inf)
    _expect(folder, pq_path, "AV track 'AV'", "non-finite position")


def test_focal_missing_at_current_step(tmp_path):
    folder, pq_path, _ = _copy(tmp_path)
    table = pq.read_table(pq_path)
    drop = pc.and_(
        pc.equal(table.column("track_id"), "138951"), pc.equal(table.column("timestep"), 49)
    )
    pq.write_table(table.filter(pc.invert(drop)), pq_path)
    _expect(folder, pq_path, "focal", "current step")


def test_empty_map(tmp_path):
    folder, _, map_path = _copy(tmp_path)
    data = json.loads(map_path.read_text())
    data["lane_segments"] = {}
    map_path.write_text(json.dumps(data))
    _expect(folder, map_path, "no lane segments")


def test_malformed_json(tmp_path):
    folder, _, map_path = _copy(tmp_path)
    map_path.write_text(map_path.read_text()[:1000])
    _expect(folder, map_path, "unreadable map JSON")


def test_bad_lane_attribute(tmp_path):
    folder, _, map_path = _copy(tmp_path)
    data = json.loads(map_path.read_text())
    next(iter(data["lane_segments"].values()))["lane_type"] = "HOVERCRAFT"
    map_path.write_text(json.dumps(data))
    _expect(folder, map_path, "lane segment", "HOVERCRAFT")


def test_missing_files(tmp_path):
    with pytest.raises(RawDataError, match="expected one scenario_"):
        argoverse2.read_scenario_folder(tmp_path)
