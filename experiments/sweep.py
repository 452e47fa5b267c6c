"""DDIM step sweep: realism metrics and sampling time per scene as functions of K (reference-notes §6.5).

    python -m experiments.sweep --checkpoint PATH --shards DIR --ddim-steps 1,2,5,10,20,50,100
        [--samples S] [--subset all|R20P|C500|FILE] [--batch-size B] [--wosac-config 2024|2025]
        [--seed N] [--no-postprocess] [--weights ema|raw] [--set eval.KEY=VALUE] [--out sweep_out]

The model comes with its whole saved config (``epd_jax.checkpoint.load_model``); the flags
override its ``eval`` settings. For every K, ``epd_jax.evaluate.timed_pass`` compiles the sampler
ONCE ahead of time (compile time reported apart), runs one untimed warm-up, times only that
executable over device-resident batches and counts compiles inside the timed region
(``compiles_during_timing``; 0 means the timing excludes compilation); post-processing and
scoring run after the timing. K must divide the schedule length (1000).

Outputs in ``--out``: ``sweep.json`` (per K: summary of every metric, timings), ``sweep.md`` (table)
and ``sweep.png`` (realism meta metric and sampling time per scene vs K).
"""

from __future__ import annotations

import argparse
import math
import pathlib
import sys
from typing import Any, Mapping, Sequence

from epd_jax import cli

# (field, header, digits) of the sweep table; timings are added by ``markdown``.
TABLE = (
    ("realism_meta_metric", "Realism meta", 4),
    ("kinematic_metrics", "Kinematic", 4),
    ("interactive_metrics", "Interactive", 4),
    ("map_based_metrics", "Map", 4),
    ("min_average_displacement_error", "minADE (WOSAC, m)", 3),
    ("min_ade", "minADE (m)", 3),
    ("coverage", "Coverage (m)", 3),
)


def sweep(
    checkpoint,
    shards,
    ddim_steps: Sequence[int],
    *,
    out=None,
    progress: bool = True,
    weights: str = "ema",
    verify: bool = True,
    **eval_fields,
) -> dict:
    """Runs the sweep (module docstring); returns {"run": ..., "results": [timed_pass dicts]}."""
    from epd_jax import checkpoint as ckpt_lib
    from epd_jax import diffusion, outputs
    from epd_jax import evaluate as ev_lib
    from epd_jax.config import replace

    if out is not None:
        outputs.check_writable(out)  # before any work
    model = ckpt_lib.load_model(checkpoint, weights=weights)
    for k in ddim_steps:
        try:
            diffusion.sampler_timesteps(model.config.diffusion, k)
        except ValueError as e:
            raise ev_lib.EvalError(f"--ddim-steps {k}: {e}") from e
    ecfg = replace(model.config, **{f"eval.{k}": v for k, v in eval_fields.items()}).eval
    scenes = ev_lib.SceneSet(shards, ecfg, model.config.model, verify=verify)
    results = []
    for k in ddim_steps:
        res = ev_lib.timed_pass(model, scenes, replace(ecfg, ddim_steps=k))
        results.append(res)
        if progress:
            meta = res["predictors"][ev_lib.MODEL]["realism_meta_metric"]["mean"]
            print(
                f"K={k}: realism meta {meta:.4f}, {1e3 * res['sample_s_per_scene']:.1f} ms/scene "
                f"(compile {res['compile_s']:.1f} s)",
                file=sys.stderr,
            )
    summary = {
        "run": {
            "checkpoint": model.source,
            "shards": str(shards),
            "subset": ecfg.subset,
            "samples": ecfg.num_samples,
            "batch_size": scenes.batch_size,
            "config": ecfg.wosac_config,
            "seed": ecfg.seed,
            "postprocess": ecfg.postprocess,
            "representation": model.config.model.representation,
            "num_scenes": len(scenes.records),
        },
        "results": results,
    }
    if out is not None:
        write_outputs(summary, pathlib.Path(out))
    return summary


def _mean(res, field):
    s = res["predictors"].get("model", {}).get(field)
    return math.nan if s is None else s["mean"]


