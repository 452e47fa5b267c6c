"""experiments.sweep (compile once per K, timing without compilation) and experiments.ablate
(tiny spec: polynomial vs sequence, comparison outputs, resume, degree mismatch refused) on the
three-scene shard set of tests/test_eval.py."""

from __future__ import annotations

import dataclasses
import json

import jax
import numpy as np
from flax import nnx
from test_eval import shard_dir  # noqa: F401  (module fixture: 3 real A2 scenes)

from epd_jax import checkpoint, timing
from epd_jax import sampler as sampler_mod
from epd_jax.config import ModelConfig
from epd_jax.model import EPDiffuser, count_params
from experiments import ablate, sweep

SAMPLES = 4  # as tests/test_eval.py: the jitted WOSAC scorer is shared
TINY = dict(hidden=16, num_heads=2, num_freq_bands=4, num_encoder_layers=0, num_denoiser_layers=1)


def test_compile_counter_can_fail():
    f = jax.jit(lambda x: x * 3.0 + 1.0)
    with timing.count_backend_compiles() as n:
        f(np.float32(2.0)).block_until_ready()
        first = n[0]
        f(np.float32(5.0)).block_until_ready()
        assert n[0] == first >= 1  # a fresh function compiles; a second call does not


def _random_checkpoint(path, mc: ModelConfig):
    abstract = nnx.state(nnx.eval_shape(lambda: EPDiffuser(mc, nnx.Rngs(0))), nnx.Param)
    rng = np.random.default_rng(0)
    params = jax.tree.map(lambda s: rng.normal(0.0, 0.2, s.shape).astype(s.dtype), abstract)
    checkpoint.save_params(path, params, meta={"model_config": dataclasses.asdict(mc)})


def test_sweep_compiles_once_per_k(shard_dir, tmp_path, monkeypatch):  # noqa: F811
    mc = ModelConfig(representation="sequence", **TINY)
    _random_checkpoint(tmp_path / "ckpt", mc)
    traces = []
    real = sampler_mod.make_sample_fn

    def counting(graphdef, cfg, num_samples, ddim_steps, **kw):
        fn = real(graphdef, cfg, num_samples, ddim_steps, **kw)

        def traced(*args):
            traces.append(ddim_steps)  # runs once per trace (jit caches afterwards)
            return fn(*args)

        return traced

    monkeypatch.setattr(sampler_mod, "make_sample_fn", counting)
    out = tmp_path / "out"
    rc = sweep.main(
        [
            "--checkpoint",
            str(tmp_path / "ckpt"),
            "--shards",
            str(shard_dir),
            "--ddim-steps",
            "1,2",
            "--samples",
            str(SAMPLES),
            "--batch-size",
            "2",
            "--out",
            str(out),
            "--quiet",
        ]
    )
    assert rc == 0
    assert traces == [1, 2]  # one trace per K although 2 batches (+ warm-up) ran per K
    res = json.loads((out / "sweep.json").read_text())
    assert [r["ddim_steps"] for r in res["results"]] == [1, 2]
    for r in res["results"]:
        assert r["compiles_during_timing"] == 0
        assert r["num_scenes"] == 3 and r["sample_s_per_scene"] > 0 and r["compile_s"] > 0
        meta = r["predictors"]["model"]["realism_meta_metric"]
        assert meta["n"] == 3 and 0.0 <= meta["mean"] <= 1.0
    assert res["run"]["representation"] == "sequence"
    assert "| 2 |" in (out / "sweep.md").read_text()
    assert (out / "sweep.png").stat().st_size > 0
    # K must divide 1000
    assert (
        sweep.main(
            [
                "--checkpoint",
                str(tmp_path / "ckpt"),
                "--shards",
                str(shard_dir),
                "--ddim-steps",
                "3",
                "--out",
                str(out),
                "--quiet",
            ]
        )
        == 2
    )


