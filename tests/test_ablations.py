"""experiments.sweep (compile once per K, timing without compilation) and experiments.ablate
(tiny spec: polynomial vs sequence, comparison outputs, resume, degree mismatch refused) on the
three-scene shard set of tests/test_eval.py."""

from __future__ import annotations

import dataclasses
import json
import os
import re

import jax
import numpy as np
import pytest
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


def test_guide_sweep_multiplies_each_cost_factor_by_the_row_weight(
    shard_dir,
    tmp_path,
    monkeypatch,  # noqa: F811
):
    """``--guide collision=1,offroad=3 --guide-weights 0,0.5``: the rows guide collision at 0 / 0.5
    and off-road at 0 / 1.5 (the weights the sampler is given and the ones recorded); a bare name
    is factor 1."""
    from epd_jax import evaluate as ev_lib

    _random_checkpoint(tmp_path / "ckpt", ModelConfig(**TINY))
    given = []
    real = ev_lib.ModelSampler.set_weights

    def recording(self, weights):
        given.append(dict(weights))
        return real(self, weights)

    monkeypatch.setattr(ev_lib.ModelSampler, "set_weights", recording)
    out = tmp_path / "gs"
    args = ["--checkpoint", str(tmp_path / "ckpt"), "--shards", str(shard_dir), "--ddim-steps", "1"]
    args += ["--samples", "2", "--batch-size", "3", "--quiet", "--guide-weights", "0,0.5"]
    rc = sweep.main(args + ["--guide", "collision=1,offroad=3", "--out", str(out)])
    assert rc == 0
    assert given == [{"collision": 0.0, "offroad": 0.0}, {"collision": 0.5, "offroad": 1.5}]
    res = json.loads((out / "guide_sweep.json").read_text())
    assert [r["cost_weights"] for r in res["results"]] == given
    assert res["run"]["guidance"]["weights"] == {"collision": 1.0, "offroad": 3.0}
    assert "collision x 1, offroad x 3" in (out / "guide_sweep.md").read_text()
    given.clear()
    assert sweep.main(args + ["--guide", "collision,offroad=2", "--out", str(tmp_path / "g2")]) == 0
    assert given[1] == {"collision": 0.5, "offroad": 1.0}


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
        share = r["sample_machine"]  # the timed sampling's share of the machine
        assert share["cores"] == os.cpu_count() and share["process_cpu_s"] > 0
        assert share["cpu_per_wall"] == pytest.approx(share["process_cpu_s"] / share["wall_s"])
        assert r["train_sessions"][0]["machine"]["process_cpu_s"] > 0
        cfg = json.loads((tmp_path / "res" / "variants" / r["name"] / "config.json").read_text())
        assert cfg["train"]["seed"] == 7 and cfg["train"]["max_steps"] == 2
    md = (tmp_path / "res" / "comparison.md").read_text()
    assert "| poly | polynomial |" in md and "| seq | sequence |" in md
    for r in by.values():  # the training and sampling cells say the machine share they had
        m = r["train_sessions"][0]["machine"]
        share = f"CPU/wall {m['process_cpu_s'] / m['wall_s']:.2f} of {os.cpu_count()}"
        assert f"({r['steps']} steps; {share})" in md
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


# --------------------------------------------------------------------------------------------
# Seeds, extra evaluation sets, resume per (variant, seed), --status
# --------------------------------------------------------------------------------------------


SEEDS = (7, 8)


def _seed_spec(shard_dir):  # noqa: F811
    """Two variants x two seeds of the tiny model. The variants differ in their budget only
    (2 vs 3 updates; the schedule depends on the epochs, not max_steps), so every run compiles the
    same programs (the session's persistent compilation cache) and the test stays short. Seed 7 is
    the seed of test_ablate_tiny_spec_and_resume: the model init (the seed is a constant of its
    program) compiles once for both."""
    common = {f"model.{k}": v for k, v in TINY.items()}
    return {
        "_comment": "notes are allowed",
        "out": "res",
        "train_shards": str(shard_dir),
        "eval_shards": str(shard_dir),
        "extra_eval": {"again": str(shard_dir), "later": "not_there_yet"},
        "config": "smoke",
        "seeds": list(SEEDS),
        "set": {**common, "train.batch_size": 2, "train.max_steps": 2, "train.log_every": 1},
        "eval": {"samples": SAMPLES, "ddim_steps": 2, "batch_size": 3},
        "variants": [
            {"name": "short", "_note": "ignored"},
            {"name": "long", "set": {"train.max_steps": 3}},
        ],
    }


