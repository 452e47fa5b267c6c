"""Shard codec and loader: Arrow IPC shard files -> numpy batches for training, records for evaluation.

A shard directory (written by ``data_prep.shards``) holds ``manifest.json`` and files
``shard-<k>.arrow``: Arrow IPC *file* format (Feather v2), one row per scene, one record batch per
shard. Fixed-size fields of ``epd_jax.schema`` are flat ``fixed_size_list<prim>[prod(shape)]``
columns (plain primitive columns for scalars) whose field metadata holds ``shape`` and ``dtype``;
variable fields are list/struct columns (``source`` is a JSON string). Each file's schema metadata
(key ``epd_shard``) repeats that shard's manifest entry, so a shard file is self-describing and a
rename makes it complete in one atomic step.

Why Arrow IPC rather than Parquet: uncompressed IPC files are memory-mapped and read zero-copy, so a
shuffled batch is a gather from the page cache with no decoding, and every dtype (bool, int32,
float64, fixed-size lists) comes back exactly as written. Optional IPC buffer compression (zstd /
lz4) trades that for ~3x smaller files (the real A2 scene at A=64, M=160: 217 KB -> 71 KB with
zstd) and whole-shard decompression on load; the reader handles both.

Shuffling (``ShardDataset.batches``): per epoch the shard order is permuted with
``default_rng([seed, epoch])``; consecutive groups of ``window`` shards (in that order) form shuffle
windows whose rows are permuted jointly with ``default_rng([seed, epoch, 1 + window_start])``; the
epoch's scene sequence is the concatenation of the windows and batches are consecutive slices of it
(a batch may span windows). The cursor counts scenes, so it is independent of the batch size.

``drop_last=True`` (default): each epoch yields ``N // B`` full batches and the ``N % B`` scenes at
the end of that epoch's sequence are not seen in that epoch (a different set each epoch).
``drop_last=False``: the last batch is padded to ``B`` with empty records (``empty_record``, all
masks False) and ``scene_valid`` marks the real rows; ``ceil(N / B)`` batches per epoch.
"""

from __future__ import annotations

import collections
import dataclasses
import hashlib
import json
import pathlib
from typing import Any, Iterable, Iterator, Mapping, Sequence

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from epd_jax.schema import (
    MAP_FEATURE_KINDS,
    SCHEMA_VERSION,
    VARIABLE_FIELDS,
    RecordError,
    SceneSizes,
    empty_record,
    fixed_fields,
)

FORMAT_NAME = "epd-shards"
FORMAT_VERSION = 1
MANIFEST_NAME = "manifest.json"
SHARD_META_KEY = b"epd_shard"

_ARROW_TYPES = {
    np.dtype(np.bool_): pa.bool_(),
    np.dtype(np.int8): pa.int8(),
    np.dtype(np.int32): pa.int32(),
    np.dtype(np.int64): pa.int64(),
    np.dtype(np.float32): pa.float32(),
    np.dtype(np.float64): pa.float64(),
}
_XY = pa.list_(pa.float32(), 2)
_MAP_FEATURE = pa.struct(
    [
        pa.field("kind", pa.string(), nullable=False),
        pa.field("id", pa.int64(), nullable=False),
        pa.field("xy", pa.list_(_XY), nullable=False),
        pa.field("z", pa.list_(pa.float32()), nullable=True),  # null <-> None in the record
    ]
)
_SIGNAL = pa.struct(
    [
        pa.field("lane_id", pa.int64(), nullable=False),
        pa.field("states", pa.list_(pa.int8()), nullable=False),
        pa.field("stop_xy", _XY, nullable=False),
    ]
)


class ShardFormatError(ValueError):
    """A shard file or manifest is malformed; the message names the file."""


class ManifestMismatchError(ValueError):
    """The manifest does not match the Config; the message names the manifest and the fields."""


# --------------------------------------------------------------------------------------------
# Codec: records <-> Arrow table
# --------------------------------------------------------------------------------------------


def arrow_schema(sizes: SceneSizes) -> pa.Schema:
    """The Arrow schema of a shard for ``sizes`` (without the per-shard metadata)."""
    fields = []
    for name, (dtype, shape) in fixed_fields(sizes).items():
        prim = _ARROW_TYPES[dtype]
        typ = prim if shape == () else pa.list_(prim, int(np.prod(shape)))
        meta = {b"shape": json.dumps(list(shape)).encode(), b"dtype": dtype.name.encode()}
        fields.append(pa.field(name, typ, nullable=False, metadata=meta))
    fields += [
        pa.field("scenario_id", pa.string(), nullable=False),
        pa.field("agent_ids", pa.list_(pa.string()), nullable=False),
        pa.field("map_features", pa.list_(_MAP_FEATURE), nullable=False),
        pa.field("traffic_signals", pa.list_(_SIGNAL), nullable=False),
        pa.field("source", pa.string(), nullable=False),  # JSON, sorted keys
    ]
    sizes_meta = json.dumps(sizes.to_dict(), sort_keys=True).encode()
    return pa.schema(fields, metadata={b"epd_sizes": sizes_meta})


