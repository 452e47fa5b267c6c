"""DDIM step sweep: realism metrics and sampling time per scene as functions of K (REFERENCE §6.5).

    python -m experiments.sweep --checkpoint DIR --shards DIR --ddim-steps 1,2,5,10,20,50,100
        [--samples 32] [--subset all|R20P|C500|FILE] [--batch-size 8] [--config 2024|2025]
        [--seed 0] [--no-postprocess] [--out sweep_out]

For every K the sampler (``epd_jax.sampler.make_sample_fn``) is lowered and compiled ONCE ahead of
time (``jax.jit(...).lower(...).compile()``); the compile time is reported apart. The timed loop
then calls only that compiled executable over device-resident batches (one untimed warm-up call
first), blocking on each result, and a ``jax.monitoring`` listener counts backend compiles inside
the timed region (reported as ``compiles_during_timing``; 0 means the timing excludes compilation).
Sampling time per scene = the timed total / the number of real (unpadded) scenes. Post-processing
(REFERENCE §9.2; finite-difference headings for the sequence representation) and WOSAC scoring
(``experiments.eval.score_futures``) run after the timing on the host.

Outputs in ``--out``: ``sweep.json`` (per K: summary of every metric, timings), ``sweep.md`` (table)
and ``sweep.png`` (log-log: realism meta metric and sampling time per scene vs K).
K must divide 1000 (REFERENCE §6.5).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import pathlib
import sys
import time
from typing import Any, Mapping, Sequence

import numpy as np

from epd_jax import data
from experiments import eval as ev

# (field, header, digits) of the sweep table; timings are added by ``markdown``.
TABLE = (
    ("realism_meta_metric", "Realism meta", 4), ("kinematic_metrics", "Kinematic", 4),
    ("interactive_metrics", "Interactive", 4), ("map_based_metrics", "Map", 4),
    ("min_average_displacement_error", "minADE (WOSAC, m)", 3), ("min_ade", "minADE (m)", 3),
    ("coverage", "Coverage (m)", 3),
)


class SweepError(RuntimeError):
    """Bad sweep input; the message names it."""


@contextlib.contextmanager
def count_backend_compiles():
    """Counts XLA backend compilations inside the ``with`` block: yields a one-element list."""
    import jax
    from jax._src import dispatch

    counter = [0]
    active = [True]

    def listener(event: str, duration: float, **kwargs) -> None:
        if active[0] and event == dispatch.BACKEND_COMPILE_EVENT:
            counter[0] += 1

    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        yield counter
    finally:
        active[0] = False  # inert even if the (private) unregister below changes
        with contextlib.suppress(Exception):
            from jax._src import monitoring
            monitoring.unregister_event_duration_listener(listener)


def check_model_degrees(manifest: Mapping[str, Any], model_config, where: str) -> None:
    """Shards must be prepared with the model's degrees and step counts (``data.check_manifest``
    restricted to the model fields: evaluation shards may use other padding sizes)."""
    from epd_jax import data
    from epd_jax.config import Config
    from epd_jax.schema import SceneSizes

    sizes = SceneSizes.from_dict(manifest["sizes"])
    data.check_manifest(manifest, Config(model=model_config, data=sizes), where)


def futures_of(out: Mapping[str, np.ndarray], b: int, rec, model_config, pp) -> dict:
    """Post-processed global futures of scene ``b`` of a sampler output (as
    ``experiments.eval.ModelSampler``, for both representations)."""
    from epd_jax import features, geometry
    from epd_jax.postprocess import postprocess

    tb = features.target_builder(rec)
    cps = out["cps"][b] if model_config.representation == "polynomial" else None
    fut = postprocess(out["traj_agent"][b], cps, tb["agent_origin"], tb["agent_theta"],
                      np.zeros(2, np.float32), np.float32(0.0), pp)
    scene_xy = np.asarray(fut.scene_xy, np.float64)
    theta = float(rec["global_theta"])
    gxy = geometry.from_frame(scene_xy, np.asarray(rec["global_origin"], np.float64), theta)
    gh = geometry.wrap_angle(np.asarray(fut.global_heading, np.float64) + theta)
    return {"global_xy": gxy, "global_heading": gh,
            "stationary_fraction": float(np.mean(np.asarray(fut.stationary)))}


def postprocess_config(model_config, enabled: bool):
    from epd_jax.postprocess import PostprocessConfig

    source = "finite_difference" if model_config.representation == "sequence" else "derivative"
    return PostprocessConfig(enabled=enabled, heading_source=source)


class SceneSet:
    """The evaluation scenes, their host batches (padded by repetition) and metric scenes, built
    once and shared by every K."""

    def __init__(self, shards, model_config, *, subset: str = "all", batch_size: int = 8,
                 config: str = "2024", samples: int = 32, seed: int = 0):
        from epd_jax import train
        from epd_jax.data import ShardDataset

        cache: dict = {}
        ids, self.missing = ev._select(shards, subset, config, samples, seed, False, cache)
        ds = ShardDataset(shards, subset=ids, missing_ok=True)
        check_model_degrees(ds.manifest, model_config, str(ds.manifest_path))
        self.records = list(ds.records())
        if not self.records:
            raise SweepError(f"{shards}: no scenes selected (subset {subset!r})")
        self.batch_size = max(1, min(batch_size, len(self.records)))
        self.prepared = [ev.prepare_scene(r) for r in self.records]
        self.batches = []  # (records, host batch)
        for i in range(0, len(self.records), self.batch_size):
            recs = self.records[i:i + self.batch_size]
            padded = recs + [recs[-1]] * (self.batch_size - len(recs))
            self.batches.append((recs, train.batch_from_records(
                padded, monitor=False, representation=model_config.representation,
                seq_map_points=model_config.seq_map_points)))


def run_k(model: "ev.LoadedModel", scenes: SceneSet, k: int, *, samples: int, seed: int,
          config: str, postprocess: bool) -> dict:
    """Compile once, time the sampling, then post-process and score every scene for one K.

    Returns:
      dict: ddim_steps, compile_s, sample_s_total, sample_s_per_scene, warmup_s,
      compiles_during_timing, num_scenes, predictors (``eval.summarize`` of the model rows), rows.
    """
    import jax

    from epd_jax import sampler

    fn = jax.jit(sampler.make_sample_fn(model.graphdef, model.config, samples, k, jit=False))
    key = jax.random.key(seed)
    dev = [jax.device_put(b) for _, b in scenes.batches]
    params = jax.device_put(model.params)
    t0 = time.perf_counter()
    compiled = fn.lower(params, dev[0], key).compile()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    jax.block_until_ready(compiled(params, dev[0], key))  # warm-up (allocations, first run)
    warmup_s = time.perf_counter() - t0
    # Keys derived before the timed region (an eager fold_in compiles on first use).
    keys = jax.block_until_ready([jax.random.fold_in(key, i) for i in range(len(dev))])
    outs, total = [], 0.0
    with count_backend_compiles() as compiles:
        for b, kb in zip(dev, keys):
            t0 = time.perf_counter()
            out = jax.block_until_ready(compiled(params, b, kb))
            total += time.perf_counter() - t0
            outs.append(out)
        n_compiles = compiles[0]
    pp = postprocess_config(model.config.model, postprocess)
    rows = []
    j = 0
    for (recs, _), out in zip(scenes.batches, outs):
        host = jax.device_get(out)
        for b, rec in enumerate(recs):
            fut = futures_of(host, b, rec, model.config.model, pp)
            res = ev.score_futures(rec, fut, config, scenes.prepared[j])
            res["stationary_fraction"] = fut["stationary_fraction"]
            rows.append({"scenario_id": rec["scenario_id"], "predictor": ev.MODEL, **res})
            j += 1
    n = len(scenes.records)
    return {"ddim_steps": k, "compile_s": compile_s, "warmup_s": warmup_s,
            "sample_s_total": total, "sample_s_per_scene": total / n,
            "compiles_during_timing": n_compiles, "num_scenes": n,
            "predictors": ev.summarize(rows), "rows": rows}


def sweep(checkpoint, shards, ddim_steps: Sequence[int], *, samples: int = 32,
          subset: str = "all", batch_size: int = 8, config: str = "2024", seed: int = 0,
          postprocess: bool = True, out=None, progress: bool = True) -> dict:
    """Runs the sweep (module docstring); returns {"run": ..., "results": [run_k dicts]}."""
    from epd_jax import diffusion

    model = ev.load_model(checkpoint)
    for k in ddim_steps:
        try:
            diffusion.sampler_timesteps(model.config.diffusion, k)
        except ValueError as e:
            raise SweepError(f"--ddim-steps {k}: {e}") from e
    scenes = SceneSet(shards, model.config.model, subset=subset, batch_size=batch_size,
                      config=config, samples=samples, seed=seed)
    results = []
    for k in ddim_steps:
        res = run_k(model, scenes, k, samples=samples, seed=seed, config=config,
                    postprocess=postprocess)
        results.append(res)
        if progress:
            meta = res["predictors"][ev.MODEL]["realism_meta_metric"]["mean"]
            print(f"K={k}: realism meta {meta:.4f}, {1e3 * res['sample_s_per_scene']:.1f} ms/scene "
                  f"(compile {res['compile_s']:.1f} s)", file=sys.stderr)
    summary = {"run": {"checkpoint": str(checkpoint), "shards": str(shards), "subset": subset,
                       "samples": samples, "batch_size": scenes.batch_size, "config": config,
                       "seed": seed, "postprocess": postprocess,
                       "representation": model.config.model.representation,
                       "num_scenes": len(scenes.records)},
               "results": results}
    if out is not None:
        write_outputs(summary, pathlib.Path(out))
    return summary


def _mean(res, field):
    s = res["predictors"].get(ev.MODEL, {}).get(field)
    return math.nan if s is None else s["mean"]


def markdown(summary: Mapping[str, Any]) -> str:
    run = summary["run"]
    lines = ["# DDIM step sweep", "",
             f"Checkpoint `{run['checkpoint']}` ({run['representation']}), "
             f"shards `{run['shards']}`, subset `{run['subset']}` ({run['num_scenes']} scenes), "
             f"{run['samples']} samples, "
             f"batch {run['batch_size']}, WOSAC config {run['config']}.", "",
             "| K | " + " | ".join(h for _, h, _ in TABLE)
             + " | Sampling (ms/scene) | Compile (s) |",
             "|---" * (len(TABLE) + 3) + "|"]
    for r in summary["results"]:
        cells = [f"{_mean(r, f):.{d}f}" for f, _, d in TABLE]
        lines.append(f"| {r['ddim_steps']} | " + " | ".join(cells)
                     + f" | {1e3 * r['sample_s_per_scene']:.2f} | {r['compile_s']:.2f} |")
    lines += ["", "Sampling time: compiled sampler only (compile reported apart, one warm-up call "
              "excluded), per real scene, including the encoder; post-processing and scoring "
              "excluded.", ""]
    return "\n".join(lines)


def write_outputs(summary: Mapping[str, Any], out: pathlib.Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    slim = {"run": summary["run"],
            "results": [{k: v for k, v in r.items() if k != "rows"} for r in summary["results"]]}
    (out / "sweep.json").write_text(json.dumps(slim, indent=2, sort_keys=True))
    (out / "sweep.md").write_text(markdown(summary))
    plot(summary, out / "sweep.png")


def plot(summary: Mapping[str, Any], path: pathlib.Path) -> None:
    """Log-log panels: realism meta metric vs K and sampling time per scene vs K."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ks = [r["ddim_steps"] for r in summary["results"]]
    meta = [_mean(r, "realism_meta_metric") for r in summary["results"]]
    ms = [1e3 * r["sample_s_per_scene"] for r in summary["results"]]
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.6))
    axes[0].loglog(ks, meta, "o-")
    axes[0].set_ylabel("realism meta metric")
    axes[1].loglog(ks, ms, "s-", color="tab:red")
    axes[1].set_ylabel("sampling time per scene (ms)")
    for ax in axes:
        ax.set_xlabel("DDIM steps K")
        ax.grid(True, which="both", alpha=0.3)
    fig.suptitle(f"DDIM sweep ({summary['run']['representation']}, "
                 f"{summary['run']['num_scenes']} scenes)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m experiments.sweep",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", required=True, help="params checkpoint folder")
    ap.add_argument("--shards", required=True)
    ap.add_argument("--ddim-steps", default="1,2,5,10,20,50,100",
                    help="comma list of K (divisors of 1000)")
    ap.add_argument("--samples", type=int, default=32)
    ap.add_argument("--subset", default="all")
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--config", default="2024", choices=("2024", "2025"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-postprocess", action="store_true")
    ap.add_argument("--out", default="sweep_out")
    ap.add_argument("--quiet", action="store_true")
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        ks = [int(s) for s in args.ddim_steps.split(",") if s.strip()]
    except ValueError:
        print(f"sweep: --ddim-steps {args.ddim_steps!r}: expected a comma list of integers",
              file=sys.stderr)
        return 2
    try:
        summary = sweep(args.checkpoint, args.shards, ks, samples=args.samples,
                        subset=args.subset, batch_size=args.batch_size, config=args.config,
                        seed=args.seed, postprocess=not args.no_postprocess, out=args.out,
                        progress=not args.quiet)
    except (SweepError, ev.EvalError, FileNotFoundError, data.ManifestMismatchError,
            data.ShardFormatError) as e:
        print(f"sweep: {e}", file=sys.stderr)
        return 2
    print(markdown(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
