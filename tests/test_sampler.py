"""The jitted sampler: parity with the original's DDIM traces, no retrace, determinism, frames."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _scenes import fields_with_inputs, parity_record
from conftest import shared_path
from flax import nnx

from epd_jax import geometry, interop, polynomials, sampler, train
from epd_jax import model as model_lib
from epd_jax.config import Config, replace


def _close(a, ref, what, axes=(-1,)):
    """Parity tolerance: 1e-4 absolute plus 1e-5 of the magnitude of the compared vector (values
    reach ~200 m, so float32 sums over them carry ~1e-4 absolute error even where an entry is
    small; the scale is the max |ref| over ``axes``)."""
    a, ref = np.asarray(a), np.asarray(ref)
    err = np.abs(a - ref)
    scale = np.max(np.abs(ref), axis=axes, keepdims=True)
    assert np.all(err <= 1e-4 + 1e-5 * scale), f"{what}: max error {err.max()}"


@pytest.fixture(scope="module")
def parity_model():
    cfg = Config()
    model = model_lib.EPDiffuser(cfg.model, nnx.Rngs(0))
    sd = interop.read_state_dict(shared_path("data", "parity", "weights_seed0.npz"))
    interop.load_torch_state_dict(model, sd)
    gd, params, rest = train.split_model(model)
    return cfg, gd, params, rest


@pytest.mark.parametrize("k", [10, 5])
def test_ddim_parity_S2(parity_model, k):
    """With the imported weights and the oracle's initial noise, every DDIM step and the final
    control points / trajectories match the original (reference-notes §6.5, parity README)."""
    cfg, gd, params, rest = parity_model
    o = np.load(shared_path("data", "parity", "oracle_S2.npz"))
    batch = fields_with_inputs([parity_record("S2")])
    fn = sampler.make_sample_fn(gd, cfg, 4, k, trace=True)
    out = fn((params, rest), batch, jax.random.key(0), jnp.asarray(o["ddim_x_T"])[None])
    tr = out["trace"]
    np.testing.assert_array_equal(tr["t"][0], o[f"ddim{k}_trace_t"])
    np.testing.assert_array_equal(tr["t_prev"][0], o[f"ddim{k}_trace_t_prev"])
    for name in ("x_in", "eps", "x_out"):
        _close(tr[name][0], o[f"ddim{k}_trace_{name}"], f"K={k} {name}")
    _close(np.asarray(out["cps"][0]).reshape(4, -1, 14), o[f"ddim{k}_cps"], f"K={k} cps")
    _close(out["traj_agent"][0], o[f"ddim{k}_traj"], f"K={k} traj", axes=(-2, -1))


# ---------------------------------------------------------------------------------------------
# Tiny model: retrace guard, determinism, frames
# ---------------------------------------------------------------------------------------------

TINY = replace(
    Config(),
    **{
        "model.hidden": 16,
        "model.num_heads": 2,
        "model.num_freq_bands": 4,
        "model.num_denoiser_layers": 1,
    },
)


@pytest.fixture(scope="module")
def tiny():
    model = model_lib.EPDiffuser(TINY.model, nnx.Rngs(1))
    gd, params, rest = train.split_model(model)
    batch = fields_with_inputs([parity_record("S2"), parity_record("S1", 7, 20)], TINY.model)
    traces = {"n": 0}
    fn = sampler.make_sample_fn(gd, TINY, 3, 5, jit=False)

    def counted(p, b, k):
        traces["n"] += 1
        return fn(p, b, k)

    return jax.jit(counted), (params, rest), batch, traces


def test_no_retrace_and_deterministic(tiny):
    fn, p, batch, traces = tiny
    a = fn(p, batch, jax.random.key(3))
    b = fn(p, batch, jax.random.key(3))
    c = fn(p, batch, jax.random.key(4))
    assert traces["n"] == 1
    np.testing.assert_array_equal(a["x0"], b["x0"])
    assert np.abs(np.asarray(a["x0"]) - np.asarray(c["x0"])).max() > 1e-3
    # Different scenes of one batch and different samples get different noise.
    assert np.abs(np.asarray(a["x0"][0, 0]) - np.asarray(a["x0"][0, 1])).max() > 1e-3
    assert a["cps"].shape == (2, 3, 7, 7, 2) and a["traj_global"].shape == (2, 3, 7, 60, 2)


def test_output_frames(tiny):
    fn, p, batch, _ = tiny
    out = jax.device_get(fn(p, batch, jax.random.key(5)))
    cps = out["cps"]
    np.testing.assert_array_equal(cps[..., 0, :], 0.0)  # c0 pinned to the agent's position
    np.testing.assert_allclose(
        np.diff(cps, axis=-2).reshape(cps.shape[:-2] + (12,)), out["x0"], rtol=1e-5, atol=1e-4
    )
    phi = polynomials.future_basis()
    np.testing.assert_allclose(
        out["traj_agent"], np.einsum("tp,...pc->...tc", phi, cps), rtol=1e-5, atol=1e-4
    )
    dphi = polynomials.future_basis(deriv=1, horizon=6.0)
    vel = np.einsum("tp,...pc->...tc", dphi, cps)
    np.testing.assert_allclose(out["vel_agent"], vel, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(
        out["heading_agent"], np.arctan2(vel[..., 1], vel[..., 0]), atol=1e-4
    )
    # scene and global frames, independently with numpy float64
    pos, th = batch["agent_pos"][:, None, :, None, :], batch["agent_heading"][:, None, :, None]
    scene = geometry.from_frame(out["traj_agent"].astype(np.float64), pos, th)
    np.testing.assert_allclose(out["traj_scene"], scene, rtol=1e-5, atol=1e-3)
    g = geometry.from_frame(
        scene,
        batch["global_origin"][:, None, None, None, :],
        batch["global_theta"][:, None, None, None],
    )
    np.testing.assert_allclose(out["traj_global"], g, rtol=1e-5, atol=2e-2)
    dh = geometry.wrap_angle(
        out["heading_global"].astype(np.float64)
        - out["heading_agent"]
        - th
        - batch["global_theta"][:, None, None, None]
    )
    np.testing.assert_allclose(dh, 0.0, atol=1e-4)


def test_x0_scale_scales_samples_back(tiny):
    """``model.x0_scale = s``: the same weights and noise give s times the unit-scale futures (the
    loop runs in diffusion units; only the output is converted to metres)."""
    fn, p, batch, _ = tiny
    gd = train.split_model(model_lib.EPDiffuser(TINY.model, nnx.Rngs(1)))[0]
    one = fn(p, batch, jax.random.key(5))  # the fixture's compiled unit-scale sampler
    three = sampler.make_sample_fn(gd, replace(TINY, **{"model.x0_scale": 3.0}), 3, 5)(
        p, batch, jax.random.key(5)
    )
    np.testing.assert_allclose(three["x0"], 3.0 * np.asarray(one["x0"]), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(
        three["traj_agent"], 3.0 * np.asarray(one["traj_agent"]), rtol=1e-5, atol=1e-4
    )


def test_rejects_bad_step_count():
    model = model_lib.EPDiffuser(TINY.model, nnx.Rngs(1))
    gd, _, _ = train.split_model(model)
    with pytest.raises(ValueError, match="divisor"):
        sampler.make_sample_fn(gd, TINY, 2, 3)