def _f32(value, shape_tail: tuple[int, ...], where: str) -> np.ndarray:
    arr = np.asarray(value)
    if arr.dtype != np.float32:
        raise RecordError(f"{where}: dtype {arr.dtype}, expected float32")
    if arr.shape[1:] != shape_tail or arr.ndim != 1 + len(shape_tail):
        raise RecordError(f"{where}: shape {arr.shape}, expected (N, {shape_tail})")
    return arr


def _offsets(counts: Sequence[int]) -> pa.Array:
    return pa.array(np.concatenate([[0], np.cumsum(counts, dtype=np.int64)]).astype(np.int32))


def _list_of(counts: Sequence[int], values: pa.Array, mask: np.ndarray | None = None) -> pa.Array:
    if mask is None:
        return pa.ListArray.from_arrays(_offsets(counts), values)
    return pa.ListArray.from_arrays(_offsets(counts), values, mask=pa.array(mask, pa.bool_()))


def _xy_array(chunks: list[np.ndarray]) -> pa.Array:
    flat = np.concatenate([c.reshape(-1) for c in chunks]) if chunks else np.zeros(0, np.float32)
    return pa.FixedSizeListArray.from_arrays(pa.array(flat, pa.float32()), 2)


def _encode_map_features(records: Sequence[Mapping[str, Any]], where: Sequence[str]) -> pa.Array:
    kinds, ids, xys, zs, z_null, per_rec = [], [], [], [], [], []
    for rec, w in zip(records, where):
        feats = rec["map_features"]
        per_rec.append(len(feats))
        for i, f in enumerate(feats):
            fw = f"{w}: map_features[{i}]"
            if set(f) != {"kind", "id", "xy", "z"}:
                raise RecordError(f"{fw}: keys {sorted(f)}, expected ['id', 'kind', 'xy', 'z']")
            if f["kind"] not in MAP_FEATURE_KINDS:
                raise RecordError(f"{fw}: kind {f['kind']!r} not in {MAP_FEATURE_KINDS}")
            kinds.append(f["kind"])
            ids.append(int(f["id"]))
            xys.append(_f32(f["xy"], (2,), f"{fw}.xy"))
            z_null.append(f["z"] is None)
            zs.append(np.zeros(0, np.float32) if f["z"] is None else _f32(f["z"], (), f"{fw}.z"))
    xy = _list_of([len(a) for a in xys], _xy_array(xys))
    zflat = np.concatenate(zs) if zs else np.zeros(0, np.float32)
    z = _list_of([len(a) for a in zs], pa.array(zflat, pa.float32()), np.array(z_null, bool))
    struct = pa.StructArray.from_arrays(
        [pa.array(kinds, pa.string()), pa.array(ids, pa.int64()), xy, z], fields=list(_MAP_FEATURE)
    )
    return _list_of(per_rec, struct)


def _encode_signals(records: Sequence[Mapping[str, Any]], where: Sequence[str]) -> pa.Array:
    lanes, states, stops, per_rec = [], [], [], []
    for rec, w in zip(records, where):
        sigs = rec["traffic_signals"]
        per_rec.append(len(sigs))
        for i, s in enumerate(sigs):
            sw = f"{w}: traffic_signals[{i}]"
            if set(s) != {"lane_id", "states", "stop_xy"}:
                raise RecordError(
                    f"{sw}: keys {sorted(s)}, expected ['lane_id', 'states', 'stop_xy']"
                )
            st = np.asarray(s["states"])
            if st.dtype != np.int8 or st.ndim != 1:
                raise RecordError(f"{sw}.states: {st.dtype} {st.shape}, expected int8 (T,)")
            stop = np.asarray(s["stop_xy"])
            if stop.dtype != np.float32 or stop.shape != (2,):
                raise RecordError(f"{sw}.stop_xy: {stop.dtype} {stop.shape}, expected float32 (2,)")
            lanes.append(int(s["lane_id"]))
            states.append(st)
            stops.append(stop.reshape(1, 2))
    sflat = np.concatenate(states) if states else np.zeros(0, np.int8)
    struct = pa.StructArray.from_arrays(
        [
            pa.array(lanes, pa.int64()),
            _list_of([len(a) for a in states], pa.array(sflat, pa.int8())),
            _xy_array(stops),
        ],
        fields=list(_SIGNAL),
    )
    return _list_of(per_rec, struct)


