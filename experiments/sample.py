"""Sample futures for every scene of a shard directory and write them to one ``.npz``.

    python -m experiments.sample --shards DIR --checkpoint PATH --out FILE.npz [--weights ema|raw]
        [--num-samples S] [--ddim-steps K] [--batch-size B] [--max-scenes N] [--seed N]
        [--no-postprocess] [--fields cps,traj_global,...] [--subset IDS.txt]
        [--guide collision=1.0,offroad=1.0] [--guide-mode x0|full] [--goal AGENT:X,Y[,T]]
        [--fix-agents IDS --fix-from log|FILE.npz] [--guide-last-steps K] [--guide-inner-steps N]

The model (an export, a training run directory or imported weights) is loaded with
``epd_jax.checkpoint.load_model`` and sampled with the settings saved with it (diffusion schedule,
eta, prediction, units; S, K, batch size, seed and post-processing from its ``eval`` section); the
flags override those ``eval`` fields explicitly, and the overrides are printed. Sampling goes
through ``epd_jax.evaluate.ModelSampler``, the same path (padding, keys, post-processing) as
``experiments.eval`` and ``experiments.sweep``, so the same checkpoint, scenes, batch size, seed,
S and K give the same futures in all three.

Output arrays (N scenes in shard storage order, S samples, A agents, T = 60 steps):
  scenario_id (N,) str; agent_valid, agent_current (N, A) bool;
  global_xy (N, S, A, T, 2) and global_heading (N, S, A, T) float64: the post-processed futures in
  the global frame (what eval scores); and the requested raw sampler fields, default cps
  (N, S, A, 7, 2) agent frame, traj_scene / traj_global (N, S, A, T, 2), heading_scene /
  heading_global (N, S, A, T), vel_global (N, S, A, T, 2). Plus ``meta_json``: the loaded weights,
  S, K, seed, the sampler and the overrides.

Guidance (``epd_jax.guidance``; the guidance flags): the futures come from the guided sampler
(same noise, S, K and seed: ``--guide NAME=0`` gives the unguided futures bit for bit); the npz
adds ``fix_mask`` (N, A) bool, the agents held on a given future, and ``meta_json`` the guidance
settings.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

from epd_jax import cli

DEFAULT_FIELDS = (
    "cps",
    "traj_scene",
    "heading_scene",
    "traj_global",
    "heading_global",
    "vel_global",
)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m experiments.sample", description=__doc__.split("\n\n")[0]
    )
    p.add_argument("--shards", required=True)
    p.add_argument("--checkpoint", required=True, help="export / run directory / weights")
    p.add_argument("--weights", default="ema", choices=("ema", "raw"))
    p.add_argument("--out", required=True)
    p.add_argument("--num-samples", type=int, default=None)
    p.add_argument("--ddim-steps", type=int, default=None)
    p.add_argument("--batch-size", type=int, default=None, help="scenes per sampler call")
    p.add_argument("--max-scenes", type=int, default=None)
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--no-postprocess", action="store_true")
    p.add_argument("--fields", default=",".join(DEFAULT_FIELDS))
    p.add_argument(
        "--no-verify", action="store_true", help="read shards without checking their sha256"
    )
    p.add_argument("--subset", default=None, help="text file of scenario ids to keep")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    cli.add_guidance_args(p)
    return cli.add_common_args(p)


def sample(
    shards,
    checkpoint,
    out,
    *,
    weights: str = "ema",
    fields=DEFAULT_FIELDS,
    max_scenes: int | None = None,
    subset_file: str | None = None,
    verify: bool = True,
    progress: bool = True,
    guidance=None,
    **eval_fields,
) -> dict:
    """Samples every (selected) scene and writes ``out`` (npz); returns its meta dict.
    ``progress``: a bar of scenes on stderr (else one line per batch); ``guidance``: a
    ``guidance.GuidanceSpec`` (the guided sampler)."""
    import numpy as np

    from epd_jax import checkpoint as ckpt_lib
    from epd_jax import data, outputs
    from epd_jax import evaluate as ev_lib
    from epd_jax import guidance as guidance_mod
    from epd_jax.config import replace

    out = pathlib.Path(out)
    outputs.check_writable(out.parent)  # before any work
    model = ckpt_lib.load_model(checkpoint, weights=weights)
    ecfg = replace(model.config, **{f"eval.{k}": v for k, v in eval_fields.items()}).eval
    subset = None
    if subset_file:
        subset = [line.strip() for line in open(subset_file) if line.strip()]
    ds = data.ShardDataset(shards, subset=subset, verify=verify)
    ev_lib.check_shards_for_model(ds, model.config.model)
    n_total = ds.num_scenes if max_scenes is None else min(ds.num_scenes, max_scenes)
    if n_total == 0:
        raise ev_lib.EvalError(f"{shards}: no scenes to sample")
    batch_size = max(1, min(ecfg.batch_size, n_total))
    ms = ev_lib.ModelSampler.for_eval(model, ecfg, batch_size, ds, guidance=guidance)
    records = (rec for i, rec in zip(range(n_total), ds.records()))
    arrays: dict[str, list] = {f: [] for f in fields}
    gxy, gh, ids, valid, current, fixed = [], [], [], [], [], []
    t0 = time.time()
    bar = ev_lib.progress_bar(None, n_total, progress, "sample") if progress else None
    for index, recs in enumerate(ev_lib.chunks(records, batch_size)):
        raw, futs = ms(recs, index)
        if guidance is not None:  # which agents were held
            for rec in recs:
                fm = np.zeros(len(rec["agent_valid"]), bool)
                fm[list(guidance_mod.fixed_agents(rec, guidance))] = True
                fixed.append(fm)
        for f in fields:
            if f not in raw:
                raise ev_lib.EvalError(
                    f"--fields: unknown sampler output {f!r} (have {sorted(raw)})"
                )
            arrays[f].append(raw[f])
        gxy += [f["global_xy"] for f in futs]
        gh += [f["global_heading"] for f in futs]
        ids += [r["scenario_id"] for r in recs]
        valid += [np.asarray(r["agent_valid"], bool) for r in recs]
        current += [
            np.asarray(r["agent_valid"], bool) & np.asarray(r["agent_x_mask"], bool)[:, -1]
            for r in recs
        ]
        if bar is not None:
            bar.update(len(recs))
        else:
            print(f"sample: {len(ids)}/{n_total} scenes", file=sys.stderr, flush=True)
    if bar is not None:
        bar.close()
    meta = {
        "weights": model.source,
        "num_samples": ecfg.num_samples,
        "ddim_steps": ecfg.ddim_steps,
        "seed": ecfg.seed,
        "batch_size": batch_size,
        "postprocess": ecfg.postprocess,
        "overrides": eval_fields,
        "sampler": model.config.diffusion.sampler,
        "eta": model.config.diffusion.eta,
        "guidance": None if guidance is None else ev_lib.guidance_summary(guidance),
        "seconds": time.time() - t0,
    }
    payload = dict(
        scenario_id=np.asarray(ids),
        agent_valid=np.stack(valid),
        agent_current=np.stack(current),
        global_xy=np.stack(gxy),
        global_heading=np.stack(gh),
        meta_json=np.asarray(json.dumps(meta)),
        **{f: np.concatenate(v) for f, v in arrays.items()},
    )
    if guidance is not None:
        payload["fix_mask"] = np.stack(fixed)
    outputs.write_with(out, lambda p: np.savez(p, **payload))  # temporary name, then rename
    meta["num_scenes"] = len(ids)
    return meta


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    cli.setup(args)
    from epd_jax.config import eval_overrides, overrides_line

    flags = {
        "num_samples": args.num_samples,
        "ddim_steps": args.ddim_steps,
        "batch_size": args.batch_size,
        "seed": args.seed,
        "postprocess": False if args.no_postprocess else None,
    }
    try:
        spec = cli.guidance_from_args(args)
        over = eval_overrides(flags, [])
        if line := overrides_line("sample", over):
            print(line, file=sys.stderr)
        meta = sample(
            args.shards,
            args.checkpoint,
            args.out,
            weights=args.weights,
            fields=[f for f in args.fields.split(",") if f],
            max_scenes=args.max_scenes,
            subset_file=args.subset,
            verify=not args.no_verify,
            progress=not args.no_progress,
            guidance=spec,
            **over,
        )
    except cli.known_errors() as e:
        return cli.fail("sample", e, args)
    print(
        f"wrote {args.out}: {meta['num_scenes']} scenes x {meta['num_samples']} samples, "
        f"K={meta['ddim_steps']}, {meta['seconds']:.1f} s ({meta['weights']})"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
