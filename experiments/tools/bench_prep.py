"""Prep throughput: scenes/s per worker and where the time goes (read / tracking / future fit /
map fit / rest of the record / shard writing), on the real A2 scenario repeated under new ids.

  .venv/bin/python -m experiments.tools.bench_prep --scenes 24 --runs 5

Each run prepares ``--scenes`` copies through ``data_prep.shards.build_dataset`` (the CLI's code
path) with ``--workers`` workers (default 1: the per-worker rate) and times the whole run; phase
shares come from the per-scene ``stats["timings"]`` of ``data_prep.scene.prepare_scenario``. The
median over ``--runs`` is reported with a projection for ``--target`` scenes on ``--cores`` cores
assuming linear scaling (shard tasks share nothing).

Time inside the TLS line search (``data_prep.map_fit._line_search``, wrapped by a timer in this
process when it exists) is reported as a share of the map fit and of the whole run.

Before/after comparisons: ``--against TREE`` runs every round twice, alternated, once with this
checkout's ``data_prep`` and once with the one in TREE (another checkout, e.g. a ``git worktree``
of the previous commit), each round in a fresh subprocess, and reports the medians of both:

  git worktree add /tmp/before HEAD~1
  .venv/bin/python -m experiments.tools.bench_prep --scenes 24 --runs 5 --against /tmp/before
"""

from __future__ import annotations

import argparse
import json
import pathlib
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from typing import Callable

REPO = pathlib.Path(__file__).resolve().parents[2]  # experiments/tools/ -> the repository root
REAL = REPO.parent / "shared" / "data" / "real" / "argoverse2" / "motion_forecasting"
PRIORS = REPO.parent / "shared" / "data" / "priors"


