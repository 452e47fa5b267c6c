"""``python -m data_prep av2``: skips, --strict, interrupt + resume (byte-identical), Ray, real data."""

from __future__ import annotations

import os
import pathlib
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from conftest import REPO, shared_path
from test_shards import FAKE, assert_records_equal, make_raw

from data_prep.__main__ import main
from epd_jax import data
from experiments.tools.bench_prep import copy_scenario_as

TESTS = pathlib.Path(__file__).resolve().parent
REAL_ID = "0a1e6f0a-1817-4a98-b02e-db8c9327d151"


def _args(raw, out, *extra):
    return [
        "av2",
        "--raw",
        str(raw),
        "--out",
        str(out),
        "--priors",
        str(shared_path("data", "priors")),
        "--prepare",
        FAKE,
        "--max-agents",
        "4",
        "--max-map-elements",
        "6",
        "--shard-size",
        "2",
        "--no-progress",
        *extra,
    ]


def _cli(args, **kw):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(TESTS), str(REPO)]))
    env.update(kw.pop("env", {}))
    return subprocess.Popen(
        [sys.executable, "-m", "data_prep", *args],
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        **kw,
    )


def _tree(d: pathlib.Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(d.iterdir())}


def test_missing_priors_says_how_to_get_them(tmp_path, capsys):
    assert main(["av2", "--raw", str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "--priors DIR is required" in err and "python -m data_prep priors" in err


def test_bad_scenarios_listed_and_strict_stops(tmp_path, capsys):
    make_raw(tmp_path / "raw" / "val", 5, bad=(0, 3))  # DIR/<split>/ layout
    assert main(_args(tmp_path / "raw", tmp_path / "out", "--split", "val", "--workers", "1")) == 0
    m = data.read_manifest(tmp_path / "out")
    assert m["split"] == "val" and m["num_scenes"] == 3 and m["num_shards"] == 3
    assert {s["scenario_id"] for s in m["skipped"]} == {"s000", "s003"}
    assert "skipped s000: RawDataError" in capsys.readouterr().out
    rc = main(
        _args(tmp_path / "raw", tmp_path / "strict", "--split", "val", "--workers", "1", "--strict")
    )
    assert rc == 1
    assert "s000" in capsys.readouterr().err
    assert not (tmp_path / "strict" / "manifest.json").exists()


def test_interrupted_multiworker_run_resumes_byte_identical(tmp_path, capsys):
    raw = tmp_path / "raw"
    make_raw(raw, 10, bad=(4,))
    out = tmp_path / "out"
    proc = _cli(
        _args(raw, out, "--workers", "2"), env={"FAKE_PREPARE_SLEEP": "0.4"}, start_new_session=True
    )
    deadline = time.time() + 60
    while not list(out.glob("shard-*.arrow")):
        assert proc.poll() is None, proc.communicate()[0]
        assert time.time() < deadline, "no shard within 60 s"
        time.sleep(0.02)
    os.killpg(proc.pid, signal.SIGKILL)  # the CLI and its workers, mid-run
    proc.wait()
    landed = sorted(p.name for p in out.glob("shard-*.arrow"))
    assert 1 <= len(landed) < 5 and not (out / "manifest.json").exists()
    # Rerun (in this process, to keep the test fast: the kept shards came from 2 workers).
    assert main(_args(raw, out, "--workers", "1")) == 0
    assert f"{len(landed)} shards kept from an earlier run" in capsys.readouterr().out
    # Reference: one uninterrupted run.
    assert main(_args(raw, tmp_path / "ref", "--workers", "1")) == 0
    got, ref = _tree(out), _tree(tmp_path / "ref")
    assert list(got) == list(ref) == ["manifest.json"] + [f"shard-0000{k}.arrow" for k in range(5)]
    assert got == ref


def test_ray_executor_matches_local_pool(tmp_path):
    try:
        import ray  # noqa: F401
    except ImportError:
        pytest.skip("ray is not installed (pip install 'epd-jax[ray]')")
    raw = tmp_path / "raw"
    make_raw(raw, 5, bad=(2,))
    proc = _cli(_args(raw, tmp_path / "ray", "--executor", "ray", "--workers", "2"))
    log = proc.communicate(timeout=180)[0]
    assert proc.returncode == 0, log
    assert main(_args(raw, tmp_path / "local", "--workers", "1")) == 0
    assert _tree(tmp_path / "ray") == _tree(tmp_path / "local")


# ------------------------------------------------------------------ real Argoverse 2 scenario


def _copy_scenario(src, dst_root, new_id, **alter):
    copy_scenario_as(src, dst_root, new_id, **alter)


def _nan_positions(table, track="138951"):
    """position_x NaN in the first row of ``track`` (default: the focal track)."""
    import pyarrow as pa

    idx = table.schema.get_field_index("position_x")
    x = table.column("position_x").to_numpy().copy()
    x[table.column("track_id").to_pylist().index(track)] = np.nan
    return table.set_column(idx, "position_x", pa.array(x))


def test_real_scenarios_with_bad_copies(tmp_path):
    pytest.importorskip("data_prep.scene", reason="data_prep.scene (helper a2-reader) not there")
    src = shared_path("data", "real", "argoverse2", "motion_forecasting", REAL_ID)
    raw = tmp_path / "raw"
    good = ["real-a", "real-b", "real-c"]
    for sid in good:
        _copy_scenario(src, raw, sid)
    _copy_scenario(src, raw, "bad-truncated", raw_bytes_fn=lambda b: b[: len(b) // 2])
    _copy_scenario(src, raw, "bad-missing-column", table_fn=lambda t: t.drop_columns(["heading"]))
    _copy_scenario(src, raw, "bad-nan", table_fn=_nan_positions)  # in the focal track
    # A NaN in another track costs that row only: the scene is kept, the drop noted and counted.
    _copy_scenario(src, raw, "real-nan-other", table_fn=lambda t: _nan_positions(t, "138902"))
    _copy_scenario(
        src,
        raw,
        "bad-empty-map",
        map_fn=lambda d: {"lane_segments": {}, "pedestrian_crossings": {}, "drivable_areas": {}},
    )
    out = tmp_path / "out"
    rc = main(
        [
            "av2",
            "--raw",
            str(raw),
            "--out",
            str(out),
            "--priors",
            str(shared_path("data", "priors")),
            "--workers",
            "1",
            "--shard-size",
            "4",
            "--no-progress",
        ]
    )
    assert rc == 0
    m = data.read_manifest(out)
    assert m["num_scenes"] == 4
    assert m["shards"][1]["scene_ids"] == good + ["real-nan-other"]
    assert m["stats"]["nonfinite_steps_dropped"]["sum"] == 1
    reasons = {s["scenario_id"]: s["reason"] for s in m["skipped"]}
    assert sorted(reasons) == ["bad-empty-map", "bad-missing-column", "bad-nan", "bad-truncated"]
    for sid, words in {
        "bad-truncated": ["parquet"],
        "bad-missing-column": ["heading"],
        "bad-nan": ["finite", "nan"],
        "bad-empty-map": ["map"],
    }.items():
        assert sid in reasons[sid] and any(w in reasons[sid].lower() for w in words), reasons[sid]
    assert "focal track '138951'" in reasons["bad-nan"]
    assert m["stats"]["future_rms"]["count"] == 4 and m["stats"]["map_fit_rms"]["max"] < 1.0
    recs = list(data.ShardDataset(out).records())
    assert [r["scenario_id"] for r in recs] == good + ["real-nan-other"]
    note = recs[3]["source"]["nonfinite_dropped"]
    assert "'138902'" in note and "position" in note
    assert all("nonfinite_dropped" not in r["source"] for r in recs[:3])
    recs = recs[:3]
    # The stored record is exactly what prepare_scenario returns.
    from data_prep.priors import load_priors
    from data_prep.scene import prepare_scenario
    from epd_jax.schema import SceneSizes

    direct, _ = prepare_scenario(
        raw / "real-a", load_priors(shared_path("data", "priors"), "argoverse2"), SceneSizes()
    )
    assert_records_equal(recs[0], direct)
    for r in recs[1:]:  # identical copies give identical records
        for name in r:
            if isinstance(r[name], np.ndarray):
                np.testing.assert_array_equal(r[name], recs[0][name])


def test_caps_and_compression_default_by_split_and_dropped_rows_are_said(tmp_path, capsys):
    """Training shards get the model's default caps (Config.data: 64 / 160), val / test shards caps
    that drop nothing on the real scenes (256 / 512, zstd); what the caps drop is said in one line
    whose counts are the records' own (num_agents_total beyond the caps)."""
    from epd_jax.config import Config

    make_raw(tmp_path / "raw", 3)
    no_caps = [
        a for a in _args(tmp_path / "raw", tmp_path / "x", "--workers", "1") if a not in ("4", "6")
    ]
    no_caps = [a for a in no_caps if a not in ("--max-agents", "--max-map-elements")]
    want = {"train": (64, 160, None), "val": (256, 512, "zstd"), "test": (256, 512, "zstd")}
    assert want["train"][:2] == (Config().data.max_agents, Config().data.max_map_elements)
    for split, (a_cap, m_cap, comp) in want.items():
        out = tmp_path / split
        argv = [out.as_posix() if a == (tmp_path / "x").as_posix() else a for a in no_caps]
        assert main([*argv, "--split", split]) == 0
        m = data.read_manifest(out)
        assert (m["sizes"]["max_agents"], m["sizes"]["max_map_elements"]) == (a_cap, m_cap)
        assert m["compression"] == comp
        capsys.readouterr()
    # Small caps: the fake records claim up to twice the caps in total.
    assert main(_args(tmp_path / "raw", tmp_path / "small", "--workers", "1")) == 0
    err = capsys.readouterr().err
    recs = list(data.ShardDataset(tmp_path / "small").records())
    over_a = sum(max(int(r["num_agents_total"]) - 4, 0) for r in recs)
    over_m = sum(max(int(r["num_map_elements_total"]) - 6, 0) for r in recs)
    assert over_a > 0 and over_m > 0
    assert f"dropped {over_a} agents" in err and f"{over_m} map elements" in err
    assert "--max-agents" in err and len([ln for ln in err.splitlines() if "note:" in ln]) == 1
