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

Guidance weight sweep (``--guide-weights 0,0.1,1,10 --guide collision,offroad`` and the other
guidance flags; one K, the first of ``--ddim-steps`` or the model's): every weight is given to every
named cost, times the cost's factor where ``--guide`` gives one (``collision=1,offroad=10``), and
run through ONE compiled guided sampler (weights are traced), weight 0 being the unguided sampler
exactly. Outputs: ``guide_sweep.json``, ``guide_sweep.md`` (collision rate,
off-road rate, realism meta metric and its parts, minADE, sampling time per weight) and
``guide_sweep.png`` (those against the weight).
"""

from __future__ import annotations

import argparse
import math
import pathlib
import sys
from typing import Any, Mapping, Sequence

from epd_jax import cli

DEFAULT_KS = "1,2,5,10,20,50,100"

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


def guide_sweep(
    checkpoint,
    shards,
    spec,
    guide_weights: Sequence[float],
    *,
    ddim_steps: int | None = None,
    out=None,
    progress: bool = True,
    weights: str = "ema",
    verify: bool = True,
    **eval_fields,
) -> dict:
    """The guidance weight sweep (module docstring): ``spec`` a ``guidance.GuidanceSpec`` whose
    costs get each weight of ``guide_weights`` in turn, times their factor (``spec.weights``: 1 for
    a cost named without one; ``collision=1,offroad=10`` at weight 0.1 guides collision at 0.1 and
    off-road at 1). Returns {"run", "results"}, one ``timed_pass`` dict per weight (with
    ``weight`` and ``cost_weights``)."""
    from epd_jax import checkpoint as ckpt_lib
    from epd_jax import evaluate as ev_lib
    from epd_jax import outputs
    from epd_jax.config import replace

    if out is not None:
        outputs.check_writable(out)
    if spec is None or not spec.config.costs:
        raise ev_lib.EvalError("--guide-weights needs --guide NAME[,NAME...] (or --goal)")
    model = ckpt_lib.load_model(checkpoint, weights=weights)
    fields = dict(eval_fields)
    if ddim_steps is not None:
        fields["ddim_steps"] = ddim_steps
    ecfg = replace(model.config, **{f"eval.{k}": v for k, v in fields.items()}).eval
    scenes = ev_lib.SceneSet(shards, ecfg, model.config.model, verify=verify)
    msampler = ev_lib.ModelSampler.for_eval(
        model, ecfg, scenes.batch_size, scenes.records, guidance=spec
    )
    results = []
    factors = {c: float(spec.weights.get(c, 1.0)) for c in spec.config.costs}
    for w in guide_weights:
        cost_weights = {c: float(w) * f for c, f in factors.items()}
        msampler.set_weights(cost_weights)
        res = ev_lib.timed_pass(model, scenes, ecfg, msampler=msampler)
        res["weight"] = float(w)
        res["cost_weights"] = cost_weights
        results.append(res)
        if progress:
            p = res["predictors"][ev_lib.MODEL]
            print(
                f"weight {w:g}: realism meta {p['realism_meta_metric']['mean']:.4f}, collision "
                f"{p['simulated_collision_rate']['mean']:.4f}, off-road "
                f"{p['simulated_offroad_rate']['mean']:.4f}, "
                f"{1e3 * res['sample_s_per_scene']:.1f} ms/scene",
                file=sys.stderr,
            )
    summary = {
        "run": {
            "checkpoint": model.source,
            "shards": str(shards),
            "subset": ecfg.subset,
            "samples": ecfg.num_samples,
            "ddim_steps": ecfg.ddim_steps,
            "batch_size": scenes.batch_size,
            "config": ecfg.wosac_config,
            "seed": ecfg.seed,
            "representation": model.config.model.representation,
            "num_scenes": len(scenes.records),
            "guidance": ev_lib.guidance_summary(spec),
        },
        "results": results,
    }
    if out is not None:
        out = pathlib.Path(out)
        slim = {
            "run": summary["run"],
            "results": [{k: v for k, v in r.items() if k != "rows"} for r in results],
        }
        outputs.write_json(out / "guide_sweep.json", slim)
        outputs.write_text(out / "guide_sweep.md", guide_markdown(summary))
        guide_plot(summary, out / "guide_sweep.png")
    return summary


GUIDE_TABLE = (
    ("simulated_collision_rate", "Collision rate", 4),
    ("simulated_offroad_rate", "Off-road rate", 4),
    ("vehicle_collision_rate", "Vehicle collision rate", 4),
    ("vehicle_offroad_rate", "Vehicle off-road rate", 4),
    ("realism_meta_metric", "Realism meta", 4),
    ("kinematic_metrics", "Kinematic", 4),
    ("interactive_metrics", "Interactive", 4),
    ("map_based_metrics", "Map", 4),
    ("min_ade", "minADE (m)", 3),
)


def _factors(g: Mapping[str, Any]) -> str:
    """'collision, offroad (each at the row's weight)' or 'collision x 1, offroad x 10 (the row's
    weight times the factor)'."""
    f = {c: g.get("weights", {}).get(c, 1.0) for c in g["costs"]}
    if all(v == 1.0 for v in f.values()):
        return f"{', '.join(g['costs'])} (each at the row's weight)"
    return ", ".join(f"{c} x {v:g}" for c, v in f.items()) + " (the row's weight times the factor)"


