"""epd_jax.quality and experiments.tools.quality_curve: a run's checkpoints evaluated one by one
(the validation monitor reproduces the training loop's own validation rows), resume, bad input,
and the updates-to-quality arithmetic on hand cases."""

from __future__ import annotations

import json
import shutil

import pytest
from test_eval import shard_dir  # noqa: F401  (module fixture: 3 real A2 scenes)
from test_run_logic import TINY as RUN_LOGIC_TINY  # the tiny model and a 2-update budget

from epd_jax import checkpoint, evaluate, quality
from experiments import train as train_cli
from experiments.tools import quality_curve

TINY = {
    **RUN_LOGIC_TINY,
    "train.eval_every": 1,
    "train.checkpoint_every": 1,
    "train.keep_checkpoints": 5,
    "train.seed": 0,  # the loop validates with key(seed); the curve with key(0)
}


def _rows(name, steps, realism, ade, **extra):
    return [
        {"name": name, "step": s, "realism_meta_metric": r, "val_minADE_1": a, **extra}
        for s, r, a in zip(steps, realism, ade)
    ]


def test_time_to_quality_hand_case():
    orig = _rows("orig", [100, 200, 300, 400], [0.2, 0.3, 0.35, 0.34], [5.0, 4.0, 3.5, 3.6])
    ref = _rows("ref", [100, 200, 300], [0.345, 0.5, 0.6], [3.55, 3.4, 3.0])
    slow = _rows("slow", [100, 200], [0.1, 0.2], [9.0, 8.0])
    ref.append({"name": "ref", "step": 50, "error": "OSError: gone"})  # skipped, not a value
    out = quality.time_to_quality({"orig": orig, "ref": ref, "slow": slow}, "orig")
    m = out["measures"]["realism_meta_metric"]
    assert out["bar_step"] == 400 and m["final"] == 0.34 and m["best"] == (300, 0.35)
    r = m["runs"]["ref"]
    # final 0.34 reached at step 100 (0.345): 400 / 100; best 0.35 first at 200: 300 / 200
    assert (r["reach_final"], r["speedup_final"]) == (100, 4.0)
    assert (r["reach_best"], r["speedup_best"]) == (200, 1.5)
    assert m["runs"]["slow"]["reach_final"] is None and m["runs"]["slow"]["speedup_final"] is None
    a = out["measures"]["val_minADE_1"]["runs"]["ref"]  # lower is better: 3.6 at 100, 3.5 at 200
    assert (a["reach_final"], a["reach_best"]) == (100, 200)
    # Twice the seconds per update halves the speed-up.
    out2 = quality.time_to_quality({"orig": orig, "ref": ref}, "orig", {"orig": 1.0, "ref": 2.0})
    assert out2["measures"]["realism_meta_metric"]["runs"]["ref"]["speedup_final"] == 2.0
    with pytest.raises(quality.QualityError, match="bar run 'nope'"):
        quality.time_to_quality({"orig": orig}, "nope")
    assert quality.first_reaching(orig, "realism_meta_metric", 0.31) == 300
    assert quality.first_reaching(orig, "val_minADE_1", 3.9, higher_is_better=False) == 300
    assert quality.first_reaching(orig, "realism_meta_metric", 0.9) is None


@pytest.fixture(scope="module")
def tiny_run(shard_dir, tmp_path_factory):  # noqa: F811
    work = tmp_path_factory.mktemp("quality") / "work"
    sets = [x for k, v in TINY.items() for x in ("--set", f"{k}={v!r}")]
    args = ["--shards", str(shard_dir), "--val-shards", str(shard_dir), "--workdir", str(work)]
    assert train_cli.main([*args, "--config", "smoke", "--no-progress", *sets]) == 0
    return work


def _cmd(run, shard_dir, out, *extra):  # noqa: F811
    return quality_curve.main(
        [
            "--run", f"tiny={run}", "--run", f"again={run}", "--bar", "tiny",
            "--val-shards", str(shard_dir), "--shards", str(shard_dir),
            "--samples", "4", "--ddim-steps", "2", "--batch-size", "2",
            "--out", str(out), *extra,
        ]
    )  # fmt: skip


