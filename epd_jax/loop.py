"""The training loop: ``train_and_evaluate(cfg, train_data, val_data, workdir)``.

The one loop that ``experiments.train``, ``experiments.ablate`` and ``experiments.demo`` call.
Sections follow big_vision's ``train.py``: config checks -> mesh -> data -> model + optimizer
(``eval_shape`` first, then a placed init) -> update and evaluation steps -> resume -> loop ->
export.

Resume order (explicit): (1) the workdir's own checkpoints when ``resume`` is set (state, RNG and
data cursor: an exact continuation); (2) ``init_from``, a weights-only checkpoint (optimizer and
cursor start fresh); (3) scratch. A workdir that already holds checkpoints without ``resume`` is
refused rather than overwritten. A resumed run keeps the settings in its ``config.json``: a config
that differs in anything but the budget and the bookkeeping (``RESUMABLE_CHANGES``) is refused,
naming the fields; an allowed change is logged and written to ``config.json``.

Outputs in the workdir: ``config.json`` (the whole ``Config``), ``metrics.jsonl`` (one JSON object
per logged step and per evaluation; ``step`` is the number of updates applied when the row was
written, for training and validation rows alike; a resumed run first drops the rows after its
checkpoint, so no step appears twice), ``checkpoints/<step>/`` (``epd_jax.checkpoint``) and
``export/step_<N>/`` (the weights the sampler should use, EMA when kept, with the whole config:
``checkpoint.load_model`` reads it).

Every host -> device transfer inside the loop is explicit (``jax.transfer_guard("disallow")`` around
the loop only, so callers keep their own setting).

Several processes (``jax.distributed.initialize`` called first, ``jax.process_count() > 1``): the
mesh spans ``jax.devices()`` (every process's), parameters replicated over it; every process runs
the same global batch stream and reads only its own rows of each batch
(``train.process_part``: the rows its devices hold, process p the p-th block of B / P with one
device per process), assembled into the global batch with ``jax.make_array_from_process_local_data``
(``train.assemble_batch``), so the updates are those of one process with the same global batch.
Every process calls the Orbax checkpoint save / restore and the export (Orbax coordinates them);
only process 0 writes ``config.json`` and ``metrics.jsonl``, logs and shows progress.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import pathlib
import time
from typing import Any, Callable

import jax
import numpy as np
from flax import nnx

from epd_jax import checkpoint, data, features, outputs, timing, train
from epd_jax import model as model_lib
from epd_jax.config import Config, ConfigError

# What a resumed run may change: how long it runs and how often it logs, evaluates and saves.
# Anything else (the model, the objective, the optimizer and its schedule, the data sizes) would
# make the continuation a different run from the one its checkpoints belong to.
RESUMABLE_CHANGES = (
    "train.max_steps",
    "train.log_every",
    "train.checkpoint_every",
    "train.keep_checkpoints",
    "train.eval_every",
)


class TrainError(RuntimeError):
    """Bad training input (data too small, batch not divisible, workdir conflict, a resume under
    other settings, a non-finite loss); names it."""


def _flat(d: dict, prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def config_changes(old: Config, new: Config) -> dict[str, tuple[Any, Any]]:
    """{dotted field: (old, new)} where the two configs differ (the ``name`` label excluded)."""
    a, b = _flat(old.to_dict()), _flat(new.to_dict())
    return {
        k: (a.get(k), b.get(k))
        for k in sorted(set(a) | set(b))
        if k != "name" and a.get(k) != b.get(k)
    }


def read_run_config(workdir: str | pathlib.Path) -> Config | None:
    """The ``config.json`` of a training run directory (None when there is none).

    Raises:
      TrainError: the file is not JSON or not a Config (naming the file and the field).
    """
    path = pathlib.Path(workdir) / "config.json"
    if not path.is_file():
        return None
    try:
        return Config.from_dict(json.loads(path.read_text()), str(path))
    except json.JSONDecodeError as e:
        raise TrainError(f"{path}: not JSON ({e})") from e
    except ConfigError as e:
        raise TrainError(str(e)) from e


def check_resume_config(workdir: pathlib.Path, cfg: Config, log: Callable[[str], None]) -> None:
    """Refuses a resume under settings other than the run's own (``RESUMABLE_CHANGES`` aside)."""
    saved = read_run_config(workdir)
    if saved is None:
        return
    changes = config_changes(saved, cfg)
    bad = {k: v for k, v in changes.items() if k not in RESUMABLE_CHANGES}
    if bad:
        listed = "; ".join(f"{k} {o!r} (saved) vs {n!r} (given)" for k, (o, n) in bad.items())
        raise TrainError(
            f"{workdir}/config.json: the run was trained with other settings: {listed}. Resume "
            "with its own settings (no --config; --set only for "
            f"{', '.join(RESUMABLE_CHANGES)}) or train into a new workdir (--init-from to start "
            "from its weights)"
        )
    for k, (o, n) in changes.items():
        log(f"resume: {k} {o!r} -> {n!r} (config.json updated)")