def test_ablate_seeds_resume_and_aggregates(shard_dir, tmp_path, monkeypatch, capsys):  # noqa: F811
    path = tmp_path / "spec.json"
    path.write_text(json.dumps(_seed_spec(shard_dir)))
    out = tmp_path / "res"
    vdir = out / "variants"

    # 1. one variant only (both its seeds).
    first = ablate.ablate(path, only=["short"], progress=False)
    assert first["ran"] == ["short/seed_7", "short/seed_8"]
    assert [a["name"] for a in first["aggregates"]] == ["short"]
    kept = {
        (s, f): (vdir / "short" / f"seed_{s}" / f).stat().st_mtime_ns
        for s in SEEDS
        for f in ("result.json", "metrics.jsonl", "train_sessions.json")
    }

    # 2. the next run is interrupted after training long/seed_8 (its evaluation fails): long/seed_7
    #    finishes, long/seed_8 is left with its checkpoint and no result.
    real = ablate.evaluate_on

    def failing(model, shards, ecfg, model_cfg):
        if ecfg.seed == 8 and "long" in str(model.source):
            raise KeyboardInterrupt("interrupted")
        return real(model, shards, ecfg, model_cfg)

    monkeypatch.setattr(ablate, "evaluate_on", failing)
    with pytest.raises(KeyboardInterrupt):
        ablate.ablate(path, progress=False)
    monkeypatch.setattr(ablate, "evaluate_on", real)
    assert (vdir / "long" / "seed_7" / "result.json").is_file()
    assert not (vdir / "long" / "seed_8" / "result.json").exists()
    assert ablate.checkpoint_step(vdir / "long" / "seed_8") == 3
    capsys.readouterr()
    assert ablate.main(["--spec", str(path), "--status"]) == 0
    st = capsys.readouterr().out
    assert "short/seed_7  finished (2 steps); extra: again; extra not evaluated yet: later" in st
    assert "long/seed_8   in progress (checkpoint step 3 of 3)" in st
    assert "3 finished, 1 in progress, 0 not started (of 4)" in st

    # 3. rerun the whole spec: only long/seed_8 runs, resumed from its checkpoint (no update redone).
    done = ablate.ablate(path, progress=False)
    assert done["ran"] == ["long/seed_8"]
    for (s, f), mtime in kept.items():  # not retrained, not re-evaluated
        assert (vdir / "short" / f"seed_{s}" / f).stat().st_mtime_ns == mtime
    per = {
        (v, s): json.loads((vdir / v / f"seed_{s}" / "result.json").read_text())
        for v in ("short", "long")
        for s in SEEDS
    }
    resumed = per[("long", 8)]
    assert resumed["resumed_from_step"] == 3  # no update redone; both sessions' times kept
    assert [(x["from"], x["to"], x["steps_run"]) for x in resumed["train_sessions"]] == [
        (0, 3, 3),
        (3, 3, 0),
    ]
    assert np.isfinite(per[("long", 8)]["final_loss"])  # read back from metrics.jsonl
    for (v, s), r in per.items():
        assert r["seed"] == s and r["steps"] == {"short": 2, "long": 3}[v]
        cfg = json.loads((vdir / v / f"seed_{s}" / "config.json").read_text())
        assert cfg["train"]["seed"] == s
        assert set(r["extra"]) == {"again"}  # "later" has no shards yet: skipped
        assert r["extra"]["again"]["num_eval_scenes"] == 3
    assert per[("long", 7)]["final_loss"] != per[("long", 8)]["final_loss"]  # seeds differ

    # 4. per-seed rows and aggregated rows = mean and sample std over the per-seed result files.
    comp = json.loads((out / "comparison.json").read_text())
    assert [(r["name"], r["seed"]) for r in comp["results"]] == [
        ("short", 7),
        ("short", 8),
        ("long", 7),
        ("long", 8),
    ]
    aggs = {a["name"]: a for a in comp["aggregates"]}
    extra_aggs = {a["name"]: a for a in comp["extra_aggregates"]["again"]}
    for v in ("short", "long"):
        for f, _, _ in ablate.COLUMNS:
            for agg, get in (
                (aggs[v], lambda r: r["metrics"][f]["mean"]),
                (extra_aggs[v], lambda r: r["extra"]["again"]["metrics"][f]["mean"]),
            ):
                vals = [get(per[(v, s)]) for s in SEEDS]
                if any(x is None for x in vals):  # NaN in JSON
                    continue
                got = agg["metrics"][f]
                assert got["n"] == 2
                np.testing.assert_allclose(got["mean"], (vals[0] + vals[1]) / 2, rtol=1e-12)
                np.testing.assert_allclose(
                    got["std"], abs(vals[0] - vals[1]) / np.sqrt(2), rtol=1e-9, atol=1e-15
                )
                assert (got["min"], got["max"]) == (min(vals), max(vals))
        assert aggs[v]["seeds"] == list(SEEDS) and aggs[v]["num_seeds"] == 2
    meta = [per[("long", s)]["metrics"]["realism_meta_metric"]["mean"] for s in SEEDS]
    md = (out / "comparison.md").read_text()
    m = aggs["long"]["metrics"]["realism_meta_metric"]
    assert f"| long | 2/2 | polynomial | 5/6/3 | {per[('long', 7)]['num_params']:,} | " in md
    assert f"{m['mean']:.4f} ± {np.std(meta, ddof=1):.4f} [{min(meta):.4f}–{max(meta):.4f}]" in md
    assert "| short | 7 | polynomial |" in md and "| long | 8 | polynomial |" in md
    assert "sample standard deviation" in md and "## Extra evaluation set `again`" in md
    # the resumed run's train cell: both sessions' times, and the CPU share of the timed updates
    assert re.search(r"\(3 of 3 steps timed, resumed; CPU/wall \d+\.\d\d of \d+\)", md), md
    assert (out / "comparison.png").stat().st_size > 0


