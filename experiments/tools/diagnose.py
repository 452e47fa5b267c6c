"""Where a trained denoiser goes wrong: ``python -m experiments.tools.diagnose --shards DIR
(--checkpoint PARAMS | --workdir RUN [--step N] [--weights raw|ema]) [--scenes 16] [--samples 8]
[--ddim-steps 10]``.

Prints two tables for the first ``--scenes`` scenes of a shard split:

1. per diffusion step t (all agents at the same t, dropout off): the training loss (the cumulative
   MSE of the network output, eps or v) and the RMS error in metres of the one-step x0 estimate
   against the fitted future, over the loss-masked agents;
2. per DDIM step of the sampler: the RMS of x_t and of the implied eps, the RMS of the x0 estimate
   (diffusion units) and its spread over samples.

A well-trained model's one-step error falls towards the prior spread at large t; an eps head that is
not yet exact near t = T shows errors of tens of metres there, and its DDIM x0 estimates stay at the
size the first step gave them (BENCHMARKS, "Why the short runs were dispersed").
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import sys
from typing import Sequence

import numpy as np

from epd_jax import cli


def load(args):
    """(graphdef, (params, rest), Config, description) of ``--checkpoint`` or ``--workdir``
    (``epd_jax.checkpoint.load_model``: EMA weights when the run kept them, else the raw ones, and
    the description says which)."""
    from epd_jax.checkpoint import load_model

    lm = load_model(args.checkpoint or args.workdir, weights=args.weights, step=args.step)
    return lm.graphdef, lm.variables, lm.config, lm.source


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m experiments.tools.diagnose", description=__doc__.split("\n\n")[0]
    )
    p.add_argument("--shards", required=True)
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", help="params checkpoint (save_params / export/step_<N>)")
    src.add_argument("--workdir", help="training run directory (train-state checkpoints)")
    p.add_argument("--step", type=int, default=None, help="checkpoint step (default: latest)")
    p.add_argument(
        "--weights",
        choices=("raw", "ema"),
        default="ema",
        help="with --workdir: the EMA weights (when the run kept them) or the raw ones",
    )
    p.add_argument("--scenes", type=int, default=16)
    p.add_argument("--samples", type=int, default=8)
    p.add_argument("--ddim-steps", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default=None, help="also write the tables to this file")
    return cli.add_common_args(p)


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    cli.setup(args)
    import jax

    from epd_jax import data, features
    from epd_jax.diagnostics import ddim_table, per_t_table
    from epd_jax.evaluate import check_shards_for_model

    try:
        gd, weights, cfg, where = load(args)
        ds = data.ShardDataset(args.shards)
        check_shards_for_model(ds, cfg.model)
    except cli.known_errors() as e:
        return cli.fail("diagnose", e, args)
    recs = []
    for r in ds.records():
        recs.append(r)
        if len(recs) == args.scenes:
            break
    if not recs:
        raise SystemExit(f"{args.shards}: no scenes")
    batch = features.stack_fields(recs)
    key = jax.random.key(args.seed)
    m = cfg.model
    print(
        f"{where}: prediction {m.prediction}, x0_scale {m.x0_scale:g} m, {len(recs)} scenes of "
        f"{args.shards}, {int(np.asarray(features.host_inputs(batch, cfg.model)['loss_mask']).sum())} loss-masked agents"
    )
    per_t = per_t_table(gd, weights, cfg, batch, key)
    print("\n| t | loss | one-step x0 RMS error (m) |\n|---|---|---|")
    for r in per_t:
        print(f"| {r['t']} | {r['loss']:.4f} | {r['x0_rms_err_m']:.3f} |")
    rows, final = ddim_table(
        gd, weights, cfg, batch, jax.random.fold_in(key, 1), args.samples, args.ddim_steps
    )
    print(
        f"\nDDIM, {args.samples} samples x {args.ddim_steps} steps (diffusion units):\n"
        "| t | RMS x_t | RMS eps | RMS x0 estimate | x0 spread over samples |\n|---|---|---|---|---|"
    )
    for r in rows:
        print(
            f"| {r['t']} | {r['x_rms']:.3f} | {r['eps_rms']:.3f} | {r['x0_rms']:.3f} | "
            f"{r['x0_spread']:.3f} |"
        )
    print(
        f"\nsampled x0 RMS {final['final_x0_rms_m']:.3f} m; data x0 RMS "
        f"{final['data_x0_rms_m']:.3f} m"
    )
    if args.json:
        pathlib.Path(args.json).write_text(
            json.dumps(
                {
                    "source": where,
                    "config": dataclasses.asdict(m),
                    "per_t": per_t,
                    "ddim": rows,
                    **final,
                },
                indent=2,
            )
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
