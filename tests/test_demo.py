"""The one-command demo: stage skipping/invalidation (fast, hand cases) and the tiny configuration
end to end (SUMO -> sensor logs -> shards -> train -> DDIM samples -> eval -> report), then a rerun
that reuses every stage."""

from __future__ import annotations

import json
import pathlib

import pytest
from conftest import shared_path

from experiments import demo


def test_runner_skips_reruns_and_invalidates(tmp_path):
    calls = []

    def make(name, value):
        def fn(folder: pathlib.Path):
            calls.append(name)
            (folder / "out.txt").write_text(str(value))
            return {"value": value, "summary": name}

        return fn

    def run(a_value, b_key):
        r = demo.Runner(tmp_path, 2, log=lambda m: None)
        r.stage("a", {"v": a_value}, make("a", a_value))
        r.stage("b", {"k": b_key}, make("b", b_key), needs=("a",))
        return r

    run(1, "x")
    assert calls == ["a", "b"]
    r = run(1, "x")
    assert calls == ["a", "b"] and all(res.skipped for res in r.results.values())
    run(1, "y")  # only b's own key changed
    assert calls == ["a", "b", "b"]
    run(2, "y")  # a changed: b depends on it and reruns too
    assert calls == ["a", "b", "b", "a", "b"]
    assert (tmp_path / "a" / "out.txt").read_text() == "2"
    # An interrupted stage (folder without DONE.json) runs again and keeps what is there.
    (tmp_path / "b" / demo.DONE).unlink()
    (tmp_path / "b" / "partial").write_text("kept")
    run(2, "y")
    assert calls[-1] == "b" and (tmp_path / "b" / "partial").read_text() == "kept"


def test_runner_names_the_failing_stage(tmp_path):
    r = demo.Runner(tmp_path, 1, log=lambda m: None)

    def boom(folder):
        raise ValueError("bad input file x.parquet")

    with pytest.raises(demo.DemoError, match="stage 'a' failed: ValueError: bad input file"):
        r.stage("a", {}, boom)
    assert not (tmp_path / "a" / demo.DONE).exists()


def test_settings_from_args():
    s = demo.settings_from_args(["--tiny", "--out", "x", "--steps", "7"])
    assert s.tiny and s.steps == 7 and s.train_scenes == demo.TINY["train_scenes"]
    d = demo.settings_from_args(["--scenes", "40", "--model", "full"])
    assert (d.train_scenes, d.val_scenes, d.model) == (40, 10, "full")
    name, over = demo.config_overrides(d)
    assert name == "base" and over["train.max_steps"] == d.steps
    assert over["train.epochs"] * over["train.steps_per_epoch"] >= d.steps
    # The short-budget recipe: v-prediction in ~unit-RMS units, EMA with a horizon of steps / 6.
    cfg = demo.model_config(demo.settings_from_args([]))
    assert (cfg.model.prediction, cfg.model.x0_scale) == ("v", 3.0)
    assert cfg.train.ema_decay == 0.99 and demo.ema_decay_for(3000) == 0.998
    assert demo.ema_decay_for(3) == 0.9 and demo.ema_decay_for(10**6) == 0.999


def check_tiny_output(out):
    """What ``python -m experiments.demo --tiny`` leaves in ``out`` (run as written by
    tests/test_readme.py, from the README's fast block): every stage done, the three evaluation
    splits scored with the model beside the baselines, the report and its figures."""
    shared_path("data", "real", "argoverse2", "sensor_logs")
    for stage in demo.STAGES:
        assert (out / stage / demo.DONE).is_file(), stage
    ev = json.loads((out / "eval" / demo.DONE).read_text())["info"]
    assert set(ev) >= {"sumo-val", "sensor", "a2-real"}
    assert ev["sumo-val"]["num_scenes"] == demo.TINY["val_scenes"]
    assert ev["sensor"]["num_scenes"] == 1 and ev["a2-real"]["num_scenes"] == 1
    for split in ("sumo-val", "sensor", "a2-real"):
        preds = ev[split]["predictors"]
        assert set(preds) == {"model", "constant_velocity", "logged_replay"}
        # The logged replay reproduces the log: its displacement error is zero.
        assert preds["logged_replay"]["min_ade"]["mean"] < 1e-3
        assert preds["model"]["min_ade"]["mean"] > 0.0
        for p in preds.values():
            assert 0.0 <= p["realism_meta_metric"]["mean"] <= 1.0
    report = (out / "report" / "report.md").read_text()
    for title in demo.SPLIT_TITLES.values():
        assert title in report
    assert "Where to look" in report and "smoke" in report
    pngs = list((out / "eval").glob("*/plots/*.png"))
    assert len(pngs) >= 3