def _trim_metrics(path: pathlib.Path, keep_through: int) -> None:
    """Drops the rows of ``metrics.jsonl`` written after step ``keep_through`` (the steps a
    resumed run redoes; all of them when it starts over), atomically."""
    if not path.is_file():
        return
    kept = []
    for line in path.read_text().splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:  # a line cut by a kill: it is being redone
            continue
        if isinstance(row, dict) and int(row.get("step", 0)) <= keep_through:
            kept.append(line)
    outputs.write_text(path, "".join(f"{line}\n" for line in kept))


@dataclasses.dataclass
class TrainResult:
    """What ``train_and_evaluate`` leaves behind.

    Attributes:
      state: the final ``train.TrainState`` (on the devices).
      graphdef: the model's graph definition.
      config: the run's Config.
      steps: updates applied in total (including resumed ones).
      steps_run: updates applied by this call.
      export: the exported weights folder (None if ``export=False``).
      losses: training loss of every update this call ran (host floats).
      first_step_s: wall time of the first update of this call (compile included).
      train_s: wall time of the other updates of this call (compile excluded).
      num_params: parameter count.
      last_val: the last validation result (None without validation).
      machine: ``timing.MachineShare`` of the ``train_s`` window (how much of the machine the
        timed updates had; None when fewer than two updates ran).
    """

    state: Any
    graphdef: Any
    config: Config
    steps: int
    steps_run: int
    export: pathlib.Path | None
    losses: list[float]
    first_step_s: float
    train_s: float
    num_params: int
    last_val: dict | None = None
    machine: dict | None = None

    @property
    def final_loss(self) -> float:
        """Mean of the last 10 training losses (NaN if none ran)."""
        return float(np.mean(self.losses[-10:])) if self.losses else math.nan

    @property
    def train_s_per_step(self) -> float:
        return self.train_s / max(self.steps_run - 1, 1)


def steps_for(cfg: Config, num_scenes: int, where: str) -> tuple[int, int]:
    """(steps per epoch, total steps) of ``cfg.train`` on a dataset of ``num_scenes`` scenes."""
    bs = cfg.train.batch_size
    steps_per_epoch = cfg.train.steps_per_epoch or num_scenes // bs
    if steps_per_epoch < 1:
        raise TrainError(f"{where}: {num_scenes} scenes < batch size {bs}")
    total = cfg.train.epochs * steps_per_epoch
    if cfg.train.max_steps is not None:
        total = min(total, cfg.train.max_steps)
    return steps_per_epoch, total


def _to_devices(fields, mesh, part, batch_size: int):
    """A batch's fields on the mesh: the whole batch (one process) or this process's ``part`` of
    the global batch (several)."""
    if part is None:
        return train.shard_batch(fields, mesh)
    return train.assemble_batch(fields, mesh, batch_size)


