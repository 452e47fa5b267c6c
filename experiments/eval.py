"""Evaluation: shards -> samples -> post-processing -> WOSAC realism + displacement report.

    python -m experiments.eval --checkpoint PATH|none --shards DIR [--subset all|R20P|C500|FILE]
        [--samples S] [--ddim-steps K] [--wosac-config 2024|2025] [--no-postprocess]
        [--baselines cv,replay,noise] [--batch-size B] [--seed N] [--plots N] [--weights ema|raw]
        [--set eval.KEY=VALUE ...] [--out DIR]

The model (``--checkpoint``: an export, a training run directory or imported weights) is loaded
with ``epd_jax.checkpoint.load_model``: its WHOLE saved config drives the sampler (diffusion
schedule, eta, prediction, units) and its ``eval`` section gives the evaluation defaults; every
option above overrides one ``eval`` field explicitly and is reported. ``--checkpoint none`` scores
only the baselines. The driver is ``epd_jax.evaluate.evaluate`` (its docstring: scene selection,
one padding policy, one post-processing path, the baselines beside the model).

Outputs in ``--out``: ``per_scenario.jsonl`` (one line per scene and predictor), ``summary.json``
(mean, std, n per field and predictor), ``report.md`` (the paper's results-table layout) and PNG
figures of the first ``--plots`` scenes.
"""

from __future__ import annotations

import argparse
import sys
from typing import Sequence

from epd_jax import cli

# eval.* fields the flags below set (flag dest -> EvalConfig field).
FLAG_FIELDS = {
    "subset": "subset",
    "samples": "num_samples",
    "ddim_steps": "ddim_steps",
    "wosac_config": "wosac_config",
    "baselines": "baselines",
    "batch_size": "batch_size",
    "seed": "seed",
    "plots": "plots",
}


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m experiments.eval", description=__doc__.split("\n\n")[0]
    )
    ap.add_argument(
        "--checkpoint",
        required=True,
        help="export / run directory / imported weights, or 'none' (baselines only)",
    )
    ap.add_argument("--shards", required=True, help="shard directory (A2 or homogenized WOMD)")
    ap.add_argument("--subset", help="all | R20P | C500 | id-list file")
    ap.add_argument("--samples", type=int)
    ap.add_argument("--ddim-steps", type=int)
    ap.add_argument("--wosac-config", choices=("2024", "2025"))
    ap.add_argument("--no-postprocess", action="store_true")
    ap.add_argument("--baselines", help="comma list of cv, replay, noise ('' for none)")
    ap.add_argument("--batch-size", type=int)
    ap.add_argument("--seed", type=int)
    ap.add_argument("--plots", type=int, help="scenes to draw")
    ap.add_argument(
        "--weights",
        default="ema",
        choices=("ema", "raw"),
        help="from a training run: EMA (when kept) or raw weights",
    )
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="eval.KEY=VALUE",
        help="any EvalConfig field (repeatable)",
    )
    ap.add_argument("--out", default="eval_out")
    ap.add_argument(
        "--no-verify", action="store_true", help="read shards without checking their sha256"
    )
    ap.add_argument(
        "--no-progress",
        "--quiet",
        dest="no_progress",
        action="store_true",
        help="no progress lines (--quiet, as in sweep and ablate)",
    )
    cli.add_guidance_args(ap)
    return cli.add_common_args(ap)


def evaluate(
    shards,
    checkpoint=None,
    *,
    out=None,
    progress: bool = True,
    weights: str = "ema",
    verify: bool = True,
    guidance=None,
    **eval_fields,
) -> dict:
    """``epd_jax.evaluate.evaluate`` with the model at ``checkpoint`` (None/"none": baselines only),
    its saved eval settings overridden by ``eval_fields`` (EvalConfig fields; ``samples`` and
    ``config`` are accepted for ``num_samples`` and ``wosac_config``); writes report.md and plots.
    ``guidance`` (a ``guidance.GuidanceSpec``): the guided sampler scored beside the unguided one
    (predictor ``model_guided``)."""
    import pathlib

    from epd_jax import checkpoint as ckpt_lib
    from epd_jax import evaluate as ev_lib
    from epd_jax import outputs, plots
    from epd_jax.config import Config, replace

    aliases = {"samples": "num_samples", "config": "wosac_config"}
    fields = {aliases.get(k, k): v for k, v in eval_fields.items()}
    model = None
    if checkpoint is not None and str(checkpoint).lower() != "none":
        model = ckpt_lib.load_model(checkpoint, weights=weights)
    base = model.config if model is not None else Config()
    ecfg = replace(base, **{f"eval.{k}": v for k, v in fields.items()}).eval
    summary = ev_lib.evaluate(
        shards,
        model,
        ecfg,
        out=out,
        progress=progress,
        plot=plots.plot_predictions,
        verify=verify,
        guidance=guidance,
    )
    if out is not None:
        outputs.write_text(pathlib.Path(out) / "report.md", ev_lib.markdown(summary))
    return summary


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    cli.setup(args)
    from epd_jax import evaluate as ev_lib
    from epd_jax.config import eval_overrides, overrides_line

    flags = {field: getattr(args, dest) for dest, field in FLAG_FIELDS.items()}
    flags["postprocess"] = False if args.no_postprocess else None
    try:
        spec = cli.guidance_from_args(args)
        over = eval_overrides(flags, args.set)
        if line := overrides_line("eval", over):
            print(line, file=sys.stderr)
        summary = evaluate(
            args.shards,
            args.checkpoint,
            out=args.out,
            progress=not args.no_progress,
            weights=args.weights,
            verify=not args.no_verify,
            guidance=spec,
            **over,
        )
    except cli.known_errors() as e:
        return cli.fail("eval", e, args)
    print(ev_lib.markdown(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
