"""WOMD Scenario reader, decoder and homogenization (data_prep.readers.womd_proto / readers.womd / waymo) on the two real
scenario records, checked against the facts of shared/data/real/README.md and metrics-and-formats-notes WOMD format and
against an independent hand-written wire-format decode."""

from __future__ import annotations

import struct
from collections import Counter

import numpy as np
import pytest
from conftest import shared_path

from data_prep import map_fit, waymo
from data_prep.raw import RawDataError

FILES = {"one": "motion_data_one_scenario.tfrecord", "input": "womd_scenario_input.tfrecord"}


def _path(key):
    return shared_path("data", "real", "womd", "scenario_proto", FILES[key])


@pytest.fixture(scope="module")
def decoded():
    out = {}
    for key in FILES:
        path = _path(key)
        ((index, msg),) = list(waymo.read_scenarios(path))
        raw, extras = waymo.decode_scenario(msg, path=str(path), record=index)
        out[key] = (raw, extras, msg)
    return out


@pytest.fixture(scope="module")
def homogenized(decoded):
    return {k: waymo.homogenize(raw, ex, "homogenized") for k, (raw, ex, _) in decoded.items()}


# ------------------------------------------------------------------------------------------
# An independent decoder of a few fields, straight from the wire format (metrics-and-formats-notes WOMD format §2).
# ------------------------------------------------------------------------------------------


def _varint(buf, pos):
    result = shift = 0
    while True:
        b = buf[pos]
        pos += 1
        result |= (b & 0x7F) << shift
        shift += 7
        if not b & 0x80:
            return result, pos


def _fields(buf):
    """Yields (field number, wire type, value) of one message; value = int, or bytes for 1/2/5."""
    pos = 0
    while pos < len(buf):
        key, pos = _varint(buf, pos)
        num, wt = key >> 3, key & 7
        if wt == 0:
            val, pos = _varint(buf, pos)
        elif wt == 1:
            val, pos = buf[pos : pos + 8], pos + 8
        elif wt == 2:
            n, pos = _varint(buf, pos)
            val, pos = buf[pos : pos + n], pos + n
        elif wt == 5:
            val, pos = buf[pos : pos + 4], pos + 4
        else:
            raise ValueError(f"wire type {wt}")
        yield num, wt, val


def _signed32(v):
    v &= (1 << 64) - 1
    v = v - (1 << 64) if v >> 63 else v
    return int(np.int32(v))


def _hand_decode(payload):
    ids, first_x, n_states, feature_kinds = [], [], [], Counter()
    sid = sdc = None
    for num, wt, val in _fields(payload):
        if num == 5:
            sid = val.decode()
        elif num == 6:
            sdc = _signed32(val)
        elif num == 2:  # Track
            states = []
            for tn, twt, tv in _fields(val):
                if tn == 1:
                    ids.append(_signed32(tv))
                elif tn == 3:
                    states.append(tv)
            n_states.append(len(states))
            x = 0.0  # proto2 default when the field is absent
            for sn, swt, sv in _fields(states[0]):
                if sn == 2 and swt == 1:
                    x = struct.unpack("<d", sv)[0]
            first_x.append(x)
        elif num == 8:  # MapFeature: the oneof field number tells the kind
            kinds = [fn for fn, _, _ in _fields(val) if fn in (3, 4, 5, 7, 8, 9, 10)]
            feature_kinds[kinds[-1]] += 1
    return sid, sdc, ids, first_x, n_states, feature_kinds


@pytest.mark.parametrize("key", list(FILES))
def test_matches_independent_wire_decode(decoded, key):
    raw, extras, _ = decoded[key]
    from data_prep.readers.tfrecord import read_records

    ((_, payload),) = list(read_records(_path(key)))
    sid, sdc, ids, first_x, n_states, kinds = _hand_decode(payload)
    assert raw.scenario_id == sid
    assert raw.av_index == sdc == extras.sdc_track_index
    assert extras.track_ids.tolist() == ids
    assert raw.tracks.ids == [str(i) for i in ids]
    np.testing.assert_array_equal(extras.states[:, 0, 0], first_x)
    assert set(n_states) == {91}
    names = {
        3: "lane_center",
        4: "road_line",
        5: "road_edge",
        7: "stop_sign",
        8: "crosswalk",
        9: "speed_bump",
        10: "driveway",
    }
    assert Counter(f["kind"] for f in raw.map.features) == {names[k]: v for k, v in kinds.items()}