def validate(
    eval_step,
    state,
    dataset: data.ShardDataset,
    cfg: Config,
    mesh,
    key,
    max_batches: int | None = None,
    part=None,
    buckets=None,
) -> dict[str, float]:
    """Validation loss and the one-step minADE/minFDE monitor over a shard directory (``part``:
    this process's rows of every batch, ``train.process_part``, in a multi-process run;
    ``buckets``: batches cut to these size buckets, ``val_buckets``).

    Every batch uses ``key`` (the same draws at every evaluation, so the curve is not noise). The
    draws are per batch position and padded shape: the same scenes batched in other shapes give
    another (equally unbiased) estimate; the same shapes give the same numbers at any caps."""
    tot: dict[str, float] = {}
    bs = cfg.train.batch_size
    stream = dataset.batches(bs, seed=0, drop_last=False, num_epochs=1, part=part, buckets=buckets)
    for i, b in enumerate(stream):
        if max_batches is not None and i >= max_batches:
            break
        fields = features.stack_fields(b.arrays, monitor=True, frames=False)
        dev = _to_devices(fields, mesh, part, bs)
        out = jax.device_get(eval_step(state.params, state.rest, dev, key))
        for k, v in out.items():
            tot[k] = tot.get(k, 0.0) + float(v)
    res = {"val_loss": tot.get("sq_sum", 0.0) / max(tot.get("elements", 0.0), 1.0)}
    if tot.get("focal", 0.0) > 0:
        res["val_minADE_1"] = tot["ade_sum"] / tot["focal"]
        res["val_minFDE_1"] = tot["fde_sum"] / tot["focal"]
    return res


def _open_dataset(src, cfg: Config, verify: bool = True) -> data.ShardDataset:
    return src if isinstance(src, data.ShardDataset) else data.ShardDataset(src, cfg, verify=verify)


def open_val(src, cfg: Config, verify: bool = True) -> data.ShardDataset:
    """Validation shards: every size but the padding (``data.CAP_FIELDS``) must match ``cfg``
    (evaluation shards are prepared at caps that drop nothing, ``data_prep av2 --split val``)."""
    ds = src if isinstance(src, data.ShardDataset) else data.ShardDataset(src, verify=verify)
    data.check_manifest(ds.manifest, cfg, str(ds.manifest_path), any_caps=True)
    return ds


def val_buckets(val: data.ShardDataset, cfg: Config):
    """The validation monitor's size buckets: the training's bucket count (``train.size_buckets``)
    or, for shards at other caps than ``Config.data``, the evaluation's (``eval.size_buckets``);
    None (every batch at the shards' caps) when neither applies."""
    n = cfg.train.size_buckets
    caps = (val.sizes.max_agents, val.sizes.max_map_elements)
    if not n and caps != (cfg.data.max_agents, cfg.data.max_map_elements):
        n = cfg.eval.size_buckets
    return val.buckets(n) if n else None


