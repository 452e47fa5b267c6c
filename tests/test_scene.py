"""Scene records from the real A2 scenario against the original preprocessing, plus truncation and
padding rules."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import shared_path

from data_prep import priors as priors_mod
from data_prep import scene
from data_prep.readers import argoverse2
from epd_jax import geometry
from epd_jax.schema import SceneSizes, validate_record

SCENARIO = "0a1e6f0a-1817-4a98-b02e-db8c9327d151"
A = 38


def _folder():
    return shared_path("data", "real", "argoverse2", "motion_forecasting", SCENARIO)


@pytest.fixture(scope="module")
def priors():
    return priors_mod.load_priors(shared_path("data", "priors"), "argoverse2")


@pytest.fixture(scope="module")
def fixture():
    return np.load(shared_path("data", "parity", "prep_a2_0a1e6f0a.npz"))


@pytest.fixture(scope="module")
def raw():
    return argoverse2.read_scenario_folder(_folder())


@pytest.fixture(scope="module")
def built(priors):
    return scene.prepare_scenario(_folder(), priors, SceneSizes())


def _close_f32(got, ref_f64, atol):
    """|float32 record value - f64 reference| <= atol + half a float32 ulp of the value."""
    got = np.asarray(got)
    assert got.dtype == np.float32
    tol = atol + 0.5 * np.spacing(np.abs(ref_f64).astype(np.float32)).astype(np.float64)
    err = np.abs(got.astype(np.float64) - ref_f64)
    assert np.all(err <= tol), float((err - tol).max())


def test_record_validates(built):
    rec, stats = built
    validate_record(rec, SceneSizes(), where=SCENARIO)
    assert rec["scenario_id"] == SCENARIO
    assert stats["num_agents"] == A and stats["agents_truncated"] == 0
    assert stats["num_map_elements"] == 83 == stats["num_lanes"] + 2 * stats["num_crosswalks"]


def test_agents_match_original(built, fixture):
    rec, _ = built
    assert rec["agent_ids"][:A] == fixture["agent_ids"].tolist()
    assert rec["agent_ids"][A:] == [""] * (64 - A)
    np.testing.assert_array_equal(rec["agent_type"][:A], fixture["object_type"])
    np.testing.assert_array_equal(rec["agent_category"][:A], fixture["track_category"])
    assert int(rec["av_index"]) == 37 and int(rec["focal_index"]) == 1
    np.testing.assert_array_equal(rec["agent_x_mask"][:A], fixture["timestep_x_mask"])
    np.testing.assert_array_equal(rec["agent_y_mask"][:A], fixture["timestep_y_mask"])
    _close_f32(rec["agent_x"][:A], fixture["x_f64"], 1e-9)
    _close_f32(rec["agent_y"][:A], fixture["y_f64"], 1e-9)
    _close_f32(rec["agent_time_window"][:A], fixture["time_window_f64"], 0.0)
    np.testing.assert_allclose(rec["global_origin"], fixture["global_origin"], atol=1e-12)
    np.testing.assert_allclose(rec["global_theta"], fixture["global_theta"], atol=1e-12)
    np.testing.assert_allclose(
        geometry.rotation_matrix(rec["global_theta"]), fixture["global_R"], atol=1e-12
    )


def test_history_cps_match_tracker(built, fixture):
    rec, stats = built
    # float64 agreement is ~1e-10 m; the record's float32 rounding dominates.
    _close_f32(rec["agent_cps_hist"][:A], fixture["cps_mean_phib64_f64"], 1e-7)
    assert stats["hist_end_error_max"] < 0.05


def test_future_cps_match_fit(built, fixture):
    rec, _ = built
    has = rec["agent_has_future_fit"][:A]
    expected = fixture["timestep_y_mask"].any(axis=1) | fixture["timestep_x_mask"][:, -1]
    np.testing.assert_array_equal(has, expected)
    _close_f32(rec["agent_cps_fut"][:A][has], fixture["cps_mean_fut_f64"][has], 1e-5)
    assert np.all(rec["agent_cps_fut"][:A][~has] == 0)


def test_map_matches_original(built, fixture, raw):
    rec, _ = built
    m = 83
    assert rec["map_valid"][:m].all() and not rec["map_valid"][m:].any()
    np.testing.assert_array_equal(rec["map_ids"][:m], fixture["mapel_ids"])
    np.testing.assert_array_equal(rec["map_type"][:m], fixture["mapel_type"])
    np.testing.assert_array_equal(rec["map_boundary_type"][:m], fixture["mapel_boundary_type"])
    np.testing.assert_array_equal(rec["map_is_intersection"][:m], fixture["mapel_is_intersection"])
    assert np.all(rec["map_type"][m:] == -1) and np.all(rec["map_cps"][m:] == 0)
    # Element reference poses (centreline at tau = 0.5) against the original's load-time
    # transform (float32): every element, TLS-refined centrelines included, agrees to float32
    # rounding (the map fit reproduces the original's TLS, test_map_fit).
    pos, head = geometry.element_reference_pose(rec["map_cps"][:m, 2].astype(np.float64))
    d = np.hypot(*(pos - fixture["tb_reference_pos"]).T)
    dh = np.abs(geometry.wrap_angle(head - fixture["tb_reference_heading"]))
    assert d.max() < 1e-4 and dh.max() < 1e-5, (d.max(), dh.max())


def test_map_features_in_scene_frame(built, fixture):
    rec, _ = built
    feats = rec["map_features"]
    assert [f["kind"] for f in feats].count("drivable_area") == 2
    cws = np.array([f["xy"] for f in feats if f["kind"] == "crosswalk"], np.float64)
    ref = (fixture["sim_crosswalk_polygons"][:, :, :2] - fixture["global_origin"]) @ fixture[
        "global_R"
    ]
    np.testing.assert_allclose(cws, ref, atol=1e-4)
    assert all(f["xy"].dtype == np.float32 and f["z"].size == 0 for f in feats)


def test_agent_sizes_and_z(built, fixture):
    rec, _ = built
    sizes = rec["agent_size"][:A]
    types = fixture["object_type"]
    boxes = {
        0: (4.8, 2.0, 1.0),
        1: (0.6, 0.6, 1.7),
        5: (0.5, 0.5, 1.0),
        6: (0.5, 0.5, 1.0),
        8: (0.5, 0.5, 1.0),
    }
    for a in range(A):
        np.testing.assert_allclose(sizes[a], boxes[int(types[a])], atol=1e-6)
    # The WOSAC conversion's boxes (reference-notes §9.3) are the fixture's sim track sizes.
    np.testing.assert_allclose(sizes, fixture["sim_track_states"][:, 49, 3:6], atol=1e-6)
    assert np.all(rec["agent_size"][A:] == 0) and np.all(rec["agent_z"] == 0)


def test_stats_and_timings(built):
    _, stats = built
    for k in ("future_rms", "map_fit_rms", "hist_end_error_mean"):
        assert np.isfinite(stats[k]) and 0 <= stats[k] < 0.5, (k, stats[k])
    assert set(stats["timings"]) == {"tracking", "future_fit", "map_fit", "rest", "read"}
    assert all(v > 0 for v in stats["timings"].values())


def test_real_sizes_override_boxes(raw, priors):
    raw2 = argoverse2.read_scenario_folder(_folder())
    raw2.tracks.size[0] = (3.0, 1.5, 1.2)
    rec, _ = scene.build_record(raw2, priors, SceneSizes())
    np.testing.assert_allclose(rec["agent_size"][0], (3.0, 1.5, 1.2), atol=1e-6)
    np.testing.assert_allclose(rec["agent_size"][2], (4.8, 2.0, 1.0), atol=1e-6)


def test_truncation_keeps_focal_av_scored_then_nearest(raw, priors):
    sizes = SceneSizes(max_agents=6, max_map_elements=20)
    rec, stats = scene.build_record(raw, priors, sizes)
    validate_record(rec, sizes)
    tr = raw.tracks
    # Independent expectation: focal, AV, scored; fill with the nearest (last history position).
    must = [raw.focal_index, raw.av_index] + [
        i for i in range(tr.num_tracks) if tr.category[i] >= 2 and i != raw.focal_index
    ]
    focal_pos = tr.position[raw.focal_index, 49]
    dist = {}
    for i in range(tr.num_tracks):
        last = max(t for t in range(50) if tr.valid[i, t])
        dist[i] = float(np.linalg.norm(tr.position[i, last] - focal_pos))
    rest = sorted((i for i in range(tr.num_tracks) if i not in must), key=lambda i: dist[i])
    expected = sorted(must + rest[: 6 - len(must)])
    assert rec["agent_ids"][:6] == [tr.ids[i] for i in expected]
    assert rec["agent_ids"][int(rec["focal_index"])] == tr.ids[raw.focal_index]
    assert rec["agent_ids"][int(rec["av_index"])] == "AV"
    assert stats["agents_truncated"] == A - 6 and int(rec["num_agents_total"]) == A
    # The focal agent is still the scene origin.
    np.testing.assert_allclose(rec["agent_x"][int(rec["focal_index"]), 49, :3], 0, atol=1e-5)
    # Map: the 20 elements whose reference point is nearest the focal agent, in original order.
    # The two directions of a crosswalk share their reference point (up to rounding), so a tie at
    # the cut may go either way: selected rows are full rows in order, none farther than any
    # unselected one (1e-6 m).
    full, _ = scene.build_record(raw, priors, SceneSizes())
    pos, _ = geometry.element_reference_pose(full["map_cps"][:83, 2].astype(np.float64))
    dist = np.hypot(*pos.T)
    rows = [
        int(
            np.flatnonzero(
                (full["map_cps"][:83] == c).all(axis=(1, 2, 3)) & (full["map_ids"][:83] == i)
            )[0]
        )
        for c, i in zip(rec["map_cps"][:20], rec["map_ids"][:20])
    ]
    assert rows == sorted(set(rows)) and len(rows) == 20
    others = np.setdiff1d(np.arange(83), rows)
    assert dist[rows].max() <= dist[others].min() + 1e-6
    near = np.sort(np.argsort(dist)[:20])
    assert np.abs(np.sort(dist[rows]) - np.sort(dist[near])).max() < 1e-6
    assert stats["map_elements_truncated"] == 63 and int(rec["num_map_elements_total"]) == 83


def test_truncation_cap_below_priority_keeps_focal_and_av(raw, priors):
    rec, stats = scene.build_record(raw, priors, SceneSizes(max_agents=2))
    assert sorted(rec["agent_ids"][:2]) == sorted(["138951", "AV"])
    assert stats["num_agents"] == 2


def _drop_steps(raw, k, steps):
    """Reference: ``raw`` with the steps of track k made unobserved (values 0) by hand."""
    import copy

    ref = copy.deepcopy(raw)
    for name in ("position", "velocity", "heading", "z"):
        getattr(ref.tracks, name)[k, steps] = 0.0
    ref.tracks.valid[k, steps] = False
    return ref


def test_nonfinite_state_of_another_agent_drops_only_those_steps(raw, priors):
    """NaN / inf at valid steps of a non-focal, non-AV agent: the record is the one of the scene
    with those steps unobserved, the drop is listed in the record's source and counted in the
    stats (hence in the manifest); non-finite values at invalid steps are zeroed silently."""
    import copy

    k = 0
    assert k not in (raw.focal_index, raw.av_index)
    valid_steps = np.flatnonzero(raw.tracks.valid[k, :50])
    invalid_steps = np.flatnonzero(~raw.tracks.valid[k])
    t1, t2 = int(valid_steps[-1]), int(valid_steps[len(valid_steps) // 2])
    bad = copy.deepcopy(raw)
    bad.tracks.position[k, t1, 0] = np.nan
    bad.tracks.z[k, t2] = np.inf
    bad.tracks.heading[k, invalid_steps[0]] = np.nan  # not an observation: no drop, no count
    rec, stats = scene.build_record(bad, priors, SceneSizes())
    ref, ref_stats = scene.build_record(_drop_steps(raw, k, [t2, t1]), priors, SceneSizes())
    validate_record(rec, SceneSizes())
    for name, value in rec.items():
        if isinstance(value, np.ndarray):
            np.testing.assert_array_equal(value, ref[name], err_msg=name)
    assert rec["agent_ids"] == ref["agent_ids"]
    assert stats["nonfinite_steps_dropped"] == 2 and ref_stats["nonfinite_steps_dropped"] == 0
    note = rec["source"]["nonfinite_dropped"]
    assert repr(raw.tracks.ids[k]) in note and str(sorted([t1, t2])) in note
    assert "position" in note and "'z'" in note
    assert "nonfinite_dropped" not in ref["source"]
    assert np.isnan(bad.tracks.position[k, t1, 0])  # the caller's scene is not modified


@pytest.mark.parametrize("who,field", [("focal", "position"), ("AV", "velocity")])
def test_nonfinite_state_of_focal_or_av_refuses_the_scene(raw, priors, who, field):
    import copy

    from data_prep.raw import RawDataError

    bad = copy.deepcopy(raw)
    k = raw.focal_index if who == "focal" else raw.av_index
    getattr(bad.tracks, field)[k, 10, 1] = np.nan
    with pytest.raises(RawDataError) as e:
        scene.build_record(bad, priors, SceneSizes())
    msg = str(e.value)
    assert raw.source["scenario_file"] in msg, msg
    assert f"{who} track {raw.tracks.ids[k]!r} has non-finite {field} at step(s) [10]" in msg, msg