def markdown(summary: Mapping[str, Any]) -> str:
    run = summary["run"]
    lines = [
        "# DDIM step sweep",
        "",
        f"Checkpoint `{run['checkpoint']}` ({run['representation']}), "
        f"shards `{run['shards']}`, subset `{run['subset']}` ({run['num_scenes']} scenes), "
        f"{run['samples']} samples, "
        f"batch {run['batch_size']}, WOSAC config {run['config']}.",
        "",
        "| K | " + " | ".join(h for _, h, _ in TABLE) + " | Sampling (ms/scene) | Compile (s) |",
        "|---" * (len(TABLE) + 3) + "|",
    ]
    for r in summary["results"]:
        cells = [f"{_mean(r, f):.{d}f}" for f, _, d in TABLE]
        lines.append(
            f"| {r['ddim_steps']} | "
            + " | ".join(cells)
            + f" | {1e3 * r['sample_s_per_scene']:.2f} | {r['compile_s']:.2f} |"
        )
    lines += [
        "",
        "Sampling time: compiled sampler only (compile reported apart, one warm-up call "
        "excluded), per real scene, including the encoder; post-processing and scoring "
        "excluded.",
        "",
    ]
    return "\n".join(lines)


def write_outputs(summary: Mapping[str, Any], out: pathlib.Path) -> None:
    from epd_jax import outputs

    slim = {
        "run": summary["run"],
        "results": [{k: v for k, v in r.items() if k != "rows"} for r in summary["results"]],
    }
    outputs.write_json(out / "sweep.json", slim)
    outputs.write_text(out / "sweep.md", markdown(summary))
    plot(summary, out / "sweep.png")


def timing_spread(res: Mapping[str, Any]) -> tuple[float, float] | None:
    """(fastest, slowest) sampling seconds per scene over the timed batches of one K, or None when
    the result keeps only the total.

    Read from ``sample_s_per_batch`` (wall seconds of each timed batch call) and
    ``batch_num_scenes`` (real scenes in each batch), when ``timed_pass`` records them.
    """
    per_batch, counts = res.get("sample_s_per_batch"), res.get("batch_num_scenes")
    if not per_batch or not counts or len(per_batch) != len(counts):
        return None
    per_scene = [t / n for t, n in zip(per_batch, counts) if n]
    if len(per_scene) < 2:
        return None
    return min(per_scene), max(per_scene)


def _k_axis(ax, ks) -> None:
    """x axis of a sweep panel: log when K spans a decade or more, ticks exactly at the K swept,
    labelled with the integers, no minor ticks."""
    from matplotlib import ticker

    if max(ks) >= 10 * min(ks):
        ax.set_xscale("log")
    ax.set_xticks(ks, [str(k) for k in ks])
    ax.xaxis.set_minor_locator(ticker.NullLocator())
    ax.set_xlabel("DDIM steps K")