def test_ablate_ddim_sweep_per_run_resumes_and_aggregates(shard_dir, tmp_path, capsys):  # noqa: F811
    """``"ddim_sweep": [1, 2]``: every run is swept; its K = 2 row is the main evaluation (K = 2,
    same seed: identical samples); the per-K rows over seeds are mean / sample std of the per-run
    rows; a lost K is redone alone (the same numbers), and without weights it is skipped."""
    spec = _seed_spec(shard_dir)
    spec["variants"] = spec["variants"][:1]
    spec["extra_eval"] = {}
    spec["ddim_sweep"] = [1, 2]
    path = tmp_path / "spec.json"
    path.write_text(json.dumps(spec))
    out = tmp_path / "res"
    first = ablate.ablate(path, progress=False)
    assert first["ran"] == ["short/seed_7", "short/seed_8"]
    per = {
        s: json.loads((out / "variants/short" / f"seed_{s}/result.json").read_text()) for s in SEEDS
    }
    for r in per.values():
        rows = r["ddim_sweep"]["rows"]
        assert [x["ddim_steps"] for x in rows] == [1, 2] and r["ddim_sweep"]["num_eval_scenes"] == 3
        assert rows[1]["metrics"] == r["metrics"]  # K = 2 is the main evaluation, exactly
        assert rows[0]["metrics"] != rows[1]["metrics"]
    comp = json.loads((out / "comparison.json").read_text())
    by_k = {a["ddim_steps"]: a for a in comp["ddim_sweep"]}
    for k, i in ((1, 0), (2, 1)):
        vals = [
            per[s]["ddim_sweep"]["rows"][i]["metrics"]["realism_meta_metric"]["mean"] for s in SEEDS
        ]
        got = by_k[k]["metrics"]["realism_meta_metric"]
        assert by_k[k]["seeds"] == list(SEEDS) and got["n"] == 2
        np.testing.assert_allclose(got["mean"], np.mean(vals), rtol=1e-12)
        np.testing.assert_allclose(got["std"], np.std(vals, ddof=1), rtol=1e-9, atol=1e-15)
    md = (out / "comparison.md").read_text()
    assert "## DDIM steps (main evaluation set)" in md and "| short | 1 | 2/2 | " in md
    assert (out / "ddim_sweep.png").stat().st_size > 0
    capsys.readouterr()
    assert ablate.main(["--spec", str(path), "--status"]) == 0
    assert "short/seed_7  finished (2 steps); DDIM sweep 2/2 K" in capsys.readouterr().out

    # K = 1 lost from seed 8's result: only it is redone, from the run's weights, identically
    rfile = out / "variants/short/seed_8/result.json"
    r8 = json.loads(rfile.read_text())
    r8["ddim_sweep"]["rows"] = r8["ddim_sweep"]["rows"][1:]
    rfile.write_text(json.dumps(r8))
    again = ablate.ablate(path, progress=False)
    assert again["ran"] == []
    redone = json.loads(rfile.read_text())["ddim_sweep"]["rows"]
    assert [x["metrics"] for x in redone] == [x["metrics"] for x in per[8]["ddim_sweep"]["rows"]]
    # without weights (a fresh checkout) it is skipped with a line, the result kept
    import shutil

    shutil.rmtree(out / "variants/short/seed_8/params")
    rfile.write_text(json.dumps(r8))
    capsys.readouterr()
    ablate.ablate(path, progress=True)
    assert "DDIM sweep skipped: no exported weights" in capsys.readouterr().err
    assert [x["ddim_steps"] for x in json.loads(rfile.read_text())["ddim_sweep"]["rows"]] == [2]


