"""Ablations: train and evaluate a list of variants with the same data, seed, budget and evaluation.

    python -m experiments.ablate --spec FILE.json [--only NAME,...] [--quiet]

Spec (JSON)::

    {"out": "ablations/run1",                 # results folder (relative to the spec file)
     "train_shards": "shards/train", "eval_shards": "shards/val",
     "config": "base",                        # experiments/configs name
     "set": {"train.max_steps": 2000, "train.batch_size": 32},   # shared overrides (the budget)
     "seed": 2024,                            # forced on every variant (train.seed)
     "eval": {"samples": 32, "ddim_steps": 10, "subset": "all", "batch_size": 8,
              "config": "2024", "postprocess": true},
     "variants": [
        {"name": "polynomial"},
        {"name": "sequence", "set": {"model.representation": "sequence"}},
        {"name": "sequence_wide", "set": {"model.representation": "sequence",
                                          "model.seq_embed_hidden": 1600}},
        {"name": "fut_degree_7", "set": {"model.fut_degree": 7},
         "train_shards": "shards_deg7/train", "eval_shards": "shards_deg7/val"}]}

A variant may name its own shards (a degree change needs shards prepared with that degree; the
manifest is checked against the variant's model config and a mismatch is an error naming the
fields). Everything else (seed, step budget, batch size, evaluation scenes, S, K, WOSAC config) is
shared. Per variant, in ``out/variants/<name>/``: ``config.json``, ``metrics.jsonl`` (train loss),
``params/`` (a ``checkpoint.save_params`` checkpoint usable by ``experiments.eval`` and
``experiments.sweep``), ``eval.json`` and ``result.json``. A variant with a ``result.json`` is
finished and not redone (resumable: rerun the same command after an interruption; an unfinished
variant restarts from scratch). ``out/comparison.{md,json,png}`` compare all variants: realism meta
and its three parts, minADE (WOSAC and conventional), coverage, parameters, train time (compile
excluded and reported apart), sampling time per scene.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import pathlib
import shutil
import sys
import time
from typing import Any, Mapping, Sequence

import numpy as np

from experiments import eval as ev
from experiments import sweep as sw

COLUMNS = (
    ("realism_meta_metric", "Realism meta", 4), ("kinematic_metrics", "Kinematic", 4),
    ("interactive_metrics", "Interactive", 4), ("map_based_metrics", "Map", 4),
    ("min_average_displacement_error", "minADE (WOSAC, m)", 3), ("min_ade", "minADE (m)", 3),
    ("coverage", "Coverage (m)", 3),
)
SPEC_KEYS = {"out", "train_shards", "eval_shards", "config", "set", "seed", "eval", "variants"}
EVAL_KEYS = {"samples", "ddim_steps", "subset", "batch_size", "config", "postprocess"}


class AblationError(RuntimeError):
    """Bad spec or variant; the message names the spec file and the problem."""


# --------------------------------------------------------------------------------------------
# Spec
# --------------------------------------------------------------------------------------------

def load_spec(path) -> dict:
    """Reads and validates a spec; relative paths are resolved against the spec's folder."""
    path = pathlib.Path(path)
    try:
        spec = json.loads(path.read_text())
    except FileNotFoundError:
        raise AblationError(f"{path}: spec file not found") from None
    except json.JSONDecodeError as e:
        raise AblationError(f"{path}: invalid JSON ({e})") from e
    unknown = sorted(set(spec) - SPEC_KEYS)
    if unknown:
        raise AblationError(f"{path}: unknown keys {unknown} (allowed {sorted(SPEC_KEYS)})")
    for key in ("out", "train_shards", "eval_shards", "variants"):
        if key not in spec:
            raise AblationError(f"{path}: missing {key!r}")
    bad_eval = sorted(set(spec.get("eval", {})) - EVAL_KEYS)
    if bad_eval:
        raise AblationError(f"{path}: unknown eval keys {bad_eval} (allowed {sorted(EVAL_KEYS)})")
    names = [v.get("name") for v in spec["variants"]]
    if not names or any(not isinstance(n, str) or not n or "/" in n for n in names):
        raise AblationError(f"{path}: every variant needs a non-empty 'name' without '/'")
    if len(set(names)) != len(names):
        raise AblationError(f"{path}: duplicate variant names {names}")
    for v in spec["variants"]:
        extra = sorted(set(v) - {"name", "set", "train_shards", "eval_shards"})
        if extra:
            raise AblationError(f"{path}: variant {v['name']!r} has unknown keys {extra}")
        if "train.seed" in v.get("set", {}):
            raise AblationError(f"{path}: variant {v['name']!r} sets train.seed; the seed is "
                                "shared (spec 'seed')")
    base = path.parent

    def res(p):
        return str((base / p).resolve()) if p is not None else None

    spec = dict(spec)
    spec["out"] = res(spec["out"])
    spec["train_shards"], spec["eval_shards"] = res(spec["train_shards"]), res(spec["eval_shards"])
    spec["variants"] = [dict(v, train_shards=res(v.get("train_shards")),
                             eval_shards=res(v.get("eval_shards"))) for v in spec["variants"]]
    spec["_path"] = str(path)
    return spec


