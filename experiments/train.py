"""Train EP-Diffuser on prepared shards.

    python -m experiments.train --shards DIR --workdir DIR [--config base|S|smoke] [--dry-run]
        [--resume] [--init-from PARAMS_CKPT] [--max-steps N] [--val-shards DIR] [--set key=value ...]

Sections follow big_vision's train.py: config -> mesh -> data -> model + optimizer (``eval_shape``
first) -> placement -> update step -> resume -> evaluators -> loop.

Resume order (explicit): (1) the run's own workdir checkpoints when ``--resume`` is given (state,
RNG and data cursor, exact continuation); (2) ``--init-from`` weights-only params checkpoint
(optimizer and cursor start fresh); (3) scratch. A workdir that already holds checkpoints without
``--resume`` is refused rather than overwritten.

Outputs in the workdir: ``config.json``, ``metrics.jsonl`` (one JSON object per logged step and per
evaluation), ``checkpoints/<step>/`` (``epd_jax.checkpoint``).

Every host <-> device transfer is explicit (``jax_transfer_guard="disallow"``).
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import json
import pathlib
import sys
import time

import jax
import numpy as np
from flax import nnx

from epd_jax import checkpoint, data, train
from epd_jax import model as model_lib
from epd_jax.config import replace
from experiments.configs.base import NAMES, get_config


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--shards", required=True, help="training shard directory")
    p.add_argument("--workdir", required=True, help="run directory (checkpoints, metrics)")
    p.add_argument("--config", default="base", choices=NAMES)
    p.add_argument("--dry-run", action="store_true", help="print the resolved config and exit")
    p.add_argument("--resume", action="store_true", help="continue from the workdir's checkpoint")
    p.add_argument("--init-from", default=None, help="weights-only params checkpoint to start from")
    p.add_argument("--max-steps", type=int, default=None, help="stop after this many total steps")
    p.add_argument("--val-shards", default=None, help="validation shard directory")
    p.add_argument("--val-batches", type=int, default=None, help="limit validation batches")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help='config override, e.g. --set train.lr=1e-3 (repeatable)')
    p.add_argument("--micro-batch", type=int, default=None,
                   help="scenes per gradient chunk (lax.scan accumulation; bounds memory)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p.parse_args(argv)


def _overrides(items):
    out = {}
    for item in items:
        if "=" not in item:
            raise SystemExit(f"--set expects KEY=VALUE, got {item!r}")
        k, v = item.split("=", 1)
        try:
            out[k] = ast.literal_eval(v)
        except (ValueError, SyntaxError):
            out[k] = v
    return out


def host_batch(arrays, model_cfg, monitor: bool = False):
    """Data-loader arrays (stacked schema fields) -> numpy model-input batch (host)."""
    n = next(iter(arrays.values())).shape[0]
    records = [{k: v[i] for k, v in arrays.items()} for i in range(n)]
    return train.batch_from_records(records, monitor=monitor, frames=False,
                                    representation=model_cfg.representation,
                                    seq_map_points=model_cfg.seq_map_points)


def evaluate(eval_step, state, dataset, cfg, mesh, key, max_batches=None):
    """Validation loss and the one-step minADE/minFDE monitor over a shard directory."""
    tot = {}
    for i, b in enumerate(dataset.batches(cfg.train.batch_size, seed=0, drop_last=False,
                                          num_epochs=1)):
        if max_batches is not None and i >= max_batches:
            break
        dev = train.shard_batch(host_batch(b.arrays, cfg.model, monitor=True), mesh)
        out = jax.device_get(eval_step(state.params, state.rest, dev, key))
        for k, v in out.items():
            tot[k] = tot.get(k, 0.0) + float(v)
    res = {"val_loss": tot.get("sq_sum", 0.0) / max(tot.get("elements", 0.0), 1.0)}
    if tot.get("focal", 0.0) > 0:
        res["val_minADE_1"] = tot["ade_sum"] / tot["focal"]
        res["val_minFDE_1"] = tot["fde_sum"] / tot["focal"]
    return res


def main(argv=None) -> int:
    args = parse_args(argv)
    cfg = get_config(args.config, **_overrides(args.set))
    if args.max_steps is not None:
        cfg = replace(cfg, **{"train.max_steps": args.max_steps})
    workdir = pathlib.Path(args.workdir)

    # --- model shapes (abstract: nothing allocated) ---
    abstract_model = nnx.eval_shape(lambda: model_lib.EPDiffuser(cfg.model, nnx.Rngs(0)))
    num_params = model_lib.count_params(abstract_model)
    if args.dry_run:
        print(json.dumps(cfg.to_dict(), indent=2))
        print(f"parameters: {num_params}")
        return 0

    jax.config.update("jax_transfer_guard", "disallow")

    # --- mesh ---
    mesh = train.make_mesh()
    n_dev = mesh.shape[train.DATA_AXIS]
    if cfg.train.batch_size % n_dev:
        raise SystemExit(f"batch_size {cfg.train.batch_size} is not divisible by {n_dev} devices")

    # --- data ---
    dataset = data.ShardDataset(args.shards, cfg)
    steps_per_epoch = cfg.train.steps_per_epoch or dataset.num_scenes // cfg.train.batch_size
    if steps_per_epoch < 1:
        raise SystemExit(f"{args.shards}: {dataset.num_scenes} scenes < batch size "
                         f"{cfg.train.batch_size}")
    total_steps = cfg.train.epochs * steps_per_epoch
    if cfg.train.max_steps is not None:
        total_steps = min(total_steps, cfg.train.max_steps)
    val = data.ShardDataset(args.val_shards, cfg) if args.val_shards else None

    # --- model + optimizer: eval_shape first, then a placed init ---
    tx = train.make_optimizer(cfg.train, steps_per_epoch)
    gd, _, _ = train.split_model(abstract_model)

    def init():
        return train.init_state(model_lib.EPDiffuser(cfg.model, nnx.Rngs(cfg.train.seed)), tx, cfg)

    abstract_state = jax.eval_shape(init)
    rep = train.replicated(mesh)
    abstract_state = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=rep),
                                  abstract_state)
    update = train.make_train_step(gd, tx, cfg, micro_batch=args.micro_batch)
    eval_step = train.make_eval_step(gd, cfg) if val is not None else None

    # --- resume (order: own workdir with --resume, then --init-from, then scratch) ---
    ckpt = checkpoint.Checkpointer(workdir / "checkpoints", keep=cfg.train.keep_checkpoints)
    cursor = None
    if ckpt.latest_step() is not None and not args.resume:
        raise SystemExit(f"{workdir}: has checkpoints (latest step {ckpt.latest_step()}); pass "
                         "--resume to continue or choose another --workdir")
    if args.resume and ckpt.latest_step() is not None:
        state, cur, meta = ckpt.restore(abstract_state)
        cursor = data.Cursor.from_dict(cur)
        print(f"resumed from {ckpt.directory}/{ckpt.latest_step()} (cursor {cur})")
    else:
        with jax.transfer_guard("allow"):  # initialisation materialises constants on device
            state = jax.jit(init, out_shardings=rep)()
        if args.init_from:
            params = checkpoint.restore_params(args.init_from, abstract_state.params)
            state = state.replace(params=params)
            if cfg.train.ema_decay is not None:
                state = state.replace(ema_params=params)
            print(f"initialised weights from {args.init_from}")
    workdir.mkdir(parents=True, exist_ok=True)
    (workdir / "config.json").write_text(json.dumps(cfg.to_dict(), indent=2))
    with jax.transfer_guard("allow"):
        base_key = jax.device_put(jax.random.key(cfg.train.seed), rep)

    # --- loop ---
    start = int(jax.device_get(state.step))
    eval_every = cfg.train.eval_every or steps_per_epoch
    log = (workdir / "metrics.jsonl").open("a")
    bar = None
    if not args.no_progress:
        from tqdm import tqdm
        bar = tqdm(total=total_steps, initial=start, desc="train", dynamic_ncols=True)
    pending = None  # (metrics on device) of the previous step: fetched after launching the next
    t0 = time.time()
    batches = dataset.batches(cfg.train.batch_size, seed=cfg.train.seed, cursor=cursor)
    step = start
    last_cursor = cursor
    try:
        while step < total_steps:
            b = next(batches)
            dev = train.shard_batch(host_batch(b.arrays, cfg.model), mesh)
            state, metrics = update(state, dev, base_key)
            step += 1
            last_cursor = b.cursor
            if pending is not None:
                _report(pending, log, bar, t0, cfg)
            pending = metrics
            if step % cfg.train.checkpoint_every == 0 or step == total_steps:
                ckpt.save(step, state, cursor=last_cursor,
                          meta={"config": cfg.name, "seed": cfg.train.seed, "time": time.time()})
            if val is not None and step % eval_every == 0:
                res = evaluate(eval_step, state, val, cfg, mesh, base_key, args.val_batches)
                log.write(json.dumps({"step": step, **res}) + "\n")
                log.flush()
                print(f"step {step}: " + ", ".join(f"{k} {v:.4f}" for k, v in res.items()))
        if pending is not None:
            _report(pending, log, bar, t0, cfg, force=True)
        out = export_params(workdir, state, cfg, step)
        print(f"weights for sampling/evaluation: {out}")
    finally:
        if bar is not None:
            bar.close()
        log.close()
        ckpt.close()
    return 0


def export_params(workdir: pathlib.Path, state, cfg, step: int) -> pathlib.Path:
    """Writes the weights the sampler should use (EMA when kept, else the parameters) as a
    weights-only checkpoint ``workdir/export/step_<N>`` with the model config in its metadata, so
    ``experiments.eval`` / ``sample`` / ``sweep`` can load a training run by its workdir."""
    out = workdir / "export" / f"step_{step:08d}"
    if out.exists():  # a rerun that trained no further steps
        return out
    params = state.ema_params if state.ema_params is not None else state.params
    with jax.transfer_guard("allow"):
        host = jax.device_get(params)
    checkpoint.save_params(out, host, meta={"model_config": dataclasses.asdict(cfg.model),
                                            "config": cfg.to_dict(), "step": int(step)})
    return out


def _report(metrics, log, bar, t0, cfg, force=False):
    """Fetches one step's metrics (explicitly), checks the loss, logs every ``log_every`` steps."""
    m = {k: float(v) for k, v in jax.device_get(metrics).items()}
    train.check_finite(m)
    step = int(m["step"])
    if bar is not None:
        bar.update(1)
        bar.set_postfix(loss=f"{m['loss']:.4f}")
    if force or step % cfg.train.log_every == 0:
        m["step"] = step
        m["wall_s"] = time.time() - t0
        log.write(json.dumps(m) + "\n")
        log.flush()


if __name__ == "__main__":
    sys.exit(main())
