"""The compiled sampler: encode once, DDIM (or DDPM) as one ``lax.scan``, vmapped over scenes
(reference-notes §6.5).

``make_sample_fn(graphdef, cfg, num_samples, ddim_steps)`` returns ONE jitted
``sample(state_or_params, fields, key, x_T=None)``; it compiles once per (batch shapes, S, K).
Per scene: ``model.encode`` (evaluation mode) once, ``model.prepare`` hoists everything that is
constant over samples and steps (edge projections, map keys/values), then the reverse loop runs
over precomputed (t, t_prev) pairs with all S samples batched. Outputs are raw network futures
(no post-processing; see ``epd_jax.postprocess``).

Dimension names: B scenes, S samples, A agents, X diffused size (12), P control points (7),
T future steps (60), K steps.

References: Yao et al., "EP-Diffuser", IEEE RA-L 2025; Song et al., DDIM, ICLR 2021.
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from epd_jax import containers, diffusion, features, geometry, representation
from epd_jax import guidance as guidance_mod
from epd_jax.config import Config


def _params_of(state_or_params, use_ema: bool):
    """(params, rest) from a TrainState (EMA weights when present and wanted) or a params State."""
    if hasattr(state_or_params, "opt_state"):
        st = state_or_params
        params = st.ema_params if (use_ema and st.ema_params is not None) else st.params
        return params, st.rest
    if isinstance(state_or_params, tuple) and len(state_or_params) == 2:
        return state_or_params
    return state_or_params, nnx.State({})


def future_outputs(x0, agent_pos, agent_heading, global_origin, global_theta, cfg: Config):
    """Control points, trajectories, velocities and headings of sampled x0 in all three frames.

    Args:
      x0: (..., A, X) sampled displacement vectors (agent frame).
      agent_pos: (A, 2), agent_heading: (A,): measured current poses (scene frame).
      global_origin: (2,), global_theta: (): scene -> global transform.
      cfg: config (future degree, steps; horizon 6 s).

    Returns:
      dict: cps (..., A, P, 2) agent frame with c0 = 0; traj_agent / vel_agent (..., A, T, 2),
      heading_agent (..., A, T); the same with suffixes ``_scene`` and ``_global``. Velocities and
      headings come from the polynomial derivative (horizon 6 s). Sequence representation
      (reference-notes §11): no ``cps``; trajectories are the cumulative sums of the per-step
      displacements, velocities / headings finite differences over 0.1 s steps.
    """
    dec = representation.of(cfg.model).decode(x0)
    cps, traj_a, vel_a = dec["cps"], dec["traj"], dec["vel"]
    head_a = jnp.arctan2(vel_a[..., 1], vel_a[..., 0])
    # Explicit broadcasting (rank promotion is an error in this project): (A,) -> (..., A, 1).
    lead = (1,) * (x0.ndim - 2)
    th = jnp.asarray(agent_heading, x0.dtype).reshape(lead + (-1, 1))
    org = jnp.asarray(agent_pos, x0.dtype).reshape(lead + (-1, 1, 2))
    traj_s = geometry.from_frame(traj_a, org, th)
    vel_s = geometry.rotate(vel_a, th)
    head_s = geometry.wrap_angle(head_a + th)
    g_th = jnp.asarray(global_theta, x0.dtype).reshape((1,) * head_s.ndim)
    g_org = jnp.asarray(global_origin, x0.dtype).reshape((1,) * head_s.ndim + (2,))
    traj_g = geometry.from_frame(traj_s, g_org, g_th)
    vel_g = geometry.rotate(vel_s, g_th)
    head_g = geometry.wrap_angle(head_s + g_th)
    out = {
        "cps": cps,
        "traj_agent": traj_a,
        "vel_agent": vel_a,
        "heading_agent": head_a,
        "traj_scene": traj_s,
        "vel_scene": vel_s,
        "heading_scene": head_s,
        "traj_global": traj_g,
        "vel_global": vel_g,
        "heading_global": head_g,
    }
    if cps is None:  # sequence representation: no control points
        del out["cps"]
    return out


def make_sample_fn(
    graphdef,
    cfg: Config,
    num_samples: int,
    ddim_steps: int,
    *,
    trace: bool = False,
    use_ema: bool = True,
    jit: bool = True,
    guidance=None,
) -> Callable:
    """Builds ``sample(state_or_params, fields, key, x_T=None) -> dict`` (with ``guidance``:
    ``sample(state_or_params, fields, key, x_T=None, guide=None)``).

    Args:
      graphdef: from ``train.split_model(model)`` (or ``nnx.split``).
      cfg: config (diffusion sampler, eta; model sizes).
      num_samples: S.
      ddim_steps: K (a divisor of 1000; ignored by the DDPM sampler, which takes 1000 steps).
      trace: also return the per-step trace (t, t_prev, x_in, eps, x_out), each (B, K, ...).
      use_ema: sample with a TrainState's EMA weights when it has them.
      jit: return the jitted function (default) or the plain one (for AOT lowering by callers).
      guidance: an ``epd_jax.guidance.GuidanceConfig``: cost guidance and / or fixed agents
        compiled into the same scan (``guidance.guided_reverse_loop``); the function then takes
        ``guide``, a ``guidance.GuideInputs`` (B, ...) built by ``guidance.guide_inputs`` (weights
        traced: changing them does not recompile). DDIM only; no ``trace``. A batch whose
        weights are all 0 takes a ``lax.cond`` branch without costs: the unguided sampler's
        values bit for bit at its cost; a guided batch where some scenes have weight 0 leaves
        them unguided up to float rounding in ``full`` mode (its eps comes from ``jax.vjp``).

    The returned function takes:
      state_or_params: a TrainState, a (params, rest) pair, or a params nnx.State.
      fields: the record fields the network reads, stacked over B scenes, with global_origin
        (B, 2) and global_theta (B,) (``features.stack_fields``); the model inputs are built from
        them inside (``features.batch_inputs``).
      key: PRNG key; scene b uses ``fold_in(key, b)``, its initial noise ``fold_in(., 0)`` and
        per-step noise (eta > 0 / DDPM) ``fold_in(fold_in(., 1), i)``, drawn per agent
        (``diffusion.row_normal``), so a scene's samples do not depend on its padding.
      x_T: optional (B, S, A, X) initial noise (parity with fixed noise).

    Returns:
      ``containers.SampleOutputs``: the ``future_outputs`` arrays with leading (B, S), x0
      (B, S, A, X) (and ``trace``).
    """
    dcfg = cfg.diffusion
    sched = diffusion.make_schedule(dcfg)
    diffusion.sampler_timesteps(dcfg, ddim_steps)  # validates K early, with a clear error
    x_dim = cfg.model.x_dim
    if guidance is not None and trace:
        raise ValueError("make_sample_fn: trace is not available with guidance")
    if guidance is not None and dcfg.sampler != "ddim":
        raise ValueError("make_sample_fn: guidance needs the DDIM sampler")

    def sample_scene(model, inputs, key, x_T, g=None, guidance=guidance):
        with jax.named_scope("encode"):
            enc = model.encode(inputs, deterministic=True)
            cache = model.prepare(enc)
        num_agents = inputs["agent_pos"].shape[0]
        if x_T is None:  # agent a's noise depends on (key, a) only: padding changes nothing
            x_T = diffusion.row_normal(
                jax.random.fold_in(key, 0), (num_samples, num_agents, x_dim), jnp.float32
            )

        def eps_fn(x, t):
            out = model.denoise_cached(cache, x, jnp.full(x.shape[:-1], t, jnp.int32))
            return diffusion.output_to_eps(sched, x, t, out, cfg.model.prediction)

        if guidance is not None:

            def cost_fn(y):  # (S, A, X) metres -> (S,)
                futs = guidance_mod.scene_futures(
                    y, inputs["agent_pos"], inputs["agent_heading"], cfg.model
                )
                return guidance_mod.weighted_cost(futs, g, guidance)

            with jax.named_scope("guided_ddim_loop"):
                x0 = guidance_mod.guided_reverse_loop(
                    sched,
                    dcfg,
                    eps_fn,
                    x_T,
                    ddim_steps,
                    guidance,
                    g,
                    cost_fn=cost_fn,
                    x0_scale=cfg.model.x0_scale,
                    key=jax.random.fold_in(key, 1),
                )
            tr = None
        else:
            with jax.named_scope("ddim_loop"):
                res = diffusion.reverse_loop(
                    sched,
                    dcfg,
                    eps_fn,
                    x_T,
                    ddim_steps,
                    key=jax.random.fold_in(key, 1),
                    trace=trace,
                )
            x0, tr = res if trace else (res, None)
        x0 = (
            cfg.model.x0_scale * x0
        )  # diffusion units -> metres (the trace stays in diffusion units)
        if guidance is not None and guidance.fix_agents:  # the given futures exactly, in metres
            x0 = jnp.where(g.fix_mask[None, :, None], g.fix_x0[None].astype(x0.dtype), x0)
        out = future_outputs(
            x0,
            inputs["agent_pos"],
            inputs["agent_heading"],
            inputs.get("global_origin", jnp.zeros(2, jnp.float32)),
            inputs.get("global_theta", jnp.zeros((), jnp.float32)),
            cfg,
        )
        out["x0"] = x0
        if trace:
            out["trace"] = tr
        return containers.SampleOutputs(**out)

    def sample(state_or_params, fields, key, x_T=None, guide=None):
        if (guide is None) != (guidance is None):
            raise ValueError(
                "make_sample_fn: pass `guide` exactly when the sampler was built with guidance"
            )
        params, rest = _params_of(state_or_params, use_ema)
        batch = features.batch_inputs(fields, cfg.model)  # model inputs, built on the device
        num_scenes = batch["agent_pos"].shape[0]
        keys = jax.vmap(lambda b: jax.random.fold_in(key, b))(jnp.arange(num_scenes))

        def run(gcfg):
            def one(inputs, k, xt, g):
                return sample_scene(nnx.merge(graphdef, params, rest), inputs, k, xt, g, gcfg)

            if x_T is None:
                return jax.vmap(lambda inp, k, g: one(inp, k, None, g))(batch, keys, guide)
            return jax.vmap(one)(batch, keys, x_T, guide)

        if guidance is None or not guidance.guides:
            return run(guidance)
        # A batch whose weights are all 0 runs the loop without costs (outside the scenes' vmap
        # the predicate is one scalar, so only one branch runs): the unguided sampler bit for bit
        # (fixed agents still fixed), at the unguided sampler's cost.
        unguided = guidance_mod.GuidanceConfig(
            mode=guidance.mode, fix_agents=guidance.fix_agents, max_goals=guidance.max_goals
        )
        return jax.lax.cond(
            jnp.any(guide.weights > 0), lambda: run(guidance), lambda: run(unguided)
        )

    return jax.jit(sample) if jit else sample


def to_host(out: dict[str, Any]) -> dict[str, np.ndarray]:
    """Fetches a sample output (nested dict) as numpy arrays, with an explicit device_get."""
    return jax.device_get(out)
