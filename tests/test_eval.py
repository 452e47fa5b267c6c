"""experiments.eval on a tiny shard set built from the real A2 scenario (three variants: as is,
moved in the global frame, agent rows permuted): baselines-only CLI run, reports and
figures; a tiny model checkpoint through the sampler + post-processing with the C500 subset."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from conftest import shared_path

from experiments import eval as ev

A2_ID = "0a1e6f0a-1817-4a98-b02e-db8c9327d151"
SAMPLES = 4  # same R as tests/test_metric_scene.py: the jitted A2 scorer is shared
AGENT_FIELDS = (
    "agent_valid",
    "agent_type",
    "agent_category",
    "agent_x",
    "agent_y",
    "agent_x_mask",
    "agent_y_mask",
    "agent_time_window",
    "agent_cps_hist",
    "agent_cps_fut",
    "agent_has_future_fit",
    "agent_size",
    "agent_z",
)


def variant_prepare(folder, priors, sizes):
    """Shard-writer ``prepare``: ``priors`` is a dict name -> record (the variants)."""
    import pathlib

    rec = dict(priors[pathlib.Path(folder).name])
    return rec, {"timings": {}}


def write_variants(variants: dict, root, sizes, split: str = "val"):
    """Shards (2 scenes each) of the records ``variants`` (name -> record), through the shard
    writer with ``variant_prepare``; returns the shard folder ``root / "shards"``."""
    from data_prep import shards
    from data_prep.executor import LocalExecutor

    shards.build_dataset(
        [str(root / k) for k in variants],
        root / "shards",
        sizes=sizes,
        dataset="argoverse2",
        split=split,
        priors=variants,
        priors_identity={"sha256": "test"},
        prepare="test_eval:variant_prepare",
        executor=LocalExecutor(1),
        shard_size=2,
        strict=True,
    )
    return root / "shards"


def _permuted(rec, perm):
    out = dict(rec)
    for f in AGENT_FIELDS:
        out[f] = np.asarray(rec[f])[perm]
    out["agent_ids"] = [rec["agent_ids"][i] for i in perm]
    inv = np.argsort(perm)
    out["av_index"] = np.asarray(inv[int(rec["av_index"])], np.int32)
    out["focal_index"] = np.asarray(inv[int(rec["focal_index"])], np.int32)
    return out


@pytest.fixture(scope="module")
def shard_dir(tmp_path_factory):
    from data_prep.priors import load_priors
    from data_prep.scene import prepare_scenario
    from epd_jax.schema import SceneSizes

    folder = shared_path("data", "real", "argoverse2", "motion_forecasting", A2_ID)
    sizes = SceneSizes()
    rec, _ = prepare_scenario(
        folder, load_priors(shared_path("data", "priors"), "argoverse2"), sizes
    )
    n = int(np.sum(rec["agent_valid"]))
    perm = np.concatenate([np.random.default_rng(3).permutation(n), np.arange(n, sizes.max_agents)])
    # Translated only: the A2 road-edge merge (bounding-box scaling) is not rotation invariant,
    # so a rotated copy has a different road edge (that is why it is built in the city frame).
    moved = dict(rec, global_origin=rec["global_origin"] + np.array([250.0, -120.0]))
    variants = {
        "s0": dict(rec, scenario_id="s0"),
        "s1": dict(moved, scenario_id="s1"),
        "s2": dict(_permuted(rec, perm), scenario_id="s2"),
    }
    return write_variants(variants, tmp_path_factory.mktemp("eval"), sizes)


def test_baselines_only_cli(shard_dir, tmp_path):
    out = tmp_path / "out"
    assert (
        ev.main(
            [
                "--checkpoint",
                "none",
                "--shards",
                str(shard_dir),
                "--samples",
                str(SAMPLES),
                "--baselines",
                "cv,replay",
                "--out",
                str(out),
                "--no-progress",
                "--plots",
                "1",
            ]
        )
        == 0
    )
    rows = [json.loads(line) for line in (out / "per_scenario.jsonl").read_text().splitlines()]
    assert len(rows) == 6
    by = {(r["scenario_id"], r["predictor"]): r for r in rows}
    for sid in ("s0", "s1", "s2"):
        rep, cv = by[sid, "logged_replay"], by[sid, "constant_velocity"]
        assert rep["min_average_displacement_error"] == pytest.approx(0.0, abs=2e-3)
        assert rep["min_ade"] == pytest.approx(0.0, abs=2e-3)
        assert rep["coverage"] == pytest.approx(0.0, abs=1e-6)  # identical samples
        assert rep["realism_meta_metric"] > cv["realism_meta_metric"] + 0.1
        # Conventional minADE over future steps vs the WOSAC one (history in the denominator):
        # for a fully observed agent WOSAC = 60/110 of the future-only ADE; ours is per-agent
        # min (= ADE here, all samples identical), so they agree up to that ratio and the
        # partially observed agents.
        assert cv["min_ade"] > cv["min_average_displacement_error"]
    for pred in ("logged_replay", "constant_velocity"):
        a, b, c = by["s0", pred], by["s2", pred], by["s1", pred]
        for k in (
            "realism_meta_metric",
            "kinematic_metrics",
            "interactive_metrics",
            "map_based_metrics",
            "min_average_displacement_error",
            "min_ade",
            "min_fde",
        ):
            assert b[k] == pytest.approx(a[k], abs=1e-5), (pred, k)  # rows permuted
            assert c[k] == pytest.approx(a[k], abs=2e-3), (pred, k)  # moved
    summary = json.loads((out / "summary.json").read_text())
    assert summary["num_scenes"] == 3 and summary["run"]["checkpoint"] == "none"
    vals = [by[s, "constant_velocity"]["realism_meta_metric"] for s in ("s0", "s1", "s2")]
    s = summary["predictors"]["constant_velocity"]["realism_meta_metric"]
    assert s["mean"] == pytest.approx(np.mean(vals)) and s["std"] == pytest.approx(np.std(vals))
    assert s["n"] == 3
    md = (out / "report.md").read_text()
    assert "| Method | Realism meta | Kinematic | Interactive | Map | minADE (WOSAC, m)" in md
    assert f"| constant_velocity | {s['mean']:.3f} ± {s['std']:.3f}" in md
    pngs = sorted(p.name for p in (out / "plots").glob("*.png"))
    assert pngs == ["s0_constant_velocity_kinematics.png", "s0_constant_velocity_scene.png"]
    assert all((out / "plots" / p).stat().st_size > 20_000 for p in pngs)


def test_bad_options_are_errors(shard_dir, tmp_path, capsys):
    assert (
        ev.main(
            [
                "--checkpoint",
                "none",
                "--shards",
                str(shard_dir),
                "--baselines",
                "zzz",
                "--out",
                str(tmp_path),
                "--no-progress",
            ]
        )
        == 2
    )
    assert "unknown ['zzz']" in capsys.readouterr().err
    assert (
        ev.main(
            [
                "--checkpoint",
                str(tmp_path / "nope"),
                "--shards",
                str(shard_dir),
                "--out",
                str(tmp_path),
                "--no-progress",
            ]
        )
        == 2
    )
    assert "not a params checkpoint" in capsys.readouterr().err


def test_model_checkpoint_with_c500(shard_dir, tmp_path):
    import jax
    from flax import nnx

    from epd_jax import checkpoint
    from epd_jax.config import ModelConfig
    from epd_jax.model import EPDiffuser

    mc = ModelConfig(hidden=16, num_heads=2, num_freq_bands=4, num_denoiser_layers=1)
    ckpt = tmp_path / "ckpt"
    # Random weights on the abstract parameter tree (eager init of the network is slow on CPU).
    abstract = nnx.state(nnx.eval_shape(lambda: EPDiffuser(mc, nnx.Rngs(0))), nnx.Param)
    rng = np.random.default_rng(0)
    params = jax.tree.map(lambda s: rng.normal(0.0, 0.2, s.shape).astype(s.dtype), abstract)
    checkpoint.save_params(ckpt, params, meta={"model_config": dataclasses.asdict(mc)})
    summary = ev.evaluate(
        shard_dir,
        ckpt,
        subset="C500",
        samples=SAMPLES,
        ddim_steps=2,
        baselines=("cv",),
        out=tmp_path / "out",
        batch_size=2,
        plots=1,
        progress=False,
    )
    rows = summary["rows"]
    assert sorted({r["scenario_id"] for r in rows}) == ["s0", "s1", "s2"]  # <= 500: all
    model = [r for r in rows if r["predictor"] == "model"]
    assert len(model) == 3
    for r in model:
        for k in ("realism_meta_metric", "min_average_displacement_error", "min_ade", "coverage"):
            assert np.isfinite(r[k]), k
        assert 0.0 <= r["realism_meta_metric"] <= 1.0
        assert 0.0 <= r["stationary_fraction"] <= 1.0
    # An untrained network's samples differ from each other (coverage > 0 unless every agent was
    # frozen by the stationary correction).
    assert any(r["coverage"] > 0 for r in model)
    assert (tmp_path / "out" / "plots" / "s0_model_scene.png").exists()
    assert "| model |" in (tmp_path / "out" / "report.md").read_text()


def test_scored_scene_is_padded_to_its_own_agents_not_the_caps(tmp_path):
    """A record written at large caps (128 agents, as scored shards are) is scored at the power
    of two above its 38 valid agents (64), with exactly the scores of the caps' padding, and of
    the evaluated-agent slots padded (max_eval 16 or 64) or not."""
    from data_prep.priors import load_priors
    from data_prep.scene import prepare_scenario
    from epd_jax import evaluate
    from epd_jax.metrics import scene as ms
    from epd_jax.metrics import score_scenario
    from epd_jax.schema import SceneSizes

    folder = shared_path("data", "real", "argoverse2", "motion_forecasting", A2_ID)
    rec, _ = prepare_scenario(
        folder, load_priors(shared_path("data", "priors"), "argoverse2"), SceneSizes(128, 256)
    )
    n_valid = int(np.sum(rec["agent_valid"]))
    assert len(rec["agent_ids"]) == 128 and n_valid == 38
    scene, steps, max_eval = evaluate.prepare_scene(rec)
    assert np.shape(scene.valid)[0] == 64  # next power of two >= 38, not the caps' 128
    n_eval = int(np.sum(scene.eval_mask))
    fut = evaluate.baseline_futures("cv", rec, SAMPLES)
    got = evaluate.score_futures(rec, fut, "2024", prepared=(scene, steps, max_eval))
    at_caps = ms.pad_scene(ms.metric_scene_from_record(rec), n_agents=128)
    for sc, m in ((at_caps, max_eval), (scene, n_eval), (scene, 64)):
        rolls = ms.rollouts_from_futures(rec, fut["global_xy"], fut["global_heading"], scene=sc)
        want = score_scenario(sc, rolls, "2024", steps, m)
        for k, v in want.items():
            assert got[k] == v or (np.isnan(v) and np.isnan(got[k])), (k, m)


def test_bench_scoring_tool(shard_dir, tmp_path, capsys):
    """``experiments.tools.bench_scoring``: one row per scene with the padded sizes, the median
    of its timed calls and a digest that equals that of the scene's scores; bad shards: exit 2."""
    from epd_jax import data, evaluate
    from experiments.tools import bench_scoring

    out = tmp_path / "bench.json"
    args = ["--shards", str(shard_dir), "--runs", "2", "--samples", str(SAMPLES)]
    assert bench_scoring.main([*args, "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    (one,) = res["sets"]
    rows = {r["scenario_id"]: r for r in one["scenes"]}
    assert sorted(rows) == ["s0", "s1", "s2"]
    for rec in data.ShardDataset(shard_dir).records():
        r = rows[rec["scenario_id"]]
        want = evaluate.score_futures(rec, evaluate.baseline_futures("cv", rec, SAMPLES), "2024")
        assert r["scores_digest"] == bench_scoring.scene_digest(want)
        assert r["realism_meta_metric"] == want["realism_meta_metric"]
        assert (r["agents_valid"], r["agents_padded"]) == (38, 64)
        assert len(r["times_s"]) == 2 and r["median_s"] == float(np.median(r["times_s"]))
    assert res["machine"]["wall_s"] > 0 and one["seconds_per_scene"] > 0
    assert bench_scoring.main(["--shards", str(tmp_path / "none")]) == 2
    assert "no manifest" in capsys.readouterr().err