def test_first_scenario_facts(decoded):
    raw, ex, msg = decoded["one"]
    assert raw.scenario_id == "637f20cafde22ff8"
    assert raw.tracks.num_tracks == 83 and ex.states.shape == (83, 91, 9)
    assert ex.current_time_index == 10 and raw.current_index == 10
    assert int(ex.valid[:, 10].sum()) == 50
    assert int(ex.valid.all(axis=1).sum()) == 24
    assert raw.av_index == 82
    assert len(ex.tracks_to_predict) == 3 and ex.objects_of_interest.size == 0
    assert Counter(ex.womd_object_type.tolist()) == {1: 70, 2: 10, 3: 3}
    # A2 index: vehicle 0, pedestrian 1, cyclist 3.
    assert Counter(raw.tracks.object_type.tolist()) == {0: 70, 1: 10, 3: 3}
    kinds = Counter(f["kind"] for f in raw.map.features)
    assert kinds == {
        "lane_center": 199,
        "road_line": 59,
        "road_edge": 28,
        "stop_sign": 8,
        "crosswalk": 4,
        "speed_bump": 3,
    }
    assert len(raw.map.lanes) == 199 and len(raw.map.crosswalks) == 4
    # Traffic signals at all 91 steps.
    assert len(msg.dynamic_map_states) == 91 and raw.map.signals
    assert all(s["states"].shape == (91,) for s in raw.map.signals)
    np.testing.assert_allclose(raw.timestamps[[0, 10, 90]], [0.0, 1.0, 9.0], atol=1e-3)
    # Spot values: the proto ObjectState of track 0 at step 0, and zeroing of invalid steps.
    s = msg.tracks[0].states[0]
    np.testing.assert_array_equal(raw.tracks.position[0, 0], [s.center_x, s.center_y])
    assert raw.tracks.heading[0, 0] == s.heading
    inv = ~raw.tracks.valid
    assert np.all(raw.tracks.position[inv] == 0) and np.all(raw.tracks.heading[inv] == 0)


def test_second_scenario_facts(decoded):
    raw, ex, msg = decoded["input"]
    assert raw.scenario_id == "ee519cf571686d19"
    assert raw.tracks.num_tracks == 257 and int(ex.valid[:, 10].sum()) == 84
    assert raw.av_index == 256 and len(ex.tracks_to_predict) == 4
    assert ex.objects_of_interest.size == 2
    assert Counter(raw.tracks.object_type.tolist()) == {0: 189, 1: 68}
    kinds = Counter(f["kind"] for f in raw.map.features)
    assert kinds == {
        "lane_center": 114,
        "road_edge": 75,
        "road_line": 12,
        "speed_bump": 6,
        "crosswalk": 4,
        "stop_sign": 4,
    }
    assert sum(kinds.values()) == 215
    assert raw.map.signals == [] and len(msg.dynamic_map_states) in (0, 91)


@pytest.mark.parametrize("key", list(FILES))
def test_homogenized_agents_focal_categories(decoded, homogenized, key):
    raw, ex, _ = decoded[key]
    h = homogenized[key]
    v = ex.valid
    agents = [i for i in range(v.shape[0]) if v[i, :50].any()]
    assert h.source["track_indices"] == agents
    assert h.tracks.ids == [str(ex.track_ids[i]) for i in agents]
    assert h.current_index == 49 and h.timestamps.shape == (91,)
    assert h.tracks.position.shape == (len(agents), 91, 2)
    # Focal: first tracks_to_predict entry (not the SDC) valid at all of 49..90.
    focal = next(k for k in ex.tracks_to_predict if k != ex.sdc_track_index and v[k, 49:].all())
    assert agents[h.focal_index] == focal
    assert agents[h.av_index] == ex.sdc_track_index
    cat = h.tracks.category
    assert cat[h.focal_index] == 3 and np.sum(cat == 3) == 1
    scored = {
        agents.index(k)
        for k in ex.tracks_to_predict
        if k != ex.sdc_track_index and k != focal and k in agents
    }
    assert set(np.nonzero(cat == 2)[0].tolist()) == scored
    rest = [r for r in range(len(agents)) if cat[r] < 2]
    full = v[np.asarray(agents)[rest], :50].all(1)
    np.testing.assert_array_equal(cat[rest], np.where(full, 1, 0))
    np.testing.assert_array_equal(h.tracks.valid, v[agents])


