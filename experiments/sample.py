"""Sample futures for every scene of a shard directory and write them to one ``.npz``.

    python -m experiments.sample --shards DIR (--workdir RUN | --params CKPT) --out FILE.npz
        [--config NAME] [--num-samples S] [--ddim-steps K] [--batch-size B] [--max-scenes N]
        [--seed N] [--fields cps,traj_global,...] [--subset IDS.txt]

Weights: ``--workdir`` restores the run's latest train-state checkpoint (its EMA weights when the
run kept an EMA), ``--params`` a weights-only checkpoint (``epd_jax.checkpoint.save_params``, e.g.
from ``experiments.import_torch``). The config is the run's ``config.json`` when there is one, else
``--config``.

Output arrays (N scenes in shard storage order, S samples, A agents, T = 60 steps):
  scenario_id (N,) str; agent_valid, agent_current (N, A) bool;
  and the requested sampler fields, default cps (N, S, A, 7, 2) agent frame, traj_scene /
  traj_global (N, S, A, T, 2), heading_scene / heading_global (N, S, A, T), vel_global
  (N, S, A, T, 2). Raw network output: post-processing (``epd_jax.postprocess``) is the next
  stage's job. Plus ``meta_json``: config name, S, K, seed, weights path.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

import jax
import numpy as np
from flax import nnx

from epd_jax import checkpoint, data, sampler, train
from epd_jax import model as model_lib
from epd_jax.config import Config, DiffusionConfig, ModelConfig, SampleConfig, TrainConfig
from epd_jax.schema import SceneSizes, empty_record
from experiments.configs.base import NAMES, get_config

DEFAULT_FIELDS = ("cps", "traj_scene", "heading_scene", "traj_global", "heading_global",
                  "vel_global")


def config_from_json(path: pathlib.Path) -> Config:
    d = json.loads(path.read_text())
    return Config(name=d["name"], model=ModelConfig(**d["model"]),
                  diffusion=DiffusionConfig(**d["diffusion"]), train=TrainConfig(**d["train"]),
                  sample=SampleConfig(**d["sample"]), data=SceneSizes(**d["data"]))


def load_weights(args, cfg: Config, step: int | None = None, weights: str = "ema"):
    """(graphdef, (params, rest), where) from --workdir (checkpoint ``step``, default the latest;
    the EMA weights when the run kept them, unless ``weights="raw"``) or --params."""
    abstract_model = nnx.eval_shape(lambda: model_lib.EPDiffuser(cfg.model, nnx.Rngs(0)))
    gd, a_params, a_rest = train.split_model(abstract_model)
    if args.params:
        return gd, (checkpoint.restore_params(args.params, a_params), nnx.State({})), args.params
    tx = train.make_optimizer(cfg.train, 1)
    abstract_state = jax.eval_shape(lambda: train.init_state(
        model_lib.EPDiffuser(cfg.model, nnx.Rngs(0)), tx, cfg))
    ck = checkpoint.Checkpointer(pathlib.Path(args.workdir) / "checkpoints")
    try:
        step = ck.latest_step() if step is None else step
        if step is None:
            raise SystemExit(f"{args.workdir}/checkpoints: no checkpoint to load")
        state, _, _ = ck.restore(abstract_state, step=step)
    finally:
        ck.close()
    use_ema = weights == "ema" and state.ema_params is not None
    params = state.ema_params if use_ema else state.params
    where = f"{args.workdir}/checkpoints/{step}" + (" (EMA)" if use_ema else "")
    return gd, (params, state.rest), where


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--shards", required=True)
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--workdir")
    src.add_argument("--params")
    p.add_argument("--out", required=True)
    p.add_argument("--config", default="base", choices=NAMES)
    p.add_argument("--num-samples", type=int, default=None)
    p.add_argument("--ddim-steps", type=int, default=None)
    p.add_argument("--batch-size", type=int, default=1, help="scenes per sampler call")
    p.add_argument("--max-scenes", type=int, default=None)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--fields", default=",".join(DEFAULT_FIELDS))
    p.add_argument("--subset", default=None, help="text file of scenario ids to keep")
    args = p.parse_args(argv)

    cfg_json = pathlib.Path(args.workdir or ".") / "config.json"
    cfg = config_from_json(cfg_json) if args.workdir and cfg_json.exists() else get_config(args.config)
    s = args.num_samples or cfg.sample.num_samples
    k = args.ddim_steps or cfg.sample.ddim_steps
    fields = [f for f in args.fields.split(",") if f]
    jax.config.update("jax_transfer_guard", "disallow")

    subset = None
    if args.subset:
        subset = [line.strip() for line in open(args.subset) if line.strip()]
    dataset = data.ShardDataset(args.shards, cfg, subset=subset)
    with jax.transfer_guard("allow"):
        gd, weights, where = load_weights(args, cfg)
        key = jax.random.key(args.seed)
    weights = jax.device_put(weights)
    fn = sampler.make_sample_fn(gd, cfg, s, k)

    out = {f: [] for f in fields}
    ids, valid, current = [], [], []
    pad = empty_record(dataset.sizes)
    chunk: list = []
    t0 = time.time()
    n_done = 0

    def flush(chunk):
        n = len(chunk)
        recs = chunk + [pad] * (args.batch_size - n)  # fixed batch shape: compile once
        host = train.batch_from_records(recs, monitor=False, frames=True,
                                         representation=cfg.model.representation,
                                         seq_map_points=cfg.model.seq_map_points)
        k = jax.random.fold_in(key, jax.device_put(np.uint32(n_done)))  # explicit transfer
        res = jax.device_get(fn(weights, jax.device_put(host), k))
        for f in fields:
            if f not in res:
                raise SystemExit(f"--fields: unknown sampler output {f!r}")
            out[f].append(np.asarray(res[f][:n]))
        valid.append(host["agent_valid"][:n])
        current.append(host["agent_current"][:n])

    for rec in dataset.records():
        if args.max_scenes is not None and len(ids) >= args.max_scenes:
            break
        ids.append(rec["scenario_id"])
        chunk.append(rec)
        if len(chunk) == args.batch_size:
            flush(chunk)
            n_done += len(chunk)
            chunk = []
    if chunk:
        flush(chunk)
        n_done += len(chunk)
    if not ids:
        raise SystemExit(f"{args.shards}: no scenes to sample")
    meta = {"config": cfg.name, "num_samples": s, "ddim_steps": k, "seed": args.seed,
            "weights": str(where), "sampler": cfg.diffusion.sampler, "eta": cfg.diffusion.eta,
            "seconds": time.time() - t0}
    arrays = {f: np.concatenate(v) for f, v in out.items()}
    pathlib.Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    np.savez(args.out, scenario_id=np.asarray(ids), agent_valid=np.concatenate(valid),
             agent_current=np.concatenate(current), meta_json=np.asarray(json.dumps(meta)),
             **arrays)
    print(f"wrote {args.out}: {len(ids)} scenes x {s} samples, K={k}, {meta['seconds']:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
