"""The one-command demo: stage skipping/invalidation (fast, hand cases) and the tiny configuration
end to end (SUMO -> sensor logs -> shards -> train -> DDIM samples -> eval -> report), then a rerun
that reuses every stage."""

from __future__ import annotations

import json
import pathlib
import shutil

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


# --------------------------------------------------------------------------------------------
# --pretrained: a shipped model instead of training one
# --------------------------------------------------------------------------------------------


def _ship_tiny_model(models_dir: pathlib.Path, name: str = "tiny-ref", seed: int = 1):
    """A random tiny model exported as ``models_dir/name`` (what ``models/sumo-ref-s`` is)."""
    from flax import nnx
    from test_model import TINY as TINY_MODEL
    from test_model import random_model

    from epd_jax import checkpoint
    from epd_jax.config import replace

    base = demo.model_config(demo.DemoSettings(**demo.TINY))
    cfg = replace(base, model=replace(TINY_MODEL, prediction="v", x0_scale=demo.DEMO_X0_SCALE))
    model = random_model(cfg.model, seed=seed)
    folder = models_dir / name
    checkpoint.export_model(folder, nnx.state(model, nnx.Param), cfg, meta={"step": 7})
    (folder / "README.md").write_text(f"# {name}\n\nA random test model.\n")
    return folder, cfg


def test_pretrained_demo_skips_training_and_evaluates_the_shipped_model(tmp_path, monkeypatch):
    from epd_jax import checkpoint

    priors = shared_path("data", "priors")
    pytest.importorskip("sumo", reason="SUMO not installed: pip install 'epd-jax[sumo]'")
    models = tmp_path / "models"
    folder, cfg = _ship_tiny_model(models)
    monkeypatch.setattr(checkpoint, "MODELS_DIR", models)
    assert checkpoint.shipped_models() == ["tiny-ref"]
    out = tmp_path / "out"
    tiny = dict(demo.TINY, val_scenes=1, num_samples=4, ddim_steps=2, plots=0)
    s = demo.DemoSettings(
        out=out, pretrained="tiny-ref", sensor_logs=None, a2_real=None, tiny=True, **tiny
    )
    logs: list[str] = []
    res = demo.run_demo(s, log=logs.append)
    assert "train" not in res and "sumo-train" not in res
    for stage in ("train", "sumo-train"):
        assert not (out / stage).exists(), stage
        assert any(f"] {stage}: pretrained model tiny-ref, skipped" in m for m in logs), logs
    pri = json.loads((out / "priors" / demo.DONE).read_text())["info"]
    assert pri["root"] == str(priors.resolve()) and not pri["estimated"]
    # Only the evaluation splits, at the model's own caps (not the settings' 16 / 32).
    sh = json.loads((out / "shards" / demo.DONE).read_text())
    assert sh["key"]["splits"] == ["sumo-val"]
    assert (sh["key"]["max_agents"], sh["key"]["max_map_elements"]) == (
        cfg.data.max_agents,
        cfg.data.max_map_elements,
    )
    ev = json.loads((out / "eval" / demo.DONE).read_text())
    assert ev["key"]["pretrained"] == "tiny-ref"
    assert ev["key"]["params_sha256"] == demo.params_sha256(folder)
    assert ev["info"]["params"]["params"] == str(folder)
    assert ev["info"]["model"]["num_params"] > 0
    assert set(ev["info"]["sumo-val"]["predictors"]) == {
        "model",
        "constant_velocity",
        "logged_replay",
    }
    report = (out / "report" / "report.md").read_text()
    assert "pretrained `tiny-ref`" in report and "README.md" in report
    assert f"{ev['info']['model']['num_params']:,} parameters" in report
    assert SPLIT_SUMO in report and "Training loss" not in report
    # A rerun reuses every stage; a changed model (same name) has another eval key.
    logs.clear()
    demo.run_demo(s, log=logs.append)
    assert not any("running" in m for m in logs), logs
    shutil.rmtree(folder)
    _ship_tiny_model(models, seed=2)
    key, _ = demo.stage_eval(s, folder, {"sumo-val": out / "shards" / "sumo-val"}, "tiny-ref")
    assert key["params_sha256"] not in (None, ev["key"]["params_sha256"])


SPLIT_SUMO = demo.SPLIT_TITLES["sumo-val"]


def test_pretrained_settings_refuse_what_they_cannot_use(tmp_path, monkeypatch, capsys):
    from epd_jax import checkpoint

    monkeypatch.setattr(checkpoint, "MODELS_DIR", tmp_path / "models")
    # An unknown name: one line naming it and the shipped models, exit 2, before any work.
    out = tmp_path / "out"
    assert demo.main(["--pretrained", "no-such-model", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no-such-model" in err[0] and "shipped models" in err[0], err
    assert not out.exists()
    # Training flags are usage errors with --pretrained; the README's command parses.
    for flag in (["--steps", "3"], ["--model", "full"], ["--scenes", "8"]):
        with pytest.raises(SystemExit) as e:
            demo.settings_from_args(["--pretrained", "x", *flag])
        assert e.value.code == 2
    s = demo.settings_from_args(["--pretrained", "sumo-ref-s"])
    assert s.pretrained == "sumo-ref-s" and s.out == pathlib.Path("demo_sumo-ref-s")
    assert demo.settings_from_args([]).out == pathlib.Path("demo_out")
    # A model of other polynomial degrees than the shards' is refused, naming the field; so is a
    # missing priors folder.
    from flax import nnx
    from test_model import TINY as TINY_MODEL
    from test_model import random_model

    from epd_jax.config import Config, replace

    cfg = Config(model=replace(TINY_MODEL, fut_degree=5))
    checkpoint.export_model(
        tmp_path / "models" / "deg5", nnx.state(random_model(cfg.model), nnx.Param), cfg
    )
    with pytest.raises(demo.DemoError, match="model.fut_degree is 5"):
        demo.pretrained_settings(demo.DemoSettings(out=out, pretrained="deg5"))
    folder, _ = _ship_tiny_model(tmp_path / "models")
    with pytest.raises(demo.DemoError, match="--priors"):
        demo.pretrained_settings(
            demo.DemoSettings(out=out, pretrained="tiny-ref", priors=tmp_path / "none")
        )
    monkeypatch.setattr(demo, "PUBLISHED_PRIORS", tmp_path / "none")
    with pytest.raises(demo.DemoError, match="give --priors DIR"):
        demo.pretrained_settings(demo.DemoSettings(out=out, pretrained="tiny-ref"))