def records_to_table(
    records: Sequence[Mapping[str, Any]],
    sizes: SceneSizes,
    metadata: Mapping[bytes, bytes] | None = None,
) -> pa.Table:
    """Encodes scene records as one Arrow table (one row per record).

    Args:
      records: records matching ``sizes`` exactly (``schema.validate_record`` is the caller's job);
        fixed fields must have the schema dtypes, ``map_features[*].xy`` float32 (N, 2), ``z``
        float32 (N,) or None, ``traffic_signals[*].states`` int8 (T,), ``stop_xy`` float32 (2,).
      metadata: extra schema metadata (the shard meta).

    Raises:
      RecordError: a field has another dtype/shape, an unknown key, or a record has extra fields.
    """
    schema = arrow_schema(sizes)
    if metadata:
        schema = schema.with_metadata({**schema.metadata, **metadata})
    where = [f"record {r.get('scenario_id', i)!r}" for i, r in enumerate(records)]
    known = set(fixed_fields(sizes)) | set(VARIABLE_FIELDS)
    for rec, w in zip(records, where):
        extra = set(rec) - known
        if extra:
            raise RecordError(f"{w}: fields {sorted(extra)} are not in epd_jax.schema")
    columns = []
    for name, (dtype, shape) in fixed_fields(sizes).items():
        stacked = np.empty((len(records),) + shape, dtype)
        for i, rec in enumerate(records):
            arr = np.asarray(rec[name])
            if arr.dtype != dtype or arr.shape != shape:
                raise RecordError(
                    f"{where[i]}: field {name!r} is {arr.dtype} {arr.shape}, "
                    f"expected {dtype} {shape}"
                )
            stacked[i] = arr
        values = pa.array(stacked.reshape(-1), _ARROW_TYPES[dtype])
        columns.append(
            values
            if shape == ()
            else pa.FixedSizeListArray.from_arrays(values, int(np.prod(shape)))
        )
    for rec, w in zip(records, where):
        if len(rec["agent_ids"]) != sizes.max_agents:
            raise RecordError(
                f"{w}: agent_ids has {len(rec['agent_ids'])} entries, expected {sizes.max_agents}"
            )
    columns += [
        pa.array([str(r["scenario_id"]) for r in records], pa.string()),
        pa.array([[str(a) for a in r["agent_ids"]] for r in records], pa.list_(pa.string())),
        _encode_map_features(records, where),
        _encode_signals(records, where),
        pa.array([json.dumps(r["source"], sort_keys=True) for r in records], pa.string()),
    ]
    return pa.Table.from_arrays(columns, schema=schema)


def _list_parts(arr: pa.Array) -> tuple[pa.Array, np.ndarray]:
    """(logical child values, starts (n+1,)) of a list array, robust to slicing and nulls."""
    lengths = pc.list_value_length(arr).fill_null(0).to_numpy(zero_copy_only=False)
    starts = np.concatenate([[0], np.cumsum(lengths, dtype=np.int64)])
    return arr.flatten(), starts


def _np_values(arr: pa.Array) -> np.ndarray:
    return arr.to_numpy(zero_copy_only=False)


def fixed_columns(table: pa.Table, sizes: SceneSizes) -> dict[str, np.ndarray]:
    """Fixed-size fields of every row as numpy arrays of shape (n, *shape) with schema dtypes.

    For uncompressed memory-mapped shards the non-bool arrays are zero-copy views of the file.
    """
    out = {}
    for name, (dtype, shape) in fixed_fields(sizes).items():
        col = table.column(name).combine_chunks()
        flat = _np_values(col if shape == () else col.flatten())
        out[name] = flat.reshape((len(table),) + shape).astype(dtype, copy=False)
    return out


def _decode_map_features(col: pa.Array) -> list[list[dict[str, Any]]]:
    struct, rec_starts = _list_parts(col)
    kind, fid, xy, z = struct.flatten()
    kinds, ids = kind.to_pylist(), _np_values(fid)
    xy_vals, xy_starts = _list_parts(xy)
    xy_np = _np_values(xy_vals.flatten()).reshape(-1, 2)
    z_vals, z_starts = _list_parts(z)
    z_np, z_null = _np_values(z_vals), _np_values(z.is_null())
    feats = [
        {
            "kind": kinds[j],
            "id": int(ids[j]),
            "xy": xy_np[xy_starts[j] : xy_starts[j + 1]].copy(),
            "z": None if z_null[j] else z_np[z_starts[j] : z_starts[j + 1]].copy(),
        }
        for j in range(len(kinds))
    ]
    return [feats[rec_starts[i] : rec_starts[i + 1]] for i in range(len(col))]


def _decode_signals(col: pa.Array) -> list[list[dict[str, Any]]]:
    struct, rec_starts = _list_parts(col)
    lane, states, stop = struct.flatten()
    lanes = _np_values(lane)
    st_vals, st_starts = _list_parts(states)
    st_np = _np_values(st_vals)
    stop_np = _np_values(stop.flatten()).reshape(-1, 2)
    sigs = [
        {
            "lane_id": int(lanes[j]),
            "states": st_np[st_starts[j] : st_starts[j + 1]].copy(),
            "stop_xy": stop_np[j].copy(),
        }
        for j in range(len(lanes))
    ]
    return [sigs[rec_starts[i] : rec_starts[i + 1]] for i in range(len(col))]


