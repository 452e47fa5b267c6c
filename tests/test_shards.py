"""Shard writer (data_prep.shards): exact round trip, atomic writes, skips, resume, statistics.

Also home of the synthetic records and the fake ``prepare`` used by test_data / test_prep_cli
(importable as ``test_shards:fake_prepare`` with tests/ on the path).
"""

from __future__ import annotations

import os
import pathlib
import time
import zlib

import numpy as np
import pytest

from data_prep import shards
from data_prep.executor import LocalExecutor
from data_prep.raw import RawDataError
from epd_jax import data as shard_format
from epd_jax.schema import (
    MAP_FEATURE_KINDS,
    VARIABLE_FIELDS,
    RecordError,
    SceneSizes,
    empty_record,
    fixed_fields,
)

TINY = SceneSizes(max_agents=4, max_map_elements=6, hist_steps=5, fut_steps=6)
FAKE = "test_shards:fake_prepare"


def random_record(sizes: SceneSizes, rng: np.random.Generator, scenario_id: str) -> dict:
    """A schema-conformant record with random values in every field (variable ones included)."""
    rec = empty_record(sizes)
    for name, (dtype, shape) in fixed_fields(sizes).items():
        if dtype.kind == "f":
            rec[name] = rng.normal(size=shape).astype(dtype)
        elif dtype.kind == "b":
            rec[name] = rng.random(shape) < 0.5
        else:
            rec[name] = rng.integers(-1, 2 * sizes.max_agents, size=shape).astype(dtype)
    rec["scenario_id"] = scenario_id
    rec["agent_ids"] = [
        ("" if rng.random() < 0.3 else f"a{rng.integers(1000)}") for _ in range(sizes.max_agents)
    ]
    feats = []
    for i in range(int(rng.integers(0, 4))):
        n = int(rng.integers(0, 5))
        z = None if rng.random() < 0.4 else rng.normal(size=(n,)).astype(np.float32)
        feats.append(
            {
                "kind": MAP_FEATURE_KINDS[int(rng.integers(len(MAP_FEATURE_KINDS)))],
                "id": int(rng.integers(-5, 2**40)),
                "xy": rng.normal(size=(n, 2)).astype(np.float32),
                "z": z,
            }
        )
    rec["map_features"] = feats
    rec["traffic_signals"] = [
        {
            "lane_id": int(rng.integers(0, 99)),
            "states": rng.integers(-3, 9, size=int(rng.integers(0, sizes.total_steps))).astype(
                np.int8
            ),
            "stop_xy": rng.normal(size=2).astype(np.float32),
        }
        for _ in range(int(rng.integers(0, 3)))
    ]
    rec["source"] = {"dataset": "synthetic", "file": f"{scenario_id}.bin"}
    return rec


def fake_prepare(folder, priors, sizes, split="train"):
    """Stand-in for ``data_prep.scene.prepare_scenario``: a deterministic random record per folder
    name; raises for folders holding a ``FAIL`` file; sleeps ``FAKE_PREPARE_SLEEP`` seconds."""
    folder = pathlib.Path(folder)
    if (folder / "FAIL").exists():
        raise RawDataError(f"{folder}: synthetic failure")
    time.sleep(float(os.environ.get("FAKE_PREPARE_SLEEP", "0")))
    rng = np.random.default_rng(zlib.crc32(folder.name.encode()))
    rec = random_record(sizes, rng, folder.name)
    rec["num_agents_total"] = np.asarray(int(rng.integers(0, 2 * sizes.max_agents)), np.int32)
    rec["num_map_elements_total"] = np.asarray(
        int(rng.integers(0, 2 * sizes.max_map_elements)), np.int32
    )
    stats = {
        "fit_rms": rng.random(3),
        "num_agents": int(rec["agent_valid"].sum()),
        "nested": {"err": float(rng.random())},
        "scenario_id": folder.name,
        "timings": {"tracking": 0.01, "future_fit": 0.02, "map_fit": 0.03},
    }
    return rec, stats


