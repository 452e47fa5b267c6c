"""Benchmark of the evaluation pipeline's scorer on real shards: seconds per scene after compiling.

Each scene of each shard directory is scored the way ``experiments.eval`` scores it
(``evaluate.prepare_scene`` -> ``evaluate.score_futures``: WOSAC fields and displacement metrics)
for constant-velocity futures of 32 samples; one warm-up call per scene compiles, then the median
of ``--runs`` calls is its time. The report gives, per scene, the padded sizes, the median
seconds and a digest of the scores (equal digests: identical scores, to compare two versions of
the code), plus the machine share of the timed calls (``epd_jax.timing.MachineShare``).

  python -m experiments.tools.bench_scoring --shards runs/ref/shards/womd [--shards ...]
      [--runs 3] [--samples 32] [--json out.json]

For a before / after comparison run it alternately from two checkouts in one session (the
machine drifts), e.g. ``PYTHONPATH=OLD_CHECKOUT python experiments/tools/bench_scoring.py ...``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import pathlib
import platform
import statistics
import sys
import time

import jax
import numpy as np

from epd_jax import data, evaluate
from epd_jax.timing import MachineShare


def scene_digest(row: dict) -> str:
    """sha256 of the scores' float values (field order fixed), first 12 hex digits."""
    vals = [(k, float(v)) for k, v in sorted(row.items()) if isinstance(v, (int, float))]
    return hashlib.sha256(json.dumps(vals).encode()).hexdigest()[:12]


def bench_scene(record, samples: int, runs: int) -> dict:
    futures = evaluate.baseline_futures("cv", record, samples)
    t0 = time.perf_counter()
    prepared = evaluate.prepare_scene(record)
    row = evaluate.score_futures(record, futures, "2024", prepared=prepared)
    first = time.perf_counter() - t0
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        row = evaluate.score_futures(
            record, futures, "2024", prepared=evaluate.prepare_scene(record)
        )
        times.append(time.perf_counter() - t0)
    scene = prepared[0]
    return {
        "scenario_id": str(record["scenario_id"]),
        "agents_valid": int(np.sum(np.asarray(record["agent_valid"], bool))),
        "agents_padded": int(np.shape(scene.valid)[0]),
        "evaluated": int(np.sum(np.asarray(scene.eval_mask))),
        "max_eval": int(prepared[2]),
        "road_edge": list(np.shape(scene.road_edge_valid)),
        "first_call_s": first,
        "median_s": statistics.median(times),
        "times_s": times,
        "scores_digest": scene_digest(row),
        "realism_meta_metric": float(row["realism_meta_metric"]),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shards", action="append", required=True, help="shard directory (repeat)")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--samples", type=int, default=32)
    ap.add_argument("--json", default="")
    args = ap.parse_args(argv)
    sets = []
    share = MachineShare()
    for root in args.shards:
        try:
            records = list(data.ShardDataset(root).records())
        except evaluate.input_errors() as e:
            print(f"{root}: {e}", file=sys.stderr)
            return 2
        rows = []
        for rec in records:
            rows.append(bench_scene(rec, args.samples, args.runs))
            print(
                json.dumps({k: rows[-1][k] for k in ("scenario_id", "agents_padded", "median_s")})
            )
        total = sum(r["median_s"] for r in rows)
        sets.append({"shards": str(root), "scenes": rows, "seconds_per_scene": total / len(rows)})
        print(f"{root}: {len(rows)} scenes, {total / len(rows):.3f} s per scene", flush=True)
    out = {
        "date": time.strftime("%Y-%m-%d"),
        "jax": jax.__version__,
        "cpu": platform.processor() or platform.machine(),
        "code": str(pathlib.Path(evaluate.__file__).resolve().parents[1]),
        "samples": args.samples,
        "runs": args.runs,
        "machine": share.summary(),
        "sets": sets,
    }
    if args.json:
        path = pathlib.Path(args.json)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(json.dumps(out, indent=1))
        tmp.replace(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