def test_first_scenario_focal_is_first_tracks_to_predict(homogenized, decoded):
    _, ex, _ = decoded["one"]
    h = homogenized["one"]
    # tracks_to_predict = [72, 43, 42]; 72 is valid at all of 49..90 -> focal.
    assert ex.tracks_to_predict.tolist() == [72, 43, 42]
    assert h.source["track_indices"][h.focal_index] == 72


def test_native_layout(decoded):
    raw, ex, _ = decoded["one"]
    n = waymo.homogenize(raw, ex, "native")
    assert n.timestamps.shape == (130,) and n.current_index == 49
    assert n.source["step_offset"] == -39
    rows = n.source["track_indices"]
    assert rows == [i for i in range(83) if ex.valid[i, :11].any()]
    # Row 49 is WOMD step 10; row 129 step 90; rows 0..38 are padding.
    np.testing.assert_array_equal(n.tracks.position[:, 49], raw.tracks.position[rows, 10])
    np.testing.assert_array_equal(n.tracks.position[:, 129], raw.tracks.position[rows, 90])
    assert not n.tracks.valid[:, :39].any()
    np.testing.assert_allclose(np.diff(n.timestamps[:40]), 0.1, atol=1e-3)
    np.testing.assert_allclose(n.timestamps[49] - n.timestamps[39], 1.0, atol=1e-3)
    focal = rows[n.focal_index]
    assert focal in ex.tracks_to_predict and ex.valid[focal, 10:].all()
    assert all(s["states"].shape == (130,) for s in n.map.signals)


def test_no_focal_is_skipped(decoded):
    raw, ex, _ = decoded["one"]
    import dataclasses

    bad = dataclasses.replace(ex, tracks_to_predict=np.asarray([82, 43], np.int32))
    with pytest.raises(waymo.SkipScenario, match="637f20cafde22ff8.*no tracks_to_predict"):
        waymo.homogenize(raw, bad)


def test_bad_payload_names_record(tmp_path):
    from data_prep.readers.tfrecord import write_records

    p = tmp_path / "junk.tfrecord"
    good = _path("one").read_bytes()[12:-4]
    write_records(p, [good, b"\x0a\xff\xff"])  # field 1 (double) with a wrong wire type and junk
    with pytest.raises(RawDataError, match=r"junk\.tfrecord: record 1"):
        list(waymo.read_scenarios(p))
    bad = []
    assert [i for i, _ in waymo.read_scenarios(p, skip_bad=True, bad=bad)] == [0]
    assert bad[0].index == 1


# ------------------------------------------------------------------------------------------
# Map elements
# ------------------------------------------------------------------------------------------


