"""Training: cumulative-noise loss, AdamW with the original groups and schedule, the jitted update step,
validation and data-parallel placement (reference-notes §6.2-6.3, §7, §9.7).

The update step is built once by ``make_train_step(graphdef, tx, cfg)`` and has the big_vision form
``update(state, batch, base_key) -> (state, metrics)``: jitted, the state donated, randomness from
``fold_in(base_key, state.step)`` so nothing rng-related is carried. ``batch`` is the record fields
the network reads, stacked over B scenes (``features.stack_fields``: what the loader yields); the
model inputs are built from them inside the compiled step (``features.batch_inputs``), so a batch
crosses to the device once, as the loader stacked it. ``scene_loss_terms`` / ``batched_terms`` take
model inputs (``features.model_inputs`` keys).

Dimension names: B scenes, A agents, X diffused size (12), TF future steps.

References: Yao et al., "EP-Diffuser", IEEE RA-L 2025.
"""

from __future__ import annotations

from typing import Any, Callable, Mapping

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from epd_jax import diffusion, features, polynomials
from epd_jax.config import Config, TrainConfig
from epd_jax.representation import of as representation_of

DATA_AXIS = "data"


@flax.struct.dataclass
class TrainState:
    """Everything a resumed run needs besides the data cursor.

    Attributes:
      step: () int32, number of updates applied.
      params: nnx.State of the model's ``nnx.Param`` variables.
      rest: nnx.State of the model's other variables (empty for EP-Diffuser; kept for generality).
      opt_state: optax state of ``tx``.
      ema_params: EMA of ``params`` or None (the original uses none).
      base_key: (2,) uint32 raw key data of the run's base PRNG key.
    """

    step: jax.Array
    params: Any
    rest: Any
    opt_state: Any
    ema_params: Any
    base_key: jax.Array


# ----------------------------------------------------------------------------------------------
# Learning-rate schedule and optimizer (reference-notes §7)
# ----------------------------------------------------------------------------------------------


def epoch_lr(epoch, tcfg: TrainConfig):
    """LR at a (possibly fractional) epoch index e = 0..epochs-1.

    Warmup: ``lr (f + (1 - f) e / (W - 1))`` for e < W (f = 0.1, W = 10 gives lr (e + 1) / 10);
    then cosine to the floor over the remaining ``epochs - W`` epochs:
    ``floor + (lr - floor) (1 + cos(pi (e - W) / (epochs - W))) / 2``.
    """
    lr, w, f, floor = tcfg.lr, tcfg.warmup_epochs, tcfg.warmup_start_factor, tcfg.lr_floor
    e = jnp.asarray(epoch, jnp.float32)
    # Clamped at lr: the per-step variant reads fractional e in (W - 1, W), where the unclamped ramp
    # would overshoot (1.45 lr just before e = 3 for W = 3); clamped, it interpolates the epoch values.
    warm = lr * jnp.minimum(f + (1.0 - f) * e / max(w - 1, 1), 1.0)
    span = max(tcfg.epochs - w, 1)
    cos = floor + (lr - floor) * 0.5 * (1.0 + jnp.cos(jnp.pi * (e - w) / span))
    return jnp.where(e < w, warm, cos) if w > 0 else cos


