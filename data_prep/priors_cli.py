"""``python -m data_prep priors``: its parser, importable without JAX (the estimation itself is
``data_prep.priors_estimate``, imported when the command runs)."""

from __future__ import annotations

import argparse
import pathlib
import sys

# Optimiser defaults of ``priors_estimate.FitSettings`` (kept here so --help needs no JAX).
# Time: 600 steps x 8 files (4 families x 5 s / 6 s, every degree 1-8 fitted at once) is the bulk
# of a run; README "Preparing data" gives measured times and --steps for a quicker estimate.
DEFAULT_STEPS = 600
DEFAULT_BATCH_SIZE = 1024


def add_cli(subparsers) -> None:
    """Register ``python -m data_prep priors``."""
    p = subparsers.add_parser(
        "priors",
        help="estimate trajectory priors (reference-notes §2.3) from a "
        "dataset's own tracks by empirical Bayes",
    )
    p.add_argument("--raw", required=True, type=pathlib.Path, help="folder of A2-format scenarios")
    p.add_argument("--out", required=True, type=pathlib.Path, help="output priors/<dataset> folder")
    p.add_argument("--dataset-name", default="", help="recorded in the JSON files")
    p.add_argument("--max-scenarios", type=int, default=None)
    p.add_argument("--horizons", type=int, nargs="+", default=[5, 6])
    p.add_argument("--degrees", type=int, nargs="+", default=list(range(1, 9)))
    p.add_argument("--steps", type=int, default=DEFAULT_STEPS)
    p.add_argument("--batch-size", type=int, default=DEFAULT_BATCH_SIZE)
    p.add_argument("--stride", type=int, default=10, help="window start stride in steps")
    p.add_argument("--strict", action="store_true", help="stop at the first unreadable scenario")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=_run_cli)


def _run_cli(args: argparse.Namespace) -> int:
    from data_prep.priors_estimate import FitSettings, estimate_dataset
    from data_prep.raw import RawDataError

    settings = FitSettings(steps=args.steps, batch_size=args.batch_size)
    if sorted(args.degrees) != list(range(1, len(args.degrees) + 1)):
        print(f"error: --degrees must be 1..D without gaps, got {args.degrees}", file=sys.stderr)
        return 2
    try:
        estimate_dataset(
            args.raw,
            args.out,
            args.dataset_name,
            args.max_scenarios,
            args.horizons,
            args.degrees,
            settings,
            args.stride,
            progress=not args.no_progress,
            strict=args.strict,
        )
    except RawDataError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0