def test_crosswalk_edges_pair_opposite_sides():
    # 4-point rectangle whose first side is the long one: edges 0-1 and 3-2.
    rect = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 3.0], [0.0, 3.0]])
    e1, e2 = waymo.crosswalk_edges(rect)
    np.testing.assert_array_equal(e1, [[0, 0], [10, 0]])
    np.testing.assert_array_equal(e2, [[0, 3], [10, 3]])
    # First side short: edges 1-2 and 0-3.
    e1, e2 = waymo.crosswalk_edges(rect[[1, 2, 3, 0]][::-1])  # starts with a 3 m side
    assert np.hypot(*(e1[1] - e1[0])) == pytest.approx(10.0)
    np.testing.assert_allclose(e1[1] - e1[0], e2[1] - e2[0])  # same orientation
    # 6-point polygon (a rotated 12 x 4 hexagon-ish shape): minimum rotated rectangle, long sides
    # paired with the opposite one (parallel, 4 m apart) even when the rectangle starts long.
    th = 0.3
    r = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    poly = np.array([[0, 0], [6, -0.0], [12, 0], [12, 4], [6, 4], [0, 4]], float) @ r.T
    e1, e2 = waymo.crosswalk_edges(poly)
    d1, d2 = e1[1] - e1[0], e2[1] - e2[0]
    assert np.hypot(*d1) == pytest.approx(12.0) and np.hypot(*d2) == pytest.approx(12.0)
    np.testing.assert_allclose(d1, d2, atol=1e-9)
    # Distance between the parallel edges = the short side (4 m), i.e. the opposite side.
    n = np.array([-d1[1], d1[0]]) / 12.0
    assert abs(np.dot(e2[0] - e1[0], n)) == pytest.approx(4.0)


def test_split_fit_lane_recursion_rule():
    # A fake fit whose end control points miss the raw ends by 0.2 m whenever K > 10 points:
    # 40 -> 21 + 20 -> (11 + 11) + (11 + 10) -> 11-point pieces split once more (depth 3 stop).
    calls = []

    def fit(p):
        calls.append(len(p))
        cps = np.linspace(p[0], p[-1], 4)
        if len(p) > 10:
            cps[0] += 0.2
        return cps

    pts = np.stack([np.arange(40.0), np.zeros(40)], axis=1)
    pieces = map_fit.split_fit_lane(pts, fit=fit)
    assert calls[:3] == [40, 21, 11]
    # Leaves: 11->(6,6), 11->(6,6), 11->(6,6), 10 (no split) = 7 pieces.
    assert len(pieces) == 7
    assert pieces[0][-1][0] == pytest.approx(5.0)  # first leaf ends at the shared middle point
    assert pieces[-1][-1][0] == pytest.approx(39.0)
    # Depth limit: a fit that never reaches the ends stops at 8 pieces.
    pts = np.stack([np.arange(200.0), np.zeros(200)], axis=1)
    pieces = map_fit.split_fit_lane(pts, fit=lambda p: np.linspace(p[0], p[-1], 4) + 1.0)
    assert len(pieces) == 8
    # Short polylines (< 8 points) are never split.
    assert (
        len(map_fit.split_fit_lane(pts[:7], fit=lambda p: np.linspace(p[0], p[-1], 4) + 1.0)) == 1
    )


def test_womd_map_elements_real(homogenized):
    h = homogenized["one"]
    me = waymo.womd_map_elements(h.map)
    lanes = [l for l in h.map.lanes if len(l.centerline) >= 2]
    n_lane_el = me.num_elements - 8
    assert n_lane_el >= len(lanes)
    assert me.ids[:n_lane_el].tolist() == sorted(
        me.ids[:n_lane_el].tolist(), key=[l.id for l in lanes].index
    )
    # Crosswalks interleaved: cw1, cw1 reversed, cw2, ...; boundaries zero; types and flags.
    cw_ids = [c.id for c in h.map.crosswalks]
    assert me.ids[n_lane_el:].tolist() == [i for c in cw_ids for i in (c, c)]
    np.testing.assert_array_equal(me.cps[n_lane_el + 1 :: 2, 2], me.cps[n_lane_el::2, 2, ::-1])
    assert np.all(me.cps[:, :2] == 0)
    assert me.type[n_lane_el:].tolist() == [3] * 8
    assert np.all(me.boundary_type[:n_lane_el] == 0) and np.all(me.boundary_type[n_lane_el:] == 15)
    assert np.all(me.is_intersection == 2)
    # Every lane's first / last sub-element starts / ends within 0.1 m of the raw polyline ends,
    # unless it hit the depth limit (then at most 8 pieces).
    for lane in lanes:
        rows = np.nonzero(me.ids[:n_lane_el] == lane.id)[0]
        assert 1 <= len(rows) <= 8
        if len(rows) == 1 and len(lane.centerline) >= 8:
            c = me.cps[rows[0], 2]
            assert np.hypot(*(c[0] - lane.centerline[0])) <= 0.1
            assert np.hypot(*(c[-1] - lane.centerline[-1])) <= 0.1
    # Crosswalk centre = mean of the two long polygon edges.
    cw = h.map.crosswalks[0]
    c = me.cps[n_lane_el, 2]
    np.testing.assert_allclose(c[0], 0.5 * (cw.edge1[0] + cw.edge2[0]), atol=1e-6)
    np.testing.assert_allclose(c[-1], 0.5 * (cw.edge1[-1] + cw.edge2[-1]), atol=1e-6)


