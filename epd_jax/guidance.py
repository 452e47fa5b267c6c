"""Controllable generation inside the one compiled sampler (issue 17): cost guidance on the x0
estimate and fixed agents by inpainting.

``GuidanceConfig`` (static: part of the compiled function) says which costs are compiled in, the
mode, the steps guided, the inner steps and the clip; ``GuideInputs`` (traced: a pytree with a
leading scene axis B) carries what may change between calls without a recompile: the cost
weights, each scene's ``guidance_costs.GuidanceScene``, goals and fixed-agent futures. The host
side builds ``GuideInputs`` from records and a ``GuidanceSpec`` (``guide_inputs``).

One guided DDIM step at (t, t_prev) (``guided_reverse_loop``), per scene, all S samples at once:

1. fixed agents: their rows of x_t are replaced by the forward-noised given future
   ``sqrt(abar_t) x0_fix + sqrt(1 - abar_t) x_T`` (their own initial noise, so the deterministic
   DDIM path of a fixed agent is the one that ends at x0_fix); the joint denoiser sees them and
   conditions every other agent on them (inpainting, as in RePaint / MotionDiffuser);
2. eps = network(x_t, t); x0 = (x_t - sqrt(1 - abar_t) eps) / sqrt(abar_t);
3. on guided steps, ``inner_steps`` times: y = x0_scale x0 (metres),
   ``dy = -grad_y C(y)`` with C the weighted cost sum over samples, clipped to ``max_step`` metres
   per (sample, agent) (the control-point-difference vector), x0 += dy / x0_scale; fixed agents'
   rows of dy are zero (they are not moved, but other agents are pushed away from them):
   * ``mode="x0"``: the gradient of the cost of the x0 estimate, C(y) with the denoiser output held
     fixed: no backward pass through the network (reconstruction guidance on x0);
   * ``mode="full"``: the gradient with respect to x_t through the denoiser, mapped to x0 by
     ``sqrt(abar_t)`` (exactly the x0 mode's update when eps does not depend on x_t); each inner
     step re-noises the corrected estimate with the same eps and differentiates the network there;
4. fixed agents' rows of x0 are set to x0_fix; x_{t_prev} = DDIM update from (x0, eps) (the
   network's eps is kept, so the correction moves the sample by ``sqrt(abar_prev) dx0``).

Weights are traced: a weight sweep is one compile. The correction is selected with ``where`` on
(some weight > 0), so a scene with weight 0 gets the unguided values (under the scenes' ``vmap``
a per-scene ``lax.cond`` would run both branches, so such a scene still pays for the gradient); a
batch whose weights are all 0 skips the costs altogether (``sampler.make_sample_fn``'s
``lax.cond``, outside the vmap): the unguided sampler bit for bit, at its cost. ``last_steps`` is
static: the reverse loop is two scans, the unguided steps first, so the steps that are not guided
never compute the cost.

Dimension names: B scenes, S samples, A agents, X diffused size, T future steps, G goals.
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
from typing import Any, Callable, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from epd_jax import diffusion, geometry, guidance_costs, polynomials, representation

MODES = ("x0", "full")
# Static cost parameters used unless a config sets them (BENCHMARKS "Guidance"): collision
# between each agent and its 6 nearest agents (the dense all-pairs cost and its gradient take
# ~1.2 s at S = 32, A = 50 on 2 CPU cores, about twice the whole unguided sampler; 6 neighbours
# ~90 ms), exact whenever every overlapping pair is among them; collision and off-road on every
# third step (0.3 s: two boxes that cross overlap for at least (L1 + L2) / v_rel, ~0.6 s at
# 15 m/s, and the futures are smooth polynomials), a third of the work.
DEFAULT_PARAMS = {
    "collision": {"neighbors": 6, "step_stride": 3},
    "offroad": {"step_stride": 3},
}
GOAL = "goal"  # the goal cost reads the GuideInputs' goals (not a static parameter)


def _register(cls):
    names = [f.name for f in dataclasses.fields(cls)]
    return jax.tree_util.register_dataclass(cls, data_fields=names, meta_fields=[])


def _freeze(params: Mapping[str, Mapping[str, Any]] | None) -> tuple:
    """{cost: {key: value}} -> a hashable, sorted tuple of tuples."""
    if not params:
        return ()
    return tuple(sorted((str(c), tuple(sorted(dict(kw).items()))) for c, kw in params.items()))


@dataclasses.dataclass(frozen=True)
class GuidanceConfig:
    """The static half of guidance (compiled into the sampler).

    Attributes:
      costs: names of ``guidance_costs.COSTS`` compiled in (weights come with each call).
      mode: ``"x0"`` or ``"full"`` (module docstring, step 3).
      last_steps: guide only the last k reverse steps (None: every step).
      inner_steps: correction iterations per guided step.
      max_step: clip (m) of each correction per (sample, agent); None: no clip.
      cost_params: ``{cost: {keyword: value}}`` static keyword arguments of the costs (e.g.
        ``{"speed": {"limit": 15.0}, "offroad": {"margin": 0.5}}``), frozen to a tuple.
      fix_agents: compile in fixed agents (the ``GuideInputs`` say which and their futures).
      max_goals: G, goals per scene (padded; unused goals are off).
    """

    costs: tuple[str, ...] = ()
    mode: str = "x0"
    last_steps: int | None = None
    inner_steps: int = 1
    max_step: float | None = 1.0
    cost_params: Any = ()
    fix_agents: bool = False
    max_goals: int = 1

    def __post_init__(self):
        costs = (self.costs,) if isinstance(self.costs, str) else tuple(self.costs)
        object.__setattr__(self, "costs", tuple(str(c) for c in costs))
        if isinstance(self.cost_params, Mapping):
            object.__setattr__(self, "cost_params", _freeze(self.cost_params))
        unknown = sorted(set(self.costs) - set(guidance_costs.COSTS))
        if unknown:
            raise ValueError(
                f"unknown guidance cost(s) {unknown}; registered: {sorted(guidance_costs.COSTS)}"
            )
        if len(set(self.costs)) != len(self.costs):
            raise ValueError(f"guidance costs named twice: {list(self.costs)}")
        bad_params = sorted({c for c, _ in self.cost_params} - set(self.costs))
        if bad_params:
            raise ValueError(f"parameters for cost(s) {bad_params} that are not guided")
        if GOAL in {c for c, _ in self.cost_params}:
            raise ValueError("goal parameters come with the goals (GuidanceSpec.goals), not here")
        for cost, kw in self.cost_params:
            accepted = set(inspect.signature(guidance_costs.COSTS[cost]).parameters) - {
                "futures",
                "scene",
            }
            bad = sorted({k for k, _ in kw} - accepted)
            if bad:
                raise ValueError(
                    f"cost {cost!r} has no parameter(s) {bad}; it takes {sorted(accepted)}"
                )
        if self.mode not in MODES:
            raise ValueError(f"guidance mode must be one of {MODES}, got {self.mode!r}")
        if int(self.inner_steps) < 1:
            raise ValueError(f"guidance inner_steps must be >= 1, got {self.inner_steps}")
        if self.last_steps is not None and int(self.last_steps) < 1:
            raise ValueError(f"guidance last_steps must be >= 1 or None, got {self.last_steps}")
        if self.max_step is not None and not float(self.max_step) > 0:
            raise ValueError(f"guidance max_step must be > 0 or None, got {self.max_step}")
        if int(self.max_goals) < 1:
            raise ValueError(f"guidance max_goals must be >= 1, got {self.max_goals}")

    @property
    def params(self) -> dict[str, dict[str, Any]]:
        """Static keyword arguments per guided cost: ``DEFAULT_PARAMS`` under ``cost_params``."""
        given = {c: dict(kw) for c, kw in self.cost_params}
        return {
            c: {**DEFAULT_PARAMS.get(c, {}), **given.get(c, {})}
            for c in self.costs
            if c in given or c in DEFAULT_PARAMS
        }

    @property
    def guides(self) -> bool:
        """Whether any cost is compiled in."""
        return bool(self.costs)

    def to_dict(self) -> dict:
        return {
            "costs": list(self.costs),
            "mode": self.mode,
            "last_steps": self.last_steps,
            "inner_steps": int(self.inner_steps),
            "max_step": self.max_step,
            "cost_params": self.params,
            "fix_agents": bool(self.fix_agents),
            "max_goals": int(self.max_goals),
        }


@_register
@dataclasses.dataclass(frozen=True)
class GuideInputs:
    """The traced half of guidance, (B, ...) per field (one scene inside the vmap).

    Attributes:
      weights: (B, C) float32, one per ``GuidanceConfig.costs`` entry.
      scene: ``guidance_costs.GuidanceScene`` with leading B.
      goal_agent: (B, G) int32 agent rows; goal_xy: (B, G, 2) float32 scene frame (m);
      goal_step: (B, G) int32 future step index (59 = 6 s); goal_on: (B, G) bool.
      fix_mask: (B, A) bool fixed agents; fix_x0: (B, A, X) float32 their diffused variable in
        metres (the representation's x0: agent-frame control-point differences or per-step
        displacements), 0 elsewhere.
    """

    weights: Any
    scene: Any
    goal_agent: Any
    goal_xy: Any
    goal_step: Any
    goal_on: Any
    fix_mask: Any
    fix_x0: Any


# --------------------------------------------------------------------------------------------
# Device side
# --------------------------------------------------------------------------------------------


def scene_futures(x0_m, agent_pos, agent_heading, model_cfg) -> dict:
    """Scene-frame ``traj`` (S, A, T, 2), ``heading`` (S, A, T), its unit vectors ``heading_dir``
    (S, A, T, 2) and ``vel`` (S, A, T, 2) of sampled x0 in metres (S, A, X), for the costs.
    Headings are atan2 of the velocity with a zero-velocity guard (0 there, zero gradient), so
    stopped agents do not make the gradient NaN; ``heading_dir`` is the same direction as
    v / |v| (the current heading where stopped), which the box costs read instead of cos / sin
    of the angle: fused by XLA into the costs' consumers, the atan2 alone took 1.7 ms of each
    cost gradient in a profile of the guided sampler on S1 (session 16, BENCHMARKS "Guidance at
    the last step")."""
    dec = representation.of(model_cfg).decode(x0_m)
    traj_a, vel_a = dec["traj"], dec["vel"]
    vx, vy = vel_a[..., 0], vel_a[..., 1]
    sq = vx * vx + vy * vy
    moving = sq > 1e-12
    head_a = jnp.arctan2(jnp.where(moving, vy, 0.0), jnp.where(moving, vx, 1.0))
    inv = jax.lax.rsqrt(jnp.where(moving, sq, 1.0))
    ca, sa = jnp.where(moving, vx * inv, 1.0), jnp.where(moving, vy * inv, 0.0)
    th = agent_heading.astype(x0_m.dtype)[None, :, None]
    org = agent_pos.astype(x0_m.dtype)[None, :, None, :]
    ct, st = jnp.cos(th), jnp.sin(th)  # (1, A, 1): one per agent, rotated by hand below
    return {
        "traj": geometry.from_frame(traj_a, org, th),
        "heading": head_a + th,
        "heading_dir": jnp.stack([ct * ca - st * sa, st * ca + ct * sa], axis=-1),
        "vel": geometry.rotate(vel_a, th),
    }


def goal_cost(futures, g: GuideInputs):
    """(S,) sum over the goals that are on of |p_agent(step) - xy|^2 / 2 (m^2).

    Squared, not the distance: its gradient is the error itself, so repeated corrections
    (inner steps, later steps) shrink it geometrically; the distance's gradient is a unit vector
    whatever the error, so clipped steps of fixed length overshoot and oscillate around the goal
    (measured on the reference model: 5 inner steps left the 6 s positions 2-4.5 m off a goal that
    one step per DDIM step brought to within ~1 m). With the polynomial representation the end
    point is the sum of the 6 control-point differences, so a weight w moves it by 6 w times the
    error per correction (w < 1/3 converges; 1/6 lands in one step, before the clip)."""
    traj = futures["traj"]
    p = traj[:, g.goal_agent, g.goal_step]  # (S, G, 2)
    diff = jnp.where(g.goal_on[None, :, None], p - g.goal_xy[None].astype(traj.dtype), 0.0)
    return 0.5 * jnp.sum(diff * diff, axis=(-2, -1))


def weighted_cost(futures, g: GuideInputs, gcfg: GuidanceConfig):
    """(S,) the weighted cost of one scene's futures."""
    params = gcfg.params
    traj = futures["traj"]
    total = jnp.zeros(traj.shape[:1], traj.dtype)
    for i, name in enumerate(gcfg.costs):
        if name == GOAL:
            c = goal_cost(futures, g)
        else:
            c = guidance_costs.COSTS[name](futures, g.scene, **params.get(name, {}))
        total = total + g.weights[i].astype(traj.dtype) * c
    return total


def _clip(dy, max_step):
    """Scales each (sample, agent) update vector (..., X) to at most ``max_step`` in norm."""
    if max_step is None:
        return dy
    sq = jnp.sum(dy * dy, axis=-1, keepdims=True)
    norm = guidance_costs._safe_sqrt(sq)
    scale = jnp.where(norm > max_step, max_step / jnp.where(norm > 0, norm, 1.0), 1.0)
    return dy * scale


def _finite(x):
    return jnp.where(jnp.isfinite(x), x, 0.0)


def guided_reverse_loop(
    sched: diffusion.Schedule,
    dcfg,
    eps_fn: Callable,
    x_T,
    num_steps: int,
    gcfg: GuidanceConfig,
    g: GuideInputs,
    *,
    cost_fn: Callable,
    x0_scale: float,
    key=None,
):
    """``diffusion.reverse_loop`` with guidance and fixed agents (module docstring), DDIM only.

    Args:
      sched, dcfg, eps_fn, x_T, num_steps, key: as ``diffusion.reverse_loop`` (x_T (S, A, X)).
      gcfg: the static guidance settings; g: one scene's ``GuideInputs`` (no B axis).
      cost_fn: ``cost_fn(y) -> (S,)`` the weighted cost of x0 in metres (S, A, X).
      x0_scale: metres per diffusion unit.

    Returns:
      (S, A, X) x0 in diffusion units; fixed agents' rows hold x0_fix / x0_scale.
    """
    if dcfg.sampler != "ddim":
        raise ValueError("guided sampling runs the DDIM sampler (diffusion.sampler='ddim')")
    ts, tps = diffusion.sampler_timesteps(dcfg, num_steps)
    n = len(ts)
    first = 0 if gcfg.last_steps is None else max(0, n - int(gcfg.last_steps))
    stochastic = dcfg.eta > 0.0
    if stochastic and key is None:
        raise ValueError(f"sampler with eta={dcfg.eta} needs a PRNG key")
    scale = float(x0_scale)
    fix = g.fix_mask[None, :, None] if gcfg.fix_agents else None  # (1, A, 1)
    x0_fix = (g.fix_x0 / scale).astype(x_T.dtype)[None] if gcfg.fix_agents else None
    movable = (
        jnp.ones_like(x_T[..., :1], bool)
        if fix is None
        else jnp.broadcast_to(~fix, x_T[..., :1].shape)
    )

    def y_cost(y):  # metres -> scalar (samples are independent: the sum's gradient is per sample)
        return jnp.sum(cost_fn(y))

    def correct(x0, dy):
        return x0 + jnp.where(movable, _clip(_finite(dy), gcfg.max_step), 0.0) / scale

    def through_denoiser(x_in, t, abar):
        """(d C(x0(x_t)) / d x_t at x_in, eps(x_in), x0(x_in)): one forward and one backward pass
        of the network (``jax.vjp``; differentiating C(x0(x_t)) with ``jax.grad`` would run the
        forward pass again beside the one that gives eps). x0 = (x_t - sqrt(1 - abar) eps(x_t)) /
        sqrt(abar), so dC/dx_t = (g - sqrt(1 - abar) J_eps^T g) / sqrt(abar), g = dC/dx0."""
        e, eps_vjp = jax.vjp(lambda xt: eps_fn(xt, t), x_in)
        x0_at = diffusion.ddim_x0(sched, x_in, t, e)
        g0 = scale * jax.grad(y_cost)(scale * x0_at)
        (back,) = eps_vjp(g0)
        return (g0 - jnp.sqrt(1.0 - abar) * back) / jnp.sqrt(abar), e, x0_at

    def body(x, inp, guided: bool):
        i, t, t_prev = inp
        if fix is not None:
            x = jnp.where(fix, diffusion.q_sample(sched, x0_fix, t, x_T), x)
        full = guided and gcfg.mode == "full"
        if full:  # the first inner step's forward pass gives eps
            abar = diffusion._at(sched.alphas_cumprod, t, x)
            grad_xt, eps, x0 = through_denoiser(x, t, abar)
        else:
            eps = eps_fn(x, t)
            x0 = diffusion.ddim_x0(sched, x, t, eps)
        if guided:
            x0g, eps_g = x0, eps
            for k in range(int(gcfg.inner_steps)):
                if gcfg.mode == "x0":
                    dy = -jax.grad(y_cost)(scale * x0g)
                    x0g = correct(x0g, dy)
                else:  # through the denoiser: d C(x0(x_t)) / d x_t
                    if k > 0:  # the corrected estimate re-noised with the same eps
                        x_in = diffusion.q_sample(sched, x0g, t, eps_g)
                        grad_xt, eps_g, x0_at = through_denoiser(x_in, t, abar)
                    else:
                        x0_at = x0
                    # dx0 = -sqrt(abar) grad_xt / scale^2, i.e. dy = -sqrt(abar) grad_xt / scale
                    x0g = correct(x0_at, -jnp.sqrt(abar) * grad_xt / scale)
            use = jnp.any(g.weights > 0)
            x0 = jnp.where(use, x0g, x0)
            eps = jnp.where(use, eps_g, eps)
        if fix is not None:
            x0 = jnp.where(fix, x0_fix, x0)
        z = (
            diffusion.row_normal(jax.random.fold_in(key, i), x.shape, x.dtype)
            if stochastic
            else None
        )
        return diffusion.ddim_step_from_x0(sched, x0, eps, t, t_prev, dcfg.eta, z), None

    xs = (jnp.arange(n, dtype=jnp.int32), jnp.asarray(ts), jnp.asarray(tps))
    # Two scans, not one with a per-step switch: the steps before the guided ones never compute
    # the cost gradient (a `where` on the step index would compute it and throw it away).
    split = first if gcfg.guides else n
    x0 = x_T
    with jax.named_scope("guided_reverse_loop"):
        for lo, hi, guided in ((0, split, False), (split, n, True)):
            if hi > lo:
                part = jax.tree.map(lambda a, lo=lo, hi=hi: a[lo:hi], xs)
                x0, _ = jax.lax.scan(functools.partial(body, guided=guided), x0, part)
    if fix is not None:  # the last step lands at t = 0, not exactly on x0_fix
        x0 = jnp.where(fix, x0_fix, x0)
    return x0


# --------------------------------------------------------------------------------------------
# Host side: records + a spec -> GuideInputs
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Goal:
    """A goal: ``agent`` is an agent id of the scene, or ``"focal"`` / ``"av"``; ``xy`` in the
    global frame (m); ``t`` seconds after the current step (None: 6 s, the end)."""

    agent: str
    xy: tuple[float, float]
    t: float | None = None


@dataclasses.dataclass(frozen=True)
class GuidanceSpec:
    """Everything a guided run needs besides the model: the static config, the weights, goals
    and fixed agents.

    Attributes:
      config: ``GuidanceConfig``.
      weights: cost name -> weight (every cost of ``config.costs``; missing ones are 0).
      goals: ``Goal`` list (applied to every scene that has the agent; others: goal off).
      fix: agent ids (or ``"focal"`` / ``"av"``) held on a given future; a scene without one of
        them samples it freely (the output's fix mask says which were held).
      fix_from: ``"log"`` (the record's logged future, as the training target) or the given
        futures ``{scenario_id: {agent_id: (60, 2) global positions}}`` (``load_fixed_futures``);
        with these and no ``fix``, every agent they hold is fixed in its scene.
    """

    config: GuidanceConfig
    weights: Mapping[str, float] = dataclasses.field(default_factory=dict)
    goals: tuple[Goal, ...] = ()
    fix: tuple[str, ...] = ()
    fix_from: Any = "log"

    def __post_init__(self):
        unknown = sorted(set(self.weights) - set(self.config.costs))
        if unknown:
            raise ValueError(f"weights for cost(s) {unknown} not in the guidance config's costs")
        if self.goals and GOAL not in self.config.costs:
            raise ValueError("goals given but the 'goal' cost is not guided")
        if len(self.goals) > self.config.max_goals:
            raise ValueError(f"{len(self.goals)} goals > GuidanceConfig.max_goals")
        if (self.fix or not isinstance(self.fix_from, str)) and not self.config.fix_agents:
            raise ValueError("fixed agents given but GuidanceConfig.fix_agents is off")
        if isinstance(self.fix_from, str) and self.fix_from != "log":
            raise ValueError(f"fix_from must be 'log' or loaded futures, got {self.fix_from!r}")

    def with_weights(self, weights: Mapping[str, float]) -> "GuidanceSpec":
        return dataclasses.replace(self, weights=dict(weights))


class GuidanceError(ValueError):
    """A goal or fixed agent that does not fit a scene (names the scene and the agent)."""


def agent_row(record: Mapping[str, Any], agent: str) -> int | None:
    """Row of ``agent`` (an id, ``"focal"`` or ``"av"``) in a record, None when absent."""
    if agent in ("focal", "av"):
        key = "focal_index" if agent == "focal" else "av_index"
        r = int(np.asarray(record[key]))
        return r if r >= 0 and bool(np.asarray(record["agent_valid"])[r]) else None
    ids = [str(x) for x in np.asarray(record["agent_ids"]).tolist()]
    valid = np.asarray(record["agent_valid"], bool)
    for r, a in enumerate(ids):
        if a == str(agent) and valid[r]:
            return r
    return None


def logged_x0(record: Mapping[str, Any], model_cfg) -> np.ndarray:
    """(A, X) the record's logged future as the diffused variable in metres (the training
    target: the fitted future control points in the agent frame, as differences)."""
    return np.asarray(representation.of(model_cfg).inputs(record)["x0"], np.float32)


def trajectory_to_x0(traj_global, record, row: int, model_cfg) -> np.ndarray:
    """(X,) the diffused variable of agent ``row`` for a given global future (T, 2) at 10 Hz:
    polynomial: the least-squares control points (c0 = the current position) of the future
    basis; sequence: the per-step displacements."""
    traj = np.asarray(traj_global, np.float64)
    t = model_cfg.fut_steps
    if traj.shape != (t, 2):
        raise GuidanceError(f"fixed future of shape {traj.shape}, expected ({t}, 2)")
    scene = geometry.to_frame(
        traj, np.asarray(record["global_origin"], np.float64), float(record["global_theta"])
    )
    cur = np.asarray(record["agent_x"], np.float64)[row, -1]
    local = geometry.to_frame(scene, cur[:2], float(cur[2]))  # (T, 2) agent frame
    if model_cfg.representation == "sequence":
        prev = np.concatenate([np.zeros((1, 2)), local[:-1]], 0)
        return polynomials.flatten_interleaved(local - prev).astype(np.float32)
    basis = np.asarray(polynomials.future_basis(t, model_cfg.fut_degree), np.float64)  # (T, P)
    # c0 = 0 (the current position): solve for c1..cP in the least-squares sense
    sol, *_ = np.linalg.lstsq(basis[:, 1:], local, rcond=None)
    cps = np.concatenate([np.zeros((1, 2)), sol], 0)
    return polynomials.flatten_interleaved(polynomials.ctrl_to_deltas(cps)).astype(np.float32)


def load_fixed_futures(path) -> dict[str, dict[str, np.ndarray]]:
    """Given futures from an .npz with ``scenario_id`` (N,), ``agent_id`` (N,) and ``traj``
    (N, 60, 2) global-frame positions at 10 Hz (0.1 .. 6 s): ``{scenario_id: {agent_id: traj}}``
    (``guide_inputs`` fits them to the representation, ``trajectory_to_x0``).

    Raises:
      GuidanceError: not an npz, a missing key, a wrong shape or a non-finite value (named).
    """
    try:
        with np.load(path, allow_pickle=False) as z:
            sids = [str(s) for s in z["scenario_id"].tolist()]
            aids = [str(a) for a in z["agent_id"].tolist()]
            trajs = np.asarray(z["traj"], np.float64)
    except KeyError as e:
        raise GuidanceError(f"{path}: missing array {e} (needs scenario_id, agent_id, traj)") from e
    except (OSError, ValueError) as e:
        raise GuidanceError(f"{path}: not a readable .npz ({e})") from e
    if trajs.ndim != 3 or trajs.shape[2] != 2 or not (len(sids) == len(aids) == len(trajs)):
        raise GuidanceError(
            f"{path}: traj of shape {trajs.shape} for {len(sids)} scenario ids and "
            f"{len(aids)} agent ids, expected (N, 60, 2) and N of each"
        )
    if not np.all(np.isfinite(trajs)):
        raise GuidanceError(f"{path}: traj holds non-finite values")
    out: dict[str, dict[str, np.ndarray]] = {}
    for sid, aid, tr in zip(sids, aids, trajs):
        out.setdefault(sid, {})[aid] = tr
    return out


def fixed_agents(record: Mapping[str, Any], spec: GuidanceSpec) -> dict[int, tuple]:
    """The agents ``spec`` holds in this scene: ``{row: (agent id, given global future (60, 2)
    or None for the log)}``.

    * ``fix_from="log"``: every ``fix`` id the scene has (``"focal"`` / ``"av"`` included) is
      held on its logged future; ids the scene does not have are sampled freely (several scenes
      share one list); an id whose future is not fully logged is refused (its "future" would be
      a partial fit).
    * given futures: the scene's entries (only those named by ``fix`` when it is given;
      ``"focal"`` / ``"av"`` match the futures keyed by those agents' ids); a scene without
      entries is not conditioned.

    Raises:
      GuidanceError: a given future for an agent the scene does not have, a ``fix`` id with no
        given future in a scene that has given futures, or a partially logged future.
    """
    sid = str(record["scenario_id"])
    rows: dict[int, tuple] = {}
    if spec.fix_from == "log":
        full = np.all(np.asarray(record["agent_y_mask"], bool), axis=-1)
        for aid in spec.fix:
            row = agent_row(record, aid)
            if row is None:
                continue
            if not full[row]:
                raise GuidanceError(
                    f"scene {sid}: fixed agent {aid!r} has no fully logged future to hold"
                )
            rows[row] = (aid, None)
        return rows
    given = dict(spec.fix_from.get(sid, {}))
    if not given:
        return rows
    for aid, traj in given.items():
        row = agent_row(record, aid)
        if row is None:
            raise GuidanceError(f"scene {sid}: fixed agent {aid!r} is not a valid agent")
        rows[row] = (aid, traj)
    if spec.fix:
        wanted = {agent_row(record, aid): aid for aid in spec.fix}
        missing = [aid for r, aid in wanted.items() if r is None or r not in rows]
        if missing:
            raise GuidanceError(f"scene {sid}: no given future for fixed agent(s) {missing}")
        rows = {r: v for r, v in rows.items() if r in wanted}
    return rows


_EDGE_FIELDS = ("edge_start", "edge_end", "edge_valid", "edge_prev", "edge_next")
_EDGE_FIELDS += ("edge_convex_prev", "edge_convex_next")


def _pad_segments(scene, n: int):
    """A ``GuidanceScene`` with its road-edge segment axis padded (or cut: only padding) to n."""
    g = len(scene.edge_valid)
    if int(np.sum(scene.edge_valid[n:])) > 0:
        raise ValueError(f"{int(np.sum(scene.edge_valid))} road-edge segments do not fit {n}")
    out = {}
    for name in _EDGE_FIELDS:
        x = np.asarray(getattr(scene, name))[:n]
        fill = -1 if name in ("edge_prev", "edge_next") else 0
        out[name] = np.pad(x, [(0, max(0, n - g))] + [(0, 0)] * (x.ndim - 1), constant_values=fill)
    return dataclasses.replace(scene, **out)


SCENE_CACHE_SIZE = 256  # GuidanceScenes a scene_cache keeps (one tile table: up to ~8 MB)


def _scene_of(record: Mapping[str, Any], cache: dict | None, tiles: bool):
    """``guidance_costs.guidance_scene(record)`` (search tiles only when ``tiles``: only the
    off-road cost reads them), through ``cache`` when one is given: the last
    ``SCENE_CACHE_SIZE`` scenes, oldest dropped first, so a long evaluation does not hold every
    scene's tables."""
    n_tiles = guidance_costs.EDGE_TILES if tiles else None
    if cache is None:
        return guidance_costs.guidance_scene(record, tiles=n_tiles)
    key = (
        str(record.get("scenario_id")),
        len(record["agent_valid"]),
        np.shape(record["map_cps"])[0],
        n_tiles,
    )
    if key not in cache:
        while len(cache) >= SCENE_CACHE_SIZE:
            cache.pop(next(iter(cache)))
        cache[key] = guidance_costs.guidance_scene(record, tiles=n_tiles)
    return cache[key]


def _pad_tiles(scene, k: int):
    """A ``GuidanceScene`` with its search-tile candidate axis padded with -1 to k."""
    cand = np.asarray(scene.edge_tile_cand, np.int32)
    widths = [(0, 0), (0, 0), (0, k - cand.shape[-1])]
    return dataclasses.replace(scene, edge_tile_cand=np.pad(cand, widths, constant_values=-1))


def guide_inputs(
    records: Sequence[Mapping[str, Any]],
    spec: GuidanceSpec,
    model_cfg,
    *,
    n_segments: int | None = None,
    scene_cache: dict | None = None,
) -> GuideInputs:
    """The stacked ``GuideInputs`` of a batch of records (as the sampler sees them: already cut
    to their bucket). Road-edge segments are padded to ``n_segments`` (default: the batch's
    largest, rounded up to a power of two >= 256, so a data set compiles a few shapes; 0 when no
    scene of the batch has a road edge: the off-road cost then compiles to nothing), the search
    tiles' candidate lists to the batch's longest, rounded up to a power of two.

    ``scene_cache``: a dict that keeps the last ``SCENE_CACHE_SIZE`` records' ``GuidanceScene``
    (keyed by scenario id and padded sizes) across calls, e.g. across the weights of a sweep
    (building one merges the road edges and, when the off-road cost is guided, the search
    tiles: ~0.3-4 s per real scene).

    Raises:
      GuidanceError: a given future (``fix_from`` futures) for an agent its scene does not have.
    """
    cfg = spec.config
    weights = np.asarray([float(spec.weights.get(c, 0.0)) for c in cfg.costs], np.float32)
    scenes = [_scene_of(r, scene_cache, "offroad" in cfg.costs) for r in records]
    if n_segments is None:
        n_real = max(int(np.sum(sc.edge_valid)) for sc in scenes)
        n_segments = 0 if n_real == 0 else max(256, 1 << int(np.ceil(np.log2(n_real))))
    k_real = max(int(np.shape(sc.edge_tile_cand)[-1]) for sc in scenes)
    k_pad = 0 if n_segments == 0 or k_real == 0 else 1 << int(np.ceil(np.log2(k_real)))
    scenes = [_pad_tiles(_pad_segments(sc, n_segments), k_pad) for sc in scenes]
    x_dim = representation.of(model_cfg).x_dim
    g_n = cfg.max_goals
    rows = {k: [] for k in ("goal_agent", "goal_xy", "goal_step", "goal_on", "fix_mask", "fix_x0")}
    t_steps = model_cfg.fut_steps
    for rec in records:
        a = len(rec["agent_valid"])
        ga, gxy = np.zeros(g_n, np.int32), np.zeros((g_n, 2), np.float32)
        gs, gon = np.full(g_n, t_steps - 1, np.int32), np.zeros(g_n, bool)
        for k, goal in enumerate(spec.goals):
            row = agent_row(rec, goal.agent)
            if row is None:
                continue
            ga[k], gon[k] = row, True
            gxy[k] = geometry.to_frame(
                np.asarray(goal.xy, np.float64),
                np.asarray(rec["global_origin"], np.float64),
                float(rec["global_theta"]),
            )
            if goal.t is not None:
                gs[k] = int(np.clip(round(goal.t / guidance_costs.DT) - 1, 0, t_steps - 1))
        fmask, fx0 = np.zeros(a, bool), np.zeros((a, x_dim), np.float32)
        held = fixed_agents(rec, spec)
        logged = logged_x0(rec, model_cfg) if any(tr is None for _, tr in held.values()) else None
        for row, (_, traj) in held.items():
            fx0[row] = logged[row] if traj is None else trajectory_to_x0(traj, rec, row, model_cfg)
            fmask[row] = True
        for k, v in zip(rows, (ga, gxy, gs, gon, fmask, fx0)):
            rows[k].append(v)
    stacked_scene = jax.tree.map(lambda *xs: np.stack(xs), *scenes)
    return GuideInputs(
        weights=np.broadcast_to(weights, (len(records), len(weights))).copy(),
        scene=stacked_scene,
        **{k: np.stack(v) for k, v in rows.items()},
    )