def crashing_prepare(folder, priors, sizes):
    """Kills its worker process for folders holding a ``CRASH`` file (an OOM kill, say)."""
    if (pathlib.Path(folder) / "CRASH").exists():
        os._exit(3)
    return fake_prepare(folder, priors, sizes)


def make_raw(root: pathlib.Path, n: int, bad: tuple[int, ...] = ()) -> list[str]:
    """``n`` scenario folders ``s000..`` (content irrelevant to ``fake_prepare``)."""
    root.mkdir(parents=True, exist_ok=True)
    out = []
    for i in range(n):
        d = root / f"s{i:03d}"
        d.mkdir(exist_ok=True)
        if i in bad:
            (d / "FAIL").write_text("x")
        out.append(str(d))
    return out


def assert_records_equal(a: dict, b: dict) -> None:
    assert set(a) == set(b)
    for name in sorted(set(a) - set(VARIABLE_FIELDS)):
        x, y = np.asarray(a[name]), np.asarray(b[name])
        assert x.dtype == y.dtype and x.shape == y.shape, name
        np.testing.assert_array_equal(x, y, err_msg=name)
    assert a["scenario_id"] == b["scenario_id"] and a["agent_ids"] == b["agent_ids"]
    assert a["source"] == b["source"]
    assert len(a["map_features"]) == len(b["map_features"])
    for fa, fb in zip(a["map_features"], b["map_features"]):
        assert fa["kind"] == fb["kind"] and fa["id"] == fb["id"]
        assert fa["xy"].dtype == fb["xy"].dtype == np.float32
        np.testing.assert_array_equal(fa["xy"], fb["xy"])
        assert (fa["z"] is None) == (fb["z"] is None)
        if fa["z"] is not None:
            assert fb["z"].dtype == np.float32
            np.testing.assert_array_equal(fa["z"], fb["z"])
    assert len(a["traffic_signals"]) == len(b["traffic_signals"])
    for sa, sb in zip(a["traffic_signals"], b["traffic_signals"]):
        assert sa["lane_id"] == sb["lane_id"]
        for k in ("states", "stop_xy"):
            assert sa[k].dtype == sb[k].dtype
            np.testing.assert_array_equal(sa[k], sb[k])


@pytest.mark.parametrize("compression", [None, "zstd"])
def test_round_trip_exact(tmp_path, compression):
    rng = np.random.default_rng(0)
    records = [random_record(TINY, rng, f"id{i}") for i in range(6)]
    records[0]["map_features"] = []  # an empty variable list
    records[1]["map_features"] = [
        {"kind": "crosswalk", "id": 7, "z": None, "xy": np.zeros((0, 2), np.float32)}
    ]
    meta = {"index": 3, "note": "hello"}
    info = shards.write_shard(tmp_path / "s.arrow", records, TINY, meta, compression)
    assert info["bytes"] == (tmp_path / "s.arrow").stat().st_size
    assert info["sha256"] == shards.sha256_file(tmp_path / "s.arrow")
    back = shard_format.table_to_records(shard_format.open_shard_table(tmp_path / "s.arrow"), TINY)
    meta_back = shard_format.read_shard_meta(tmp_path / "s.arrow")
    assert meta_back == meta
    assert len(back) == len(records)
    for a, b in zip(records, back):
        assert_records_equal(a, b)
    # The fixed columns are flat fixed-size lists carrying their shape.
    table = shard_format.open_shard_table(tmp_path / "s.arrow")
    field = table.schema.field("map_cps")
    assert field.type.list_size == 6 * 3 * 4 * 2
    assert field.metadata[b"shape"] == b"[6, 3, 4, 2]"


def test_round_trip_default_sizes_and_empty(tmp_path):
    sizes = SceneSizes()
    rec = random_record(sizes, np.random.default_rng(1), "big")
    shards.write_shard(tmp_path / "a.arrow", [rec], sizes, {"run": {"sizes": sizes.to_dict()}})
    (back,), _ = shards.read_shard(tmp_path / "a.arrow")
    assert_records_equal(rec, back)
    shards.write_shard(tmp_path / "e.arrow", [], TINY, {"run": {"sizes": TINY.to_dict()}})
    assert shards.read_shard(tmp_path / "e.arrow")[0] == []


