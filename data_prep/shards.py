"""Scene records -> Arrow IPC shard files + ``manifest.json`` (format: ``epd_jax.data``).

A run maps a sorted list of inputs (scenario folders) to shards: shard k holds the records of inputs
``[k * shard_size, (k + 1) * shard_size)`` that prepared cleanly, in input order; the others are
listed as skipped with the reason. Each shard file is written to a temporary name, fsynced and
renamed, and carries its own metadata (inputs, scene ids, skips, truncation counts, fit-error
statistics, run identity), so a file either exists complete or not at all. A rerun with the same
run identity keeps the complete shards, redoes the missing ones and rewrites the manifest
(also atomically): the result is byte-identical to an uninterrupted run.

Nothing nondeterministic (wall time, output path, host) goes into the files; timings reported by
``prepare`` under ``stats["timings"]`` are returned to the caller but not stored.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import inspect
import io
import json
import os
import pathlib
import subprocess
import sys
from typing import Any, Callable, Iterable, Mapping, Sequence

import numpy as np
import pyarrow as pa

from epd_jax import data as shard_format
from epd_jax.data import sha256_file
from epd_jax.schema import SCHEMA_VERSION, SceneSizes, validate_record

SHARD_PATTERN = "shard-{:05d}.arrow"
TMP_PREFIX = ".tmp-"
TIMING_KEY = "timings"  # stats[TIMING_KEY]: {phase: seconds}, not stored (nondeterministic)
COMPRESSIONS = (None, "zstd", "lz4")

_REPO = pathlib.Path(__file__).resolve().parents[1]
_PACKAGES = ("data_prep", "epd_jax")


class PrepError(RuntimeError):
    """A prep run cannot go on (strict failure, output from another run, ...)."""


# --------------------------------------------------------------------------------------------
# Atomic files
# --------------------------------------------------------------------------------------------


def _fsync_dir(path: pathlib.Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write_bytes(path: str | pathlib.Path, data: bytes) -> None:
    """Writes ``data`` to ``path`` via a temporary file in the same folder, fsync and rename, so
    readers (and reruns) see either the old state or the complete file."""
    path = pathlib.Path(path)
    tmp = path.with_name(f"{TMP_PREFIX}{os.getpid()}-{path.name}")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    _fsync_dir(path.parent)


def atomic_write_json(path: str | pathlib.Path, obj: Any) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=1, sort_keys=True) + "\n").encode())


def remove_stale_temporaries(out_dir: pathlib.Path) -> list[pathlib.Path]:
    """Deletes temporary files left by an interrupted run (they are never complete)."""
    stale = sorted(out_dir.glob(f"{TMP_PREFIX}*"))
    for p in stale:
        p.unlink()
    return stale


# --------------------------------------------------------------------------------------------
# Shard files
# --------------------------------------------------------------------------------------------


def encode_shard(
    records: Sequence[Mapping[str, Any]],
    sizes: SceneSizes,
    meta: Mapping[str, Any],
    compression: str | None = None,
) -> bytes:
    """The bytes of one shard file (Arrow IPC file, one record batch).

    Args:
      records: scene records matching ``sizes``.
      meta: JSON-able shard metadata stored under the schema key ``epd_shard``.
      compression: None, "zstd" or "lz4" (IPC buffer compression).
    """
    if compression not in COMPRESSIONS:
        raise ValueError(f"compression must be one of {COMPRESSIONS}, got {compression!r}")
    table = shard_format.records_to_table(
        records, sizes, {shard_format.SHARD_META_KEY: json.dumps(meta, sort_keys=True).encode()}
    )
    sink = io.BytesIO()
    options = pa.ipc.IpcWriteOptions(compression=compression)
    with pa.ipc.new_file(sink, table.schema, options=options) as writer:
        # One record batch per shard: the loader reads whole shards anyway.
        writer.write_table(table, max_chunksize=max(1, len(table)))
    return sink.getvalue()


def write_shard(
    path: str | pathlib.Path,
    records: Sequence[Mapping[str, Any]],
    sizes: SceneSizes,
    meta: Mapping[str, Any],
    compression: str | None = None,
) -> dict[str, Any]:
    """Encodes and atomically writes one shard; returns ``{"bytes", "sha256"}`` of the file."""
    blob = encode_shard(records, sizes, meta, compression)
    atomic_write_bytes(path, blob)
    return {"bytes": len(blob), "sha256": hashlib.sha256(blob).hexdigest()}


read_shard = shard_format.read_shard


# --------------------------------------------------------------------------------------------
# Statistics
# --------------------------------------------------------------------------------------------


def flatten_stats(stats: Mapping[str, Any], prefix: str = "") -> dict[str, np.ndarray]:
    """Numeric leaves of a (nested) stats dict as float64 arrays, keyed by dotted path;
    ``stats["timings"]`` is left out (wall time is not reproducible)."""
    out: dict[str, np.ndarray] = {}
    for key, value in stats.items():
        name = f"{prefix}{key}"
        if not prefix and key == TIMING_KEY:
            continue
        if isinstance(value, Mapping):
            out.update(flatten_stats(value, f"{name}."))
            continue
        arr = np.asarray(value)
        if arr.dtype.kind in "biuf":
            out[name] = arr.astype(np.float64).reshape(-1)
    return out


def summarize_stats(per_scene: Iterable[Mapping[str, Any]]) -> dict[str, dict[str, float]]:
    """Per numeric stat over all scenes (array stats: over all elements): count / sum / min / max of
    the finite values and the number of non-finite ones (mergeable across shards)."""
    values: dict[str, list[np.ndarray]] = {}
    for stats in per_scene:
        for key, arr in flatten_stats(stats).items():
            values.setdefault(key, []).append(arr)
    out = {}
    for key in sorted(values):
        arr = np.concatenate(values[key])
        fin = arr[np.isfinite(arr)]
        out[key] = {
            "count": int(fin.size),
            "sum": float(fin.sum()),
            "min": float(fin.min()) if fin.size else None,
            "max": float(fin.max()) if fin.size else None,
            "nonfinite": int(arr.size - fin.size),
        }
    return out


def merge_stats(parts: Iterable[Mapping[str, Mapping[str, Any]]]) -> dict[str, dict[str, Any]]:
    """Merges ``summarize_stats`` outputs (in the given order) and adds ``mean``."""
    out: dict[str, dict[str, Any]] = {}
    for part in parts:
        for key, s in part.items():
            m = out.setdefault(
                key, {"count": 0, "sum": 0.0, "min": None, "max": None, "nonfinite": 0}
            )
            m["count"] += s["count"]
            m["sum"] += s["sum"]
            m["nonfinite"] += s["nonfinite"]
            for k, fn in (("min", min), ("max", max)):
                if s[k] is not None:
                    m[k] = s[k] if m[k] is None else fn(m[k], s[k])
    for m in out.values():
        m["mean"] = m["sum"] / m["count"] if m["count"] else None
    return dict(sorted(out.items()))


def truncation_counts(records: Sequence[Mapping[str, Any]], sizes: SceneSizes) -> dict[str, int]:
    """Scenes whose agents / map elements exceeded the padded sizes, and how many were dropped."""
    agents = np.array([int(r["num_agents_total"]) for r in records], np.int64)
    maps = np.array([int(r["num_map_elements_total"]) for r in records], np.int64)
    over_a = np.maximum(agents - sizes.max_agents, 0)
    over_m = np.maximum(maps - sizes.max_map_elements, 0)
    return {
        "scenes_truncated_agents": int((over_a > 0).sum()),
        "agents_dropped": int(over_a.sum()),
        "scenes_truncated_map": int((over_m > 0).sum()),
        "map_elements_dropped": int(over_m.sum()),
    }


def _merge_counts(parts: Iterable[Mapping[str, int]]) -> dict[str, int]:
    out: dict[str, int] = {}
    for part in parts:
        for k, v in part.items():
            out[k] = out.get(k, 0) + int(v)
    return dict(sorted(out.items()))


# --------------------------------------------------------------------------------------------
# Run identity
# --------------------------------------------------------------------------------------------


def code_files(prepare: Callable) -> list[pathlib.Path]:
    """Source files whose content determines the bytes a run writes: the shard format
    (``data_prep/shards.py``, ``epd_jax/data.py``, ``epd_jax/schema.py``), the module of
    ``prepare`` and the project modules that module uses directly (one import level)."""
    mod = sys.modules[prepare.__module__]
    files = {
        pathlib.Path(__file__).resolve(),
        pathlib.Path(shard_format.__file__).resolve(),
        pathlib.Path(sys.modules["epd_jax.schema"].__file__).resolve(),
        pathlib.Path(mod.__file__).resolve(),
    }
    for value in vars(mod).values():
        used = (
            value
            if inspect.ismodule(value)
            else sys.modules.get(getattr(value, "__module__", None) or "")
        )
        name = getattr(used, "__name__", "")
        path = getattr(used, "__file__", None)
        if name.split(".")[0] in _PACKAGES and path:
            files.add(pathlib.Path(path).resolve())
    return sorted(files)


def code_version(prepare: Callable) -> dict[str, Any]:
    """Package version, git commit (None outside a checkout) and a sha256 of ``code_files``."""
    import epd_jax

    digest = hashlib.sha256()
    for p in code_files(prepare):
        rel = p.relative_to(_REPO) if p.is_relative_to(_REPO) else pathlib.Path(p.name)
        digest.update(str(rel).encode() + b"\0" + p.read_bytes() + b"\0")
    commit = None
    if (_REPO / ".git").exists():
        try:
            commit = subprocess.run(
                ["git", "-C", str(_REPO), "rev-parse", "HEAD"],
                check=True,
                capture_output=True,
                text=True,
                timeout=10,
            ).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            commit = None
    return {
        "package": epd_jax.__version__,
        "git_commit": commit,
        "source_sha256": digest.hexdigest(),
    }


def run_identity(
    *,
    sizes: SceneSizes,
    dataset: str,
    split: str,
    priors_sha256: str | None,
    shard_size: int,
    compression: str | None,
    prepare: str,
    source_sha256: str,
) -> dict[str, Any]:
    """What must agree between a shard already on disk and the current run to reuse it."""
    return {
        "format_version": shard_format.FORMAT_VERSION,
        "schema_version": SCHEMA_VERSION,
        "sizes": sizes.to_dict(),
        "dataset": dataset,
        "split": split,
        "priors_sha256": priors_sha256,
        "shard_size": int(shard_size),
        "compression": compression,
        "prepare": prepare,
        "source_sha256": source_sha256,
    }


# --------------------------------------------------------------------------------------------
# One shard of work
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass
class ShardTask:
    """Everything a worker needs to produce shard ``index`` (picklable).

    Attributes:
      inputs: scenario folders of this shard, sorted; ``scenario_id`` = folder name.
      prepare: ``"module:function"`` with ``fn(folder, priors, sizes[, split=...]) -> (record,
        stats)``; ``split`` is passed when the function accepts it (required for "test").
      priors: the loaded priors object, passed through to ``prepare``.
    """

    index: int
    inputs: list[str]
    out_dir: str
    run: dict[str, Any]
    prepare: str
    priors: Any
    sizes: SceneSizes
    split: str
    strict: bool = False
    compression: str | None = None


@dataclasses.dataclass
class ShardResult:
    """What a worker returns: the shard's metadata (also stored in the file), the file info and the
    per-scene timings (not stored)."""

    index: int
    meta: dict[str, Any]
    file: dict[str, Any]
    timings: list[dict[str, float]]


def resolve(spec: str) -> Callable:
    """``"package.module:function"`` -> the function."""
    module, _, name = spec.partition(":")
    if not module or not name:
        raise ValueError(f"expected 'module:function', got {spec!r}")
    return getattr(importlib.import_module(module), name)


def prepare_takes_split(fn: Callable) -> bool:
    """Whether ``fn`` accepts ``split=`` (needed for the test split, which has no future)."""
    params = inspect.signature(fn).parameters.values()
    return any(p.name == "split" or p.kind is p.VAR_KEYWORD for p in params)


def check_prepare(spec: str, split: str) -> Callable:
    """Resolves ``spec``; raises ``PrepError`` if it cannot prepare ``split``."""
    fn = resolve(spec)
    if split == "test" and not prepare_takes_split(fn):
        raise PrepError(
            f"{spec} takes no `split` argument, so it cannot prepare the test split "
            f"(no future to fit)"
        )
    return fn


def _describe(e: BaseException) -> str:
    return f"{type(e).__name__}: {e}"


def run_shard_task(task: ShardTask) -> ShardResult:
    """Prepares every input of one shard and writes the shard file (runs in a worker).

    A failing input is recorded in ``meta["skipped"]`` with the reason, or, with ``task.strict``,
    stops the shard with ``PrepError`` naming the scenario.
    """
    prepare = check_prepare(task.prepare, task.split)
    # train and val are prepared alike; only the test split needs to be told (no future).
    kwargs = {"split": task.split} if prepare_takes_split(prepare) else {}
    records, stats, timings, skipped = [], [], [], []
    for folder in task.inputs:
        sid = pathlib.Path(folder).name
        try:
            record, st = prepare(folder, task.priors, task.sizes, **kwargs)
            if record.get("scenario_id") != sid:
                raise ValueError(
                    f"record scenario_id {record.get('scenario_id')!r} differs from "
                    f"the folder name {sid!r}"
                )
            validate_record(record, task.sizes, where=str(folder))
            # Encode alone first: a record the codec rejects is this scenario's failure, not the
            # shard's.
            shard_format.records_to_table([record], task.sizes)
        except MemoryError:
            raise  # a property of the machine, not of the scenario: never a (nondeterministic) skip
        except Exception as e:  # noqa: BLE001 - any failure of one scenario is recorded or raised
            if task.strict:
                raise PrepError(f"scenario {folder}: {_describe(e)} (--strict)") from None
            skipped.append({"scenario_id": sid, "reason": _describe(e)})
            continue
        records.append(record)
        stats.append(st)
        timings.append({k: float(v) for k, v in dict(st.get(TIMING_KEY, {})).items()})
    meta = {
        "index": task.index,
        "file": SHARD_PATTERN.format(task.index),
        "run": task.run,
        "inputs": [pathlib.Path(f).name for f in task.inputs],
        "scene_ids": [r["scenario_id"] for r in records],
        "num_scenes": len(records),
        "skipped": skipped,
        "truncation": truncation_counts(records, task.sizes),
        "stats": summarize_stats(stats),
    }
    info = write_shard(
        pathlib.Path(task.out_dir) / meta["file"], records, task.sizes, meta, task.compression
    )
    return ShardResult(task.index, meta, info, timings)


# --------------------------------------------------------------------------------------------
# A whole run
# --------------------------------------------------------------------------------------------


def duplicate_inputs_message(inputs: Sequence[str], limit: int = 5) -> str:
    """The refusal of inputs that share a scenario id (last path component), naming every input
    (folder, or WOMD ``file#record@offset/id``) of the first ``limit`` clashing ids."""
    by_id: dict[str, list[str]] = {}
    for p in inputs:
        by_id.setdefault(pathlib.Path(p).name, []).append(str(p))
    dup = sorted((sid, ps) for sid, ps in by_id.items() if len(ps) > 1)
    shown = "; ".join(f"{sid!r} in {', '.join(ps)}" for sid, ps in dup[:limit])
    more = f"; and {len(dup) - limit} more" if len(dup) > limit else ""
    return f"{len(dup)} duplicate scenario id(s) among the inputs: {shown}{more}"


def plan(inputs: Sequence[str], shard_size: int) -> list[list[str]]:
    """Sorted inputs cut into consecutive slices of ``shard_size`` (shard k = slice k).

    Raises ``PrepError`` when two inputs share a scenario id, naming the inputs that clash.
    """
    if shard_size < 1:
        raise ValueError(f"shard_size must be >= 1, got {shard_size}")
    inputs = sorted(inputs, key=lambda p: pathlib.Path(p).name)
    names = [pathlib.Path(p).name for p in inputs]
    if len(set(names)) != len(names):
        raise PrepError(duplicate_inputs_message(inputs))
    return [list(inputs[i : i + shard_size]) for i in range(0, len(inputs), shard_size)]


def _existing(
    out_dir: pathlib.Path, slices: list[list[str]], run: Mapping[str, Any]
) -> dict[int, dict[str, Any]]:
    """Metadata of the complete shards already in ``out_dir`` that belong to this run."""
    done = {}
    planned = {SHARD_PATTERN.format(k) for k in range(len(slices))}
    for path in sorted(out_dir.glob("shard-*.arrow")):
        if path.name not in planned:
            raise PrepError(
                f"{path}: not a shard of this run ({len(slices)} shards planned); "
                f"use a fresh --out or --overwrite"
            )
        meta = shard_format.read_shard_meta(path)
        k = int(meta["index"])
        want_inputs = [pathlib.Path(f).name for f in slices[k]]
        if meta["run"] != run or meta["inputs"] != want_inputs:
            diff = [key for key in run if meta["run"].get(key) != run[key]]
            what = f"run settings differ in {diff}" if diff else "its input list differs"
            raise PrepError(
                f"{path}: written by another run ({what}); use a fresh --out or --overwrite"
            )
        done[k] = meta
    return done


def build_manifest(
    metas: Sequence[Mapping[str, Any]],
    files: Sequence[Mapping[str, Any]],
    *,
    run: Mapping[str, Any],
    code: Mapping[str, Any],
    priors_identity: Any,
    source: Mapping[str, Any],
    num_inputs: int,
) -> dict[str, Any]:
    """The manifest of a complete run (deterministic: no times, no output path)."""
    shards = []
    for meta, info in zip(metas, files):
        shards.append(
            {
                "file": meta["file"],
                "index": meta["index"],
                "num_scenes": meta["num_scenes"],
                "scene_ids": meta["scene_ids"],
                "num_inputs": len(meta["inputs"]),
                "skipped": meta["skipped"],
                "truncation": meta["truncation"],
                "stats": meta["stats"],
                **info,
            }
        )
    skipped = [s for meta in metas for s in meta["skipped"]]
    sizes = run["sizes"]
    return {
        "format": shard_format.FORMAT_NAME,
        "format_version": shard_format.FORMAT_VERSION,
        "schema_version": run["schema_version"],
        "sizes": sizes,
        "degrees": {
            "hist": sizes["hist_degree"],
            "fut": sizes["fut_degree"],
            "map": sizes["map_degree"],
        },
        "dataset": run["dataset"],
        "split": run["split"],
        "priors": priors_identity,
        "shard_size": run["shard_size"],
        "compression": run["compression"],
        "prepare": run["prepare"],
        "code_version": dict(code),
        "source": dict(source),
        "num_inputs": num_inputs,
        "num_scenes": sum(m["num_scenes"] for m in metas),
        "num_skipped": len(skipped),
        "num_shards": len(metas),
        "skipped": skipped,
        "truncation": _merge_counts(m["truncation"] for m in metas),
        "stats": merge_stats(m["stats"] for m in metas),
        "shards": shards,
    }


@dataclasses.dataclass
class RunSummary:
    manifest: dict[str, Any]
    resumed: list[int]  # shards found complete on disk
    written: list[int]
    timings: list[dict[str, float]]  # per prepared scene of the shards written by this run


def build_dataset(
    inputs: Sequence[str],
    out_dir: str | pathlib.Path,
    *,
    sizes: SceneSizes,
    dataset: str,
    split: str,
    priors: Any,
    priors_identity: Any,
    prepare: str,
    executor,
    shard_size: int = 1000,
    strict: bool = False,
    compression: str | None = None,
    overwrite: bool = False,
    source: Mapping[str, Any] | None = None,
    progress: Callable[[ShardResult | Mapping[str, Any]], None] | None = None,
) -> RunSummary:
    """Prepares ``inputs`` into shards under ``out_dir`` and writes ``manifest.json``.

    Args:
      inputs: scenario folders (any order; sorted by name here).
      priors / priors_identity: passed to ``prepare`` / stored in the manifest
        (``priors_identity["sha256"]`` is part of the run identity).
      prepare: ``"module:function"`` (see ``ShardTask``).
      executor: ``data_prep.executor`` executor (``map_unordered(fn, tasks)``).
      overwrite: delete this folder's shards and manifest first instead of resuming.
      source: JSON-able provenance stored in the manifest (raw folder, limit, ...).
      progress: called with each shard's meta as it completes (resumed ones first).

    Raises:
      PrepError: a strict failure, or ``out_dir`` holds shards of a different run.
    """
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(out)
    if overwrite:
        for p in list(out.glob("shard-*.arrow")) + [out / shard_format.MANIFEST_NAME]:
            p.unlink(missing_ok=True)
    prepare_fn = check_prepare(prepare, split)
    slices = plan(inputs, shard_size)
    code = code_version(prepare_fn)
    sha = priors_identity.get("sha256") if isinstance(priors_identity, Mapping) else None
    run = run_identity(
        sizes=sizes,
        dataset=dataset,
        split=split,
        priors_sha256=sha,
        shard_size=shard_size,
        compression=compression,
        prepare=prepare,
        source_sha256=code["source_sha256"],
    )
    metas = _existing(out, slices, run)
    resumed = sorted(metas)
    if progress:
        for k in resumed:
            progress(metas[k])
    files: dict[int, dict[str, Any]] = {}
    tasks = [
        ShardTask(k, list(s), str(out), run, prepare, priors, sizes, split, strict, compression)
        for k, s in enumerate(slices)
        if k not in metas
    ]
    timings: list[dict[str, float]] = []
    for result in executor.map_unordered(run_shard_task, tasks):
        metas[result.index] = result.meta
        files[result.index] = result.file
        timings.extend(result.timings)
        if progress:
            progress(result)
    for k in resumed:
        path = out / SHARD_PATTERN.format(k)
        files[k] = {"bytes": path.stat().st_size, "sha256": sha256_file(path)}
    order = range(len(slices))
    manifest = build_manifest(
        [metas[k] for k in order],
        [files[k] for k in order],
        run=run,
        code=code,
        priors_identity=priors_identity,
        source=source or {},
        num_inputs=sum(len(s) for s in slices),
    )
    atomic_write_json(out / shard_format.MANIFEST_NAME, manifest)
    return RunSummary(manifest, resumed, sorted(files.keys() - set(resumed)), timings)
