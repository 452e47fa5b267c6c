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
``checkpoints/``, ``params/`` (the exported weights with the whole config, usable by
``experiments.eval`` and ``experiments.sweep``), ``eval.json`` and ``result.json``. A variant with a ``result.json`` is
finished and not redone (resumable: rerun the same command after an interruption; an unfinished
variant restarts from scratch). ``out/comparison.{md,json,png}`` compare all variants: realism meta
and its three parts, minADE (WOSAC and conventional), coverage, parameters, train time (compile
excluded and reported apart), sampling time per scene.
"""

from __future__ import annotations

import argparse
import json
import math
import pathlib
import shutil
import sys
from typing import Any, Mapping, Sequence

import numpy as np

from epd_jax import cli

COLUMNS = (
    ("realism_meta_metric", "Realism meta", 4),
    ("kinematic_metrics", "Kinematic", 4),
    ("interactive_metrics", "Interactive", 4),
    ("map_based_metrics", "Map", 4),
    ("min_average_displacement_error", "minADE (WOSAC, m)", 3),
    ("min_ade", "minADE (m)", 3),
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
            raise AblationError(
                f"{path}: variant {v['name']!r} sets train.seed; the seed is shared (spec 'seed')"
            )
    base = path.parent

    def res(p):
        return str((base / p).resolve()) if p is not None else None

    spec = dict(spec)
    spec["out"] = res(spec["out"])
    spec["train_shards"], spec["eval_shards"] = res(spec["train_shards"]), res(spec["eval_shards"])
    spec["variants"] = [
        dict(v, train_shards=res(v.get("train_shards")), eval_shards=res(v.get("eval_shards")))
        for v in spec["variants"]
    ]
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
    except (TypeError, ValueError, KeyError) as e:  # ConfigError is a ValueError
        raise AblationError(
            f"{spec['_path']}: variant {variant['name']!r}: bad override ({e})"
        ) from e
    seed = int(spec.get("seed", cfg.train.seed))
    return replace(cfg, **{"train.seed": seed}, data=sizes)


# --------------------------------------------------------------------------------------------
# One variant
# --------------------------------------------------------------------------------------------


def run_variant(spec: Mapping[str, Any], variant: Mapping[str, Any], progress: bool) -> dict:
    """Trains (``epd_jax.loop``), exports and evaluates (``epd_jax.evaluate``) one variant; writes
    and returns its result."""
    from epd_jax import checkpoint, data, loop, outputs
    from epd_jax import evaluate as ev_lib
    from epd_jax.config import replace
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
    if progress:
        print(f"[{name}] training ({cfg.model.representation}, {train_shards})", file=sys.stderr)
    tr = loop.train_and_evaluate(
        cfg,
        train_shards,
        None,
        workdir,
        export_to=workdir / "params",
        progress=False,
        log=_logger(progress, name),
    )
    e = dict(spec.get("eval", {}))
    eval_fields = {
        "num_samples": int(e.get("samples", 32)),
        "ddim_steps": int(e.get("ddim_steps", 10)),
        "subset": e.get("subset", "all"),
        "batch_size": int(e.get("batch_size", 8)),
        "wosac_config": str(e.get("config", "2024")),
        "postprocess": bool(e.get("postprocess", True)),
        "seed": int(spec.get("seed", 0)),
    }
    model = checkpoint.load_model(tr.export)
    ecfg = replace(model.config, **{f"eval.{k}": v for k, v in eval_fields.items()}).eval
    if progress:
        print(
            f"[{name}] evaluating ({eval_shards}, S={ecfg.num_samples}, K={ecfg.ddim_steps})",
            file=sys.stderr,
        )
    res = ev_lib.timed_pass(model, ev_lib.SceneSet(eval_shards, ecfg, cfg.model), ecfg)
    outputs.write_jsonl(workdir / "eval_rows.jsonl", res["rows"])
    metrics = {
        f: res["predictors"][ev_lib.MODEL].get(f, {"mean": math.nan, "std": math.nan})
        for f, _, _ in COLUMNS
    }
    result = {
        "name": name,
        "representation": cfg.model.representation,
        "degrees": {
            "hist": cfg.model.hist_degree,
            "fut": cfg.model.fut_degree,
            "map": cfg.model.map_degree,
        },
        "overrides": variant.get("set", {}),
        "train_shards": train_shards,
        "eval_shards": eval_shards,
        "num_params": tr.num_params,
        "steps": tr.steps,
        "train_s": tr.train_s,
        "train_s_per_step": tr.train_s_per_step,
        "first_step_s": tr.first_step_s,
        "final_loss": tr.final_loss,
        "weights": model.source,
        "sample_s_per_scene": res["sample_s_per_scene"],
        "compile_sampler_s": res["compile_s"],
        "compiles_during_timing": res["compiles_during_timing"],
        "num_eval_scenes": res["num_scenes"],
        "samples": ecfg.num_samples,
        "ddim_steps": ecfg.ddim_steps,
        "metrics": metrics,
    }
    outputs.write_json(workdir / "eval.json", {k2: v for k2, v in res.items() if k2 != "rows"})
    # result.json last (whole, renamed into place): its presence marks the variant finished.
    outputs.write_json(workdir / "result.json", result)
    return result


def _logger(progress: bool, name: str):
    def log(msg: str) -> None:
        if progress:
            print(f"  [{name}] {msg}", file=sys.stderr)

    return log


# --------------------------------------------------------------------------------------------
# Driver and reports
# --------------------------------------------------------------------------------------------


def ablate(spec_path, only: Sequence[str] | None = None, progress: bool = True) -> dict:
    """Runs every unfinished variant of the spec, then writes the comparison.

    Returns:
      {"spec": path, "results": [result per variant, spec order], "ran": [names run now]}.
    """
    from epd_jax import outputs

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
    summary = {
        "spec": spec["_path"],
        "eval": spec.get("eval", {}),
        "set": spec.get("set", {}),
        "seed": spec.get("seed"),
        "results": results,
        "ran": ran,
    }
    outputs.write_json(out / "comparison.json", summary)
    outputs.write_text(out / "comparison.md", markdown(summary))
    if results:
        plot(summary, out / "comparison.png")
    return summary


def markdown(summary: Mapping[str, Any]) -> str:
    e = summary.get("eval", {})
    lines = [
        "# Ablations",
        "",
        f"Spec `{summary['spec']}`: shared overrides `{json.dumps(summary.get('set', {}))}`, "
        f"seed {summary.get('seed')}, evaluation S = {e.get('samples', 32)}, "
        f"K = {e.get('ddim_steps', 10)}, subset `{e.get('subset', 'all')}`.",
        "",
        "| Variant | Repr. | Degrees h/f/m | Params | "
        + " | ".join(h for _, h, _ in COLUMNS)
        + " | Train (s) | Train compile+1st (s) | Sampling (ms/scene) |",
        "|---" * (len(COLUMNS) + 7) + "|",
    ]
    for r in summary["results"]:
        d = r["degrees"]
        cells = []
        for f, _, dig in COLUMNS:
            m = r["metrics"].get(f, {})
            mean, std = m.get("mean", math.nan), m.get("std", math.nan)
            cells.append("–" if not np.isfinite(mean) else f"{mean:.{dig}f} ± {std:.{dig}f}")
        lines.append(
            f"| {r['name']} | {r['representation']} | {d['hist']}/{d['fut']}/{d['map']} "
            f"| {r['num_params']:,} | "
            + " | ".join(cells)
            + f" | {r['train_s']:.1f} ({r['steps']} steps) | {r['first_step_s']:.1f} "
            f"| {1e3 * r['sample_s_per_scene']:.1f} |"
        )
    lines += [
        "",
        "Mean ± std over evaluation scenes. Train time: updates after the first "
        "(compile + first update reported apart). Sampling: compiled sampler per scene.",
        "",
    ]
    return "\n".join(lines)


def plot(summary: Mapping[str, Any], path: pathlib.Path) -> None:
    """Bar panels per variant: realism meta, minADE, train time, sampling time."""
    import matplotlib

    from epd_jax import outputs

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    res = summary["results"]
    names = [r["name"] for r in res]
    panels = [
        (
            "realism meta",
            [r["metrics"]["realism_meta_metric"]["mean"] for r in res],
            [r["metrics"]["realism_meta_metric"]["std"] for r in res],
        ),
        (
            "minADE (WOSAC, m)",
            [r["metrics"]["min_average_displacement_error"]["mean"] for r in res],
            [r["metrics"]["min_average_displacement_error"]["std"] for r in res],
        ),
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
    outputs.write_with(path, lambda p: fig.savefig(p, dpi=120))
    plt.close(fig)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m experiments.ablate", description=__doc__.split("\n\n")[0]
    )
    ap.add_argument("--spec", required=True, help="ablation spec (JSON)")
    ap.add_argument("--only", default=None, help="comma list: run only these variants now")
    ap.add_argument("--quiet", action="store_true")
    return cli.add_common_args(ap)


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    cli.setup(args)
    only = [s.strip() for s in args.only.split(",")] if args.only else None
    try:
        summary = ablate(args.spec, only, progress=not args.quiet)
    except cli.known_errors(AblationError) as e:
        return cli.fail("ablate", e, args)
    print(markdown(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
