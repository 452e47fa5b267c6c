"""Train EP-Diffuser on prepared shards.

    python -m experiments.train --shards DIR --workdir DIR [--config base|S|smoke] [--dry-run]
        [--resume] [--init-from WEIGHTS] [--max-steps N] [--val-shards DIR] [--set key=value ...]

The loop is ``epd_jax.loop.train_and_evaluate`` (its docstring: resume order, outputs). ``--dry-run``
prints the resolved config and the parameter count and exits (no shards or workdir needed).
"""

from __future__ import annotations

import argparse
import json
import sys


def parse_args(argv=None):
    from experiments.configs.base import NAMES

    p = argparse.ArgumentParser(
        prog="python -m experiments.train", description=__doc__.split("\n\n")[0]
    )
    p.add_argument("--shards", help="training shard directory")
    p.add_argument("--workdir", help="run directory (checkpoints, metrics, export)")
    p.add_argument("--config", default="base", choices=NAMES, help="named model/run config")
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
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = p.parse_args(argv)
    if not args.dry_run and (args.shards is None or args.workdir is None):
        p.error("--shards and --workdir are required (except with --dry-run)")
    return args


def build_config(args):
    from epd_jax.config import parse_overrides, replace
    from experiments.configs.base import get_config

    cfg = get_config(args.config, **parse_overrides(args.set))
    if args.max_steps is not None:
        cfg = replace(cfg, **{"train.max_steps": args.max_steps})
    return cfg


def main(argv=None) -> int:
    args = parse_args(argv)
    from epd_jax import data, loop
    from epd_jax.config import ConfigError

    try:
        cfg = build_config(args)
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
    except (
        ConfigError,
        loop.TrainError,
        data.ManifestMismatchError,
        data.ShardFormatError,
        FileNotFoundError,
        ValueError,
    ) as e:
        print(f"train: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