def test_focal_history_fit_ends_at_current_state(homogenized):
    from data_prep.priors import families_of, load_priors
    from data_prep.tracking import track_histories

    priors = load_priors(shared_path("data", "priors"), "waymo")
    for h in homogenized.values():
        t = h.tracks
        fam = families_of(t.object_type, h.av_index)
        cps = track_histories(
            t.position[:, :50],
            t.velocity[:, :50],
            t.heading[:, :50],
            t.valid[:, :50],
            h.timestamps[:50],
            fam,
            h.av_index,
            priors,
        )
        f = h.focal_index
        assert np.hypot(*(cps[f, -1] - t.position[f, 49])) < 0.3


# ------------------------------------------------------------------------------------------
# Scene records and the sharded CLI
# ------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def womd_priors():
    from data_prep.priors import load_priors

    return load_priors(shared_path("data", "priors"), "waymo")


@pytest.fixture(scope="module")
def lane_cache():
    return map_fit.LaneSplitCache()


def test_build_womd_record(homogenized, womd_priors, lane_cache):
    from epd_jax import geometry
    from epd_jax.schema import validate_record

    h = homogenized["one"]
    sizes = waymo.sizes_for_layout("homogenized")
    rec, stats = waymo.build_womd_record(h, womd_priors, sizes, lane_cache)
    validate_record(rec, sizes)
    f = int(rec["focal_index"])
    assert rec["agent_ids"][f] == h.tracks.ids[h.focal_index]
    assert rec["agent_category"][f] == 3
    # Scene frame: focal at the origin with heading 0 at step 49; history fit ends there.
    np.testing.assert_allclose(rec["agent_x"][f, 49, :3], 0.0, atol=1e-4)
    assert np.hypot(*rec["agent_cps_hist"][f, -1]) < 0.3
    assert rec["agent_y_mask"][f].all() and rec["agent_y"].shape[1] == 41
    # Map: WOMD elements, zero boundaries, crosswalk types, truncation to the cap (212 > 160).
    assert int(rec["num_map_elements_total"]) == stats["num_map_elements_total"] == 212
    assert rec["map_valid"].sum() == 160 and np.all(rec["map_cps"][:, :2] == 0)
    me = waymo.womd_map_elements(h.map)
    back = geometry.from_frame(
        rec["map_cps"][rec["map_valid"], 2].astype(np.float64),
        rec["global_origin"],
        float(rec["global_theta"]),
    )
    ids = rec["map_ids"][rec["map_valid"]]
    # Every kept element is one of the fitted global elements with the same id.
    for i in range(0, len(ids), 17):
        cand = me.cps[me.ids == ids[i], 2]
        assert np.min(np.abs(cand - back[i]).max(axis=(1, 2))) < 1e-2
    kinds = {m["kind"] for m in rec["map_features"]}
    assert {"road_edge", "lane_center", "crosswalk", "stop_sign"} <= kinds
    assert rec["traffic_signals"] and rec["traffic_signals"][0]["states"].shape == (91,)
    assert "path" not in rec["source"]


