"""Quality along a training run's checkpoints, and the updates a run needs to reach a given bar.

``checkpoint_curve(workdir, ...)`` evaluates the weights of every checkpoint of a training run
(EMA where the run kept them, the raw parameters otherwise, as ``checkpoint.load_model``) the same
way: the validation monitor (``ValidationMonitor``, i.e. ``loop.validate``: the run's own
validation loss, and the original's one-step minADE_1 / minFDE_1 over focal agents at t = T,
reference-notes section 7) and the realism metrics of sampled futures (``evaluate.timed_pass``). Its rows go to a JSON-lines file as they are
made, one per (run, step), so an interrupted curve resumes at the next checkpoint, and a
checkpoint that cannot be loaded is recorded with its error and skipped (a rerun tries it again).

Validation losses of runs with different objectives (epsilon vs v prediction, other diffusion
units) are different quantities and are not compared; the one-step minADE_1 (metres) and the
realism meta metric are comparable across recipes. ``first_reaching(rows, field, bar)`` is the
first step whose value reaches the bar (issue #19: training time to quality = the updates to reach
the other recipe's final quality, times the seconds per update).
"""

from __future__ import annotations

import json
import math
import pathlib
import time
import types
from typing import Any, Callable, Mapping, Sequence

import jax

from epd_jax import checkpoint, evaluate, loop, outputs, train
from epd_jax.config import EvalConfig

# Metrics of the realism pass kept per row (the model's scene means and standard deviations).
REALISM_FIELDS = (
    "realism_meta_metric",
    "kinematic_metrics",
    "interactive_metrics",
    "map_based_metrics",
    "min_average_displacement_error",
    "min_ade",
    "min_fde",
)


class QualityError(RuntimeError):
    """A run folder without checkpoints or config, or a curve file of another setup."""


def run_steps(workdir: str | pathlib.Path) -> list[int]:
    """The complete checkpoints' steps of a training run folder (``workdir/checkpoints``)."""
    ck_dir = pathlib.Path(workdir) / "checkpoints"
    if not ck_dir.is_dir():
        raise QualityError(f"{workdir}: no checkpoints/ folder")
    with checkpoint.Checkpointer(ck_dir) as ck:
        return ck.steps()


class ValidationMonitor:
    """``loop.validate`` of loaded models of one run config over every scene of ``val_shards``:
    val_loss (the model's own objective), val_minADE_1 and val_minFDE_1 (m). The shards are opened
    and the step compiled once; the draws come from ``key_seed``, the same for every checkpoint
    and run (the training loop uses the run's seed)."""

    def __init__(self, model: checkpoint.LoadedModel, val_shards, key_seed: int = 0):
        self.cfg = model.config
        self.val = loop.open_val(val_shards, self.cfg)
        self.buckets = loop.val_buckets(self.val, self.cfg)
        self.mesh = train.make_mesh()
        self.eval_step = train.make_eval_step(model.graphdef, self.cfg)
        self.key_seed = key_seed

    def __call__(self, model: checkpoint.LoadedModel) -> dict:
        state = types.SimpleNamespace(params=model.params, rest=model.rest)
        with jax.transfer_guard("allow"):
            return loop.validate(
                self.eval_step,
                state,
                self.val,
                self.cfg,
                self.mesh,
                jax.random.key(self.key_seed),
                buckets=self.buckets,
            )


def _identity(workdir, val_shards, eval_shards, ecfg: EvalConfig) -> dict:
    return {
        "run": str(pathlib.Path(workdir).resolve()),
        "val_shards": str(pathlib.Path(val_shards).resolve()),
        "eval_shards": str(pathlib.Path(eval_shards).resolve()),
        "samples": ecfg.num_samples,
        "ddim_steps": ecfg.ddim_steps,
        "wosac_config": ecfg.wosac_config,
        "subset": ecfg.subset,
        "seed": ecfg.seed,
    }


def read_curve(path: str | pathlib.Path, identity: Mapping[str, Any] | None = None) -> list[dict]:
    """The rows of a curve file (``checkpoint_curve``'s ``out``); with ``identity``, only the rows
    made with it (a line a kill cut short is dropped)."""
    p = pathlib.Path(path)
    if not p.is_file():
        return []
    rows = []
    for line in p.read_text().splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue
        if identity is None or row.get("identity") == json.loads(json.dumps(identity)):
            rows.append(row)
    return rows


