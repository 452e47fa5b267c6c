"""Diagnostics of a trained denoiser (``experiments.tools.diagnose``, the overfit check): the loss
and the one-step x0 error per diffusion step t, and what the DDIM sampler does step by step."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from epd_jax import diffusion, features, sampler, train

T_GRID = (1, 10, 50, 100, 200, 400, 600, 800, 900, 950, 999, 1000)


def per_t_table(gd, weights, cfg, fields, key, t_grid=T_GRID, draws: int = 1) -> list[dict]:
    """Loss and one-step x0 RMS error (m) at each t of ``t_grid``, means over ``draws`` noise draws
    (draw r uses ``fold_in(key, r)``; one jitted function, t traced). ``fields``: the batch's
    ``features.stack_fields``."""
    batch = features.host_inputs(fields, cfg.model)
    sched = diffusion.make_schedule(cfg.diffusion)
    params, rest = weights
    fn = jax.jit(lambda b, t, k: train.batched_terms(gd, params, rest, b, k, sched, cfg, True, t=t))
    dev = jax.device_put(batch)
    x0 = np.asarray(batch["x0"], np.float64)
    rows = []
    for t in t_grid:
        loss, err2 = [], []
        for r in range(draws):
            o = jax.device_get(fn(dev, jnp.int32(t), jax.random.fold_in(key, r)))
            mask = np.asarray(o["mask"]) > 0
            loss.append(
                float((o["sq"] * o["mask"]).sum() / (cfg.model.x_dim * max(o["mask"].sum(), 1.0)))
            )
            err = np.asarray(o["x0_hat"], np.float64) - x0
            err2.append(float((err[mask] ** 2).mean(-1).mean()))
        rows.append(
            {
                "t": int(t),
                "loss": float(np.mean(loss)),
                "x0_rms_err_m": float(np.sqrt(np.mean(err2))),
            }
        )
    return rows


def ddim_table(gd, weights, cfg, fields, key, samples: int, steps: int) -> tuple[list[dict], dict]:
    """Per DDIM step: RMS of x_in and eps, RMS of the x0 estimate and its spread over samples.
    ``fields``: the batch's ``features.stack_fields`` (with frames)."""
    sched = diffusion.make_schedule(cfg.diffusion)
    batch = features.host_inputs(fields, cfg.model)
    out = jax.device_get(
        sampler.make_sample_fn(gd, cfg, samples, steps, trace=True)(weights, fields, key)
    )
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
        rows.append(
            {
                "t": t,
                "x_rms": float(np.sqrt((x**2).mean())),
                "eps_rms": float(np.sqrt((eps**2).mean())),
                "x0_rms": float(np.sqrt((z0**2).mean())),
                "x0_spread": float(z0.std(axis=1).mean()),
            }
        )
    final = agents(out["x0"])
    truth = np.asarray(batch["x0"], np.float64)[mask]
    return rows, {
        "final_x0_rms_m": float(np.sqrt((final**2).mean())),
        "data_x0_rms_m": float(np.sqrt((truth**2).mean())),
    }