def test_build_native_record(decoded, womd_priors, lane_cache):
    from epd_jax.schema import validate_record

    raw, ex, _ = decoded["one"]
    n = waymo.homogenize(raw, ex, "native")
    sizes = waymo.sizes_for_layout("native")
    assert (sizes.hist_steps, sizes.fut_steps) == (50, 80)
    rec, _ = waymo.build_womd_record(n, womd_priors, sizes, lane_cache)
    validate_record(rec, sizes)
    f = int(rec["focal_index"])
    assert not rec["agent_x_mask"][:, :39].any()  # padded rows
    assert rec["agent_x_mask"][f, 39:].all() and rec["agent_y_mask"][f].all()
    assert np.hypot(*rec["agent_cps_hist"][f, -1]) < 0.3
    assert rec["source"]["step_offset"] == "-39"


def test_cli_writes_shards_and_skips_unreadable(tmp_path):
    from data_prep.__main__ import main
    from data_prep.readers.tfrecord import read_records, write_records
    from data_prep.readers.womd_proto import Scenario
    from epd_jax import data as shard_format

    payloads = [p for k in FILES for _, p in read_records(_path(k))]
    raw = tmp_path / "raw"
    raw.mkdir()
    # Both scenarios in one file, then a renamed copy of the first whose payload gets a flipped
    # byte after writing (the index pass reads ids without CRC checks; the prepare step must
    # reject the record), and a file cut inside its header.
    write_records(raw / "two.tfrecord-00000-of-00001", payloads)
    msg = Scenario.FromString(payloads[0])
    msg.scenario_id = "00000000deadbeef"
    write_records(raw / "bad.tfrecord", [msg.SerializeToString()])
    data = bytearray((raw / "bad.tfrecord").read_bytes())
    data[5000] ^= 0x10
    (raw / "bad.tfrecord").write_bytes(bytes(data))
    (raw / "cut.tfrecord").write_bytes(b"\x05\x00\x00")
    out = tmp_path / "out"
    rc = main(
        [
            "waymo",
            "--raw",
            str(raw),
            "--out",
            str(out),
            "--priors",
            str(shared_path("data", "priors")),
            "--workers",
            "1",
            "--no-progress",
        ]
    )
    assert rc == 0
    m = shard_format.read_manifest(out)
    assert m["num_scenes"] == 2 and m["sizes"]["fut_steps"] == 41
    # the default caps keep every agent and map element of the two real scenes (71 / 189 agents,
    # 212 / 125 map elements; the A2 caps 64 / 160 dropped 132 agents and 52 elements)
    assert m["truncation"] == {
        "agents_dropped": 0,
        "map_elements_dropped": 0,
        "scenes_truncated_agents": 0,
        "scenes_truncated_map": 0,
    }
    assert m["compression"] == "zstd"
    assert [s["scenario_id"] for s in m["skipped"]] == ["00000000deadbeef"]
    assert "payload CRC mismatch" in m["skipped"][0]["reason"]
    assert "bad.tfrecord: record 0" in m["skipped"][0]["reason"]
    idx = m["source"]["index_skipped"]
    assert len(idx) == 1 and idx[0]["path"].endswith("cut.tfrecord")
    assert "truncated" in idx[0]["reason"]
    recs, _ = shard_format.read_shard(out / "shard-00000.arrow")
    assert [r["scenario_id"] for r in recs] == ["637f20cafde22ff8", "ee519cf571686d19"]
    assert recs[0]["source"]["layout"] == "homogenized"
    kept = [(int(r["agent_valid"].sum()), int(r["map_valid"].sum())) for r in recs]
    totals = [(int(r["num_agents_total"]), int(r["num_map_elements_total"])) for r in recs]
    assert kept == totals and sorted(kept) == [(71, 212), (189, 125)], (kept, totals)


def test_input_spec_roundtrip():
    spec = waymo.input_spec("/a/b#c/x.tfrecord-00001-of-00150", 7, 123456, "637f20cafde22ff8")
    assert waymo.parse_input_spec(spec) == (
        "/a/b#c/x.tfrecord-00001-of-00150",
        7,
        123456,
        "637f20cafde22ff8",
    )
    with pytest.raises(ValueError, match="not a WOMD input spec"):
        waymo.parse_input_spec("/no/spec/here")