def checkpoint_curve(
    workdir: str | pathlib.Path,
    *,
    val_shards,
    eval_shards,
    ecfg: EvalConfig,
    out: str | pathlib.Path,
    name: str,
    steps: Sequence[int] | None = None,
    log: Callable[[str], None] = print,
) -> list[dict]:
    """Evaluates the checkpoints of one run (all, or ``steps`` among them), appending a row per
    checkpoint to ``out`` (JSON lines; rows already there for the same run and settings are kept
    and not redone, except failed ones).

    Returns:
      the rows of this run and settings, by step: name, step, identity, weights ("ema" / "raw"),
      val_loss, val_minADE_1, val_minFDE_1, realism fields (``REALISM_FIELDS``, scene means, and
      ``<field>_std``), sample_s_per_scene, machine, eval_s; a checkpoint that failed to load or
      evaluate has ``error`` instead.
    """
    ident = _identity(workdir, val_shards, eval_shards, ecfg)
    # Rows already made are kept; a checkpoint that failed before is tried again.
    have = {
        r["step"]: r for r in read_curve(out, ident) if r.get("name") == name and "error" not in r
    }
    available = run_steps(workdir)
    if steps is None:
        wanted = available
    else:
        missing = sorted(set(steps) - set(available))
        if missing:
            log(f"{name}: no checkpoint at steps {missing} in {workdir}/checkpoints (skipped)")
        wanted = [s for s in available if s in set(steps)]
    scenes = monitor = None  # the same scenes and validation step for every checkpoint
    for k, step in enumerate(wanted):
        if step in have:
            continue
        t0 = time.perf_counter()
        row: dict[str, Any] = {"name": name, "step": int(step), "identity": ident}
        try:
            model = checkpoint.load_model(workdir, "ema", step)
            if scenes is None:
                scenes = evaluate.SceneSet(eval_shards, ecfg, model.config)
                monitor = ValidationMonitor(model, val_shards)
            row["weights"] = model.weights
            row.update(monitor(model))
            res = evaluate.timed_pass(model, scenes, ecfg)
        except (checkpoint.CheckpointError, evaluate.EvalError, ValueError, OSError) as e:
            row["error"] = f"{type(e).__name__}: {e}"
            log(f"{name} step {step}: skipped ({row['error']})")
        else:
            pred = res["predictors"][evaluate.MODEL]
            for f in REALISM_FIELDS:
                row[f] = pred.get(f, {}).get("mean", math.nan)
                row[f + "_std"] = pred.get(f, {}).get("std", math.nan)
            row["num_scenes"] = res["num_scenes"]
            row["sample_s_per_scene"] = res["sample_s_per_scene"]
            row["machine"] = res["machine"]
            log(
                f"{name} step {step} ({k + 1}/{len(wanted)}): realism "
                f"{row['realism_meta_metric']:.4f}, minADE_1 {row.get('val_minADE_1', math.nan):.3f} m"
            )
        row["eval_s"] = time.perf_counter() - t0
        with open(out, "a") as f:  # one complete line per checkpoint: a kill loses at most one
            f.write(json.dumps(outputs.json_clean(row)) + "\n")
        have[step] = row
    return [have[s] for s in sorted(have)]


def check_same_run(workdirs: Sequence[str | pathlib.Path]) -> None:
    """Refuses (``QualityError`` naming the fields) workdirs whose configs differ in more than the
    budget and the bookkeeping (``loop.RESUMABLE_CHANGES``): folders that hold checkpoints of one
    run (e.g. a bit-identical replay of its first updates with denser checkpoints)."""
    configs = []
    for wd in workdirs:
        cfg = loop.read_run_config(wd)
        if cfg is None:
            raise QualityError(f"{wd}: no config.json")
        configs.append(cfg)
    for wd, cfg in zip(workdirs[1:], configs[1:]):
        diff = {
            k: v
            for k, v in loop.config_changes(configs[0], cfg).items()
            if k not in loop.RESUMABLE_CHANGES
        }
        if diff:
            fields = "; ".join(f"{k} {a!r} vs {b!r}" for k, (a, b) in diff.items())
            raise QualityError(f"{wd} is not a run of the config of {workdirs[0]}: {fields}")


def merge_curves(parts: Sequence[Sequence[Mapping[str, Any]]]) -> list[dict]:
    """Rows of one run from several folders (``check_same_run``), by step; a step in several
    folders keeps the first folder's row."""
    out: dict[int, dict] = {}
    for rows in parts:
        for r in rows:
            out.setdefault(int(r["step"]), dict(r))
    return [out[s] for s in sorted(out)]


def first_reaching(
    rows: Sequence[Mapping[str, Any]], field: str, bar: float, higher_is_better: bool = True
) -> int | None:
    """The first step (rows by step) whose ``field`` reaches ``bar`` (>= it, or <= it when lower
    is better); None when no row does."""
    for r in sorted(rows, key=lambda r: r["step"]):
        v = r.get(field)
        if v is None or not math.isfinite(v):
            continue
        if (v >= bar) if higher_is_better else (v <= bar):
            return int(r["step"])
    return None


def best(rows: Sequence[Mapping[str, Any]], field: str, higher_is_better: bool = True):
    """(step, value) of the best finite ``field`` among the rows (None when there is none)."""
    vals = [(r["step"], r[field]) for r in rows if math.isfinite(r.get(field, math.nan))]
    if not vals:
        return None
    return max(vals, key=lambda x: x[1] if higher_is_better else -x[1])


# The comparable quality measures of a curve: (field, higher is better, label).
QUALITY_MEASURES = (
    ("realism_meta_metric", True, "realism meta"),
    ("val_minADE_1", False, "one-step minADE_1 (m)"),
)