def guide_markdown(summary: Mapping[str, Any]) -> str:
    run, g = summary["run"], summary["run"]["guidance"]
    lines = [
        "# Guidance weight sweep",
        "",
        f"Checkpoint `{run['checkpoint']}` ({run['representation']}), shards `{run['shards']}`, "
        f"subset `{run['subset']}` ({run['num_scenes']} scenes), {run['samples']} samples x "
        f"{run['ddim_steps']} DDIM steps, batch {run['batch_size']}, WOSAC config "
        f"{run['config']}. Costs {_factors(g)}, mode "
        f"{g['mode']}, last steps {g['last_steps'] or 'all'}, {g['inner_steps']} inner step(s), "
        f"clip {g['max_step']} m. Weight 0 is the unguided sampler.",
        "",
        "| Weight | " + " | ".join(h for _, h, _ in GUIDE_TABLE) + " | Sampling (ms/scene) |",
        "|---" * (len(GUIDE_TABLE) + 2) + "|",
    ]
    for r in summary["results"]:
        cells = [f"{_mean(r, f):.{d}f}" for f, _, d in GUIDE_TABLE]
        lines.append(
            f"| {r['weight']:g} | "
            + " | ".join(cells)
            + f" | {1e3 * r['sample_s_per_scene']:.1f} |"
        )
    lines += [
        "",
        "Collision / off-road rate: the WOSAC features' fraction of sampled evaluated agents that "
        "collide / leave the road at some step (mean over scenes); vehicle rates: the same over "
        "the evaluated vehicles (WOMD type vehicle: cars, buses), the agents the off-road cost "
        "guides by default.",
        "",
    ]
    return "\n".join(lines)


def guide_plot(summary: Mapping[str, Any], path: pathlib.Path | None = None):
    """Collision and off-road rate, realism meta metric and minADE against the guidance weight
    (symlog x: weight 0 = unguided is on the axis)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    res = summary["results"]
    w = [r["weight"] for r in res]
    panels = (
        ("simulated_collision_rate", "collision rate"),
        ("vehicle_offroad_rate", "vehicle off-road rate"),
        ("realism_meta_metric", "realism meta metric"),
        ("min_ade", "minADE (m)"),
    )
    fig, axes = plt.subplots(1, 4, figsize=(15, 3.6))
    positive = [x for x in w if x > 0]
    lin = min(positive) if positive else 1.0
    for ax, (field, label) in zip(axes, panels):
        ys = [_mean(r, field) for r in res]
        ax.plot(w, ys, "o-", color="tab:blue", label="guided")
        if 0.0 in w:
            ax.axhline(ys[w.index(0.0)], color="0.5", ls="--", lw=1, label="unguided (weight 0)")
        ax.set_xscale("symlog", linthresh=lin)
        ax.set_xticks(w)
        ax.set_xticklabels([f"{x:g}" for x in w])
        ax.set_xlabel("guidance weight")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="best", fontsize=8)
    g = summary["run"]["guidance"]
    fig.suptitle(
        f"Guidance {'+'.join(g['costs'])} ({g['mode']} mode), {summary['run']['num_scenes']} "
        f"scenes, {summary['run']['samples']} samples x {summary['run']['ddim_steps']} steps"
    )
    fig.tight_layout()
    if path is not None:
        from epd_jax import outputs

        outputs.write_with(pathlib.Path(path), lambda p: fig.savefig(p, dpi=110, format="png"))
        plt.close(fig)
    return fig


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
        "--ddim-steps",
        default=None,
        help="comma list of K (divisors of 1000; default 1,2,5,10,20,50,100); with "
        "--guide-weights one K (default: the model's eval.ddim_steps)",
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
    cli.add_guidance_args(ap, sweep=True)
    return cli.add_common_args(ap)


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    cli.setup(args)
    from epd_jax.config import eval_overrides

    try:
        ks = [int(s) for s in (args.ddim_steps or DEFAULT_KS).split(",") if s.strip()]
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
        if args.guide_weights is not None:
            gw = [cli._number(x, "--guide-weights") for x in args.guide_weights.split(",") if x]
            spec = cli.guidance_from_args(args)
            summary = guide_sweep(
                args.checkpoint,
                args.shards,
                spec,
                gw,
                ddim_steps=ks[0] if args.ddim_steps else None,
                out=args.out,
                progress=not args.quiet,
                weights=args.weights,
                verify=not args.no_verify,
                **eval_overrides(flags, args.set),
            )
            print(guide_markdown(summary))
            return 0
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