def test_batched_lane_splitting_equals_recursive(shared):
    """split_fit_lanes (one fit_lines call per depth) == the per-lane recursion, piece for piece."""
    from data_prep import waymo as W

    path = shared("data", "real", "womd", "scenario_proto", "motion_data_one_scenario.tfrecord")
    msg = next(iter(W.read_scenarios(path)))
    msg = msg[-1] if isinstance(msg, tuple) else msg
    raw, _ = W.decode_scenario(msg, path=str(path), record=0)
    lines = [l.centerline for l in raw.map.lanes if len(l.centerline) >= 2]
    batched = map_fit.split_fit_lanes(lines)
    assert sum(len(b) for b in batched) > len(lines)  # some lanes were split
    for line, subs in zip(lines, batched):
        ref = map_fit.split_fit_lane(line)
        assert len(ref) == len(subs)
        for a, b in zip(ref, subs):
            np.testing.assert_allclose(a, b, atol=1e-9)


def test_womd_lanes_use_the_originals_tls_fit(shared):
    """WOMD lane centres go through the same fit as A2 boundaries: cleaning, 12 samples and the
    original's TLS refinement (reference-notes §2.8), in the global frame."""
    path = shared("data", "real", "womd", "scenario_proto", "motion_data_one_scenario.tfrecord")
    _, msg = next(iter(waymo.read_scenarios(path)))
    raw, _ = waymo.decode_scenario(msg, path=str(path), record=0)
    elements = waymo.womd_map_elements(raw.map)
    lanes = [la for la in raw.map.lanes if len(la.centerline) >= 2]
    checked = moved = 0
    for lane in lanes:
        rows = np.flatnonzero((elements.ids == lane.id) & (elements.type != waymo.PED_MAP_TYPE))
        if len(rows) != 1:  # split lanes are covered by the batched/recursive test
            continue
        pts = np.asarray(lane.centerline, np.float64)[:, :2]
        x = map_fit.resample(map_fit.clean_polyline(pts), map_fit.NUM_SAMPLES)
        uniform = map_fit.fit_line(pts)
        expected = map_fit.tls_refine(x[None], uniform[None]).cps[0]
        np.testing.assert_allclose(elements.cps[rows[0], 2], expected, atol=1e-12)
        checked += 1
        moved += np.abs(expected - uniform).max() > 1e-6
    assert checked > 20 and moved > checked // 2, (checked, moved)


def test_native_layout_future_fit_covers_the_8s_future(shared):
    """Native records (80 future steps) fit the future on an 8 s horizon, not the 6 s one."""
    from data_prep import waymo as W
    from data_prep.priors import load_priors

    path = shared("data", "real", "womd", "scenario_proto", "motion_data_one_scenario.tfrecord")
    pri = load_priors(shared("data", "priors"), "waymo")
    _, msg = next(iter(W.read_scenarios(path)))
    raw, extras = W.decode_scenario(msg, path=str(path), record=0)
    rmss = {}
    for layout in ("homogenized", "native"):
        scene = W.homogenize(raw, extras, layout)
        rec, stats = W.build_womd_record(scene, pri, W.sizes_for_layout(layout))
        rmss[layout] = stats["future_rms"]
        assert (rec["source"].get("fut_horizon") == "8.0") == (layout == "native")
    assert rmss["homogenized"] < 0.1 and rmss["native"] < 0.1, rmss  # native was 2.07 m on 6 s


def test_duplicate_scenario_ids_name_the_files(tmp_path, capsys):
    """The same scenario in two input files refuses the run (exit 2) naming the id and both files
    (and records); the shard planner's own refusal names the clashing inputs too."""
    from data_prep import shards
    from data_prep.__main__ import main
    from data_prep.readers.tfrecord import read_records, write_records

    one = [p for _, p in read_records(_path("one"))]
    other = [p for _, p in read_records(_path("input"))]
    raw = tmp_path / "raw"
    raw.mkdir()
    write_records(raw / "a.tfrecord", one)
    write_records(raw / "b.tfrecord", other + one)
    args = ["waymo", "--raw", str(raw), "--out", str(tmp_path / "out")]
    args += ["--priors", str(shared_path("data", "priors")), "--workers", "1", "--no-progress"]
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "637f20cafde22ff8" in err, err
    assert f"{raw / 'a.tfrecord'} (record 0)" in err and f"{raw / 'b.tfrecord'} (record 1)" in err
    assert "ee519cf571686d19" not in err
    assert not (tmp_path / "out").exists()

    specs = waymo.index_files([raw / "a.tfrecord", raw / "b.tfrecord"])
    with pytest.raises(shards.PrepError, match="1 duplicate scenario id") as e:
        shards.plan(specs, 10)
    assert str(raw / "a.tfrecord") in str(e.value) and str(raw / "b.tfrecord") in str(e.value)


