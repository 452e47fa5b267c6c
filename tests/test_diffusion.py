"""Schedule table, DDIM timesteps and updates, oracle-noise DDIM, DDPM (epd_jax.diffusion)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import shared_path

from epd_jax import diffusion
from epd_jax.config import DiffusionConfig

SCHED = diffusion.make_schedule(DiffusionConfig())

# reference-notes §6.1 table: t, abar_t, sqrt(abar_t), sqrt(1 - abar_t).
TABLE = [
    (0, 0.99990, 0.99995, 0.0100),
    (1, 0.99980, 0.99990, 0.0142),
    (100, 0.97120, 0.98550, 0.1697),
    (200, 0.88747, 0.94205, 0.3355),
    (300, 0.73696, 0.85846, 0.5129),
    (400, 0.53715, 0.73291, 0.6803),
    (500, 0.33187, 0.57608, 0.8174),
    (600, 0.16781, 0.40965, 0.9122),
    (700, 0.06704, 0.25893, 0.9659),
    (800, 0.02043, 0.14292, 0.9897),
    (900, 0.004578, 0.06766, 0.9977),
    (999, 0.000743, 0.02726, 0.99963),
    (1000, 0.000728, 0.02698, 0.99964),
]


@pytest.mark.parametrize("t,abar,sa,s1ma", TABLE)
def test_schedule_table(t, abar, sa, s1ma):
    assert SCHED.betas.shape == (1001,)
    np.testing.assert_allclose(float(SCHED.alphas_cumprod[t]), abar, rtol=2e-3)
    np.testing.assert_allclose(float(SCHED.sqrt_alphas_cumprod[t]), sa, rtol=2e-3)
    np.testing.assert_allclose(float(SCHED.sqrt_one_minus_alphas_cumprod[t]), s1ma, rtol=3e-3)


def test_schedule_betas_and_index0():
    b = np.asarray(SCHED.betas)
    np.testing.assert_allclose([b[0], b[500], b[1000]], [1e-4, 5.732e-3, 0.02], rtol=1e-3)
    # The product includes index 0: abar_0 = 1 - beta_0, not 1.
    np.testing.assert_allclose(float(SCHED.alphas_cumprod[0]), 1.0 - 1e-4, rtol=1e-7)


def test_schedule_matches_original():
    ref = np.load(shared_path("data", "parity", "oracle_S2.npz"))["schedule_alphas_cumprod"]
    np.testing.assert_allclose(np.asarray(SCHED.alphas_cumprod), ref, rtol=3e-6, atol=3e-7)


def test_paper_linear_schedule():
    s = diffusion.make_schedule(DiffusionConfig(schedule="paper_linear"))
    ac = np.asarray(s.alphas_cumprod, np.float64)
    # reference-notes §10.1: abar ~ 0.36 at s = 100, ~0.017 at s = 200, ~5e-12 at s = 500.
    np.testing.assert_allclose(ac[100], 0.36, rtol=0.03)
    np.testing.assert_allclose(ac[200], 0.017, rtol=0.1)
    assert 1e-12 < ac[500] < 2e-11
    with pytest.raises(ValueError, match="schedule"):
        diffusion.make_schedule(DiffusionConfig(schedule="cosine"))


@pytest.mark.parametrize(
    "k,expected",
    [
        (1, [1000]),
        (2, [1000, 500]),
        (5, [1000, 800, 600, 400, 200]),
        (10, list(range(1000, 0, -100))),
        (20, list(range(1000, 0, -50))),
        (1000, list(range(1000, 0, -1))),
    ],
)
def test_ddim_timesteps(k, expected):
    t, tp = diffusion.ddim_timesteps(k)
    assert t.tolist() == expected
    assert tp.tolist() == [x - 1000 // k for x in expected]
    assert tp[-1] == 0 and len(t) == k


@pytest.mark.parametrize("k", [3, 7, 0, 1001])
def test_ddim_timesteps_rejects_non_divisors(k):
    with pytest.raises(ValueError, match="divisor"):
        diffusion.ddim_timesteps(k)


def test_q_sample_eps_x0_roundtrip():
    key = jax.random.key(0)
    x0 = 10.0 * jax.random.normal(key, (3, 5, 12))
    eps = jax.random.normal(jax.random.fold_in(key, 1), (3, 5, 12))
    t = jax.random.randint(jax.random.fold_in(key, 2), (3, 5), 1, 1000)
    xt = jax.jit(diffusion.q_sample)(SCHED, x0, t, eps)
    ac = np.asarray(SCHED.alphas_cumprod, np.float64)[np.asarray(t)][..., None]
    np.testing.assert_allclose(xt, np.sqrt(ac) * x0 + np.sqrt(1 - ac) * eps, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(diffusion.eps_to_x0(SCHED, xt, t, eps), x0, rtol=1e-3, atol=2e-3)
    np.testing.assert_allclose(diffusion.x0_to_eps(SCHED, xt, t, x0), eps, rtol=1e-3, atol=2e-3)


def _oracle_eps(x0):
    return lambda x, t: diffusion.x0_to_eps(SCHED, x, t, x0)


@pytest.mark.parametrize("k", [1, 5, 10])
def test_ddim_oracle_returns_x0(k):
    """An exact noise predictor makes DDIM land on sqrt(abar_0) x0 + sqrt(1 - abar_0) eps_T: the
    residual of the final index 0 (abar_0 = 0.9999), which eps_to_x0 at t = 0 removes exactly."""
    key = jax.random.key(1)
    x0 = 8.0 * jax.random.normal(key, (4, 6, 12))
    x_T = jax.random.normal(jax.random.fold_in(key, 1), (4, 6, 12))
    run = jax.jit(lambda x: diffusion.reverse_loop(SCHED, DiffusionConfig(), _oracle_eps(x0), x, k))
    out = run(x_T)
    e_T = (np.asarray(x_T, np.float64) - np.sqrt(0.000728139) * np.asarray(x0)) / np.sqrt(
        1 - 0.000728139
    )
    expected = np.sqrt(0.9999) * np.asarray(x0) + 0.01 * e_T
    np.testing.assert_allclose(out, expected, atol=2e-3)
    assert np.abs(np.asarray(out) - np.asarray(x0)).max() > 1e-3  # the residual is really there
    recovered = diffusion.eps_to_x0(SCHED, out, 0, _oracle_eps(x0)(out, 0))
    np.testing.assert_allclose(recovered, x0, atol=2e-3)


def test_v_prediction_conversions_hand_case():
    """v = sqrt(a) eps - sqrt(1 - a) x0 and eps = sqrt(1 - a) x_t + sqrt(a) v, by hand at t = 500
    (abar = 0.33187 from the reference schedule table) in float64."""
    x0, eps, t = np.array([[2.0, -1.0]]), np.array([[0.5, 0.25]]), 500
    sa, s1 = np.sqrt(0.33187), np.sqrt(1 - 0.33187)
    v = diffusion.v_target(SCHED, jnp.asarray(x0), t, jnp.asarray(eps))
    np.testing.assert_allclose(v, sa * eps - s1 * x0, rtol=1e-4)
    x_t = sa * x0 + s1 * eps
    back = diffusion.output_to_eps(SCHED, jnp.asarray(x_t), t, v, "v")
    np.testing.assert_allclose(back, eps, rtol=1e-4, atol=1e-5)
    assert diffusion.output_to_eps(SCHED, x_t, t, eps, "eps") is eps
    with pytest.raises(ValueError, match="prediction"):
        diffusion.output_to_eps(SCHED, x_t, t, eps, "x0")


@pytest.mark.parametrize("k", [10, 5])
def test_ddim_oracle_v_predictor_returns_x0(k):
    """The exact v of the data, converted by ``output_to_eps``, drives DDIM to the same end point
    as the exact eps predictor."""
    key = jax.random.key(1)
    x0 = 8.0 * jax.random.normal(key, (4, 6, 12))
    x_T = jax.random.normal(jax.random.fold_in(key, 1), (4, 6, 12))
    oracle = _oracle_eps(x0)

    def v_fn(x, t):  # exact v for the current x_t: v = sqrt(a) eps - sqrt(1 - a) x0
        return diffusion.v_target(SCHED, x0, t, oracle(x, t))

    run = jax.jit(
        lambda x: diffusion.reverse_loop(
            SCHED,
            DiffusionConfig(),
            lambda y, t: diffusion.output_to_eps(SCHED, y, t, v_fn(y, t), "v"),
            x,
            k,
        )
    )
    ref = jax.jit(lambda x: diffusion.reverse_loop(SCHED, DiffusionConfig(), oracle, x, k))
    np.testing.assert_allclose(run(x_T), ref(x_T), atol=2e-3)
    np.testing.assert_allclose(run(x_T), x0, atol=0.2)


def test_ddim_step_matches_original_trace():
    o = np.load(shared_path("data", "parity", "oracle_S2.npz"))
    for k in (10, 5):
        t, tp = o[f"ddim{k}_trace_t"], o[f"ddim{k}_trace_t_prev"]
        t_ref, tp_ref = diffusion.ddim_timesteps(k)
        assert t.tolist() == t_ref.tolist() and tp.tolist() == tp_ref.tolist()
        for i in range(k):
            out = diffusion.ddim_step(
                SCHED,
                jnp.asarray(o[f"ddim{k}_trace_x_in"][i]),
                jnp.asarray(o[f"ddim{k}_trace_eps"][i]),
                int(t[i]),
                int(tp[i]),
            )
            np.testing.assert_allclose(out, o[f"ddim{k}_trace_x_out"][i], rtol=1e-5, atol=1e-4)


def test_ddim_eta_zero_vs_positive():
    key = jax.random.key(2)
    x = jax.random.normal(key, (2, 3, 12))
    eps = jax.random.normal(jax.random.fold_in(key, 1), (2, 3, 12))
    z = jax.random.normal(jax.random.fold_in(key, 2), (2, 3, 12))
    det = diffusion.ddim_step(SCHED, x, eps, 500, 400)
    np.testing.assert_allclose(diffusion.ddim_step(SCHED, x, eps, 500, 400, 0.0, z), det)
    sto = diffusion.ddim_step(SCHED, x, eps, 500, 400, 1.0, z)
    a_t, a_p = (float(SCHED.alphas_cumprod[i]) for i in (500, 400))
    sigma = np.sqrt((1 - a_p) / (1 - a_t)) * np.sqrt(1 - a_t / a_p)
    x0 = (np.asarray(x) - np.sqrt(1 - a_t) * np.asarray(eps)) / np.sqrt(a_t)
    ref = np.sqrt(a_p) * x0 + np.sqrt(1 - a_p - sigma**2) * np.asarray(eps) + sigma * np.asarray(z)
    np.testing.assert_allclose(sto, ref, rtol=1e-4, atol=1e-4)
    with pytest.raises(ValueError, match="noise"):
        diffusion.ddim_step(SCHED, x, eps, 500, 400, 1.0)


def test_ddim_eta_loop_uses_fold_in_noise():
    cfg = DiffusionConfig(eta=1.0)
    eps_fn = lambda x, t: jnp.zeros_like(x)
    x_T = jnp.ones((2, 12))
    a = diffusion.reverse_loop(SCHED, cfg, eps_fn, x_T, 5, key=jax.random.key(3))
    b = diffusion.reverse_loop(SCHED, cfg, eps_fn, x_T, 5, key=jax.random.key(3))
    c = diffusion.reverse_loop(SCHED, cfg, eps_fn, x_T, 5, key=jax.random.key(4))
    np.testing.assert_array_equal(a, b)
    assert np.abs(np.asarray(a) - np.asarray(c)).max() > 1e-3
    with pytest.raises(ValueError, match="key"):
        diffusion.reverse_loop(SCHED, cfg, eps_fn, x_T, 5)


def test_ddpm_oracle_recovers_x0():
    """Ancestral DDPM with the exact noise predictor: the posterior mean of the last (noise-free)
    step t = 1 -> 0 lands at sqrt(abar_0) x0 plus the accumulated posterior noise; with an exact
    predictor each step's x0_hat is x0, so the final state is close to x0 (sigma_1 = 0 at the end)."""
    cfg = dataclasses.replace(DiffusionConfig(), sampler="ddpm")
    x0 = 5.0 * jax.random.normal(jax.random.key(5), (3, 12))
    x_T = jax.random.normal(jax.random.key(6), (3, 12))
    out, tr = jax.jit(
        lambda x: diffusion.reverse_loop(
            SCHED, cfg, _oracle_eps(x0), x, 0, key=jax.random.key(7), trace=True
        )
    )(x_T)
    assert tr["t"].shape == (1000,) and int(tr["t"][-1]) == 1 and int(tr["t_prev"][-1]) == 0
    # Last step: mean only; its x0 coefficient and x_t coefficient are known in closed form.
    b1, a1, a0 = (
        float(v) for v in (SCHED.betas[1], SCHED.alphas_cumprod[1], SCHED.alphas_cumprod[0])
    )
    xin = np.asarray(tr["x_in"][-1], np.float64)
    ref = np.sqrt(a0) * b1 / (1 - a1) * np.asarray(x0) + np.sqrt(1 - b1) * (1 - a0) / (1 - a1) * xin
    np.testing.assert_allclose(out, ref, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(out, x0, atol=0.05)