def train_and_evaluate(
    cfg: Config,
    train_data,
    val_data=None,
    workdir: str | pathlib.Path | None = None,
    *,
    resume: bool = False,
    init_from: str | pathlib.Path | None = None,
    micro_batch: int | None = None,
    val_batches: int | None = None,
    export: bool = True,
    export_to: str | pathlib.Path | None = None,
    progress: bool = True,
    log: Callable[[str], None] = print,
    verify: bool = True,
) -> TrainResult:
    """Trains ``cfg`` on ``train_data`` (a shard directory or ``data.ShardDataset``).

    Args:
      cfg: the whole run config (``cfg.train``: budget, optimizer, logging, checkpoints).
      train_data: training shards (the manifest is checked against ``cfg``).
      val_data: validation shards, evaluated every ``cfg.train.eval_every`` steps (default once
        per epoch), or None; their caps may differ from ``cfg.data`` (``open_val``, batched in
        ``val_buckets``).
      workdir: run directory (config, metrics, checkpoints, export); required.
      resume: continue from the workdir's latest checkpoint (exact: state, RNG, data cursor).
      init_from: weights to start from (``checkpoint.load_model`` path), when not resuming.
      micro_batch: scenes per gradient chunk (``lax.scan`` accumulation; bounds memory).
      val_batches: limit validation batches.
      export: export the weights at the end (``export_weights``).
      export_to: where (default ``workdir/export/step_<N>``).
      progress: a tqdm bar (else one log line per ``cfg.train.log_every`` steps).
      verify: check the shard files against their manifest checksums (``--no-verify``: False).
      log: where status lines go.

    Returns:
      TrainResult.

    Several processes (``jax.process_count() > 1``, see the module docstring): every process
    calls this with the same arguments and the same shared ``workdir``; ``log`` and ``progress``
    apply to process 0 only.
    """
    if workdir is None:
        raise TrainError("train_and_evaluate needs a workdir")
    workdir = pathlib.Path(workdir)
    multi = jax.process_count() > 1
    primary = jax.process_index() == 0
    if not primary:  # one voice: process 0 logs and shows progress
        log, progress = _silent, False
    if resume and any((workdir / "checkpoints").glob("[0-9]*")):  # first: it explains the rest
        check_resume_config(workdir, cfg, log)

    # --- mesh (all processes' devices when there are several) ---
    mesh = train.make_mesh(jax.devices()) if multi else train.make_mesh()
    n_dev = mesh.shape[train.DATA_AXIS]
    if cfg.train.batch_size % n_dev:
        raise TrainError(f"batch_size {cfg.train.batch_size} is not divisible by {n_dev} devices")
    part = train.process_part(mesh, cfg.train.batch_size)  # None in one process

    # --- data ---
    dataset = _open_dataset(train_data, cfg, verify)
    steps_per_epoch, total_steps = steps_for(cfg, dataset.num_scenes, str(dataset.path))
    buckets = None
    if cfg.train.size_buckets:
        buckets = dataset.buckets(cfg.train.size_buckets)
        log(f"size buckets (agents, map elements): {list(buckets.shapes)} of caps {buckets.caps}")
    val = open_val(val_data, cfg, verify) if val_data is not None else None
    vb = val_buckets(val, cfg) if val is not None else None
    if val is not None:
        log(
            f"validation: {val.num_scenes} scenes at caps "
            f"({val.sizes.max_agents}, {val.sizes.max_map_elements})"
            + (f", size buckets {list(vb.shapes)}" if vb is not None else "")
        )

    # --- model + optimizer: eval_shape first, then a placed init ---
    tx = train.make_optimizer(cfg.train, steps_per_epoch)
    abstract_model = nnx.eval_shape(lambda: model_lib.EPDiffuser(cfg.model, nnx.Rngs(0)))
    num_params = model_lib.count_params(abstract_model)
    gd, _, _ = train.split_model(abstract_model)

    def init():
        return train.init_state(model_lib.EPDiffuser(cfg.model, nnx.Rngs(cfg.train.seed)), tx, cfg)

    rep = train.replicated(mesh)
    abstract_state = jax.tree.map(
        lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=rep), jax.eval_shape(init)
    )
    update = train.make_train_step(gd, tx, cfg, micro_batch=micro_batch)
    eval_step = train.make_eval_step(gd, cfg) if val is not None else None

    # --- resume (order: own workdir with resume, then init_from, then scratch) ---
    ckpt = checkpoint.Checkpointer(workdir / "checkpoints", keep=cfg.train.keep_checkpoints)
    cursor = None
    try:
        if ckpt.latest_step() is not None and not resume:
            raise TrainError(
                f"{workdir}: has checkpoints (latest step {ckpt.latest_step()}); "
                "resume to continue or choose another workdir"
            )
        if resume and ckpt.latest_step() is not None:
            state, cur, _ = ckpt.restore(abstract_state)
            cursor = data.Cursor.from_dict(cur)
            log(f"resumed from {ckpt.directory}/{ckpt.latest_step()} (cursor {cur})")
        else:
            if resume:  # said, not silent: a resumed run that finds nothing starts over
                log(f"resume: no complete checkpoint in {ckpt.directory}; starting from scratch")
            state = jax.jit(init, out_shardings=rep)()
            if init_from is not None:
                loaded = checkpoint.load_model(init_from)
                want = [
                    (tuple(x.shape), np.dtype(x.dtype))
                    for x in jax.tree.leaves(abstract_state.params)
                ]
                got = [
                    (tuple(np.shape(x)), np.asarray(x).dtype)
                    for x in jax.tree.leaves(loaded.params)
                ]
                if (
                    jax.tree.structure(abstract_state.params) != jax.tree.structure(loaded.params)
                    or want != got
                ):
                    raise TrainError(
                        f"init_from {loaded.source}: its model "
                        f"({loaded.config.model}) does not match this run's "
                        f"({cfg.model})"
                    )
                host = jax.device_get(loaded.params) if multi else loaded.params
                params = jax.device_put(host, rep)
                state = state.replace(params=params)
                if cfg.train.ema_decay is not None:
                    state = state.replace(ema_params=params)
                log(f"initialised weights from {loaded.source}")
        workdir.mkdir(parents=True, exist_ok=True)
        if primary:
            outputs.write_json(workdir / "config.json", cfg.to_dict(), sort_keys=False)
        if multi:  # a device array cannot be put on other processes' devices: made in place
            base_key = jax.jit(lambda: jax.random.key(cfg.train.seed), out_shardings=rep)()
        else:
            base_key = jax.device_put(jax.random.key(cfg.train.seed), rep)
        with jax.transfer_guard("disallow"):
            run = _Run(
                cfg=cfg,
                update=update,
                eval_step=eval_step,
                dataset=dataset,
                val=val,
                mesh=mesh,
                base_key=base_key,
                ckpt=ckpt,
                total_steps=total_steps,
                steps_per_epoch=steps_per_epoch,
                workdir=workdir,
                val_batches=val_batches,
                progress=progress,
                log=log,
                buckets=buckets,
                val_buckets=vb,
                part=part,
                primary=primary,
            )
            result = _loop(run, state, cursor)
    finally:
        ckpt.close()
    state, step, losses, first_s, train_s, last_val, machine = result
    out = None
    if export:  # every process: the Orbax save is collective (process 0 writes the files)
        out = export_weights(workdir, state, cfg, step, export_to)
        log(f"weights for sampling/evaluation: {out}")
    start = step - len(losses)
    return TrainResult(
        state=state,
        graphdef=gd,
        config=cfg,
        steps=step,
        steps_run=step - start,
        export=out,
        losses=losses,
        first_step_s=first_s,
        train_s=train_s,
        machine=machine,
        num_params=num_params,
        last_val=last_val,
    )