def table_to_records(table: pa.Table, sizes: SceneSizes) -> list[dict[str, Any]]:
    """Decodes every row of a shard table into a scene record (fixed fields copied, 0-d arrays for
    scalars, exactly the dtypes/shapes of ``schema.fixed_fields``; variable fields as written)."""
    fixed = fixed_columns(table, sizes)
    ids = table.column("scenario_id").to_pylist()
    agent_ids = table.column("agent_ids").to_pylist()
    feats = _decode_map_features(table.column("map_features").combine_chunks())
    sigs = _decode_signals(table.column("traffic_signals").combine_chunks())
    sources = table.column("source").to_pylist()
    records = []
    for i in range(len(table)):
        rec = {name: np.array(arr[i]) for name, arr in fixed.items()}
        rec.update(
            scenario_id=ids[i],
            agent_ids=agent_ids[i],
            map_features=feats[i],
            traffic_signals=sigs[i],
            source=json.loads(sources[i]),
        )
        records.append(rec)
    return records


# --------------------------------------------------------------------------------------------
# Files
# --------------------------------------------------------------------------------------------


def sha256_file(path: str | pathlib.Path, chunk: int = 1 << 24) -> str:
    """Hex sha256 of a file, read in chunks."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            digest.update(block)
    return digest.hexdigest()


def open_shard_table(path: str | pathlib.Path) -> pa.Table:
    """Reads a shard file memory-mapped (zero-copy when uncompressed)."""
    try:
        with pa.ipc.open_file(pa.memory_map(str(path), "r")) as reader:
            return reader.read_all()
    except (pa.ArrowInvalid, OSError) as e:
        raise ShardFormatError(f"{path}: not a readable Arrow IPC shard file ({e})") from e


def read_shard_meta(path: str | pathlib.Path) -> dict[str, Any]:
    """The ``epd_shard`` metadata of a shard file (reads only the footer/schema)."""
    try:
        with pa.ipc.open_file(pa.memory_map(str(path), "r")) as reader:
            meta = reader.schema.metadata or {}
    except (pa.ArrowInvalid, OSError) as e:
        raise ShardFormatError(f"{path}: not a readable Arrow IPC shard file ({e})") from e
    if SHARD_META_KEY not in meta:
        raise ShardFormatError(f"{path}: no {SHARD_META_KEY.decode()!r} schema metadata")
    return json.loads(meta[SHARD_META_KEY])


def read_shard(path: str | pathlib.Path) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """(records, shard meta) of one shard file."""
    table = open_shard_table(path)
    meta = json.loads(table.schema.metadata[SHARD_META_KEY])
    return table_to_records(table, SceneSizes.from_dict(meta["run"]["sizes"])), meta


def read_manifest(shard_dir: str | pathlib.Path) -> dict[str, Any]:
    path = pathlib.Path(shard_dir) / MANIFEST_NAME
    if not path.is_file():
        raise ShardFormatError(
            f"{path}: no manifest (is {shard_dir} a complete shard directory "
            f"written by `python -m data_prep`?)"
        )
    try:
        manifest = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ShardFormatError(f"{path}: invalid JSON ({e})") from e
    if manifest.get("format") != FORMAT_NAME:
        raise ShardFormatError(
            f"{path}: format {manifest.get('format')!r}, expected {FORMAT_NAME!r}"
        )
    if manifest.get("format_version") != FORMAT_VERSION:
        raise ShardFormatError(
            f"{path}: format_version {manifest.get('format_version')!r}, this "
            f"code reads {FORMAT_VERSION}"
        )
    return manifest


# The padding sizes of a record: the network is dense and masked over whatever it is given, so
# shards that are only read for outputs (sampling, scoring, the validation monitor) may have others.
CAP_FIELDS = ("max_agents", "max_map_elements")


def check_manifest(
    manifest: Mapping[str, Any],
    config,
    where: str = MANIFEST_NAME,
    *,
    scoring: bool = False,
    any_caps: bool = False,
) -> None:
    """Raises ``ManifestMismatchError`` naming ``where`` and every field where the manifest and
    ``config`` (an ``epd_jax.config.Config``) disagree: schema version, ``Config.data`` sizes, and
    the model's degrees and step counts.

    ``scoring``: shards to sample and score, not to train on: their padding sizes may differ from
    ``Config.data`` and they may log fewer future steps than the model predicts (homogenized WOMD:
    the first 41 of the 60 predicted steps are scored).
    ``any_caps``: only the padding sizes (``CAP_FIELDS``) may differ (validation shards: the
    monitor's loss needs every other size equal)."""
    problems = []
    if manifest.get("schema_version") != SCHEMA_VERSION:
        problems.append(
            f"schema_version is {manifest.get('schema_version')!r} in the manifest "
            f"but {SCHEMA_VERSION} in epd_jax.schema"
        )
    sizes = manifest["sizes"]
    for key, want in ({} if scoring else config.data.to_dict()).items():
        if any_caps and key in CAP_FIELDS:
            continue
        if sizes.get(key) != want:
            problems.append(
                f"sizes.{key} is {sizes.get(key)!r} in the manifest but {want!r} in Config.data"
            )
    model = getattr(config, "model", None)
    if model is not None:
        problems += model_mismatches(sizes, model, shorter_future_ok=scoring)
    if problems:
        raise ManifestMismatchError(f"{where}: does not match the config: " + "; ".join(problems))


def model_mismatches(sizes: Mapping[str, Any], model, shorter_future_ok: bool = False) -> list[str]:
    """Where manifest sizes and a ``ModelConfig`` disagree (degrees and step counts).

    ``shorter_future_ok``: scoring shards may log fewer future steps than the model predicts
    (homogenized WOMD: 41 of the 60; the first 41 predicted steps are scored), never more."""
    out = []
    for key in ("hist_degree", "fut_degree", "map_degree", "hist_steps", "fut_steps"):
        have, want = sizes.get(key), getattr(model, key, None)
        if want is None or have == want:
            continue
        if key == "fut_steps" and shorter_future_ok and isinstance(have, int) and have < want:
            continue
        out.append(f"sizes.{key} is {have!r} in the manifest but {want!r} in Config.model")
    return out


# --------------------------------------------------------------------------------------------
# Loader
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Cursor:
    """Position of a batch stream; save it (``to_dict``, JSON) with the checkpoint and pass it back to
    ``ShardDataset.batches`` to get exactly the batches that would have followed.

    Attributes:
      epoch: epoch index (seeds that epoch's permutations).
      shard: position, in this epoch's shuffled shard order, of the first shard of the current
        shuffle window (a multiple of ``window``).
      offset: scenes of that window already yielded.
      seed: shuffle seed.
      window: shards per shuffle window.
      num_scenes: scenes in the dataset (after subset filtering); checked on resume.
      buckets: ``Buckets.fingerprint()`` of a bucketed stream (0: one padded shape); with
        buckets, ``offset`` counts the batches of this epoch already yielded (``shard`` is 0).
    """

    epoch: int = 0
    shard: int = 0
    offset: int = 0
    seed: int = 0
    window: int = 1
    num_scenes: int = -1
    buckets: int = 0

    def to_dict(self) -> dict[str, int]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "Cursor":
        # ``buckets`` is newer than the other fields: cursors saved before it are unbucketed.
        return cls(**{f.name: int(d.get(f.name, f.default)) for f in dataclasses.fields(cls)})


@dataclasses.dataclass
class Batch:
    """One fixed-shape batch on the host.

    Attributes:
      arrays: every fixed-size field of ``epd_jax.schema`` with a leading B, plus ``scene_valid``
        (B,) bool (False for padding rows, only with ``drop_last=False``). Ready for
        ``jax.device_put`` / ``vmap``. From a bucketed stream the agent and map fields are cut
        to the bucket's (A_b, M_b).
      scenario_ids: B ids ("" for padding rows); host only.
      cursor: the position *after* this batch.
    """

    arrays: dict[str, np.ndarray]
    scenario_ids: list[str]
    cursor: Cursor


class ShardDataset:
    """A shard directory opened for reading.

    Args:
      shard_dir: folder with ``manifest.json`` and the shard files.
      config: an ``epd_jax.config.Config``; if given, the manifest is checked against it.
      subset: scenario ids to keep (evaluation subsets); others are ignored.
      missing_ok: with ``subset``, ignore ids that are not in the shards (default: raise).
      verify: check each shard file's sha256 against the manifest the first time it is read (one
        extra sequential read of the file); a mismatch raises ``ShardFormatError`` naming the file.
        False (the commands' ``--no-verify``) reads unchecked.
    """

    def __init__(
        self,
        shard_dir: str | pathlib.Path,
        config=None,
        *,
        subset: Iterable[str] | None = None,
        missing_ok: bool = False,
        cache_shards: int = 4,
        verify: bool = True,
    ):
        self.path = pathlib.Path(shard_dir)
        self.verify = verify
        self._verified: set[int] = set()
        self.manifest = read_manifest(self.path)
        self.manifest_path = self.path / MANIFEST_NAME
        if config is not None:
            check_manifest(self.manifest, config, str(self.manifest_path))
        self.sizes = SceneSizes.from_dict(self.manifest["sizes"])
        self.shard_files = [self.path / s["file"] for s in self.manifest["shards"]]
        keep = None if subset is None else set(subset)
        self._rows: list[np.ndarray] = []  # per shard: kept row indices
        self._ids: list[list[str]] = []
        found = set()
        for s in self.manifest["shards"]:
            ids = list(s["scene_ids"])
            rows = (
                np.arange(len(ids))
                if keep is None
                else np.array([i for i, sid in enumerate(ids) if sid in keep], dtype=np.int64)
            )
            self._rows.append(rows.astype(np.int64))
            self._ids.append(ids)
            found.update(ids[i] for i in rows)
        if keep is not None and not missing_ok and keep - found:
            missing = sorted(keep - found)
            raise ShardFormatError(
                f"{self.manifest_path}: {len(missing)} requested scenario ids are "
                f"not in the shards, e.g. {missing[:3]}"
            )
        self._cache: collections.OrderedDict[int, dict[str, np.ndarray]] = collections.OrderedDict()
        self._cache_size = max(1, cache_shards)
        self._bucket_cache: dict = {}  # Buckets -> per shard: bucket index of every row
        self._counts: tuple[np.ndarray, np.ndarray] | None = None  # scene_counts()

    @property
    def num_scenes(self) -> int:
        return int(sum(len(r) for r in self._rows))

    @property
    def num_shards(self) -> int:
        return len(self.shard_files)

    @property
    def scenario_ids(self) -> list[str]:
        """Kept scenario ids in storage order."""
        return [self._ids[k][i] for k in range(self.num_shards) for i in self._rows[k]]

    def _table(self, k: int) -> pa.Table:
        if self.verify and k not in self._verified:
            self._check_sha256(k)
        table = open_shard_table(self.shard_files[k])
        if len(table) != len(self._ids[k]):
            raise ShardFormatError(
                f"{self.shard_files[k]}: {len(table)} rows, the manifest says {len(self._ids[k])}"
            )
        return table

    def _check_sha256(self, k: int) -> None:
        path = self.shard_files[k]
        want = self.manifest["shards"][k].get("sha256")
        if not want:
            raise ShardFormatError(
                f"{path}: the manifest records no sha256 for it (--no-verify reads it unchecked)"
            )
        if not path.is_file():
            raise ShardFormatError(f"{path}: shard file missing")
        got = sha256_file(path)
        if got != want:
            raise ShardFormatError(
                f"{path}: sha256 {got[:16]}... does not match the manifest's {want[:16]}... (the "
                "file changed or is corrupt; --no-verify reads it anyway)"
            )
        self._verified.add(k)

    def _fixed(self, k: int) -> dict[str, np.ndarray]:
        if k in self._cache:
            self._cache.move_to_end(k)
            return self._cache[k]
        arrays = fixed_columns(self._table(k), self.sizes)
        self._cache[k] = arrays
        while len(self._cache) > self._cache_size:
            self._cache.popitem(last=False)
        return arrays

    # --- shuffling ---------------------------------------------------------------------------
    def epoch_order(
        self, epoch: int, seed: int, window: int = 1
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The scene sequence of one epoch.

        Returns:
          shard (N,) and row (N,) of every position of the epoch sequence; window_pos (W,) the
          position in the shard order of each window's first shard; window_start (W + 1,) the
          sequence index where each window starts (last entry N).
        """
        if window < 1:
            raise ValueError(f"window must be >= 1, got {window}")
        order = np.random.default_rng([seed, epoch]).permutation(self.num_shards)
        shards, rows, wpos, wstart = [], [], [], [0]
        for w0 in range(0, self.num_shards, window):
            ks = order[w0 : w0 + window]
            sk = np.concatenate([np.full(len(self._rows[k]), k, np.int64) for k in ks])
            rk = np.concatenate([self._rows[k] for k in ks])
            perm = np.random.default_rng([seed, epoch, 1 + w0]).permutation(len(sk))
            shards.append(sk[perm])
            rows.append(rk[perm])
            wpos.append(w0)
            wstart.append(wstart[-1] + len(sk))
        cat = lambda xs: np.concatenate(xs) if xs else np.zeros(0, np.int64)
        return cat(shards), cat(rows), np.array(wpos, np.int64), np.array(wstart, np.int64)

    def _gather(
        self, shards: np.ndarray, rows: np.ndarray, batch_size: int
    ) -> tuple[dict[str, np.ndarray], list[str]]:
        out = {
            name: np.zeros((batch_size,) + shape, dtype)
            for name, (dtype, shape) in fixed_fields(self.sizes).items()
        }
        pad = empty_record(self.sizes)
        for name in out:  # padded rows hold the schema's padded values (-1 for types)
            out[name][len(rows) :] = pad[name]
        ids = [""] * batch_size
        for k in np.unique(shards):
            sel = np.nonzero(shards == k)[0]
            arrays = self._fixed(int(k))
            for name in out:
                out[name][sel] = arrays[name][rows[sel]]
            for j in sel:
                ids[j] = self._ids[int(k)][rows[j]]
        valid = np.zeros(batch_size, bool)
        valid[: len(rows)] = True
        out["scene_valid"] = valid
        return out, ids

    def _gather_part(
        self, shards: np.ndarray, rows: np.ndarray, batch_size: int, part: np.ndarray | None
    ) -> tuple[dict[str, np.ndarray], list[str]]:
        """``_gather`` of a batch's positions ``part`` only (all of it when None). ``part`` is
        ascending, so its real scenes (positions below ``len(shards)``) come first and the rest
        are padding, as in a short whole batch."""
        if part is None:
            return self._gather(shards, rows, batch_size)
        keep = part[part < len(shards)]
        return self._gather(shards[keep], rows[keep], len(part))

    def batches(
        self,
        batch_size: int,
        *,
        seed: int = 0,
        cursor: Cursor | None = None,
        window: int = 1,
        drop_last: bool = True,
        num_epochs: int | None = None,
        buckets=None,
        part: np.ndarray | None = None,
    ) -> Iterator[Batch]:
        """Shuffled fixed-shape batches, epoch after epoch (see the module docstring).

        Args:
          batch_size: B.
          seed: shuffle seed (ignored when resuming: the cursor's seed is used).
          cursor: resume position (``Batch.cursor`` of the last batch consumed).
          window: shards per shuffle window (more = better mixing, more shards held in memory).
          drop_last: see the module docstring.
          num_epochs: stop before this epoch index; None = forever.
          buckets: ``epd_jax.buckets.Buckets`` (e.g. ``self.buckets()``): every batch holds scenes
            of one bucket, cut to its shape (``bucket_epoch``); None: every batch at the caps.
          part: ascending positions in ``0..B-1``: read only these rows of every batch (one
            process's share of a global batch, ``train.process_part``); ``Batch.arrays`` then
            has ``len(part)`` rows (padding rows where a short batch has no scene there). The
            stream itself (order, cursor, buckets) is the whole batch's, so every process that
            reads its part of the same stream sees the same cursor. None: the whole batch.
        """
        part = _check_part(part, batch_size)
        n = self.num_scenes
        if n == 0:
            raise ShardFormatError(f"{self.manifest_path}: no scenes to batch")
        fp = buckets.fingerprint() if buckets is not None else 0
        if cursor is None:
            cursor = Cursor(seed=seed, window=window, num_scenes=n, buckets=fp)
        if cursor.window != window or cursor.num_scenes != n or cursor.buckets != fp:
            raise ValueError(
                f"cursor {cursor} was made with window={cursor.window}, "
                f"num_scenes={cursor.num_scenes}, buckets={cursor.buckets}; this stream has "
                f"window={window}, num_scenes={n}, buckets={fp}"
            )
        if buckets is not None:
            yield from self._bucketed_batches(
                batch_size, cursor, window, drop_last, num_epochs, buckets, part
            )
            return
        # Every shard of a window is touched by its batches: keep them all decoded.
        self._cache_size = max(self._cache_size, window + 1)
        epoch, seed = cursor.epoch, cursor.seed
        sk, rk, wpos, wstart = self.epoch_order(epoch, seed, window)
        w = int(np.searchsorted(wpos, cursor.shard))
        if w >= len(wpos) or wpos[w] != cursor.shard:
            raise ValueError(
                f"cursor shard {cursor.shard} is not a window start of window={window}"
            )
        pos = int(wstart[w]) + cursor.offset
        while num_epochs is None or epoch < num_epochs:
            remaining = n - pos
            if remaining <= 0 or (drop_last and remaining < batch_size):
                epoch, pos = epoch + 1, 0
                if num_epochs is not None and epoch >= num_epochs:
                    return
                sk, rk, wpos, wstart = self.epoch_order(epoch, seed, window)
                continue
            end = min(pos + batch_size, n)
            arrays, ids = self._gather_part(sk[pos:end], rk[pos:end], batch_size, part)
            pos = end
            if pos >= n:
                after = Cursor(epoch + 1, 0, 0, seed, window, n)
            else:
                # the window holding the next scene; a boundary belongs to the next window
                wi = int(np.searchsorted(wstart, pos, side="right")) - 1
                after = Cursor(epoch, int(wpos[wi]), pos - int(wstart[wi]), seed, window, n)
            yield Batch(arrays, ids, after)
            if pos >= n:
                epoch, pos = epoch + 1, 0
                if num_epochs is not None and epoch >= num_epochs:
                    return
                sk, rk, wpos, wstart = self.epoch_order(epoch, seed, window)

    # --- size buckets ------------------------------------------------------------------------
    def scene_counts(self) -> tuple[np.ndarray, np.ndarray]:
        """Real agents and map elements of every kept scene, (N,) each in storage order (read
        from the ``agent_valid`` / ``map_valid`` columns only, once per dataset)."""
        if self._counts is not None:
            return self._counts
        na, nm = [], []
        for k in range(self.num_shards):
            if len(self._rows[k]) == 0:
                continue
            table = self._table(k)
            for name, out in (("agent_valid", na), ("map_valid", nm)):
                col = table.column(name).combine_chunks()
                flat = _np_values(col.flatten()).astype(bool)
                out.append(flat.reshape(len(table), -1).sum(axis=1)[self._rows[k]])
        cat = lambda xs: np.concatenate(xs) if xs else np.zeros(0, np.int64)
        self._counts = (cat(na), cat(nm))
        return self._counts

    def buckets(self, max_buckets: int = 4, min_size: int = 16):
        """``epd_jax.buckets.choose`` over this data set's scenes."""
        from epd_jax import buckets as buckets_mod

        na, nm = self.scene_counts()
        caps = (self.sizes.max_agents, self.sizes.max_map_elements)
        return buckets_mod.choose(na, nm, caps, max_buckets, min_size)

    def _bucket_of_rows(self, buckets) -> list[np.ndarray]:
        na, nm = self.scene_counts()
        assigned = buckets.assign(na, nm)
        out, i = [], 0
        for k in range(self.num_shards):
            full = np.full(len(self._ids[k]), -1, np.int64)
            full[self._rows[k]] = assigned[i : i + len(self._rows[k])]
            i += len(self._rows[k])
            out.append(full)
        return out

    def bucket_epoch(
        self, epoch: int, seed: int, window: int, batch_size: int, drop_last: bool, buckets
    ) -> list[tuple[int, np.ndarray, np.ndarray]]:
        """The batches of one bucketed epoch: (bucket, shard (n,), row (n,)) each, n <= B.

        The epoch's scene sequence (``epoch_order``) is split by bucket, keeping its order; each
        bucket's scenes are cut into consecutive batches (the last one short, or dropped with
        ``drop_last``); the batches of all buckets are then shuffled together with
        ``default_rng([seed, epoch, 0])``. Batches draw from the whole epoch, so with more
        shards than the decoded-shard cache some shards are read more than once (memory-mapped).
        """
        sk, rk, _, _ = self.epoch_order(epoch, seed, window)
        of = self._bucket_cache.get(buckets)
        if of is None:
            of = self._bucket_cache[buckets] = self._bucket_of_rows(buckets)
        b = np.array([of[int(k)][int(r)] for k, r in zip(sk, rk)], np.int64)
        out = []
        for j in range(len(buckets.shapes)):
            pos = np.nonzero(b == j)[0]
            for i in range(0, len(pos), batch_size):
                chunk = pos[i : i + batch_size]
                if drop_last and len(chunk) < batch_size:
                    break
                out.append((j, sk[chunk], rk[chunk]))
        order = np.random.default_rng([seed, epoch, 0]).permutation(len(out))
        return [out[i] for i in order]

    def _bucketed_batches(
        self, batch_size, cursor, window, drop_last, num_epochs, buckets, part=None
    ):
        from epd_jax import buckets as buckets_mod

        n = self.num_scenes
        self._cache_size = max(self._cache_size, window + 1)
        epoch, seed, start = cursor.epoch, cursor.seed, cursor.offset
        while num_epochs is None or epoch < num_epochs:
            plan = self.bucket_epoch(epoch, seed, window, batch_size, drop_last, buckets)
            if not plan:
                raise ShardFormatError(
                    f"{self.manifest_path}: no bucket holds {batch_size} scenes (buckets "
                    f"{buckets.shapes}); use a smaller batch or fewer buckets"
                )
            for i in range(start, len(plan)):
                j, sh, rw = plan[i]
                arrays, ids = self._gather_part(sh, rw, batch_size, part)
                arrays = buckets_mod.slice_to(arrays, buckets.shapes[j])
                last = i + 1 == len(plan)
                after = Cursor(
                    epoch + 1 if last else epoch,
                    0,
                    0 if last else i + 1,
                    seed,
                    window,
                    n,
                    buckets.fingerprint(),
                )
                yield Batch(arrays, ids, after)
            epoch, start = epoch + 1, 0

    # --- evaluation --------------------------------------------------------------------------
    def records(self, chunk: int = 64) -> Iterator[dict[str, Any]]:
        """Every kept scene as a full record (with variable fields), in storage order."""
        for k in range(self.num_shards):
            rows = self._rows[k]
            if len(rows) == 0:
                continue
            table = self._table(k).take(pa.array(rows))
            for i in range(0, len(table), chunk):
                yield from table_to_records(table.slice(i, chunk), self.sizes)


def _check_part(part, batch_size: int) -> np.ndarray | None:
    if part is None:
        return None
    part = np.asarray(part, np.int64).reshape(-1)
    if (
        len(part) == 0
        or part[0] < 0
        or part[-1] >= batch_size
        or (len(part) > 1 and np.any(np.diff(part) <= 0))
    ):
        raise ValueError(
            f"part must be ascending distinct positions in 0..{batch_size - 1}, got {part.tolist()}"
        )
    return part


def stack_records(records: Sequence[Mapping[str, Any]], sizes: SceneSizes) -> dict[str, np.ndarray]:
    """Fixed-size fields of ``records`` stacked with a leading B (host numpy)."""
    return {
        name: np.stack([np.asarray(r[name], dtype) for r in records]).reshape(
            (len(records),) + shape
        )
        for name, (dtype, shape) in fixed_fields(sizes).items()
    }
