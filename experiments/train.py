"""Train EP-Diffuser on prepared shards.

    python -m experiments.train --shards DIR --workdir DIR [--config base|S|smoke] [--dry-run]
        [--resume] [--init-from WEIGHTS] [--max-steps N] [--val-shards DIR] [--set key=value ...]

The loop is ``epd_jax.loop.train_and_evaluate`` (its docstring: resume order, outputs). ``--dry-run``
prints the resolved config and the parameter count and exits (no shards or workdir needed).

Where the settings come from, without ``--config``: ``--resume`` continues with the run's own
``config.json``, ``--init-from`` starts from the config saved with those weights, otherwise the
``base`` config; ``--set`` / ``--max-steps`` override on top, and the command says so. A resume
under different settings is refused (naming the fields) except for the budget and the logging,
evaluation and checkpoint intervals.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

from epd_jax import cli


def build_parser() -> argparse.ArgumentParser:
    from experiments.configs.base import NAMES

    p = argparse.ArgumentParser(
        prog="python -m experiments.train", description=__doc__.split("\n\n")[0]
    )
    p.add_argument("--shards", help="training shard directory")
    p.add_argument("--workdir", help="run directory (checkpoints, metrics, export)")
    p.add_argument(
        "--config",
        default=None,
        choices=NAMES,
        help="named model/run config (default: the run's own on --resume, the weights' own with "
        "--init-from, else base)",
    )
    p.add_argument("--dry-run", action="store_true", help="print the resolved config and exit")
    p.add_argument("--resume", action="store_true", help="continue from the workdir's checkpoint")
    p.add_argument("--init-from", default=None, help="weights to start from (export or run dir)")
    p.add_argument("--max-steps", type=int, default=None, help="stop after this many total steps")
    p.add_argument("--val-shards", default=None, help="validation shard directory")
    p.add_argument("--val-batches", type=int, default=None, help="limit validation batches")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="config override, e.g. --set train.lr=1e-3 (repeatable)",
    )
    p.add_argument(
        "--micro-batch",
        type=int,
        default=None,
        help="scenes per gradient chunk (lax.scan accumulation; bounds memory)",
    )
    p.add_argument(
        "--no-verify", action="store_true", help="read shards without checking their sha256"
    )
    p.add_argument(
        "--no-progress", action="store_true", help="a log line every train.log_every steps"
    )
    return cli.add_common_args(p)


def parse_args(argv=None) -> argparse.Namespace:
    p = build_parser()
    args = p.parse_args(argv)
    if not args.dry_run and (args.shards is None or args.workdir is None):
        p.error("--shards and --workdir are required (except with --dry-run)")
    return args


def build_config(args):
    """(Config, where its settings came from): the saved one or the named one, then overrides."""
    from epd_jax import checkpoint
    from epd_jax.config import parse_overrides, replace
    from experiments.configs.base import get_config

    over = parse_overrides(args.set)
    if args.max_steps is not None:
        over["train.max_steps"] = args.max_steps
    run_cfg = pathlib.Path(args.workdir) / "config.json" if args.workdir else None
    if args.config is None and args.resume and run_cfg is not None and run_cfg.is_file():
        from epd_jax import loop

        return replace(loop.read_run_config(args.workdir), **over), str(run_cfg)
    if args.config is None and args.init_from is not None:
        src = checkpoint.saved_config(args.init_from)
        return replace(src, **over), f"the weights at {args.init_from}"
    name = args.config or "base"
    return get_config(name, **over), f"config {name!r}"


def main(argv=None) -> int:
    args = parse_args(argv)
    cli.setup(args)
    from epd_jax import loop

    try:
        cfg, source = build_config(args)
        over = [*args.set, *([f"train.max_steps={args.max_steps}"] if args.max_steps else [])]
        print(
            f"train: settings from {source}" + (f"; overrides: {', '.join(over)}" if over else ""),
            file=sys.stderr,
        )
        if args.dry_run:
            from flax import nnx

            from epd_jax import model as model_lib

            n = model_lib.count_params(
                nnx.eval_shape(lambda: model_lib.EPDiffuser(cfg.model, nnx.Rngs(0)))
            )
            print(json.dumps(cfg.to_dict(), indent=2))
            print(f"parameters: {n}")
            return 0
        loop.train_and_evaluate(
            cfg,
            args.shards,
            args.val_shards,
            args.workdir,
            resume=args.resume,
            init_from=args.init_from,
            micro_batch=args.micro_batch,
            val_batches=args.val_batches,
            progress=not args.no_progress,
            verify=not args.no_verify,
        )
    except cli.known_errors() as e:
        return cli.fail("train", e, args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
