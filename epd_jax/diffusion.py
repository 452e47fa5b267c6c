"""Diffusion maths: the noise schedule as a frozen pytree of arrays plus pure functions (no network).

Indexing follows the original code (reference-notes §6): the schedule has ``num_train_timesteps + 1``
(1001) entries, is indexed directly by the integer step t (no t - 1 shift), and its cumulative
product **includes index 0**, so ``alphas_cumprod[0] = 0.9999`` and never 1. Training draws t in
[1, 999]; DDIM starts at t = 1000 and ends at the target index 0.

Dimension names: S samples, A agents, X diffused size (12), K DDIM steps; ``...`` any leading shape.

References: Yao et al., "EP-Diffuser", IEEE RA-L 2025; Song et al., "Denoising Diffusion Implicit
Models", ICLR 2021; Ho et al., "Denoising Diffusion Probabilistic Models", NeurIPS 2020.
"""

from __future__ import annotations

from typing import Callable

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from epd_jax.config import PREDICTIONS, DiffusionConfig

SCHEDULES = ("scaled_linear", "paper_linear")


@flax.struct.dataclass
class Schedule:
    """Precomputed schedule arrays, all (T + 1,) float32 indexed by the step t = 0..T.

    The leaves are numpy arrays: inside ``jit`` they become compile-time constants, so building a
    schedule never transfers anything to a device (the CLIs run with ``jax_transfer_guard``).

    Attributes:
      betas: beta_t.
      alphas_cumprod: prod_{k=0..t} (1 - beta_k) (index 0 included).
      sqrt_alphas_cumprod: sqrt(alphas_cumprod).
      sqrt_one_minus_alphas_cumprod: sqrt(1 - alphas_cumprod).
    """

    betas: jax.Array
    alphas_cumprod: jax.Array
    sqrt_alphas_cumprod: jax.Array
    sqrt_one_minus_alphas_cumprod: jax.Array

    @property
    def num_timesteps(self) -> int:
        """T: the largest valid index (1000 for the released model)."""
        return self.betas.shape[0] - 1


def schedule_betas(cfg: DiffusionConfig) -> np.ndarray:
    """The beta table (T + 1,) as float32, exactly as the reference builds it.

    * ``scaled_linear`` (the code, reference-notes §6.1): ``linspace(sqrt(b0), sqrt(b1), T + 1, float32)**2``.
    * ``paper_linear`` (the paper's table, reference-notes §10.1): ``beta_s = s (0.2 - 1e-5) / T + 1e-5``
      for s = 0..T (same indexing as the code so that t keeps its meaning).
    """
    n = cfg.num_train_timesteps + 1
    if cfg.schedule == "scaled_linear":
        lin = np.linspace(np.sqrt(cfg.beta_start), np.sqrt(cfg.beta_end), n, dtype=np.float32)
        return (lin * lin).astype(np.float32)
    if cfg.schedule == "paper_linear":
        s = np.arange(n, dtype=np.float64)
        return (s * (0.2 - 1e-5) / cfg.num_train_timesteps + 1e-5).astype(np.float32)
    raise ValueError(f"DiffusionConfig.schedule must be one of {SCHEDULES}, got {cfg.schedule!r}")


def make_schedule(cfg: DiffusionConfig = DiffusionConfig()) -> Schedule:
    """Builds the schedule pytree.

    The cumulative product runs in float64 over the float32 betas and is then cast to float32
    (agrees with torch's float32 cumprod to ~1e-6 relative).
    """
    betas = schedule_betas(cfg)
    ac = np.cumprod(1.0 - betas.astype(np.float64))
    return Schedule(
        betas=betas,
        alphas_cumprod=ac.astype(np.float32),
        sqrt_alphas_cumprod=np.sqrt(ac).astype(np.float32),
        sqrt_one_minus_alphas_cumprod=np.sqrt(1.0 - ac).astype(np.float32),
    )


def _at(table, t, like):
    """``table[t]`` as (..., 1) against ``like`` (..., X); t broadcasts to ``like.shape[:-1]``."""
    v = jnp.asarray(table)[jnp.asarray(t, jnp.int32)]
    return jnp.broadcast_to(jnp.asarray(v, like.dtype), like.shape[:-1])[..., None]


def q_sample(sched: Schedule, x0, t, eps):
    """Forward process ``x_t = sqrt(abar_t) x0 + sqrt(1 - abar_t) eps``.

    Args:
      sched: the schedule.
      x0: (..., X) clean variable.
      t: (...) integer steps (or a scalar).
      eps: (..., X) standard normal noise.

    Returns:
      (..., X) x_t.
    """
    return (
        _at(sched.sqrt_alphas_cumprod, t, x0) * x0
        + _at(sched.sqrt_one_minus_alphas_cumprod, t, x0) * eps
    )


def eps_to_x0(sched: Schedule, x_t, t, eps):
    """One-step estimate ``x0 = (x_t - sqrt(1 - abar_t) eps) / sqrt(abar_t)`` (shapes as ``q_sample``)."""
    return (x_t - _at(sched.sqrt_one_minus_alphas_cumprod, t, x_t) * eps) / _at(
        sched.sqrt_alphas_cumprod, t, x_t
    )