def make_lr_schedule(tcfg: TrainConfig, steps_per_epoch: int) -> Callable:
    """optax schedule: count (updates done) -> LR, stepped per epoch (original) or per step."""
    if steps_per_epoch < 1:
        raise ValueError(f"steps_per_epoch must be >= 1, got {steps_per_epoch}")
    if tcfg.schedule_granularity == "epoch":
        return lambda count: epoch_lr(count // steps_per_epoch, tcfg)
    if tcfg.schedule_granularity == "step":
        return lambda count: epoch_lr(jnp.asarray(count, jnp.float32) / steps_per_epoch, tcfg)
    raise ValueError(
        f"TrainConfig.schedule_granularity must be 'epoch' or 'step', "
        f"got {tcfg.schedule_granularity!r}"
    )


# Parameter names in the decay group: nnx.Linear kernels, and the stacked per-dimension Linear weights
# of layers.FourierEmbedding (torch Linear weights there too). Frequencies ("freqs"), embeddings,
# LayerNorm scales and all biases are in the no-decay group (reference-notes §7).
DECAY_NAMES = ("kernel", "w1", "w2")


def _param_name(path) -> str:
    """Name of a parameter: the last dict key of its path (skipping Variable ``.value``)."""
    keys = [e.key for e in path if isinstance(e, jax.tree_util.DictKey)]
    return str(keys[-1]) if keys else ""


def decay_mask(params):
    """Pytree of bools over ``params``: True on the Linear weights (the original's decay group)."""
    return jax.tree_util.tree_map_with_path(
        lambda path, _: _param_name(path) in DECAY_NAMES, params
    )


def make_optimizer(tcfg: TrainConfig, steps_per_epoch: int) -> optax.GradientTransformation:
    """AdamW(b1, b2, eps) with the §7 schedule and the kernel-only weight-decay mask."""
    schedule = make_lr_schedule(tcfg, steps_per_epoch)
    tx = optax.adamw(
        schedule,
        b1=tcfg.b1,
        b2=tcfg.b2,
        eps=tcfg.adam_eps,
        weight_decay=tcfg.weight_decay,
        mask=decay_mask,
    )
    return _WithSchedule(tx.init, tx.update, schedule)


# ----------------------------------------------------------------------------------------------
# Loss (reference-notes §6.2-6.3)
# ----------------------------------------------------------------------------------------------


def cumulative_noise_sq(eps_hat, eps):
    """Per-agent sum of squared errors of the cumulative noise on control points.

    Both (..., X) vectors are read as (..., X/2, 2) displacement vectors and cumulatively summed over
    the X/2 vectors (per coordinate) before the difference is squared.

    Returns:
      (...) sums over the X elements.
    """
    d = polynomials.unflatten_interleaved(eps_hat - eps)
    return jnp.sum(jnp.cumsum(d, axis=-2) ** 2, axis=(-2, -1))


def scene_loss_terms(
    model,
    inputs: Mapping[str, jax.Array],
    key,
    sched: diffusion.Schedule,
    cfg: Config,
    deterministic: bool = False,
    t=None,
):
    """Denoising terms of ONE scene (the reference's training forward, reference-notes §6.2).

    Args:
      model: an ``EPDiffuser``.
      inputs: one scene's ``features.model_inputs`` (x0 (A, X), loss_mask (A,), ...).
      key: PRNG key of this scene (t, eps, dropout).
      sched: the schedule.
      cfg: full config.
      deterministic: dropout off (validation).
      t: optional int steps, a scalar or (A,) (the same for every draw); default uniform per agent
        and draw in [train_t_min, train_t_max].

    With ``train.noise_draws = K > 1`` every agent gets K independent (t, eps) draws that share
    ONE encoder pass (the denoiser's leading sample axis); ``sq`` is then the per-agent mean over
    the draws, so the loss keeps its meaning and its expectation (K = 1 is the original, bit for
    bit). The encoder (the dense edge embeddings) is most of a step's cost, so K draws give K
    times the denoising terms per scene at a small fraction of K times the cost.

    Returns:
      dict: sq (A,) per-agent cumulative squared error of the output (eps, or v with
        ``model.prediction = "v"``) summed over X (mean over the K draws); mask (A,) float;
        x0_hat (A, X) one-step estimate (of the first draw).
    """
    dcfg = cfg.diffusion
    x0 = inputs["x0"]
    num_agents, x_dim = x0.shape
    draws = int(cfg.train.noise_draws)
    if draws < 1:
        raise ValueError(f"train.noise_draws must be >= 1, got {draws}")
    k_t, k_eps, k_enc, k_den = jax.random.split(key, 4)
    if t is None:
        t = jax.random.randint(k_t, (draws * num_agents,), dcfg.train_t_min, dcfg.train_t_max + 1)
    t = jnp.asarray(t, jnp.int32)
    t = jnp.broadcast_to(t.reshape(-1, num_agents) if t.ndim else t, (draws, num_agents))  # (K, A)
    eps = jax.random.normal(k_eps, (draws, num_agents, x_dim), x0.dtype)
    scale = cfg.model.x0_scale  # diffusion units (ModelConfig.x0_scale; 1.0 = metres, the original)
    z0 = jnp.broadcast_to(x0[None] / scale, (draws,) + x0.shape)
    x_t = diffusion.q_sample(sched, z0, t, eps)
    enc = model.encode(inputs, deterministic=deterministic, rngs=k_enc)
    out = model.denoise(enc, x_t, t, deterministic=deterministic, rngs=k_den)
    prediction = cfg.model.prediction
    # The original regresses eps; with "v" the same cumulative MSE is taken on v (ModelConfig).
    target = eps if prediction == "eps" else diffusion.v_target(sched, z0, t, eps)
    eps_hat = diffusion.output_to_eps(sched, x_t, t, out, prediction)
    return {
        "sq": jnp.mean(cumulative_noise_sq(out, target), axis=0),
        "mask": inputs["loss_mask"].astype(x0.dtype),
        "x0_hat": scale * diffusion.eps_to_x0(sched, x_t, t, eps_hat)[0],
    }


def reduce_loss(sq, mask, x_dim: int):
    """Mean over all masked agents of the whole batch and their X elements (not per scene)."""
    return jnp.sum(sq * mask) / (x_dim * jnp.maximum(jnp.sum(mask), 1.0))


def batched_terms(graphdef, params, rest, batch, key, sched, cfg, deterministic, t=None, keys=None):
    """Per-scene terms vmapped over the batch; scene b uses ``split(key, B)[b]`` (or ``keys[b]``)."""
    if keys is None:
        keys = jax.random.split(key, batch["x0"].shape[0])

    def one(inputs, k):
        model = nnx.merge(graphdef, params, rest)
        return scene_loss_terms(model, inputs, k, sched, cfg, deterministic, t)

    return jax.vmap(one)(batch, keys)


# ----------------------------------------------------------------------------------------------
# State, update step, validation
# ----------------------------------------------------------------------------------------------


def split_model(model):
    """``(graphdef, params, rest)`` with params = the ``nnx.Param`` variables."""
    return nnx.split(model, nnx.Param, ...)


def init_state(model, tx: optax.GradientTransformation, cfg: Config, base_key=None) -> TrainState:
    """Builds the initial TrainState from a constructed model (use under ``jax.eval_shape`` or
    ``jax.jit(out_shardings=...)`` for abstract / placed versions)."""
    _, params, rest = split_model(model)
    if base_key is None:
        base_key = jax.random.key(cfg.train.seed)
    return TrainState(
        step=jnp.zeros((), jnp.int32),
        params=params,
        rest=rest,
        opt_state=tx.init(params),
        ema_params=params if cfg.train.ema_decay is not None else None,
        base_key=jax.random.key_data(base_key),
    )


def make_train_step(
    graphdef, tx: optax.GradientTransformation, cfg: Config, micro_batch: int | None = None
) -> Callable:
    """Returns the jitted, donated ``update(state, batch, base_key) -> (state, metrics)``.

    ``base_key`` is a typed PRNG key (``jax.random.key(seed)``); the step's key is
    ``fold_in(base_key, state.step)``. Metrics: loss, l2_grads, l2_params, l2_updates, lr,
    loss_agents, step (the step the metrics belong to).

    ``micro_batch``: scenes per gradient chunk. None vmaps the whole batch at once; a divisor m of
    B runs ``lax.scan`` over B / m chunks and sums their gradients. The loss is a sum over scenes
    divided by the batch's masked-agent count (known up front from ``loss_mask``), so the chunked
    gradient is the same quantity (up to summation order) with the activation memory of m scenes
    (the dense edge Fourier embeddings dominate: ~1 GB per 64/160 scene in the backward pass).
    """
    sched = diffusion.make_schedule(cfg.diffusion)
    x_dim = cfg.model.x_dim
    ema = cfg.train.ema_decay

    def grads_full(state, batch, key):
        def loss_fn(params):
            terms = batched_terms(graphdef, params, state.rest, batch, key, sched, cfg, False)
            return reduce_loss(terms["sq"], terms["mask"], x_dim), terms["mask"]

        (loss, mask), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
        return loss, jnp.sum(mask), grads

    def grads_chunked(state, batch, key):
        num_scenes = batch["x0"].shape[0]
        if num_scenes % micro_batch:
            raise ValueError(
                f"micro_batch {micro_batch} does not divide the batch size {num_scenes}"
            )
        n = num_scenes // micro_batch
        keys = jax.random.split(key, num_scenes)  # the same per-scene keys as grads_full
        n_mask = jnp.sum(batch["loss_mask"].astype(jnp.float32))
        denom = x_dim * jnp.maximum(n_mask, 1.0)
        chunks = jax.tree.map(
            lambda x: x.reshape((n, micro_batch) + x.shape[1:]), {"batch": batch, "keys": keys}
        )

        def chunk_loss(params, ch):
            terms = batched_terms(
                graphdef, params, state.rest, ch["batch"], None, sched, cfg, False, keys=ch["keys"]
            )
            return jnp.sum(terms["sq"] * terms["mask"]) / denom

        def body(acc, ch):
            loss_c, g = jax.value_and_grad(chunk_loss)(state.params, ch)
            return (acc[0] + loss_c, jax.tree.map(jnp.add, acc[1], g)), None

        zeros = jax.tree.map(jnp.zeros_like, state.params)
        (loss, grads), _ = jax.lax.scan(body, (jnp.zeros((), jnp.float32), zeros), chunks)
        return loss, n_mask, grads

    def update(state: TrainState, fields, base_key):
        batch = features.batch_inputs(fields, cfg.model)  # model inputs, built on the device
        key = jax.random.fold_in(base_key, state.step)
        if micro_batch is None or micro_batch >= batch["x0"].shape[0]:
            loss, n_mask, grads = grads_full(state, batch, key)
        else:
            loss, n_mask, grads = grads_chunked(state, batch, key)
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        ema_params = state.ema_params
        if ema is not None:
            ema_params = jax.tree.map(lambda e, p: ema * e + (1.0 - ema) * p, ema_params, params)
        metrics = {
            "step": state.step,
            "loss": loss,
            "loss_agents": n_mask,
            "l2_grads": optax.tree.norm(grads),
            "l2_params": optax.tree.norm(params),
            "l2_updates": optax.tree.norm(updates),
            "lr": _current_lr(tx, state.step),
        }
        new_state = state.replace(
            step=state.step + 1, params=params, opt_state=opt_state, ema_params=ema_params
        )
        return new_state, metrics

    return jax.jit(update, donate_argnums=(0,))


def _current_lr(tx, step):
    """The LR this update used (NaN when ``tx`` was not built by ``make_optimizer``)."""
    sched = getattr(tx, "_epd_schedule", None)
    return jnp.asarray(sched(step), jnp.float32) if sched is not None else jnp.asarray(jnp.nan)


class _WithSchedule(optax.GradientTransformation):
    """A GradientTransformation that also carries its LR schedule (read only for logging)."""

    def __new__(cls, init, update, schedule):
        obj = super().__new__(cls, init, update)
        obj._epd_schedule = schedule
        return obj


def make_eval_step(graphdef, cfg: Config) -> Callable:
    """Jitted validation ``evaluate(params, rest, fields, key) -> metrics`` (dropout off).

    ``fields``: ``features.stack_fields`` of the validation records (model inputs are built inside).
    Metrics (sums, so batches can be accumulated exactly): sq_sum, elements (12 x masked agents);
    and the one-step monitor of reference-notes §9.7 when the fields include ``agent_category``
    (``stack_fields(..., monitor=True)``): every agent at t = T, x0_hat -> control points ->
    trajectory; ade_sum, fde_sum, focal (count).
    """
    sched = diffusion.make_schedule(cfg.diffusion)
    x_dim = cfg.model.x_dim
    t_max = cfg.diffusion.num_train_timesteps

    def evaluate(params, rest, fields, key):
        batch = features.batch_inputs(fields, cfg.model)  # model inputs, built on the device
        terms = batched_terms(graphdef, params, rest, batch, key, sched, cfg, True)
        out = {
            "sq_sum": jnp.sum(terms["sq"] * terms["mask"]),
            "elements": x_dim * jnp.sum(terms["mask"]),
        }
        if "fut_target" in batch:
            mon = batched_terms(
                graphdef, params, rest, batch, jax.random.fold_in(key, 1), sched, cfg, True, t=t_max
            )
            out.update(one_step_monitor(mon["x0_hat"], batch, cfg))
        return out

    return jax.jit(evaluate)


def one_step_monitor(x0_hat, batch, cfg: Config):
    """minADE_1 / minFDE_1 sums over focal agents from the one-step estimate (reference-notes §9.7).

    Args:
      x0_hat: (B, A, X) one-step estimates.
      batch: with fut_target (B, A, TF, 2) agent-frame positions, fut_mask (B, A, TF), is_focal (B, A).

    Returns:
      dict of ade_sum, fde_sum and focal count (scalars).
    """
    tf = batch["fut_target"].shape[-2]
    traj = representation_of(cfg.model).decode(x0_hat)["traj"][..., :tf, :]  # (B, A, TF, 2)
    m = batch["fut_mask"].astype(jnp.float32)
    err = jnp.linalg.norm(traj - batch["fut_target"], axis=-1)
    n_valid = jnp.sum(m, axis=-1)
    ade = jnp.sum(err * m, axis=-1) / jnp.maximum(n_valid, 1.0)
    last = jnp.argmax(jnp.where(m > 0, jnp.arange(tf), -1), axis=-1)
    fde = jnp.take_along_axis(err, last[..., None], axis=-1)[..., 0]
    focal = batch["is_focal"].astype(jnp.float32) * (n_valid > 0)
    return {
        "ade_sum": jnp.sum(ade * focal),
        "fde_sum": jnp.sum(fde * focal),
        "focal": jnp.sum(focal),
    }


# ----------------------------------------------------------------------------------------------
# Data parallelism
# ----------------------------------------------------------------------------------------------


def make_mesh(devices=None) -> jax.sharding.Mesh:
    """1-D mesh named ``data`` over all local devices (or the given ones: ``jax.devices()`` for
    the global mesh of a multi-process run)."""
    devices = list(devices) if devices is not None else jax.local_devices()
    return jax.make_mesh(
        (len(devices),), (DATA_AXIS,), devices=devices, axis_types=(jax.sharding.AxisType.Auto,)
    )


def batch_sharding(mesh) -> NamedSharding:
    return NamedSharding(mesh, P(DATA_AXIS))


def replicated(mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


def shard_batch(batch, mesh):
    """Explicit host -> device transfer of a batch, split over the ``data`` axis."""
    n = mesh.shape[DATA_AXIS]
    for k, v in batch.items():
        if v.shape[0] % n:
            raise ValueError(
                f"batch field {k!r} has {v.shape[0]} scenes, not divisible by the "
                f"{n} devices of the mesh"
            )
    return jax.device_put(batch, batch_sharding(mesh))


def is_local(mesh) -> bool:
    """Whether every device of ``mesh`` belongs to this process (always so in one process)."""
    return replicated(mesh).is_fully_addressable


def process_part(mesh, batch_size: int) -> np.ndarray | None:
    """The positions of a global batch of ``batch_size`` scenes that this process's devices hold
    under ``batch_sharding(mesh)``, ascending (the order ``jax.make_array_from_process_local_data``
    maps its local rows to); None for a mesh of this process's devices only. On a mesh over
    ``jax.devices()`` with one device per process, process p holds the p-th block of B / P scenes.
    """
    if is_local(mesh):
        return None
    idx = batch_sharding(mesh).addressable_devices_indices_map((batch_size,))
    return np.array(
        sorted({i for sl in idx.values() for i in range(*sl[0].indices(batch_size))}), np.int64
    )


def assemble_batch(local, mesh, batch_size: int):
    """Multi-process counterpart of ``shard_batch``: every process passes its rows
    (``process_part``) of the global batch; returns global arrays of ``batch_size`` scenes split
    over the ``data`` axis (``jax.make_array_from_process_local_data``; an explicit transfer of
    this process's rows to its devices)."""
    n = mesh.shape[DATA_AXIS]
    if batch_size % n:
        raise ValueError(f"batch size {batch_size} is not divisible by the {n} devices of the mesh")
    sharding = batch_sharding(mesh)
    # Explicit, as ``shard_batch``'s device_put (the guard counts this API's transfers as implicit).
    with jax.transfer_guard_host_to_device("allow"):
        return {
            k: jax.make_array_from_process_local_data(sharding, v, (batch_size,) + v.shape[1:])
            for k, v in local.items()
        }


def replicate(tree, mesh):
    """Explicit placement of a pytree (the train state) on every device of the mesh."""
    return jax.device_put(tree, replicated(mesh))