def test_ablate_tiny_spec_and_resume(shard_dir, tmp_path, capsys):  # noqa: F811
    common = {f"model.{k}": v for k, v in TINY.items()}
    spec = {
        "out": "res",
        "train_shards": str(shard_dir),
        "eval_shards": str(shard_dir),
        "config": "smoke",
        "seed": 7,
        "set": {**common, "train.batch_size": 2, "train.max_steps": 2, "train.log_every": 1},
        "eval": {"samples": SAMPLES, "ddim_steps": 2, "batch_size": 3},
        "variants": [
            {"name": "poly"},
            {"name": "seq", "set": {"model.representation": "sequence"}},
        ],
    }
    path = tmp_path / "spec.json"
    path.write_text(json.dumps(spec))
    summary = ablate.ablate(path, progress=False)
    assert summary["ran"] == ["poly", "seq"]
    by = {r["name"]: r for r in summary["results"]}
    assert by["poly"]["representation"] == "polynomial"
    assert by["seq"]["representation"] == "sequence"
    for r in by.values():  # the parameter count of the variant's own network
        mc = ModelConfig(representation=r["representation"], **TINY)
        assert r["num_params"] == count_params(nnx.eval_shape(lambda: EPDiffuser(mc, nnx.Rngs(0))))
    assert by["seq"]["num_params"] != by["poly"]["num_params"]
    for r in by.values():
        assert r["steps"] == 2 and np.isfinite(r["final_loss"])
        assert r["metrics"]["realism_meta_metric"]["n"] == 3
        assert 0.0 <= r["metrics"]["realism_meta_metric"]["mean"] <= 1.0
        assert r["compiles_during_timing"] == 0
        cfg = json.loads((tmp_path / "res" / "variants" / r["name"] / "config.json").read_text())
        assert cfg["train"]["seed"] == 7 and cfg["train"]["max_steps"] == 2
    md = (tmp_path / "res" / "comparison.md").read_text()
    assert "| poly | polynomial |" in md and "| seq | sequence |" in md
    assert (tmp_path / "res" / "comparison.png").stat().st_size > 0
    # the checkpoint of a variant is usable by experiments.sweep / eval (model_config in meta)
    meta = checkpoint.read_params_meta(tmp_path / "res" / "variants" / "seq" / "params")
    assert meta["model_config"]["representation"] == "sequence"

    # Resume: finished variants are kept, not redone.
    done = tmp_path / "res" / "variants" / "poly" / "result.json"
    before = done.stat().st_mtime_ns
    again = ablate.ablate(path, progress=False)
    assert again["ran"] == [] and done.stat().st_mtime_ns == before
    assert [r["name"] for r in again["results"]] == ["poly", "seq"]

    # A degree variant on shards prepared at the default degrees is refused, naming the field.
    spec["variants"].append({"name": "fut7", "set": {"model.fut_degree": 7}})
    path.write_text(json.dumps(spec))
    assert ablate.main(["--spec", str(path), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "sizes.fut_degree is 6 in the manifest but 7 in Config.model" in err
    # Bad specs are errors naming the file.
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({**spec, "variants": [{"name": "a"}, {"name": "a"}]}))
    assert ablate.main(["--spec", str(bad), "--quiet"]) == 2
    assert "duplicate variant names" in capsys.readouterr().err


def test_the_example_spec_reads_the_default_demos_output():
    """experiments/configs/ablation_example.json (README, "Ablations") runs on what
    ``python -m experiments.demo`` leaves in demo_out/: its split folders and record sizes."""
    import pathlib

    from conftest import REPO

    from experiments import demo
    from experiments.configs.base import get_config

    spec = ablate.load_spec(REPO / "experiments" / "configs" / "ablation_example.json")
    shards = REPO / "demo_out" / "shards"  # the demo's default --out, run from the repository
    assert pathlib.Path(spec["train_shards"]).resolve() == shards / "train"
    assert pathlib.Path(spec["eval_shards"]).resolve().parent == shards
    assert pathlib.Path(spec["eval_shards"]).name in ("sumo-val", "sensor", "a2-real")
    cfg = get_config(spec["config"], **spec["set"])
    d = demo.DemoSettings()
    assert (cfg.data.max_agents, cfg.data.max_map_elements) == (d.max_agents, d.max_map_elements)