def time_to_quality(
    curves: Mapping[str, Sequence[Mapping[str, Any]]],
    bar_run: str,
    s_per_update: Mapping[str, float] | None = None,
) -> dict:
    """How many updates (and, with ``s_per_update``, seconds) each run needs to reach the quality
    of ``bar_run`` at its last evaluated checkpoint, and at its best one, per ``QUALITY_MEASURES``.

    Returns:
      {"bar_run", "bar_step", "measures": {field: {"final": v, "best": (step, v),
      "runs": {name: {"reach_final": step | None, "reach_best": step | None, "speedup_final":
      bar_step / reach_final (x s/update ratio when given), "speedup_best": best step / reach_best
      ...}}}}}; a run that never reaches a bar has None there.
    """
    rows = {n: [r for r in rs if "error" not in r] for n, rs in curves.items()}
    if not rows.get(bar_run):
        raise QualityError(f"no evaluated checkpoint of the bar run {bar_run!r}")
    last = max(rows[bar_run], key=lambda r: r["step"])
    out: dict[str, Any] = {"bar_run": bar_run, "bar_step": int(last["step"]), "measures": {}}
    spu = dict(s_per_update or {})
    for field, higher, label in QUALITY_MEASURES:
        final = last.get(field, math.nan)
        top = best(rows[bar_run], field, higher)
        entry: dict[str, Any] = {"label": label, "final": final, "best": top, "runs": {}}
        for name, rs in rows.items():
            if name == bar_run:
                continue
            rf = first_reaching(rs, field, final, higher) if math.isfinite(final) else None
            rb = first_reaching(rs, field, top[1], higher) if top else None
            cost = (spu[name] / spu[bar_run]) if name in spu and bar_run in spu else 1.0
            entry["runs"][name] = {
                "reach_final": rf,
                "reach_best": rb,
                "speedup_final": (last["step"] / (rf * cost)) if rf else None,
                "speedup_best": (top[0] / (rb * cost)) if (rb and top) else None,
                "steps_evaluated": [int(r["step"]) for r in sorted(rs, key=lambda r: r["step"])],
            }
        out["measures"][field] = entry
    out["s_per_update"] = spu or None
    return out


def _fmt(v, digits: int = 4) -> str:
    return (
        "–" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.{digits}f}"
    )


def markdown(curves: Mapping[str, Sequence[Mapping[str, Any]]], ttq: Mapping[str, Any]) -> str:
    """A table per run (step, validation monitor, realism parts, minADE) and the time-to-quality
    statement of ``time_to_quality``."""
    lines = ["# Quality along training", ""]
    for name, rs in curves.items():
        lines += [
            f"## {name}",
            "",
            "| step | weights | val loss (own objective) | minADE_1 (m) | minFDE_1 (m) | realism meta "
            "| kinematic | interactive | map | minADE (m) | sampling s/scene |",
            "|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for r in sorted(rs, key=lambda r: r["step"]):
            if "error" in r:
                lines.append(f"| {r['step']} | {r['error']} |" + " |" * 9)
                continue
            lines.append(
                f"| {r['step']} | {r.get('weights', '')} | {_fmt(r.get('val_loss'))} "
                f"| {_fmt(r.get('val_minADE_1'), 3)} | {_fmt(r.get('val_minFDE_1'), 3)} "
                f"| {_fmt(r['realism_meta_metric'])} ± {_fmt(r['realism_meta_metric_std'], 3)} "
                f"| {_fmt(r['kinematic_metrics'])} | {_fmt(r['interactive_metrics'])} "
                f"| {_fmt(r['map_based_metrics'])} | {_fmt(r['min_ade'], 3)} "
                f"| {_fmt(r['sample_s_per_scene'], 3)} |"
            )
        lines.append("")
    bar = ttq["bar_run"]
    lines += [
        f"## Updates to reach {bar}'s quality",
        "",
        f"Bars: {bar} at its last evaluated checkpoint (step {ttq['bar_step']}) and at its best "
        "one. Speed-up: the bar run's updates over the other run's"
        + (
            " (times their seconds per update)"
            if ttq.get("s_per_update")
            else " (equal cost per update assumed)"
        )
        + ".",
        "",
        "| measure | bar | run | first step reaching it | speed-up |",
        "|---|---|---|---|---|",
    ]
    for m in ttq["measures"].values():
        for name, r in m["runs"].items():
            lines.append(
                f"| {m['label']} | final {_fmt(m['final'])} (step {ttq['bar_step']}) | {name} "
                f"| {r['reach_final'] or 'not reached'} | {_fmt(r['speedup_final'], 1)} |"
            )
            if m["best"]:
                lines.append(
                    f"| {m['label']} | best {_fmt(m['best'][1])} (step {m['best'][0]}) | {name} "
                    f"| {r['reach_best'] or 'not reached'} | {_fmt(r['speedup_best'], 1)} |"
                )
    return "\n".join(lines) + "\n"
