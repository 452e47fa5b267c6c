"""Where a trained denoiser goes wrong: ``python -m experiments.diagnose --shards DIR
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

import jax
import jax.numpy as jnp
import numpy as np

T_GRID = (1, 10, 50, 100, 200, 400, 600, 800, 900, 950, 999, 1000)


def load(args):
    """(graphdef, (params, rest), Config, description) from a params checkpoint or a training run."""
    from experiments.eval import load_model
    from experiments.sample import config_from_json, load_weights

    if args.checkpoint:
        lm = load_model(args.checkpoint)
        return lm.graphdef, lm.params, lm.config, lm.path
    cfg = config_from_json(pathlib.Path(args.workdir) / "config.json")
    gd, weights, where = load_weights(argparse.Namespace(params=None, workdir=args.workdir), cfg,
                                      step=args.step, weights=args.weights)
    if args.weights == "ema" and "(EMA)" not in where:
        raise SystemExit(f"{args.workdir}: the run kept no EMA weights (train.ema_decay unset); "
                         f"pass --weights raw")
    return gd, weights, cfg, where


def per_t_table(gd, weights, cfg, batch, key, t_grid=T_GRID, draws: int = 1) -> list[dict]:
    """Loss and one-step x0 RMS error (m) at each t of ``t_grid``, means over ``draws`` noise draws
    (draw r uses ``fold_in(key, r)``; one jitted function, t traced)."""
    from epd_jax import diffusion, train

    sched = diffusion.make_schedule(cfg.diffusion)
    params, rest = weights
    fn = jax.jit(lambda b, t, k: train._batched_terms(gd, params, rest, b, k, sched, cfg, True,
                                                      t=t))
    dev = jax.device_put(batch)
    x0 = np.asarray(batch["x0"], np.float64)
    rows = []
    for t in t_grid:
        loss, err2 = [], []
        for r in range(draws):
            o = jax.device_get(fn(dev, jnp.int32(t), jax.random.fold_in(key, r)))
            mask = np.asarray(o["mask"]) > 0
            loss.append(float((o["sq"] * o["mask"]).sum()
                              / (cfg.model.x_dim * max(o["mask"].sum(), 1.0))))
            err = np.asarray(o["x0_hat"], np.float64) - x0
            err2.append(float((err[mask] ** 2).mean(-1).mean()))
        rows.append({"t": int(t), "loss": float(np.mean(loss)),
                     "x0_rms_err_m": float(np.sqrt(np.mean(err2)))})
    return rows


def ddim_table(gd, weights, cfg, batch, key, samples: int, steps: int) -> tuple[list[dict], dict]:
    """Per DDIM step: RMS of x_in and eps, RMS of the x0 estimate and its spread over samples."""
    from epd_jax import diffusion, sampler

    sched = diffusion.make_schedule(cfg.diffusion)
    out = jax.device_get(sampler.make_sample_fn(gd, cfg, samples, steps, trace=True)(
        weights, batch, key))
    tr = out["trace"]
    mask = np.asarray(batch["loss_mask"]).astype(bool)  # (B, A)
    ab = np.asarray(sched.alphas_cumprod, np.float64)

    def agents(a):  # (B, S, A, X) -> (N, S, X) over loss-masked agents
        return np.swapaxes(np.asarray(a, np.float64), 1, 2)[mask]

    rows = []
    for i in range(tr["t"].shape[1]):
        t = int(tr["t"][0, i])
        x, eps = agents(tr["x_in"][:, i]), agents(tr["eps"][:, i])
        z0 = (x - np.sqrt(1 - ab[t]) * eps) / np.sqrt(ab[t])
        rows.append({"t": t, "x_rms": float(np.sqrt((x ** 2).mean())),
                     "eps_rms": float(np.sqrt((eps ** 2).mean())),
                     "x0_rms": float(np.sqrt((z0 ** 2).mean())),
                     "x0_spread": float(z0.std(axis=1).mean())})
    final = agents(out["x0"])
    truth = np.asarray(batch["x0"], np.float64)[mask]
    return rows, {"final_x0_rms_m": float(np.sqrt((final ** 2).mean())),
                  "data_x0_rms_m": float(np.sqrt((truth ** 2).mean()))}


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--shards", required=True)
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", help="params checkpoint (save_params / export/step_<N>)")
    src.add_argument("--workdir", help="training run directory (train-state checkpoints)")
    p.add_argument("--step", type=int, default=None, help="checkpoint step (default: latest)")
    p.add_argument("--weights", choices=("raw", "ema"), default="ema",
                   help="with --workdir: the EMA or the raw weights")
    p.add_argument("--scenes", type=int, default=16)
    p.add_argument("--samples", type=int, default=8)
    p.add_argument("--ddim-steps", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default=None, help="also write the tables to this file")
    args = p.parse_args(argv)

    from epd_jax import data, train

    gd, weights, cfg, where = load(args)
    ds = data.ShardDataset(args.shards)
    recs = []
    for r in ds.records():
        recs.append(r)
        if len(recs) == args.scenes:
            break
    if not recs:
        raise SystemExit(f"{args.shards}: no scenes")
    batch = train.batch_from_records(recs, monitor=False)
    key = jax.random.key(args.seed)
    m = cfg.model
    print(f"{where}: prediction {m.prediction}, x0_scale {m.x0_scale:g} m, {len(recs)} scenes of "
          f"{args.shards}, {int(np.asarray(batch['loss_mask']).sum())} loss-masked agents")
    per_t = per_t_table(gd, weights, cfg, batch, key)
    print("\n| t | loss | one-step x0 RMS error (m) |\n|---|---|---|")
    for r in per_t:
        print(f"| {r['t']} | {r['loss']:.4f} | {r['x0_rms_err_m']:.3f} |")
    rows, final = ddim_table(gd, weights, cfg, batch, jax.random.fold_in(key, 1), args.samples,
                             args.ddim_steps)
    print(f"\nDDIM, {args.samples} samples x {args.ddim_steps} steps (diffusion units):\n"
          "| t | RMS x_t | RMS eps | RMS x0 estimate | x0 spread over samples |\n|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['t']} | {r['x_rms']:.3f} | {r['eps_rms']:.3f} | {r['x0_rms']:.3f} | "
              f"{r['x0_spread']:.3f} |")
    print(f"\nsampled x0 RMS {final['final_x0_rms_m']:.3f} m; data x0 RMS "
          f"{final['data_x0_rms_m']:.3f} m")
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(
            {"source": where, "config": dataclasses.asdict(m), "per_t": per_t, "ddim": rows,
             **final}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