def test_same_as_variant_uses_the_other_specs_run_and_refuses_other_settings(
    shard_dir,  # noqa: F811
    tmp_path,
):
    """A ``same_as`` variant is the other spec's run: not retrained, read under its own name, its
    extra sets evaluated into the shared folder; a spec whose settings differ from the run's (a
    training field, the evaluation samples) is refused, naming the field."""
    first = _seed_spec(shard_dir)
    first["seeds"], first["variants"] = [7], first["variants"][:1]  # short/seed_7 only
    first["extra_eval"] = {}
    (tmp_path / "a").mkdir()
    pa = tmp_path / "a" / "spec.json"
    pa.write_text(json.dumps(first))
    ablate.ablate(pa, progress=False)
    shared = tmp_path / "a" / "res" / "variants" / "short"
    before = json.loads((shared / "seed_7" / "result.json").read_text())
    mtime = (shared / "seed_7" / "metrics.jsonl").stat().st_mtime_ns

    second = dict(first, out="res", extra_eval={"again": str(shard_dir)})
    second["variants"] = [{"name": "same", "same_as": "../a/res/variants/short"}]
    (tmp_path / "b").mkdir()
    pb = tmp_path / "b" / "spec.json"
    pb.write_text(json.dumps(second))
    spec_b = ablate.load_spec(pb)
    assert ablate.run_dir(spec_b, "same", 7) == shared / "seed_7"
    got = ablate.ablate(pb, progress=False)
    assert got["ran"] == []  # not retrained
    assert (shared / "seed_7" / "metrics.jsonl").stat().st_mtime_ns == mtime
    (row,) = got["results"]
    assert row["name"] == "same" and row["same_as"] == str(shared)
    assert row["metrics"] == before["metrics"]
    # this spec's extra set was evaluated into the shared run's result; its file keeps its name
    after = json.loads((shared / "seed_7" / "result.json").read_text())
    assert after["name"] == "short" and after["extra"]["again"]["num_eval_scenes"] == 3
    assert "| same | 7 | polynomial |" in (tmp_path / "b" / "res" / "comparison.md").read_text()
    (st,) = ablate.status(pb)
    assert st["state"] == "finished" and "[same_as: " in ablate.status_text([st])

    for change, field in (
        ({"set": {**second["set"], "train.lr": 0.5}}, "train.lr 0.0005 (there) vs 0.5 (here)"),
        ({"eval": {**second["eval"], "samples": SAMPLES + 1}}, f"samples {SAMPLES} (there)"),
    ):
        pb.write_text(json.dumps({**second, **change}))
        with pytest.raises(ablate.AblationError, match=re.escape(field)):
            ablate.ablate(pb, progress=False)
    assert json.loads((shared / "seed_7" / "result.json").read_text()) == after  # untouched
    pb.write_text(json.dumps({**second, "variants": [{"name": "x", "same_as": "res/variants/y"}]}))
    with pytest.raises(ablate.AblationError, match="this spec's own results"):
        ablate.load_spec(pb)


