"""The run-level logic as a user meets it: a model trained with non-default diffusion settings is
sampled, evaluated and swept with THOSE settings (not the defaults); sample, eval and sweep give
the same futures for the same checkpoint, scenes, seed, S and K; the training loop gives the same
parameters whether ``experiments.train`` or ``experiments.ablate`` calls it. On the three-scene
shard set of tests/test_eval.py."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest
from test_eval import shard_dir  # noqa: F401  (module fixture: 3 real A2 scenes)

from epd_jax import checkpoint
from epd_jax import evaluate as ev_lib
from epd_jax import sampler as sampler_mod
from experiments import ablate, sample, sweep
from experiments import eval as ev
from experiments import train as train_cli

TINY = {
    "model.hidden": 16,
    "model.num_heads": 2,
    "model.num_freq_bands": 4,
    "model.num_encoder_layers": 0,
    "model.num_denoiser_layers": 1,
    "train.batch_size": 2,
    "train.max_steps": 2,
    "train.log_every": 1,
}
# Non-default settings outside ModelConfig that change what the sampler does.
DIFFUSION = {"diffusion.beta_end": 0.025, "diffusion.eta": 0.5}
S, K = 4, 2


def _sets(d):
    return [x for k, v in d.items() for x in ("--set", f"{k}={v!r}")]


@pytest.fixture(scope="module")
def run_dir(shard_dir, tmp_path_factory):  # noqa: F811
    work = tmp_path_factory.mktemp("run") / "work"
    rc = train_cli.main(
        [
            "--shards",
            str(shard_dir),
            "--workdir",
            str(work),
            "--config",
            "smoke",
            "--no-progress",
            *_sets({**TINY, **DIFFUSION, "train.seed": 7}),
        ]
    )
    assert rc == 0
    return work


def _record_sampler_configs(monkeypatch):
    seen = []
    real = sampler_mod.make_sample_fn

    def recording(graphdef, cfg, num_samples, ddim_steps, **kw):
        seen.append((cfg.diffusion, num_samples, ddim_steps))
        return real(graphdef, cfg, num_samples, ddim_steps, **kw)

    monkeypatch.setattr(sampler_mod, "make_sample_fn", recording)
    return seen


def _record_futures(monkeypatch):
    got: dict[str, list] = {}
    real = ev_lib.score_futures

    def recording(record, futures, *a, **kw):
        if "stationary_fraction" in futures:  # the model's (baselines have none)
            got.setdefault(record["scenario_id"], []).append(np.array(futures["global_xy"]))
        return real(record, futures, *a, **kw)

    monkeypatch.setattr(ev_lib, "score_futures", recording)
    return got


def test_commands_use_the_saved_diffusion_settings_and_agree(
    run_dir, shard_dir, tmp_path, monkeypatch
):  # noqa: F811
    trained = checkpoint.load_model(run_dir).config.diffusion
    assert trained.beta_end == 0.025 and trained.eta == 0.5
    seen = _record_sampler_configs(monkeypatch)
    futures = _record_futures(monkeypatch)
    common = ["--samples", str(S), "--batch-size", "2", "--seed", "3"]

    assert (
        sample.main(
            [
                "--shards",
                str(shard_dir),
                "--checkpoint",
                str(run_dir),
                "--out",
                str(tmp_path / "s.npz"),
                "--num-samples",
                str(S),
                "--ddim-steps",
                str(K),
                "--batch-size",
                "2",
                "--seed",
                "3",
            ]
        )
        == 0
    )
    assert (
        ev.main(
            [
                "--checkpoint",
                str(run_dir),
                "--shards",
                str(shard_dir),
                "--ddim-steps",
                str(K),
                "--baselines",
                "",
                "--plots",
                "0",
                "--out",
                str(tmp_path / "e"),
                "--no-progress",
                *common,
            ]
        )
        == 0
    )
    assert (
        sweep.main(
            [
                "--checkpoint",
                str(run_dir),
                "--shards",
                str(shard_dir),
                "--ddim-steps",
                str(K),
                "--out",
                str(tmp_path / "w"),
                "--quiet",
                *common,
            ]
        )
        == 0
    )
    # Every command built its sampler with the trained diffusion settings (not the defaults).
    assert len(seen) == 3 and all(d == trained and (s, k) == (S, K) for d, s, k in seen)
    # The same futures: sample's npz, and what eval and sweep scored, scene by scene.
    z = np.load(tmp_path / "s.npz")
    assert list(z["scenario_id"]) == ["s0", "s1", "s2"]
    for i, sid in enumerate(z["scenario_id"]):
        from_eval, from_sweep = futures[sid]
        np.testing.assert_array_equal(from_eval, z["global_xy"][i])
        np.testing.assert_array_equal(from_sweep, z["global_xy"][i])
    meta = json.loads(str(z["meta_json"]))
    assert meta["eta"] == 0.5 and "checkpoints" in meta["weights"]


def test_train_and_ablate_run_the_same_loop(run_dir, shard_dir, tmp_path):  # noqa: F811
    spec = {
        "out": "res",
        "train_shards": str(shard_dir),
        "eval_shards": str(shard_dir),
        "config": "smoke",
        "seed": 7,
        "set": {**TINY, **DIFFUSION},
        "eval": {"samples": S, "ddim_steps": K, "batch_size": 3},
        "variants": [{"name": "v"}],
    }
    path = tmp_path / "spec.json"
    path.write_text(json.dumps(spec))
    ablate.ablate(path, progress=False)
    ours = checkpoint.load_model(tmp_path / "res" / "variants" / "v" / "params")
    theirs = checkpoint.load_model(run_dir, weights="raw")
    assert ours.config == theirs.config
    for a, b in zip(jax.tree.leaves(ours.params), jax.tree.leaves(theirs.params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_scoring_shards_may_log_a_shorter_future_but_not_other_degrees():
    """Homogenized WOMD shards (41 logged future steps) are sampled and scored by a 60-step model;
    other degrees or a longer future are refused, naming the manifest and the field."""
    import types

    from epd_jax import data
    from epd_jax.config import ModelConfig
    from epd_jax.schema import SCHEMA_VERSION, SceneSizes

    def shards(**sizes):
        return types.SimpleNamespace(
            manifest={
                "schema_version": SCHEMA_VERSION,
                "sizes": {**SceneSizes().to_dict(), **sizes},
            },
            manifest_path="womd/manifest.json",
        )

    ev_lib.check_shards_for_model(shards(fut_steps=41, max_agents=256), ModelConfig())
    with pytest.raises(
        data.ManifestMismatchError,
        match=r"womd/manifest.json: .*sizes.fut_degree is 5 in the manifest but 6",
    ):
        ev_lib.check_shards_for_model(shards(fut_steps=41, fut_degree=5), ModelConfig())
    with pytest.raises(data.ManifestMismatchError, match="sizes.fut_steps is 80 in the manifest"):
        ev_lib.check_shards_for_model(shards(fut_steps=80), ModelConfig())
    # Training shards must match exactly.
    with pytest.raises(data.ManifestMismatchError, match="sizes.fut_steps is 41"):
        from epd_jax.config import Config

        data.check_manifest(shards(fut_steps=41).manifest, Config(data=SceneSizes(fut_steps=41)))


def test_model_input_checks_name_the_key():
    """The compiled builders check the model inputs they build (chex, at trace time): inputs of
    the polynomial representation are refused for a sequence model, naming the key."""
    from _scenes import parity_record

    from epd_jax import features
    from epd_jax.config import ModelConfig

    fields = features.stack_fields([parity_record("S2")])
    inputs = features.host_inputs(fields, ModelConfig())
    features.check_inputs(inputs, ModelConfig())  # what the polynomial model is built for
    with pytest.raises(AssertionError, match="model input 'hist_input'"):
        features.check_inputs(inputs, ModelConfig(representation="sequence"))
    with pytest.raises(AssertionError, match="model input 'x0'"):
        features.check_inputs(inputs, ModelConfig(fut_degree=5))
    with pytest.raises(KeyError, match="missing 'loss_mask'"):
        features.check_inputs({k: v for k, v in inputs.items() if k != "loss_mask"}, ModelConfig())


def _metric_steps(workdir):
    rows = [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]
    return [r["step"] for r in rows if "loss" in r], rows


def test_resume_keeps_the_runs_settings_and_its_metrics_rows(run_dir, shard_dir, tmp_path, capsys):  # noqa: F811
    """A resume takes the run's own config.json; other settings are refused naming the field (and
    config.json is left alone); a longer budget is allowed and reported; the rows of steps that
    are redone after an interruption appear once; training rows count updates from 1."""
    import shutil

    work = tmp_path / "work"
    shutil.copytree(run_dir, work)
    saved = (work / "config.json").read_text()
    steps, _ = _metric_steps(work)
    assert steps == [1, 2]  # TINY: log_every 1, two updates, counted from 1 (as validation)
    base = ["--shards", str(shard_dir), "--workdir", str(work), "--resume", "--no-progress"]

    capsys.readouterr()
    assert train_cli.main([*base, "--set", "train.lr=0.001"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert "train.lr 0.0005 (saved) vs 0.001 (given)" in err[-1] and len(err) == 2
    assert train_cli.main([*base, "--config", "S"]) == 2
    assert "model.hidden 16 (saved) vs 64 (given)" in capsys.readouterr().err
    assert (work / "config.json").read_text() == saved  # not rewritten by a refused resume

    # An interrupted step 3: logged, never checkpointed. The resume redoes it: one row for it.
    with (work / "metrics.jsonl").open("a") as f:
        f.write(json.dumps({"step": 3, "loss": -1.0}) + "\n")
        f.write('{"step": 4, "lo')  # the line a kill cut short
    assert train_cli.main([*base, "--max-steps", "3"]) == 0
    out = capsys.readouterr().out
    assert "resume: train.max_steps 2 -> 3 (config.json updated)" in out
    steps, rows = _metric_steps(work)
    assert steps == [1, 2, 3] and rows[-1]["loss"] != -1.0
    assert json.loads((work / "config.json").read_text())["train"]["max_steps"] == 3


def test_non_finite_loss_is_one_line_naming_the_step(shard_dir, tmp_path, capsys):  # noqa: F811
    args = ["--shards", str(shard_dir), "--workdir", str(tmp_path / "w"), "--config", "smoke"]
    over = {**TINY, "train.max_steps": 4, "train.lr": 1e30, "train.warmup_epochs": 0}
    assert train_cli.main([*args, "--no-progress", *_sets(over)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert "non-finite training loss" in err[-1] and "at step " in err[-1]
    assert not any("Traceback" in line for line in err)


def test_interrupted_eval_resumes_with_the_same_results(
    run_dir, shard_dir, tmp_path, monkeypatch, capsys
):  # noqa: F811
    """Killed after its first scene, a rerun keeps that scene, scores only the others and writes
    exactly what an uninterrupted run writes; a rerun with other settings starts over."""
    kw = dict(samples=S, ddim_steps=K, batch_size=1, baselines=("cv",), plots=0, progress=False)
    ev.evaluate(shard_dir, run_dir, out=tmp_path / "whole", **kw)
    whole = (tmp_path / "whole" / "per_scenario.jsonl").read_text()
    assert not (tmp_path / "whole" / ev_lib.JOURNAL).exists()

    real, calls = ev_lib.score_futures, []

    def killed_at_scene_2(record, *a, **k):
        calls.append(record["scenario_id"])
        if record["scenario_id"] == "s1":
            raise KeyboardInterrupt
        return real(record, *a, **k)

    monkeypatch.setattr(ev_lib, "score_futures", killed_at_scene_2)
    out = tmp_path / "cut"
    (out).mkdir()
    (out / "summary.json").write_text("{}")  # an earlier run's: must not pass for this one's
    with pytest.raises(KeyboardInterrupt):
        ev.evaluate(shard_dir, run_dir, out=out, **kw)
    assert (out / ev_lib.JOURNAL).exists() and not (out / "summary.json").exists()

    monkeypatch.setattr(
        ev_lib,
        "score_futures",
        lambda rec, *a, **k: calls.append(rec["scenario_id"]) or real(rec, *a, **k),
    )
    calls.clear()
    capsys.readouterr()
    ev.evaluate(shard_dir, run_dir, out=out, **kw)
    assert "1 scenes already scored" in capsys.readouterr().err
    assert sorted(set(calls)) == ["s1", "s2"]  # s0 was not scored again
    assert (out / "per_scenario.jsonl").read_text() == whole
    assert not (out / ev_lib.JOURNAL).exists()

    # A journal of another run (other seed) is discarded, not mixed in.
    monkeypatch.setattr(ev_lib, "score_futures", killed_at_scene_2)
    with pytest.raises(KeyboardInterrupt):
        ev.evaluate(shard_dir, run_dir, out=out, **kw)
    monkeypatch.setattr(ev_lib, "score_futures", real)
    capsys.readouterr()
    ev.evaluate(shard_dir, run_dir, out=out, **{**kw, "seed": 5})
    assert "belongs to another run" in capsys.readouterr().err