def _rebuilt(msg, edit, path):
    """A copy of the Scenario edited in place by ``edit(copy)``, homogenized."""
    from data_prep.readers.womd_proto import Scenario

    m = Scenario.FromString(msg.SerializeToString())
    edit(m)
    raw, ex = waymo.decode_scenario(m, path=str(path), record=0)
    return waymo.homogenize(raw, ex, "homogenized")


def test_nonfinite_state_of_another_track_drops_only_that_step(decoded, womd_priors, lane_cache):
    """WOMD: a NaN / inf state at a valid step of a non-focal, non-SDC track gives the record of
    the scenario with that step invalid (category included), listed and counted; a NaN at an
    invalid step changes nothing."""
    raw, ex, msg = decoded["one"]
    h = waymo.homogenize(raw, ex, "homogenized")
    rows = h.source["track_indices"]
    k = next(
        rows[r]
        for r in range(len(rows))
        if r not in (h.focal_index, h.av_index) and ex.valid[rows[r], :50].all()
    )
    j = int(np.flatnonzero(~ex.valid[:, 10])[0])  # a track invalid at step 10
    sizes = waymo.sizes_for_layout("homogenized")
    path = _path("one")

    def nan(m):
        m.tracks[k].states[20].center_x = float("nan")
        m.tracks[k].states[30].center_z = float("inf")
        m.tracks[j].states[10].velocity_x = float("nan")

    def invalid(m):
        m.tracks[k].states[20].valid = False
        m.tracks[k].states[30].valid = False

    rec, stats = waymo.build_womd_record(_rebuilt(msg, nan, path), womd_priors, sizes, lane_cache)
    ref, ref_stats = waymo.build_womd_record(
        _rebuilt(msg, invalid, path), womd_priors, sizes, lane_cache
    )
    for name, value in rec.items():
        if isinstance(value, np.ndarray):
            np.testing.assert_array_equal(value, ref[name], err_msg=name)
    assert rec["agent_ids"] == ref["agent_ids"] and str(ex.track_ids[k]) in rec["agent_ids"]
    a = rec["agent_ids"].index(str(ex.track_ids[k]))
    assert rec["agent_category"][a] == 0  # no longer valid at every history step
    assert stats["nonfinite_steps_dropped"] == 2 and ref_stats["nonfinite_steps_dropped"] == 0
    note = rec["source"]["nonfinite_dropped"]
    assert f"'{ex.track_ids[k]}'" in note and "[20, 30]" in note, note


@pytest.mark.parametrize("who", ["focal", "AV"])
def test_nonfinite_state_of_focal_or_sdc_refuses_the_scenario(
    decoded, womd_priors, lane_cache, who
):
    raw, ex, msg = decoded["one"]
    h = waymo.homogenize(raw, ex, "homogenized")
    k = h.source["track_indices"][h.focal_index if who == "focal" else h.av_index]

    def nan(m):
        m.tracks[k].states[60].heading = float("nan")

    bad = _rebuilt(msg, nan, _path("one"))
    with pytest.raises(RawDataError) as e:
        waymo.build_womd_record(bad, womd_priors, waymo.sizes_for_layout("homogenized"), lane_cache)
    msg_text = str(e.value)
    assert f"{_path('one')}: record 0 (scenario 637f20cafde22ff8)" in msg_text, msg_text
    assert f"{who} track '{ex.track_ids[k]}' has non-finite heading at step(s) [60]" in msg_text