def copy_scenario_as(
    src: pathlib.Path,
    dst_root: pathlib.Path,
    new_id: str,
    table_fn: Callable | None = None,
    map_fn: Callable | None = None,
    raw_bytes_fn: Callable | None = None,
) -> pathlib.Path:
    """Copies an A2 scenario folder under ``new_id`` (files renamed, ``scenario_id`` column
    rewritten), optionally altering the table, the map JSON or the parquet bytes.

    Returns:
      the new folder ``dst_root / new_id``.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    (parquet,) = src.glob("scenario_*.parquet")
    (map_json,) = src.glob("log_map_archive_*.json")
    d = dst_root / new_id
    d.mkdir(parents=True)
    table = pq.read_table(parquet)
    idx = table.schema.get_field_index("scenario_id")
    table = table.set_column(
        idx, "scenario_id", pa.array([new_id] * len(table), table.schema.field(idx).type)
    )
    if table_fn:
        table = table_fn(table)
    out = d / f"scenario_{new_id}.parquet"
    pq.write_table(table, out)
    if raw_bytes_fn:
        out.write_bytes(raw_bytes_fn(out.read_bytes()))
    doc = json.loads(map_json.read_text())
    if map_fn:
        doc = map_fn(doc)
    (d / f"log_map_archive_{new_id}.json").write_text(json.dumps(doc))
    return d


def _line_search_timer() -> list[float] | None:
    """Wraps ``map_fit._line_search`` (if this tree has it) to accumulate its wall time."""
    from data_prep import map_fit

    spent = [0.0]
    inner = getattr(map_fit, "_line_search", None)
    if inner is None:
        return None

    def timed(*args, **kwargs):
        t0 = time.perf_counter()
        try:
            return inner(*args, **kwargs)
        finally:
            spent[0] += time.perf_counter() - t0

    map_fit._line_search = timed
    return spent


def one_run(
    folders: list[str], out: pathlib.Path, workers: int, priors, compression: str | None = None
) -> dict:
    from data_prep import shards
    from data_prep.executor import LocalExecutor
    from epd_jax.schema import SceneSizes

    spent = _line_search_timer()
    t0 = time.perf_counter()
    summary = shards.build_dataset(
        folders,
        out,
        sizes=SceneSizes(),
        dataset="argoverse2",
        split="train",
        priors=priors,
        priors_identity=priors.identity(),
        prepare="data_prep.scene:prepare_scenario",
        executor=LocalExecutor(workers),
        shard_size=max(1, len(folders) // max(workers, 1)),
        compression=compression,
        overwrite=True,
    )
    wall = time.perf_counter() - t0
    if summary.manifest["num_skipped"]:
        raise RuntimeError(f"benchmark scenes were skipped: {summary.manifest['skipped'][:2]}")
    phases: dict[str, float] = {}
    for t in summary.timings:
        for k, v in t.items():
            phases[k] = phases.get(k, 0.0) + v
    per_scene = [sum(t.values()) for t in summary.timings]
    return {
        "wall_s": wall,
        "phases_s": phases,
        "prepare_s": sum(per_scene),
        "per_scene_median_s": statistics.median(per_scene),
        "line_search_s": spent[0] if spent is not None and workers <= 1 else None,
        "bytes": sum(s["bytes"] for s in summary.manifest["shards"]),
    }


def _rounds(args, count: int) -> list[dict]:
    """``count`` runs of ``args.scenes`` copies in this process (this tree's ``data_prep``)."""
    from data_prep.priors import load_priors

    (src,) = [p for p in REAL.iterdir() if p.is_dir()]
    priors = load_priors(PRIORS, "argoverse2")
    tmp = pathlib.Path(tempfile.mkdtemp(prefix="bench_prep_"))
    try:
        folders = [
            str(copy_scenario_as(src, tmp / "raw", f"bench-{i:05d}")) for i in range(args.scenes)
        ]
        comp = None if args.compression == "none" else args.compression
        return [one_run(folders, tmp / "out", args.workers, priors, comp) for _ in range(count)]
    finally:
        shutil.rmtree(tmp)


def _subprocess_round(args, tree: pathlib.Path | None) -> dict:
    """One round in a fresh interpreter, importing ``data_prep`` from ``tree`` (None: this one)."""
    cmd = [
        sys.executable,
        str(pathlib.Path(__file__).resolve()),
        "--one-round",
        "--scenes",
        str(args.scenes),
        "--workers",
        str(args.workers),
        "--compression",
        args.compression,
    ]
    env = dict(__import__("os").environ)
    root = tree if tree is not None else REPO
    env["PYTHONPATH"] = str(root) + (":" + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    out = subprocess.run(cmd, env=env, check=True, capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def _summary(args, runs: list[dict]) -> dict:
    walls = [r["wall_s"] for r in runs]
    med = sorted(runs, key=lambda r: r["wall_s"])[(len(runs) - 1) // 2]  # (lower) median run
    rate = args.scenes / med["wall_s"]  # scenes/s for the run
    per_worker = rate / args.workers
    shares = {k: v / med["wall_s"] / args.workers for k, v in sorted(med["phases_s"].items())}
    shares["shards+overhead"] = 1.0 - sum(shares.values())
    hours = args.target / (per_worker * args.cores) / 3600
    out = {
        "wall_s_all_runs": [round(w, 3) for w in walls],
        "median_wall_s": round(med["wall_s"], 3),
        "scenes_per_s_per_worker": round(per_worker, 3),
        "per_scene_prepare_median_s": round(med["per_scene_median_s"], 4),
        "per_scene_prepare_median_s_all_runs": [round(r["per_scene_median_s"], 4) for r in runs],
        "time_share": {k: round(v, 3) for k, v in shares.items()},
        "bytes_per_scene": med["bytes"] // args.scenes,
        f"projection_{args.target}_scenes_{args.cores}_cores_h": round(hours, 2),
        f"projection_{args.target}_scenes_disk_GB": round(
            med["bytes"] / args.scenes * args.target / 1e9, 1
        ),
    }
    if med.get("line_search_s") is not None:
        out["line_search_share_of_map_fit"] = round(
            med["line_search_s"] / max(med["phases_s"].get("map_fit", 0.0), 1e-12), 3
        )
        out["line_search_share_of_run"] = round(med["line_search_s"] / med["wall_s"], 3)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenes", type=int, default=24)
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--target", type=int, default=200_000)
    ap.add_argument("--cores", type=int, default=16)
    ap.add_argument("--compression", choices=("none", "zstd", "lz4"), default="none")
    ap.add_argument(
        "--against",
        type=pathlib.Path,
        default=None,
        help="another checkout: alternate rounds with its data_prep (before/after)",
    )
    ap.add_argument("--one-round", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()

    if args.one_round:  # a subprocess of --against: one run, raw numbers as one JSON line
        print(json.dumps(_rounds(args, 1)[0]))
        return
    report = {
        "host": platform.node(),
        "python": platform.python_version(),
        "scenes": args.scenes,
        "runs": args.runs,
        "workers": args.workers,
        "compression": args.compression,
    }
    if args.against is None:
        report.update(_summary(args, _rounds(args, args.runs)))
    else:
        if not (args.against / "data_prep" / "map_fit.py").is_file():
            raise SystemExit(f"--against {args.against}: not an epd-jax checkout (no data_prep/)")
        here, there = [], []
        for i in range(args.runs):  # alternated, this tree first on even rounds
            order = [(here, None), (there, args.against)]
            for runs, tree in order if i % 2 == 0 else order[::-1]:
                runs.append(_subprocess_round(args, tree))
                print(
                    f"round {i + 1}/{args.runs} {'this' if tree is None else tree}: "
                    f"{runs[-1]['wall_s']:.3f} s",
                    file=sys.stderr,
                )
        report["this_tree"] = _summary(args, here)
        report["against"] = {"tree": str(args.against), **_summary(args, there)}
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