def test_ablate_spec_rules(tmp_path):
    def write(spec):
        p = tmp_path / "s.json"
        p.write_text(json.dumps(spec))
        return p

    base = {"out": "o", "train_shards": "t", "eval_shards": "e", "variants": [{"name": "a"}]}
    spec = ablate.load_spec(write({**base, "seeds": [0, 1, 2], "_comment": ["a", "b"]}))
    assert spec["_seeds"] == [0, 1, 2] and "_comment" not in spec
    assert ablate.run_dir(spec, "a", 1) == tmp_path / "o" / "variants" / "a" / "seed_1"
    single = ablate.load_spec(write({**base, "seed": 3}))
    assert ablate.run_dir(single, "a", None) == tmp_path / "o" / "variants" / "a"
    for bad, msg in (
        ({**base, "seed": 0, "seeds": [0, 1]}, "not both"),
        ({**base, "seeds": []}, "non-empty list"),
        ({**base, "seeds": [1, 1]}, "duplicate seeds"),
        ({**base, "seeds": [0], "variants": [{"name": "a", "seeds": [1]}]}, "own seed"),
        ({**base, "extra_eval": {"x/y": "p"}}, "no '/'"),
        ({**base, "comment": "x"}, "unknown keys"),
        ({**base, "ddim_sweep": [1, 0]}, "distinct positive integers"),
        ({**base, "ddim_sweep": [2, 2]}, "distinct positive integers"),
        ({**base, "ddim_sweep": 5}, "distinct positive integers"),
    ):
        with pytest.raises(ablate.AblationError, match=msg):
            ablate.load_spec(write(bad))
    # a variant's extra sets: merged over the spec's, null drops one
    spec = ablate.load_spec(
        write(
            {
                **base,
                "extra_eval": {"x": "sx", "y": "sy"},
                "variants": [{"name": "a", "extra_eval": {"x": "ax", "y": None}}, {"name": "b"}],
            }
        )
    )
    a, b = spec["variants"]
    assert ablate.extra_sets(spec, a) == {"x": str(tmp_path / "ax")}
    assert ablate.extra_sets(spec, b) == {"x": str(tmp_path / "sx"), "y": str(tmp_path / "sy")}


def test_finished_run_without_weights_skips_new_extra_sets(tmp_path, capsys):
    """A fresh checkout keeps a finished run's committed results but not its weights: a set
    added later is skipped with a line saying so (not a traceback), and the result is kept."""
    (tmp_path / "sx").mkdir()
    (tmp_path / "sx" / "manifest.json").write_text("{}")
    p = tmp_path / "s.json"
    p.write_text(
        json.dumps(
            {
                "out": "o",
                "train_shards": "t",
                "eval_shards": "e",
                "extra_eval": {"x": "sx"},
                "seeds": [0],
                "variants": [{"name": "a"}],
            }
        )
    )
    spec = ablate.load_spec(p)
    ablate.run_dir(spec, "a", 0).mkdir(parents=True)
    result = {"metrics": {"realism_meta_metric": 0.5}}
    out = ablate.complete_extras(spec, spec["variants"][0], 0, result, progress=False)
    assert out["extra"] == {} and out["metrics"] == {"realism_meta_metric": 0.5}
    assert "no exported weights" in capsys.readouterr().err


