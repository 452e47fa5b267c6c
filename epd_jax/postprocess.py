"""Post-processing of sampled futures between the sampler and the metrics (reference-notes §9.2).

Steps, per (sample, agent), all switchable:
  1. velocities and headings from the polynomial derivative (horizon 6 s) at tau_k = k / 60;
  2. low-speed heading hold: starting from the last measured heading (step 0), a step whose speed is
     below ``hold_speed`` (1 m/s) keeps the previous step's heading (propagates through runs of slow
     steps);
  3. stationary correction: if ``|c_6 - c_0| <= stationary_dist`` (1 m, start-to-end on the 6 s
     control points, also for the 4.1 s WOMD evaluation) the trajectory is the current position and
     every heading is the last measured heading (overrides step 2);
  4. transform to the scene and global frames.

The sequence representation (Seq-Diffuser) has no polynomial: ``heading_source="finite_difference"``
takes headings from ``atan2(p_k - p_{k-1})`` and speeds from the same differences.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from epd_jax import geometry, polynomials


@dataclasses.dataclass(frozen=True)
class PostprocessConfig:
    enabled: bool = True
    stationary: bool = True
    heading_hold: bool = True
    stationary_dist: float = 1.0  # metres, |c_last - c_0|
    hold_speed: float = 1.0  # m/s
    heading_source: str = "derivative"  # "derivative" | "finite_difference"
    horizon: float = polynomials.FUT_HORIZON
    dt: float = 0.1  # step of the trajectory grid (finite differences)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Futures:
    """Post-processed futures of one scene.

    Attributes:
      agent_xy: (..., S, A, T, 2) positions in each agent's frame.
      scene_xy: (..., S, A, T, 2) scene frame.
      global_xy: (..., S, A, T, 2) global frame.
      global_heading: (..., S, A, T) global headings (rad).
      speed: (..., S, A, T) m/s.
      stationary: (..., S, A) bool, the stationary correction applied.
    """

    agent_xy: jax.Array
    scene_xy: jax.Array
    global_xy: jax.Array
    global_heading: jax.Array
    speed: jax.Array
    stationary: jax.Array


def _hold_heading(heading0, heading, slow):
    """Heading hold along the last axis.

    Args:
      heading0: (...,) heading of step 0 (last measured).
      heading: (..., T) candidate headings of steps 1..T.
      slow: (..., T) bool, step k keeps the heading of step k - 1.

    Returns:
      (..., T) held headings: each step takes the heading of the last non-slow step at or before it
      (step 0 if none).
    """
    t = heading.shape[-1]
    idx = jnp.arange(1, t + 1)
    src = jnp.where(slow, 0, jnp.broadcast_to(idx, slow.shape))  # 0 = step 0 (measured)
    src = jax.lax.cummax(src, axis=src.ndim - 1)
    full = jnp.concatenate([heading0[..., None], heading], axis=-1)
    return jnp.take_along_axis(full, src, axis=-1)


def postprocess(
    traj_agent,
    ctrl_agent,
    agent_origin,
    agent_theta,
    global_origin,
    global_theta,
    cfg: PostprocessConfig = PostprocessConfig(),
) -> Futures:
    """Post-processes sampled futures of one scene (jnp; jit/vmap friendly).

    Args:
      traj_agent: (S, A, T, 2) positions at 0.1 .. T/10 s in each agent's frame.
      ctrl_agent: (S, A, P, 2) future control points in the agent frame (c_0 = 0), or None for the
        sequence representation (then the stationary test uses the last trajectory point).
      agent_origin: (A, 2) measured current position in the scene frame.
      agent_theta: (A,) measured current heading in the scene frame.
      global_origin: (2,), global_theta: () scene -> global transform.
      cfg: switches and thresholds.

    Returns:
      Futures.
    """
    traj_agent = jnp.asarray(traj_agent)
    t = traj_agent.shape[-2]
    if cfg.heading_source == "derivative":
        if ctrl_agent is None:
            raise ValueError("heading_source='derivative' needs the control points")
        deg = ctrl_agent.shape[-2] - 1
        taus = polynomials.future_taus(polynomials.NUM_FUTURE_STEPS)[:t]
        vel = polynomials.evaluate(
            ctrl_agent, polynomials.basis(deg, taus, deriv=1, horizon=cfg.horizon)
        )
    elif cfg.heading_source == "finite_difference":
        prev = jnp.concatenate(
            [jnp.zeros_like(traj_agent[..., :1, :]), traj_agent[..., :-1, :]], axis=-2
        )
        vel = (traj_agent - prev) / cfg.dt
    else:
        raise ValueError(f"unknown heading_source {cfg.heading_source!r}")
    speed = jnp.sqrt(jnp.sum(vel**2, axis=-1))  # (S, A, T)
    s_dim, a_dim = traj_agent.shape[0], traj_agent.shape[1]
    base = jnp.broadcast_to((agent_theta + global_theta)[None, :], (s_dim, a_dim))  # (S, A)
    heading = jnp.arctan2(vel[..., 1], vel[..., 0]) + base[:, :, None]
    if cfg.enabled and cfg.heading_hold:
        heading = _hold_heading(base, heading, speed < cfg.hold_speed)
    if ctrl_agent is not None:
        disp = ctrl_agent[..., -1, :] - ctrl_agent[..., 0, :]
    else:
        disp = traj_agent[..., -1, :]
    stationary = jnp.sqrt(jnp.sum(disp**2, axis=-1)) <= cfg.stationary_dist  # (S, A)
    stationary = stationary & (cfg.enabled and cfg.stationary)
    traj = jnp.where(stationary[:, :, None, None], 0.0, traj_agent)
    heading = jnp.where(stationary[:, :, None], base[:, :, None], heading)
    scene_xy = geometry.from_frame(traj, agent_origin[None, :, None, :], agent_theta[None, :, None])
    global_xy = geometry.from_frame(scene_xy, global_origin, global_theta)
    return Futures(
        agent_xy=traj,
        scene_xy=scene_xy,
        global_xy=global_xy,
        global_heading=heading,
        speed=speed,
        stationary=stationary,
    )
