"""Can a small model memorise two scenes? ``python -m experiments.tools.overfit [--steps 1000]
[--set KEY=VALUE ...] [--variant KEY=VALUE,KEY=VALUE ...]``.

The setting of ``tests/test_train.py::test_overfits_two_scenes`` (the two parity scenes of
``../shared/data/parity``, width 64, 2 heads, 4 bands, 1 denoiser layer, no dropout, 64 (t, eps)
draws per agent per step sharing one encoder pass, AdamW lr 5e-3 with b2 0.99, cosine over the
steps), once per ``--variant`` (each a comma-separated list of dotted overrides, applied on top
of ``--set``; none: the test's setting). For each it prints the mean training loss of the first 10 and
the last 100 steps, then the loss of the final weights at fixed t on a grid of 27 steps over [1, 999]
(32 noise draws each, dropout off): their mean is the uniform-t loss, and for ``model.prediction=v``
also its eps-equivalent (eps_hat - eps = sqrt(abar_t) (v_hat - v), so that loss is abar_t times the
v loss at each t), comparable with the 3.5 of predicting zero noise.
"""

from __future__ import annotations

import argparse
import sys
import time
from typing import Sequence

import jax
import numpy as np

TEST_SETTING = {
    "model.hidden": 64,
    "model.num_heads": 2,
    "model.num_freq_bands": 4,
    "model.num_denoiser_layers": 1,
    "model.dropout": 0.0,
    "train.lr": 5e-3,
    "train.b2": 0.99,
    "train.noise_draws": 64,
    "train.warmup_epochs": 0,
    "train.steps_per_epoch": 1,
}
T_GRID = tuple(range(1, 1000, 37))
# Noise draws per fixed t: 10 loss agents per draw, so 32 draws keep the per-t means within a few %.
DRAWS = 32


def two_scenes():
    """The parity scenes S2 and S1 (truncated to 7 agents / 20 map elements) as one batch of record
    fields (``features.stack_fields``: what the compiled train step takes)."""
    from epd_jax import features
    from epd_jax.parity import parity_record

    return features.stack_fields([parity_record("S2"), parity_record("S1", 7, 20)], frames=False)


def run(overrides: dict, steps: int, batch, seed: int = 0) -> dict:
    """Trains from init seed ``seed`` (``nnx.Rngs(seed)``, step keys from ``key(seed + 1)``; 0 is
    the test's) and evaluates the final weights (see the module docstring)."""
    from flax import nnx

    from epd_jax import diffusion, train
    from epd_jax import model as model_lib
    from epd_jax.config import Config, replace
    from epd_jax.diagnostics import per_t_table

    cfg = replace(Config(), **{**TEST_SETTING, "train.epochs": steps, **overrides})
    tx = train.make_optimizer(cfg.train, cfg.train.steps_per_epoch)
    gd = train.split_model(model_lib.EPDiffuser(cfg.model, nnx.Rngs(seed)))[0]
    step = train.make_train_step(gd, tx, cfg)
    state = train.init_state(model_lib.EPDiffuser(cfg.model, nnx.Rngs(seed)), tx, cfg)
    dev = jax.device_put(batch)
    key = jax.random.key(seed + 1)
    t0 = time.perf_counter()
    losses = []
    for _ in range(steps):
        state, m = step(state, dev, key)
        losses.append(m["loss"])
    losses = np.asarray(jax.device_get(losses))
    seconds = time.perf_counter() - t0

    rows = per_t_table(
        gd, (state.params, state.rest), cfg, batch, jax.random.key(100), T_GRID, draws=DRAWS
    )
    per_t = [r["loss"] for r in rows]
    ab = np.asarray(diffusion.make_schedule(cfg.diffusion).alphas_cumprod, np.float64)
    weight = ab[list(T_GRID)] if cfg.model.prediction == "v" else np.ones(len(T_GRID))
    eps_equiv = [w * v for w, v in zip(weight, per_t)]
    return {
        "first10": float(losses[:10].mean()),
        "last100": float(losses[-100:].mean()),
        "uniform_t": float(np.mean(per_t)),
        "uniform_t_eps": float(np.mean(eps_equiv)),
        "per_t_eps": dict(zip(T_GRID, eps_equiv)),
        "seconds": seconds,
    }


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m experiments.tools.overfit", description=__doc__.split("\n\n")[0]
    )
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--variant", action="append", default=[], metavar="K=V,K=V")
    p.add_argument(
        "--seed",
        type=int,
        action="append",
        default=[],
        help="init seed (repeatable; default 0, the test's): one row per seed and variant",
    )
    return p


def main(argv: Sequence[str] | None = None) -> int:
    from epd_jax.config import parse_overrides as _overrides

    args = build_parser().parse_args(argv)
    base = _overrides(args.set)
    variants = args.variant or [""]
    try:
        batch = two_scenes()
    except FileNotFoundError as e:
        print(f"overfit: {e}", file=sys.stderr)
        return 2
    seeds = args.seed or [0]
    print(
        "| variant | seed | first 10 | last 100 | uniform-t loss | eps-equivalent | "
        + " | ".join(f"t={t}" for t in T_GRID[::3])
        + " | s |"
    )
    print("|---" * (7 + len(T_GRID[::3])) + "|")
    for v in variants:
        over = {**base, **_overrides([x for x in v.split(",") if x])}
        for seed in seeds:
            r = run(over, args.steps, batch, seed)
            cells = " | ".join(f"{r['per_t_eps'][t]:.2f}" for t in T_GRID[::3])
            print(
                f"| {v or 'test setting'} | {seed} | {r['first10']:.3f} | {r['last100']:.3f} | "
                f"{r['uniform_t']:.3f} | {r['uniform_t_eps']:.3f} | {cells} | "
                f"{r['seconds']:.0f} |",
                flush=True,
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