def test_the_reference_ablation_specs():
    """experiments/configs/ablation_ref_*.json: 3 seeds, the reference data, the reference recipe;
    the sequence model's parameter count within 0.1 % of the polynomial's."""
    from conftest import REPO
    from flax import nnx

    from epd_jax.model import EPDiffuser, count_params
    from experiments.configs.base import get_config

    shards = REPO / "runs" / "ref" / "shards"
    specs = {}
    for name in ("representation", "degrees"):
        spec = ablate.load_spec(REPO / "experiments" / "configs" / f"ablation_ref_{name}.json")
        assert spec["_seeds"] == [0, 1, 2] and spec["config"] == "S"
        # results in the repository (they survive sessions), weights and checkpoints ignored
        assert spec["out"] == str(REPO / "experiments" / "results" / f"ablation_ref_{name}")
        assert spec["train_shards"] == str(shards / "train-32x96")
        assert spec["eval_shards"] == str(shards / "val-spider")
        assert set(spec["extra_eval"]) == {"val-mixed", "sensor", "a2", "womd"}
        assert spec["set"]["train.epochs"] * spec["set"]["train.steps_per_epoch"] == 3000
        specs[name] = spec
    counts = {}
    for v in specs["representation"]["variants"]:
        cfg = get_config("S", **{**specs["representation"]["set"], **v["set"]})
        counts[v["name"]] = count_params(nnx.eval_shape(lambda: EPDiffuser(cfg.model, nnx.Rngs(0))))
    assert counts["polynomial"] == 763_116
    assert abs(counts["sequence"] - counts["polynomial"]) < 1e-3 * counts["polynomial"]
    for v in specs["degrees"]["variants"]:
        d = v["set"]["model.fut_degree"]
        sets = [
            v["train_shards"],
            v["eval_shards"],
            *ablate.extra_sets(specs["degrees"], v).values(),
        ]
        if d == 6:  # the representation spec's polynomial runs, under the same settings
            assert v["train_shards"] is None
            poly = next(x for x in specs["representation"]["variants"] if x["name"] == "polynomial")
            assert v["same_as"] == str(ablate.run_dir(specs["representation"], "polynomial", None))
            mine = get_config("S", **{**specs["degrees"]["set"], **v["set"]})
            theirs = get_config("S", **{**specs["representation"]["set"], **poly["set"]})
            assert mine.to_dict() == theirs.to_dict()
            for key in ("eval", "eval_shards", "train_shards", "extra_eval", "seeds"):
                assert specs["degrees"].get(key) == specs["representation"].get(key), key
        else:
            assert all(p.endswith(f"-deg{d}") for p in sets)


def test_machine_share_reads_the_clocks_and_the_load(monkeypatch):
    """CPU seconds per wall second and the load at both ends, from the process's own clocks: a
    stretch paused or shared for half its wall time reads 0.5 CPU per wall at full use."""
    clock = {"wall": 100.0, "cpu": 7.0, "load": 0.5}
    monkeypatch.setattr(timing.time, "perf_counter", lambda: clock["wall"])
    monkeypatch.setattr(timing.time, "process_time", lambda: clock["cpu"])
    monkeypatch.setattr(timing.os, "getloadavg", lambda: (clock["load"], 9.0, 9.0))
    share = timing.MachineShare()
    clock.update(wall=110.0, cpu=12.0, load=3.25)
    got = share.summary()
    assert got["wall_s"] == 10.0 and got["process_cpu_s"] == 5.0 and got["cpu_per_wall"] == 0.5
    assert (got["load1_start"], got["load1_end"]) == (0.5, 3.25)
    assert got["cores"] == os.cpu_count()