def plot(summary: Mapping[str, Any], path: pathlib.Path | None = None):
    """Realism meta metric vs K (linear y) and sampling time per scene vs K, ticks at the K swept.

    Each point is labelled with its value. Sampling time has error bars from the fastest to the
    slowest timed batch (per scene; ``timing_spread``) when the results hold per-batch timings,
    else a note says that only one total per K was measured. The time axis is logarithmic (with
    plain 1-2-5 tick labels) when the times span a factor of 5 or more.

    Args:
      summary: ``sweep`` summary (or the ``sweep.json`` it wrote).
      path: PNG to write (written whole under a temporary name); None: return the figure open.

    Returns:
      the matplotlib Figure (closed if ``path`` was given).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib import ticker

    results = sorted(summary["results"], key=lambda r: r["ddim_steps"])
    ks = [int(r["ddim_steps"]) for r in results]
    meta = [_mean(r, "realism_meta_metric") for r in results]
    ms = [1e3 * r["sample_s_per_scene"] for r in results]
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), layout="constrained")
    ax = axes[0]
    ax.plot(ks, meta, "o-", color="tab:blue")
    for k, m in zip(ks, meta):
        if math.isfinite(m):
            ax.annotate(
                f"{m:.3f}",
                (k, m),
                textcoords="offset points",
                xytext=(0, 7),
                ha="center",
                fontsize=7,
            )
    ax.set_yscale("linear")
    ax.margins(y=0.2)
    ax.set_ylabel("realism meta metric (higher is better)")
    ax.set_title("realism vs K", fontsize=10)
    ax = axes[1]
    spreads = [timing_spread(r) for r in results]
    if all(sp is not None for sp in spreads):
        lo = [max(0.0, m - 1e3 * sp[0]) for m, sp in zip(ms, spreads)]
        hi = [max(0.0, 1e3 * sp[1] - m) for m, sp in zip(ms, spreads)]
        ax.errorbar(
            ks,
            ms,
            yerr=[lo, hi],
            fmt="s-",
            color="tab:red",
            capsize=3,
            label="all timed batches (bars: fastest to slowest batch)",
        )
        ax.legend(loc="upper left", fontsize=7)
    else:
        ax.plot(ks, ms, "s-", color="tab:red")
        ax.text(
            0.02,
            0.97,
            "one timed pass per K: total time only, no spread measured",
            transform=ax.transAxes,
            ha="left",
            va="top",
            fontsize=7,
            color="0.3",
            gid="no_spread_note",
        )
    for k, m in zip(ks, ms):
        ax.annotate(f"{m:.3g}", (k, m), textcoords="offset points", xytext=(6, -10), fontsize=7)
    finite = [m for m in ms if m > 0 and math.isfinite(m)]
    if finite and max(finite) >= 5 * min(finite):
        ax.set_yscale("log")
        ax.yaxis.set_major_locator(ticker.LogLocator(subs=(1.0, 2.0, 5.0)))
        ax.yaxis.set_major_formatter(ticker.FormatStrFormatter("%g"))
        ax.yaxis.set_minor_formatter(ticker.NullFormatter())
    ax.margins(x=0.08, y=0.15)
    ax.set_ylabel("sampling time per scene (ms)")
    ax.set_title("sampling time vs K (compile excluded)", fontsize=10)
    for ax in axes:
        _k_axis(ax, ks)
        ax.grid(True, alpha=0.3)
    fig.suptitle(
        f"DDIM sweep ({summary['run']['representation']}, {summary['run']['num_scenes']} scenes)"
    )
    if path is None:
        return fig
    from epd_jax import outputs

    outputs.write_with(path, lambda p: fig.savefig(p, dpi=120))
    plt.close(fig)
    return fig


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m experiments.sweep", description=__doc__.split("\n\n")[0]
    )
    ap.add_argument("--checkpoint", required=True, help="export / run directory / weights")
    ap.add_argument("--shards", required=True)
    ap.add_argument(
        "--ddim-steps", default="1,2,5,10,20,50,100", help="comma list of K (divisors of 1000)"
    )
    ap.add_argument("--samples", type=int)
    ap.add_argument("--subset")
    ap.add_argument("--batch-size", type=int)
    ap.add_argument("--wosac-config", choices=("2024", "2025"))
    ap.add_argument("--seed", type=int)
    ap.add_argument("--no-postprocess", action="store_true")
    ap.add_argument("--weights", default="ema", choices=("ema", "raw"))
    ap.add_argument("--set", action="append", default=[], metavar="eval.KEY=VALUE")
    ap.add_argument(
        "--no-verify", action="store_true", help="read shards without checking their sha256"
    )
    ap.add_argument("--out", default="sweep_out")
    ap.add_argument("--quiet", action="store_true")
    return cli.add_common_args(ap)


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    cli.setup(args)
    from epd_jax.config import eval_overrides

    try:
        ks = [int(s) for s in args.ddim_steps.split(",") if s.strip()]
    except ValueError:
        print(
            f"sweep: --ddim-steps {args.ddim_steps!r}: expected a comma list of integers",
            file=sys.stderr,
        )
        return 2
    flags = {
        "num_samples": args.samples,
        "subset": args.subset,
        "batch_size": args.batch_size,
        "wosac_config": args.wosac_config,
        "seed": args.seed,
        "postprocess": False if args.no_postprocess else None,
    }
    try:
        summary = sweep(
            args.checkpoint,
            args.shards,
            ks,
            out=args.out,
            progress=not args.quiet,
            weights=args.weights,
            verify=not args.no_verify,
            **eval_overrides(flags, args.set),
        )
    except cli.known_errors() as e:
        return cli.fail("sweep", e, args)
    print(markdown(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