def test_codec_rejects_mismatched_records():
    rng = np.random.default_rng(2)
    rec = random_record(TINY, rng, "x")
    bad = dict(rec, agent_x=rec["agent_x"].astype(np.float64))
    with pytest.raises(RecordError, match="agent_x"):
        shard_format.records_to_table([bad], TINY)
    bad = dict(rec, extra_field=1)
    with pytest.raises(RecordError, match="extra_field"):
        shard_format.records_to_table([bad], TINY)
    bad = dict(
        rec, map_features=[{"kind": "lane_center", "id": 1, "z": None, "xy": np.zeros((3, 2))}]
    )
    with pytest.raises(RecordError, match=r"map_features\[0\].xy"):
        shard_format.records_to_table([bad], TINY)
    bad = dict(
        rec,
        map_features=[{"kind": "river", "id": 1, "z": None, "xy": np.zeros((3, 2), np.float32)}],
    )
    with pytest.raises(RecordError, match="river"):
        shard_format.records_to_table([bad], TINY)


def test_atomic_write_leaves_no_partial_file(tmp_path, monkeypatch):
    target = tmp_path / "shard-00000.arrow"

    def crash(src, dst):
        raise KeyboardInterrupt  # interrupted between write and rename

    monkeypatch.setattr(os, "replace", crash)
    with pytest.raises(KeyboardInterrupt):
        shards.atomic_write_bytes(target, b"abc" * 1000)
    monkeypatch.undo()
    assert not target.exists()
    stale = shards.remove_stale_temporaries(tmp_path)
    assert len(stale) == 1 and not any(tmp_path.iterdir())


def _build(raw_folders, out, **kw):
    args = dict(
        sizes=TINY,
        dataset="synthetic",
        split="train",
        priors=None,
        priors_identity={"sha256": "p0"},
        prepare=FAKE,
        executor=LocalExecutor(1),
        shard_size=3,
    )
    args.update(kw)
    return shards.build_dataset(raw_folders, out, **args)


def test_bad_scenarios_are_skipped_and_listed(tmp_path):
    folders = make_raw(tmp_path / "raw", 7, bad=(1, 5))
    summary = _build(list(reversed(folders)), tmp_path / "out")  # input order must not matter
    m = summary.manifest
    assert m["num_shards"] == 3 and m["num_inputs"] == 7 and m["num_scenes"] == 5
    assert [s["scene_ids"] for s in m["shards"]] == [["s000", "s002"], ["s003", "s004"], ["s006"]]
    assert [s["scenario_id"] for s in m["skipped"]] == ["s001", "s005"]
    assert all(
        "RawDataError" in s["reason"] and "synthetic failure" in s["reason"] for s in m["skipped"]
    )
    # Independent recomputation of truncation counts and stats from the fake records.
    good = [fake_prepare(f, None, TINY) for f in sorted(folders) if not f.endswith(("1", "5"))]
    n_agents = np.array([int(r["num_agents_total"]) for r, _ in good])
    assert m["truncation"]["agents_dropped"] == int(np.maximum(n_agents - 4, 0).sum())
    assert m["truncation"]["scenes_truncated_agents"] == int((n_agents > 4).sum())
    rms = np.concatenate([s["fit_rms"] for _, s in good])
    assert m["stats"]["fit_rms"]["count"] == 15
    assert m["stats"]["fit_rms"]["mean"] == pytest.approx(rms.mean(), rel=1e-12)
    assert m["stats"]["fit_rms"]["max"] == pytest.approx(rms.max())
    assert m["stats"]["nested.err"]["count"] == 5
    assert not any(k.startswith("timings") for k in m["stats"])  # timings are not stored
    assert m["priors"] == {"sha256": "p0"} and m["sizes"] == TINY.to_dict()
    assert m["degrees"] == {"hist": 5, "fut": 6, "map": 3}
    assert m["code_version"]["source_sha256"]
    recs, meta = shards.read_shard(tmp_path / "out" / m["shards"][1]["file"])
    assert [r["scenario_id"] for r in recs] == ["s003", "s004"] and meta["inputs"] == [
        "s003",
        "s004",
        "s005",
    ]
    assert_records_equal(recs[0], good[2][0])
    assert len(summary.timings) == 5 and summary.timings[0]["map_fit"] == 0.03