def test_curve_reproduces_the_loops_validation_and_resumes(
    tiny_run, shard_dir, tmp_path, monkeypatch
):  # noqa: F811
    out = tmp_path / "c" / "curve"
    out.parent.mkdir()
    assert _cmd(tiny_run, shard_dir, out) == 0
    res = json.loads(out.with_name("curve.json").read_text())
    rows = res["curves"]["tiny"]
    assert [r["step"] for r in rows] == [1, 2] and all(r["weights"] == "raw" for r in rows)
    # The loop validated the raw parameters with key(seed 0) after steps 1 and 2: the curve's
    # monitor, from the restored checkpoints, gives the same numbers.
    logged = {
        r["step"]: r
        for r in map(json.loads, (tiny_run / "metrics.jsonl").read_text().splitlines())
        if "val_minADE_1" in r
    }
    for r in rows:
        for f in ("val_loss", "val_minADE_1", "val_minFDE_1"):
            assert r[f] == pytest.approx(logged[r["step"]][f], rel=1e-5), (r["step"], f)
        assert 0.0 < r["realism_meta_metric"] < 1.0 and r["num_scenes"] == 3
    # Two names for one run: the same values, and against itself the best is reached at its step.
    assert [r["realism_meta_metric"] for r in res["curves"]["again"]] == [
        r["realism_meta_metric"] for r in rows
    ]
    tq = res["time_to_quality"]["measures"]["realism_meta_metric"]["runs"]["again"]
    assert tq["speedup_best"] == 1.0  # the best step is the first to reach the best value
    assert out.with_name("curve.png").stat().st_size > 0
    assert "Updates to reach tiny's quality" in out.with_name("curve.md").read_text()

    # A rerun evaluates nothing again (rows come from curve.jsonl) and writes the same results.
    def boom(*a, **k):
        raise AssertionError("re-evaluated a finished checkpoint")

    monkeypatch.setattr(evaluate, "timed_pass", boom)
    before = out.with_name("curve.json").read_text()
    assert _cmd(tiny_run, shard_dir, out) == 0
    assert out.with_name("curve.json").read_text() == before
    lines = out.with_name("curve.jsonl").read_text().splitlines()
    assert len(lines) == 4  # 2 runs x 2 checkpoints, none twice


def test_curve_bad_input_is_one_line(tiny_run, shard_dir, tmp_path, capsys):  # noqa: F811
    out = tmp_path / "curve"

    def err_of(*args):  # exit 2 with one line on stderr
        rc = quality_curve.main(
            [*args, "--val-shards", str(shard_dir), "--shards", str(shard_dir), "--out", str(out)]
        )
        lines = capsys.readouterr().err.strip().splitlines()
        assert rc == 2 and len(lines) == 1, (rc, lines)
        return lines[0]

    assert "--bar 'b' is not one of the runs ['a']" in err_of(
        "--run", f"a={tiny_run}", "--bar", "b"
    )
    assert "no config.json" in err_of("--run", f"a={tmp_path}", "--bar", "a")
    empty = tmp_path / "empty"  # a run's config but no checkpoints
    empty.mkdir()
    (empty / "config.json").write_text((tiny_run / "config.json").read_text())
    assert "no checkpoints/ folder" in err_of("--run", f"a={empty}", "--bar", "a")
    assert "--run 'a': expected NAME=WORKDIR" in err_of("--run", "a", "--bar", "a")
    bad_spu = err_of("--run", f"a={tiny_run}", "--bar", "a", "--s-per-update", "a:1")
    assert "--s-per-update 'a:1': expected NAME=VALUE" in bad_spu


def test_one_run_in_several_folders(tiny_run, tmp_path):
    """Folders of one run may differ in budget and bookkeeping only; rows merge by step."""
    cfg = json.loads((tiny_run / "config.json").read_text())
    replay, other = tmp_path / "replay", tmp_path / "other"
    for d, section, key, value in (
        (replay, "train", "checkpoint_every", 7),
        (other, "train", "lr", 0.1),
    ):
        d.mkdir()
        changed = json.loads(json.dumps(cfg))
        changed[section][key] = value
        (d / "config.json").write_text(json.dumps(changed))
    quality.check_same_run([tiny_run, replay])
    with pytest.raises(
        quality.QualityError, match=r"not a run of the config .*train\.lr 0\.0005 vs 0\.1"
    ):
        quality.check_same_run([tiny_run, replay, other])
    merged = quality.merge_curves(
        [[{"step": 250, "v": "main"}, {"step": 500, "v": "main"}],
         [{"step": 50, "v": "replay"}, {"step": 250, "v": "replay"}]]
    )  # fmt: skip
    assert [(r["step"], r["v"]) for r in merged] == [(50, "replay"), (250, "main"), (500, "main")]


def test_an_ablation_run_folder_loads_its_checkpoints_not_its_export(tiny_run, tmp_path):
    """experiments.ablate leaves params/ (the export) beside checkpoints/: with a step the
    checkpoint is loaded (it used to be read as an export: an Orbax KeyError); without
    checkpoints the export is."""
    run = tmp_path / "seed_0"
    shutil.copytree(tiny_run, run)
    shutil.copytree(tiny_run / "export" / "step_00000002", run / "params")
    shutil.rmtree(run / "export")
    first = checkpoint.load_model(run, "raw", 1)
    assert (first.step, first.weights) == (1, "raw")
    assert checkpoint.load_model(run).step == 2
    shutil.rmtree(run / "checkpoints")
    exported = checkpoint.load_model(run)
    assert (exported.weights, exported.step) == ("export", 2)