def _silent(_msg: str) -> None:
    """The ``log`` of processes other than 0."""


@dataclasses.dataclass(frozen=True)
class _Run:
    """What ``_loop`` runs with: the config, the compiled steps, the data, the mesh and key, the
    checkpointer, the budget and where the outputs go; ``part``: this process's rows of every
    batch (None in one process); ``primary``: this process writes the metrics."""

    cfg: Config
    update: Callable
    eval_step: Callable | None
    dataset: data.ShardDataset
    val: data.ShardDataset | None
    mesh: Any
    base_key: Any
    ckpt: checkpoint.Checkpointer
    total_steps: int
    steps_per_epoch: int
    workdir: pathlib.Path
    val_batches: int | None
    progress: bool
    log: Callable[[str], None]
    buckets: Any = None
    val_buckets: Any = None
    part: Any = None
    primary: bool = True


def _loop(run: _Run, state, cursor):
    cfg, workdir, total_steps, log = run.cfg, run.workdir, run.total_steps, run.log
    start = int(jax.device_get(state.step))
    if run.primary:
        _trim_metrics(workdir / "metrics.jsonl", start)
    eval_every = cfg.train.eval_every or run.steps_per_epoch
    bar = None
    if run.progress:
        from tqdm import tqdm

        bar = tqdm(total=total_steps, initial=start, desc="train", dynamic_ncols=True)
    losses: list[float] = []
    first_s, t_first_done, last_val, share = math.nan, None, None, None
    t0 = time.perf_counter()
    batches = run.dataset.batches(
        cfg.train.batch_size,
        seed=cfg.train.seed,
        cursor=cursor,
        buckets=run.buckets,
        part=run.part,
    )
    step = start
    pending = None  # metrics (on device) of the previous step: fetched after launching the next

    def report(metrics, force=False):
        m = {k: float(v) for k, v in jax.device_get(metrics).items()}
        s = int(m["step"]) + 1  # the update's own counter is the state's step before it
        if not math.isfinite(m["loss"]):
            raise TrainError(
                f"{workdir}: non-finite training loss {m['loss']} at step {s}; stopped (resume "
                "from the last checkpoint with a lower learning rate: --resume --set train.lr=...)"
            )
        losses.append(m["loss"])
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{m['loss']:.4f}")
        if force or s % cfg.train.log_every == 0:
            m["step"] = s
            m["wall_s"] = time.perf_counter() - t0
            metrics_log.write(json.dumps(outputs.json_clean(m)) + "\n")  # no Infinity
            metrics_log.flush()
            if bar is None:
                log(f"step {s}/{total_steps}: loss {m['loss']:.4f}")

    # Processes other than 0 write their (identical) rows nowhere.
    metrics_log = (workdir / "metrics.jsonl" if run.primary else pathlib.Path(os.devnull)).open("a")
    try:
        while step < total_steps:
            b = next(batches)
            fields = features.stack_fields(b.arrays, frames=False)
            dev = _to_devices(fields, run.mesh, run.part, cfg.train.batch_size)
            state, metrics = run.update(state, dev, run.base_key)
            step += 1
            if step == start + 1:  # the first update of this call: compile + run, timed apart
                jax.block_until_ready(metrics)
                first_s = time.perf_counter() - t0
                t_first_done = time.perf_counter()
                share = timing.MachineShare()
            if pending is not None:
                report(pending)
            pending = metrics
            if step % cfg.train.checkpoint_every == 0 or step == total_steps:
                run.ckpt.save(
                    step,
                    state,
                    cursor=b.cursor,
                    meta={"config": cfg.name, "seed": cfg.train.seed, "time": time.time()},
                )
            if run.val is not None and step % eval_every == 0:
                last_val = validate(
                    run.eval_step,
                    state,
                    run.val,
                    cfg,
                    run.mesh,
                    run.base_key,
                    run.val_batches,
                    run.part,
                    run.val_buckets,
                )
                metrics_log.write(json.dumps(outputs.json_clean({"step": step, **last_val})) + "\n")
                metrics_log.flush()
                log(f"step {step}: " + ", ".join(f"{k} {v:.4f}" for k, v in last_val.items()))
        if pending is not None:
            report(pending, force=True)
        jax.block_until_ready(state)
        train_s = time.perf_counter() - t_first_done if t_first_done is not None else 0.0
        machine = share.summary() if step > start + 1 else None
    finally:
        if bar is not None:
            bar.close()
        metrics_log.close()
    return state, step, losses, first_s, train_s, last_val, machine


def export_weights(
    workdir: pathlib.Path, state, cfg: Config, step: int, out: str | pathlib.Path | None = None
) -> pathlib.Path:
    """Writes the weights the sampler should use (EMA when kept, else the parameters) with the
    whole config as ``out`` (default ``workdir/export/step_<N>``; ``checkpoint.load_model``
    reads it)."""
    out = (
        pathlib.Path(out)
        if out is not None
        else (pathlib.Path(workdir) / "export" / f"step_{step:08d}")
    )
    if out.exists():  # a rerun that trained no further steps
        return out
    ema = state.ema_params is not None
    params = state.ema_params if ema else state.params
    return checkpoint.export_model(
        out,
        params,
        cfg,
        meta={"step": int(step), "weights": "ema" if ema else "raw", "source": str(workdir)},
    )