def x0_to_eps(sched: Schedule, x_t, t, x0):
    """Inverse of ``eps_to_x0``: ``eps = (x_t - sqrt(abar_t) x0) / sqrt(1 - abar_t)``."""
    return (x_t - _at(sched.sqrt_alphas_cumprod, t, x_t) * x0) / _at(
        sched.sqrt_one_minus_alphas_cumprod, t, x_t
    )


def v_target(sched: Schedule, x0, t, eps):
    """Velocity target ``v = sqrt(abar_t) eps - sqrt(1 - abar_t) x0`` (Salimans & Ho 2022)."""
    return (
        _at(sched.sqrt_alphas_cumprod, t, x0) * eps
        - _at(sched.sqrt_one_minus_alphas_cumprod, t, x0) * x0
    )


def output_to_eps(sched: Schedule, x_t, t, out, prediction: str = "eps"):
    """The network output read as the noise estimate the samplers step with.

    ``"eps"`` (the original): the output is eps. ``"v"``: the output is v, and
    ``eps = sqrt(1 - abar_t) x_t + sqrt(abar_t) v``; near t = T this takes the (almost) identity
    x_t -> eps from the parametrisation, so an output error e moves the x0 estimate by e instead of
    e / sqrt(abar_T) (37x at T = 1000).
    """
    if prediction == "eps":
        return out
    if prediction == "v":
        return (
            _at(sched.sqrt_one_minus_alphas_cumprod, t, x_t) * x_t
            + _at(sched.sqrt_alphas_cumprod, t, x_t) * out
        )
    raise ValueError(f"prediction must be one of {PREDICTIONS}, got {prediction!r}")


def ddim_timesteps(
    num_steps: int, num_train_timesteps: int = 1000
) -> tuple[np.ndarray, np.ndarray]:
    """The reference's DDIM visits: t = T, T - T/K, ..., T/K, each stepping to t_prev = t - T/K.

    Args:
      num_steps: K, a divisor of T (the reference loop misbehaves otherwise: reference-notes §6.5).
      num_train_timesteps: T (1000).

    Returns:
      (t, t_prev), each (K,) int32; the final t_prev is 0.

    >>> ddim_timesteps(5)
    (array([1000,  800,  600,  400,  200], dtype=int32), array([800, 600, 400, 200,   0], dtype=int32))
    """
    k, total = int(num_steps), int(num_train_timesteps)
    if k < 1 or total % k != 0:
        raise ValueError(
            f"DDIM step count K = {num_steps} must be a positive divisor of "
            f"{total} (e.g. 1, 2, 4, 5, 8, 10, 20, 25, 40, 50, ...)"
        )
    step = total // k
    t = np.arange(total, 0, -step, dtype=np.int32)
    return t, (t - step).astype(np.int32)


def ddim_step(sched: Schedule, x_t, eps, t, t_prev, eta: float = 0.0, noise=None):
    """One DDIM update from t to t_prev (no clipping of x0, as in the reference).

    ``x_prev = sqrt(abar_prev) x0_hat + sqrt(1 - abar_prev - sigma^2) eps + sigma z`` with
    ``sigma = eta sqrt((1 - abar_prev) / (1 - abar_t)) sqrt(1 - abar_t / abar_prev)``; eta = 0 gives
    the reference's deterministic update.

    Args:
      sched: the schedule.
      x_t: (..., X) current variable.
      eps: (..., X) predicted noise at t.
      t, t_prev: integer steps, scalars or broadcastable to ``x_t.shape[:-1]``.
      eta: stochasticity (static Python float).
      noise: (..., X) standard normal z; required when eta > 0.

    Returns:
      (..., X) x_{t_prev}.
    """
    return ddim_step_from_x0(sched, ddim_x0(sched, x_t, t, eps), eps, t, t_prev, eta, noise)


def ddim_x0(sched: Schedule, x_t, t, eps):
    """The x0 estimate exactly as the DDIM update computes it (float32 ``sqrt`` of abar_t, the
    reference's arithmetic; ``eps_to_x0`` reads the float64-rounded tables and can differ in the
    last bit)."""
    abar_t = _at(sched.alphas_cumprod, t, x_t)
    return (x_t - jnp.sqrt(1.0 - abar_t) * eps) / jnp.sqrt(abar_t)


def ddim_step_from_x0(sched: Schedule, x0, eps, t, t_prev, eta: float = 0.0, noise=None):
    """The DDIM update of ``ddim_step`` from the x0 estimate and eps (the guided sampler corrects
    x0 in between; ``ddim_step`` is this with ``x0 = eps_to_x0(x_t, t, eps)``)."""
    abar_p = _at(sched.alphas_cumprod, t_prev, x0)
    if eta == 0.0:
        return jnp.sqrt(abar_p) * x0 + jnp.sqrt(1.0 - abar_p) * eps
    if noise is None:
        raise ValueError("ddim_step: eta > 0 needs `noise`")
    abar_t = _at(sched.alphas_cumprod, t, x0)
    sigma = eta * jnp.sqrt((1.0 - abar_p) / (1.0 - abar_t)) * jnp.sqrt(1.0 - abar_t / abar_p)
    dir_coef = jnp.sqrt(jnp.maximum(1.0 - abar_p - sigma**2, 0.0))
    return jnp.sqrt(abar_p) * x0 + dir_coef * eps + sigma * noise