def test_strict_stops_at_first_failure(tmp_path):
    folders = make_raw(tmp_path / "raw", 4, bad=(2,))
    with pytest.raises(shards.PrepError, match="s002.*synthetic failure"):
        _build(folders, tmp_path / "out", strict=True)
    assert not (tmp_path / "out" / "manifest.json").exists()


def _tree_bytes(d: pathlib.Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(d.iterdir())}


def test_resume_is_byte_identical_and_refuses_other_runs(tmp_path):
    folders = make_raw(tmp_path / "raw", 8, bad=(3,))
    _build(folders, tmp_path / "full")
    _build(folders, tmp_path / "part")
    (tmp_path / "part" / "shard-00001.arrow").unlink()
    (tmp_path / "part" / "manifest.json").unlink()
    (tmp_path / "part" / ".tmp-123-shard-00002.arrow").write_bytes(b"half")
    summary = _build(folders, tmp_path / "part")
    assert summary.resumed == [0, 2] and summary.written == [1]
    assert _tree_bytes(tmp_path / "part") == _tree_bytes(tmp_path / "full")
    with pytest.raises(shards.PrepError, match="priors_sha256"):
        _build(folders, tmp_path / "part", priors_identity={"sha256": "other"})
    with pytest.raises(shards.PrepError, match="shard_size"):
        _build(folders, tmp_path / "part", shard_size=8)
    summary = _build(folders, tmp_path / "part", shard_size=8, overwrite=True)
    assert summary.manifest["num_shards"] == 1


def test_merge_stats_equals_one_pass():
    rng = np.random.default_rng(3)
    per_scene = [
        {"a": rng.normal(size=int(rng.integers(0, 4))), "b": {"c": float(rng.random())}}
        for _ in range(10)
    ]
    per_scene[4]["a"] = np.array([np.nan, 1.0])
    merged = shards.merge_stats(
        [shards.summarize_stats(per_scene[:3]), shards.summarize_stats(per_scene[3:])]
    )
    whole = shards.merge_stats([shards.summarize_stats(per_scene)])
    assert merged.keys() == whole.keys() == {"a", "b.c"}
    for k in merged:
        for f in ("count", "min", "max", "nonfinite"):
            assert merged[k][f] == whole[k][f]
        assert merged[k]["mean"] == pytest.approx(whole[k]["mean"], rel=1e-12)
    a = np.concatenate([s["a"] for s in per_scene])
    assert whole["a"]["nonfinite"] == 1
    assert whole["a"]["mean"] == pytest.approx(np.nanmean(a), rel=1e-12)


def test_prepare_without_split_cannot_do_the_test_split():
    assert shards.prepare_takes_split(fake_prepare)
    assert not shards.prepare_takes_split(crashing_prepare)
    shards.check_prepare("test_shards:crashing_prepare", "val")
    with pytest.raises(shards.PrepError, match="no `split` argument"):
        shards.check_prepare("test_shards:crashing_prepare", "test")


def test_dead_worker_is_reported_and_the_rest_resumes(tmp_path):
    from data_prep.executor import ExecutorError

    folders = make_raw(tmp_path / "raw", 4)
    (tmp_path / "raw" / "s003" / "CRASH").write_text("x")
    with pytest.raises(ExecutorError, match="worker process died"):
        _build(
            folders,
            tmp_path / "out",
            shard_size=2,
            executor=LocalExecutor(2),
            prepare="test_shards:crashing_prepare",
        )
    assert not (tmp_path / "out" / "manifest.json").exists()
    (tmp_path / "raw" / "s003" / "CRASH").unlink()
    summary = _build(
        folders, tmp_path / "out", shard_size=2, prepare="test_shards:crashing_prepare"
    )
    assert summary.manifest["num_scenes"] == 4 and not list((tmp_path / "out").glob(".tmp-*"))
