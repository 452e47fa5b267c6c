"""Size buckets against one padded shape, alternated in one process: training and sampling
throughput on a shard directory (e.g. a mix of SUMO, sensor-log and A2 scenes).

    python -m experiments.tools.bench_buckets --shards DIR [--config S] [--steps 30] [--batch 8]
        [--buckets 4] [--rounds 2] [--samples 32] [--ddim-steps 10] [--json OUT]

Training: ``epd_jax.loop.train_and_evaluate`` for ``--steps`` updates per run, each mode once per
round (order alternated), after one untimed run per mode that fills the persistent compilation
cache; reported: scenes/s over the updates after the first (``TrainResult.train_s``: compile of
the first bucket excluded; the cache-loaded compiles of the other buckets included, stated) and
the number of step executables. Sampling: ``epd_jax.evaluate.timed_pass`` over every scene
(compiled and warmed up per shape before timing), scenes/s. A random-weight model of the config
(throughput does not depend on the weights). Medians and spread over rounds.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import platform
import statistics
import sys
import tempfile
import time

from epd_jax import cli


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m experiments.tools.bench_buckets", description=__doc__.split("\n\n")[0]
    )
    p.add_argument("--shards", required=True)
    p.add_argument("--config", default="S")
    p.add_argument("--steps", type=int, default=30)
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--buckets", type=int, default=4)
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--samples", type=int, default=32)
    p.add_argument("--ddim-steps", type=int, default=10)
    p.add_argument("--eval-batch", type=int, default=4)
    p.add_argument("--json", default=None)
    return cli.add_common_args(p)


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    cli.setup(args)
    import jax
    from flax import nnx

    from epd_jax import checkpoint, data, loop
    from epd_jax import evaluate as ev_lib
    from epd_jax import model as model_lib
    from epd_jax.config import replace
    from experiments.configs.base import get_config

    ds = data.ShardDataset(args.shards)
    sizes = ds.sizes
    base = get_config(
        args.config,
        **{
            "data.max_agents": sizes.max_agents,
            "data.max_map_elements": sizes.max_map_elements,
            "train.batch_size": args.batch,
            "train.max_steps": args.steps,
            "train.log_every": 10**9,
            "train.checkpoint_every": 10**9,
        },
    )
    modes = {"caps": None, f"{args.buckets} buckets": args.buckets}
    tmp = pathlib.Path(tempfile.mkdtemp(prefix="bench-buckets-"))
    runs = 0

    def train_once(mode):
        nonlocal runs
        runs += 1
        cfg = replace(base, **{"train.size_buckets": mode})
        res = loop.train_and_evaluate(
            cfg, ds, None, tmp / f"w{runs}", export=False, progress=False, log=lambda m: None
        )
        return res.train_s, res.steps

    def sample_once(mode, loaded, scenes):
        ecfg = replace(
            loaded.config.eval,
            num_samples=args.samples,
            ddim_steps=args.ddim_steps,
            batch_size=args.eval_batch,
            size_buckets=mode,
        )
        r = ev_lib.timed_pass(loaded, scenes, ecfg)
        return r["sample_s_total"], r["num_scenes"], r["compile_s"]

    results: dict[str, dict[str, list[float]]] = {m: {"train": [], "sample": []} for m in modes}
    for m, mode in modes.items():  # untimed: fill the compilation cache
        train_once(mode)
        print(f"warm-up train ({m}) done", file=sys.stderr, flush=True)
    model = model_lib.EPDiffuser(base.model, nnx.Rngs(0))
    checkpoint.export_model(tmp / "model", nnx.state(model, nnx.Param), base)
    loaded = checkpoint.load_model(tmp / "model")
    scenes = ev_lib.SceneSet(
        args.shards, replace(base.eval, batch_size=args.eval_batch), base.model
    )
    for r in range(args.rounds):
        order = list(modes.items()) if r % 2 == 0 else list(modes.items())[::-1]
        for m, mode in order:
            t0 = time.perf_counter()
            train_s, steps = train_once(mode)
            results[m]["train"].append((steps - 1) * args.batch / train_s)
            s_s, n, comp = sample_once(mode, loaded, scenes)
            results[m]["sample"].append(n / s_s)
            print(
                f"round {r} {m}: train {results[m]['train'][-1]:.2f} scenes/s, sampling "
                f"{results[m]['sample'][-1]:.2f} scenes/s (compile {comp:.1f} s; "
                f"{time.perf_counter() - t0:.0f} s)",
                file=sys.stderr,
                flush=True,
            )
    na, nm = ds.scene_counts()
    summary = {
        "shards": str(args.shards),
        "num_scenes": ds.num_scenes,
        "caps": [sizes.max_agents, sizes.max_map_elements],
        "buckets": [list(s) for s in ds.buckets(args.buckets).shapes],
        "agents_min_median_max": [int(na.min()), float(statistics.median(na)), int(na.max())],
        "map_min_median_max": [int(nm.min()), float(statistics.median(nm)), int(nm.max())],
        "config": args.config,
        "batch": args.batch,
        "steps": args.steps,
        "samples": args.samples,
        "ddim_steps": args.ddim_steps,
        "machine": f"{platform.processor() or platform.machine()}, {jax.device_count()} "
        f"{jax.devices()[0].platform} device(s)",
        "jax": jax.__version__,
        "date": time.strftime("%Y-%m-%d"),
        "modes": {
            m: {
                k: {"median": statistics.median(v), "min": min(v), "max": max(v), "runs": v}
                for k, v in d.items()
            }
            for m, d in results.items()
        },
    }
    print(json.dumps(summary, indent=2))
    if args.json:
        from epd_jax import outputs

        outputs.write_json(args.json, summary)
    return 0


if __name__ == "__main__":
    sys.exit(main())