def ddpm_step(sched: Schedule, x_t, eps, t, noise):
    """One ancestral DDPM step t -> t - 1 with sigma_t^2 = beta_t (reference-notes §6.5), no clipping.

    Posterior mean ``mu = c0 x0_hat + ct x_t`` with ``c0 = sqrt(abar_{t-1}) beta_t / (1 - abar_t)`` and
    ``ct = sqrt(alpha_t) (1 - abar_{t-1}) / (1 - abar_t)``; noise is added for t > 1 only (the step
    into index 0 is the last and noise-free).

    Args:
      sched: the schedule.
      x_t: (..., X).
      eps: (..., X) predicted noise.
      t: scalar int step (>= 1).
      noise: (..., X) standard normal.

    Returns:
      (..., X) x_{t-1}.
    """
    t = jnp.asarray(t, jnp.int32)
    beta = _at(sched.betas, t, x_t)
    abar_t = _at(sched.alphas_cumprod, t, x_t)
    abar_p = _at(sched.alphas_cumprod, t - 1, x_t)
    x0 = (x_t - jnp.sqrt(1.0 - abar_t) * eps) / jnp.sqrt(abar_t)
    mean = (jnp.sqrt(abar_p) * beta / (1.0 - abar_t)) * x0 + (
        jnp.sqrt(1.0 - beta) * (1.0 - abar_p) / (1.0 - abar_t)
    ) * x_t
    return mean + jnp.where(t > 1, jnp.sqrt(beta), 0.0) * noise


def sampler_timesteps(cfg: DiffusionConfig, num_steps: int) -> tuple[np.ndarray, np.ndarray]:
    """(t, t_prev) lists for the configured sampler: DDIM with K steps, or DDPM's T, ..., 1."""
    if cfg.sampler == "ddim":
        return ddim_timesteps(num_steps, cfg.num_train_timesteps)
    if cfg.sampler == "ddpm":
        t = np.arange(cfg.num_train_timesteps, 0, -1, dtype=np.int32)
        return t, t - 1
    raise ValueError(f"DiffusionConfig.sampler must be 'ddim' or 'ddpm', got {cfg.sampler!r}")


def row_normal(key, shape, dtype=jnp.float32):
    """Standard normal noise of ``shape`` (..., R, X) whose row r (axis -2; agents, in the
    sampler) depends only on (key, r): a scene's noise does not depend on how many padding rows
    it is given (size buckets, other caps), so neither do its samples."""
    *lead, rows, width = shape
    draw = jax.vmap(lambda r: jax.random.normal(jax.random.fold_in(key, r), (*lead, width), dtype))
    return jnp.moveaxis(draw(jnp.arange(rows)), 0, -2)


def reverse_loop(
    sched: Schedule,
    cfg: DiffusionConfig,
    eps_fn: Callable,
    x_T,
    num_steps: int,
    key=None,
    trace: bool = False,
):
    """The full reverse process as one ``lax.scan`` over precomputed (t, t_prev) pairs.

    Args:
      sched: the schedule.
      cfg: sampler choice (``sampler``, ``eta``).
      eps_fn: ``eps_fn(x, t_scalar) -> eps`` with x (..., X); t is a traced int32 scalar.
      x_T: (..., X) initial noise.
      num_steps: K for DDIM (ignored for DDPM, which takes T steps).
      key: PRNG key for per-step noise (``row_normal(fold_in(key, i), x.shape)``); needed for
        eta > 0 or DDPM.
      trace: also return the per-step (t, t_prev, x_in, eps, x_out) stacked over steps.

    Returns:
      x_0 (..., X), and with ``trace`` a dict of (K, ...) arrays.
    """
    ts, tps = sampler_timesteps(cfg, num_steps)
    stochastic = cfg.sampler == "ddpm" or cfg.eta > 0.0
    if stochastic and key is None:
        raise ValueError(f"sampler {cfg.sampler!r} with eta={cfg.eta} needs a PRNG key")

    def body(x, inp):
        i, t, t_prev = inp
        eps = eps_fn(x, t)
        z = row_normal(jax.random.fold_in(key, i), x.shape, x.dtype) if stochastic else None
        if cfg.sampler == "ddpm":
            x_new = ddpm_step(sched, x, eps, t, z)
        else:
            x_new = ddim_step(sched, x, eps, t, t_prev, cfg.eta, z)
        out = dict(t=t, t_prev=t_prev, x_in=x, eps=eps, x_out=x_new) if trace else None
        return x_new, out

    xs = (jnp.arange(len(ts), dtype=jnp.int32), jnp.asarray(ts), jnp.asarray(tps))
    with jax.named_scope("reverse_loop"):
        x0, tr = jax.lax.scan(body, x_T, xs)
    return (x0, tr) if trace else x0
