"""experiments.tools.diagnose against closed forms: a denoiser whose output layer is zeroed predicts
eps_hat = 0, so its one-step x0 estimate is x_t / sqrt(abar_t) (RMS error s sqrt((1 - abar) / abar)
metres for s metres per unit) and its loss is E|cumsum eps|^2 / X = 3.5; DDIM with eps_hat = 0
scales x_t by sqrt(abar_prev / abar_t) per step, so the x0 estimate stays x_T / sqrt(abar_T)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from conftest import shared_path
from flax import nnx


def _zero_output_model(scale):
    from epd_jax import model as model_lib
    from epd_jax import train
    from epd_jax.config import Config, replace
    from experiments.tools.overfit import TEST_SETTING

    over = {k: v for k, v in TEST_SETTING.items() if k.startswith("model.")}
    cfg = replace(Config(), **{**over, "model.x0_scale": scale})
    m = model_lib.EPDiffuser(cfg.model, nnx.Rngs(0))
    lin = m.denoiser.output_layer.lin2
    lin.kernel[...] = jnp.zeros_like(lin.kernel[...])
    lin.bias[...] = jnp.zeros_like(lin.bias[...])
    gd, params, rest = train.split_model(m)
    return gd, (params, rest), cfg


def test_per_t_table_closed_form():
    from epd_jax import diffusion
    from epd_jax.diagnostics import per_t_table
    from experiments.tools.overfit import two_scenes

    shared_path("data", "parity", "scene_S2.npz")
    gd, w, cfg = _zero_output_model(2.0)
    ts = (1, 200, 600, 950)
    rows = per_t_table(gd, w, cfg, two_scenes(), jax.random.key(0), ts, draws=8)
    ab = np.asarray(diffusion.make_schedule(cfg.diffusion).alphas_cumprod, np.float64)
    for r in rows:
        want = 2.0 * np.sqrt((1 - ab[r["t"]]) / ab[r["t"]])
        assert abs(r["x0_rms_err_m"] / want - 1) < 0.15, (r, want)
        assert abs(r["loss"] / 3.5 - 1) < 0.25, r
    assert [r["t"] for r in rows] == list(ts)


def test_ddim_table_closed_form():
    from _scenes import fields_with_inputs

    from epd_jax import diffusion
    from epd_jax.diagnostics import ddim_table

    shared_path("data", "parity", "scene_S2.npz")
    gd, w, cfg = _zero_output_model(3.0)
    batch = fields_with_inputs(_records(), cfg.model)
    rows, final = ddim_table(gd, w, cfg, batch, jax.random.key(1), samples=4, steps=5)
    ab = np.asarray(diffusion.make_schedule(cfg.diffusion).alphas_cumprod, np.float64)
    t0 = rows[0]["t"]
    assert len(rows) == 5 and t0 == max(r["t"] for r in rows)
    for r in rows:
        np.testing.assert_allclose(r["eps_rms"], 0.0, atol=1e-7)
        np.testing.assert_allclose(
            r["x_rms"], rows[0]["x_rms"] * np.sqrt(ab[r["t"]] / ab[t0]), rtol=1e-4
        )
        np.testing.assert_allclose(r["x0_rms"], rows[0]["x_rms"] / np.sqrt(ab[t0]), rtol=1e-4)
    # The final sample is the last x0 estimate, in metres (3 m per unit).
    np.testing.assert_allclose(final["final_x0_rms_m"], 3.0 * rows[-1]["x0_rms"], rtol=1e-3)
    truth = np.asarray(batch["x0"], np.float64)[np.asarray(batch["loss_mask"]).astype(bool)]
    np.testing.assert_allclose(final["data_x0_rms_m"], np.sqrt((truth**2).mean()), rtol=1e-6)


def _records():
    """The overfit test's two parity scenes, as records (the sampler also needs their frames)."""
    from _scenes import parity_record

    return [parity_record("S2"), parity_record("S1", 7, 20)]
