"""Quality along training runs' checkpoints, and the updates one run needs to reach another's.

Every checkpoint of every ``--run NAME=WORKDIR`` (a training run folder with ``config.json`` and
``checkpoints/``; a NAME given several folders: one run's checkpoints in several places, checked to
share the config up to budget and bookkeeping, rows merged by step) is evaluated the same way (``epd_jax.quality.checkpoint_curve``): the validation
monitor over ``--val-shards`` and the realism metrics of ``--samples`` x ``--ddim-steps`` sampled
futures on ``--shards`` (``--subset``). Rows go to ``OUT/curve.jsonl`` as they are made (a rerun
resumes); then ``OUT/curve.{md,json,png}``: per-run tables, the updates each run needs to reach the
``--bar`` run's final (and best) realism and one-step minADE_1, and the curves.

  python -m experiments.tools.quality_curve --run original=DIR --run reference=DIR \
      --bar original --val-shards runs/ref/shards/val-spider --shards runs/ref/shards/val-spider \
      --subset experiments/reference/spider24.txt --out experiments/results/time_to_quality/curve \
      [--steps 250,500,1000] [--samples 32] [--ddim-steps 10] [--s-per-update original=1.3,...]
"""

from __future__ import annotations

import argparse
import pathlib
import sys

from epd_jax import cli, outputs, plots, quality
from epd_jax.config import EvalConfig


def _pairs(
    items, flag: str, cast=str, what: str = "VALUE", split: bool = True
) -> list[tuple[str, object]]:
    """``NAME=VALUE`` items (each a comma list with ``split``) -> (name, cast(value)) in order."""
    out = []
    for item in items:
        for part in item.split(",") if split else [item]:
            name, sep, value = part.partition("=")
            if not sep or not name or not value:
                raise quality.QualityError(f"{flag} {part!r}: expected NAME={what}")
            try:
                out.append((name, cast(value)))
            except ValueError as e:
                raise quality.QualityError(f"{flag} {part!r}: {e}") from e
    return out


def _eval_config(args) -> EvalConfig:
    try:
        return EvalConfig(
            num_samples=args.samples,
            ddim_steps=args.ddim_steps,
            wosac_config=args.wosac_config,
            subset=args.subset,
            baselines=(),
            batch_size=args.batch_size,
            plots=0,
        )
    except ValueError as e:  # EvalConfig's own checks, named there
        raise quality.QualityError(str(e)) from e


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m experiments.tools.quality_curve", description=__doc__.split("\n\n")[0]
    )
    p.add_argument(
        "--run",
        action="append",
        required=True,
        help="NAME=WORKDIR (repeat; one NAME may name several folders of one run, e.g. a "
        "bit-identical replay of its first updates with denser checkpoints: rows merged by step)",
    )
    p.add_argument("--bar", required=True, help="the run whose final quality is the bar")
    p.add_argument("--val-shards", required=True)
    p.add_argument("--shards", required=True, help="realism evaluation shards")
    p.add_argument("--subset", default="all")
    p.add_argument("--samples", type=int, default=32)
    p.add_argument("--ddim-steps", type=int, default=10)
    p.add_argument("--batch-size", type=int, default=4)
    p.add_argument("--wosac-config", default="2024")
    p.add_argument("--steps", default=None, help="comma list of checkpoint steps (default all)")
    p.add_argument("--s-per-update", action="append", default=[], help="NAME=SECONDS (repeat)")
    p.add_argument("--out", required=True, help="output prefix (folder/name)")
    cli.add_common_args(p)
    args = p.parse_args(argv)
    cli.setup(args)
    prog = "quality_curve"
    try:
        runs: dict[str, list[str]] = {}
        for name, wd in _pairs(args.run, "--run", what="WORKDIR", split=False):
            runs.setdefault(name, []).append(wd)
        for wds in runs.values():
            quality.check_same_run(wds)
        if args.bar not in runs:
            raise quality.QualityError(f"--bar {args.bar!r} is not one of the runs {sorted(runs)}")
        spu = dict(_pairs(args.s_per_update, "--s-per-update", float))
        try:
            steps = [int(s) for s in args.steps.split(",")] if args.steps else None
        except ValueError as e:
            raise quality.QualityError(f"--steps {args.steps!r}: a comma list of steps") from e
        ecfg = _eval_config(args)
        out = pathlib.Path(args.out)
        outputs.check_writable(out.parent)
        journal = out.with_name(out.name + ".jsonl")
        curves = {
            name: quality.merge_curves(
                [
                    quality.checkpoint_curve(
                        wd,
                        val_shards=args.val_shards,
                        eval_shards=args.shards,
                        ecfg=ecfg,
                        out=journal,
                        name=name,
                        steps=steps,
                    )
                    for wd in wds
                ]
            )
            for name, wds in runs.items()
        }
        ttq = quality.time_to_quality(curves, args.bar, spu)
    except cli.known_errors(quality.QualityError) as e:
        return cli.fail(prog, e, args)
    outputs.write_json(
        out.with_name(out.name + ".json"), {"curves": curves, "time_to_quality": ttq}
    )
    outputs.write_text(out.with_name(out.name + ".md"), quality.markdown(curves, ttq))
    plots.plot_quality_curves(curves, args.bar, out.with_name(out.name + ".png"))
    print(quality.markdown(curves, ttq))
    return 0


if __name__ == "__main__":
    sys.exit(main())