def variant_config(spec: Mapping[str, Any], variant: Mapping[str, Any], sizes):
    """The variant's Config: named config + shared overrides + variant overrides, the spec's seed,
    and the data sizes of its training shards."""
    from epd_jax.config import replace
    from experiments.configs.base import get_config

    overrides = {**spec.get("set", {}), **variant.get("set", {})}
    try:
        cfg = get_config(spec.get("config", "base"), **overrides)
    except (TypeError, ValueError, KeyError) as e:
        raise AblationError(f"{spec['_path']}: variant {variant['name']!r}: bad override ({e})") \
            from e
    seed = int(spec.get("seed", cfg.train.seed))
    return replace(cfg, **{"train.seed": seed}, data=sizes)


# --------------------------------------------------------------------------------------------
# One variant
# --------------------------------------------------------------------------------------------

def train_variant(cfg, shards: str, workdir: pathlib.Path, progress: bool) -> dict:
    """Trains from scratch for the budget in ``cfg.train`` (max_steps or epochs).

    Returns:
      dict: params, rest, graphdef, steps, train_s (compile excluded), first_step_s (compile and
      first update), final_loss (mean of the last 10 logged losses), num_params.
    """
    import jax
    from flax import nnx

    from epd_jax import data, train
    from epd_jax import model as model_lib

    ds = data.ShardDataset(shards, cfg)  # checks the manifest (degrees, sizes) against cfg
    bs = cfg.train.batch_size
    steps_per_epoch = cfg.train.steps_per_epoch or ds.num_scenes // bs
    if steps_per_epoch < 1:
        raise AblationError(f"{shards}: {ds.num_scenes} scenes < batch size {bs}")
    total = cfg.train.epochs * steps_per_epoch
    if cfg.train.max_steps is not None:
        total = min(total, cfg.train.max_steps)
    tx = train.make_optimizer(cfg.train, steps_per_epoch)
    abstract = nnx.eval_shape(lambda: model_lib.EPDiffuser(cfg.model, nnx.Rngs(cfg.train.seed)))
    gd, _, _ = train.split_model(abstract)
    state = jax.jit(lambda: train.init_state(
        model_lib.EPDiffuser(cfg.model, nnx.Rngs(cfg.train.seed)), tx, cfg))()
    update = train.make_train_step(gd, tx, cfg)
    base_key = jax.random.key(cfg.train.seed)
    rep, pts = cfg.model.representation, cfg.model.seq_map_points
    log = (workdir / "metrics.jsonl").open("w")
    losses, first_step_s, t_train = [], math.nan, 0.0
    batches = ds.batches(bs, seed=cfg.train.seed)
    try:
        for step in range(total):
            b = next(batches)
            n = next(iter(b.arrays.values())).shape[0]
            recs = [{k: v[i] for k, v in b.arrays.items()} for i in range(n)]
            host = train.batch_from_records(recs, monitor=False, frames=False,
                                            representation=rep, seq_map_points=pts)
            dev = jax.device_put(host)
            t0 = time.perf_counter()
            state, m = update(state, dev, base_key)
            loss = float(jax.device_get(m["loss"]))  # blocks: the step is done
            dt = time.perf_counter() - t0
            if step == 0:
                first_step_s = dt
            else:
                t_train += dt
            train.check_finite({"loss": loss, "step": step})
            losses.append(loss)
            if step % cfg.train.log_every == 0 or step == total - 1:
                log.write(json.dumps({"step": step, "loss": loss}) + "\n")
                log.flush()
            if progress and (step % max(1, total // 10) == 0 or step == total - 1):
                print(f"  step {step + 1}/{total}: loss {loss:.4f}", file=sys.stderr)
    finally:
        log.close()
    # Updates after the first (compiled) one, scaled to the full budget.
    per_step = t_train / max(total - 1, 1)
    return {"params": state.params, "rest": state.rest, "graphdef": gd, "steps": total,
            "train_s": t_train, "train_s_per_step": per_step, "first_step_s": first_step_s,
            "final_loss": float(np.mean(losses[-10:])),
            "num_params": model_lib.count_params(abstract)}


def run_variant(spec: Mapping[str, Any], variant: Mapping[str, Any], progress: bool) -> dict:
    """Trains, checkpoints and evaluates one variant; writes and returns its result."""
    import jax

    from epd_jax import checkpoint, data
    from epd_jax.config import Config
    from epd_jax.schema import SceneSizes

    name = variant["name"]
    workdir = pathlib.Path(spec["out"]) / "variants" / name
    if workdir.exists():  # unfinished earlier attempt: restart cleanly
        shutil.rmtree(workdir)
    workdir.mkdir(parents=True)
    train_shards = variant.get("train_shards") or spec["train_shards"]
    eval_shards = variant.get("eval_shards") or spec["eval_shards"]
    sizes = SceneSizes.from_dict(data.read_manifest(train_shards)["sizes"])
    cfg = variant_config(spec, variant, sizes)
    (workdir / "config.json").write_text(json.dumps(cfg.to_dict(), indent=2))
    if progress:
        print(f"[{name}] training ({cfg.model.representation}, {train_shards})", file=sys.stderr)
    tr = train_variant(cfg, train_shards, workdir, progress)
    params_dir = workdir / "params"
    checkpoint.save_params(params_dir, jax.device_get(tr["params"]),
                           meta={"model_config": dataclasses.asdict(cfg.model),
                                 "variant": name, "steps": tr["steps"]})
    e = dict(spec.get("eval", {}))
    samples, k = int(e.get("samples", 32)), int(e.get("ddim_steps", 10))
    model = ev.LoadedModel(tr["graphdef"], (tr["params"], tr["rest"]),
                           Config(model=cfg.model, diffusion=cfg.diffusion), str(params_dir))
    if progress:
        print(f"[{name}] evaluating ({eval_shards}, S={samples}, K={k})", file=sys.stderr)
    scenes = sw.SceneSet(eval_shards, cfg.model, subset=e.get("subset", "all"),
                         batch_size=int(e.get("batch_size", 8)), config=e.get("config", "2024"),
                         samples=samples, seed=int(spec.get("seed", 0)))
    res = sw.run_k(model, scenes, k, samples=samples, seed=int(spec.get("seed", 0)),
                   config=e.get("config", "2024"), postprocess=bool(e.get("postprocess", True)))
    with (workdir / "eval_rows.jsonl").open("w") as f:
        for r in res["rows"]:
            f.write(json.dumps(r, sort_keys=True) + "\n")
    metrics = {f: res["predictors"][ev.MODEL].get(f, {"mean": math.nan, "std": math.nan})
               for f, _, _ in COLUMNS}
    result = {
        "name": name, "representation": cfg.model.representation,
        "degrees": {"hist": cfg.model.hist_degree, "fut": cfg.model.fut_degree,
                    "map": cfg.model.map_degree},
        "overrides": variant.get("set", {}), "train_shards": train_shards,
        "eval_shards": eval_shards, "num_params": tr["num_params"], "steps": tr["steps"],
        "train_s": tr["train_s"], "train_s_per_step": tr["train_s_per_step"],
        "first_step_s": tr["first_step_s"], "final_loss": tr["final_loss"],
        "sample_s_per_scene": res["sample_s_per_scene"], "compile_sampler_s": res["compile_s"],
        "compiles_during_timing": res["compiles_during_timing"],
        "num_eval_scenes": res["num_scenes"], "samples": samples, "ddim_steps": k,
        "metrics": metrics,
    }
    (workdir / "eval.json").write_text(json.dumps(
        {k2: v for k2, v in res.items() if k2 != "rows"}, indent=2, sort_keys=True))
    # result.json last: its presence marks the variant finished.
    (workdir / "result.json").write_text(json.dumps(result, indent=2, sort_keys=True))
    return result


# --------------------------------------------------------------------------------------------
# Driver and reports
# --------------------------------------------------------------------------------------------

def ablate(spec_path, only: Sequence[str] | None = None, progress: bool = True) -> dict:
    """Runs every unfinished variant of the spec, then writes the comparison.

    Returns:
      {"spec": path, "results": [result per variant, spec order], "ran": [names run now]}.
    """
    spec = load_spec(spec_path)
    out = pathlib.Path(spec["out"])
    out.mkdir(parents=True, exist_ok=True)
    names = [v["name"] for v in spec["variants"]]
    if only:
        missing = sorted(set(only) - set(names))
        if missing:
            raise AblationError(f"{spec['_path']}: --only names unknown variants {missing}")
    results, ran = [], []
    for v in spec["variants"]:
        done = out / "variants" / v["name"] / "result.json"
        if done.is_file():
            if progress:
                print(f"[{v['name']}] finished earlier, kept ({done})", file=sys.stderr)
            results.append(json.loads(done.read_text()))
            continue
        if only and v["name"] not in only:
            continue
        results.append(run_variant(spec, v, progress))
        ran.append(v["name"])
    summary = {"spec": spec["_path"], "eval": spec.get("eval", {}), "set": spec.get("set", {}),
               "seed": spec.get("seed"), "results": results, "ran": ran}
    (out / "comparison.json").write_text(json.dumps(summary, indent=2, sort_keys=True))
    (out / "comparison.md").write_text(markdown(summary))
    if results:
        plot(summary, out / "comparison.png")
    return summary


def markdown(summary: Mapping[str, Any]) -> str:
    e = summary.get("eval", {})
    lines = ["# Ablations", "",
             f"Spec `{summary['spec']}`: shared overrides `{json.dumps(summary.get('set', {}))}`, "
             f"seed {summary.get('seed')}, evaluation S = {e.get('samples', 32)}, "
             f"K = {e.get('ddim_steps', 10)}, subset `{e.get('subset', 'all')}`.", "",
             "| Variant | Repr. | Degrees h/f/m | Params | " + " | ".join(h for _, h, _ in COLUMNS)
             + " | Train (s) | Train compile+1st (s) | Sampling (ms/scene) |",
             "|---" * (len(COLUMNS) + 7) + "|"]
    for r in summary["results"]:
        d = r["degrees"]
        cells = []
        for f, _, dig in COLUMNS:
            m = r["metrics"].get(f, {})
            mean, std = m.get("mean", math.nan), m.get("std", math.nan)
            cells.append("–" if not np.isfinite(mean) else f"{mean:.{dig}f} ± {std:.{dig}f}")
        lines.append(f"| {r['name']} | {r['representation']} | {d['hist']}/{d['fut']}/{d['map']} "
                     f"| {r['num_params']:,} | " + " | ".join(cells)
                     + f" | {r['train_s']:.1f} ({r['steps']} steps) | {r['first_step_s']:.1f} "
                     f"| {1e3 * r['sample_s_per_scene']:.1f} |")
    lines += ["", "Mean ± std over evaluation scenes. Train time: updates after the first "
              "(compile + first update reported apart). Sampling: compiled sampler per scene.", ""]
    return "\n".join(lines)


def plot(summary: Mapping[str, Any], path: pathlib.Path) -> None:
    """Bar panels per variant: realism meta, minADE, train time, sampling time."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    res = summary["results"]
    names = [r["name"] for r in res]
    panels = [
        ("realism meta", [r["metrics"]["realism_meta_metric"]["mean"] for r in res],
         [r["metrics"]["realism_meta_metric"]["std"] for r in res]),
        ("minADE (WOSAC, m)", [r["metrics"]["min_average_displacement_error"]["mean"] for r in res],
         [r["metrics"]["min_average_displacement_error"]["std"] for r in res]),
        ("train time (s)", [r["train_s"] for r in res], None),
        ("sampling (ms/scene)", [1e3 * r["sample_s_per_scene"] for r in res], None),
    ]
    fig, axes = plt.subplots(1, len(panels), figsize=(3.2 * len(panels), 3.4))
    x = np.arange(len(names))
    for ax, (title, vals, err) in zip(axes, panels):
        ax.bar(x, vals, yerr=err, color="tab:blue", alpha=0.8, capsize=3)
        ax.set_xticks(x, names, rotation=30, ha="right")
        ax.set_title(title)
        ax.grid(True, axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: Sequence[str] | None = None) -> int:
    from epd_jax import data

    ap = argparse.ArgumentParser(prog="python -m experiments.ablate",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--spec", required=True, help="ablation spec (JSON)")
    ap.add_argument("--only", default=None, help="comma list: run only these variants now")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)
    only = [s.strip() for s in args.only.split(",")] if args.only else None
    try:
        summary = ablate(args.spec, only, progress=not args.quiet)
    except (AblationError, sw.SweepError, ev.EvalError, FileNotFoundError,
            data.ManifestMismatchError, data.ShardFormatError) as e:
        print(f"ablate: {e}", file=sys.stderr)
        return 2
    print(markdown(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
