"""Importer of the original PyTorch ``state_dict`` (metrics-and-formats-notes torch layout, TORCH_KEYS.txt) into the NNX model.

The mapping is derived from the model itself: every NNX parameter path is translated to the PyTorch
key(s) it corresponds to, so the set of expected keys (and their shapes) is exact for any config, and a
state dict with a missing, unexpected or wrongly shaped key is refused with a message naming them.

Layout differences handled here:
  * ``nn.Linear`` weight [out, in] = transposed Flax kernel [in, out];
  * LayerNorm ``weight`` = Flax ``scale``; ``nn.Embedding`` ``weight`` = Flax ``embedding``;
  * FourierEmbedding per-dimension MLPs ``mlps.{i}.*`` are stacked along a leading axis here;
  * self-attention layers have one pre-norm; the reference exposes it under two names
    (``attn_prenorm_x_src`` and its ALIAS ``attn_prenorm_x_dst``), both must be present and equal.
"""

from __future__ import annotations

import pathlib
import zipfile
from typing import Mapping, NamedTuple

import jax.numpy as jnp
import numpy as np
from flax import nnx


class InteropError(ValueError):
    """A state dict does not match the model."""


# NNX module attribute -> PyTorch sub-module name (metrics-and-formats-notes torch layout, "Sub-module naming").
_MODULE_NAMES = {
    "lin1": "mlp.0",
    "norm": "mlp.1",
    "lin2": "mlp.3",  # MLPLayer
    "ff1": "ff_mlp.0",
    "ff2": "ff_mlp.3",  # AttentionLayer feed-forward
    "prenorm_src": "attn_prenorm_x_src",
    "prenorm_dst": "attn_prenorm_x_dst",
    "prenorm_r": "attn_prenorm_r",
    "postnorm": "attn_postnorm",
    "out_norm": "to_out.0",
    "out_proj": "to_out.2",  # FourierEmbedding head
}
# Leaf parameter name -> (PyTorch leaf, transpose?).
_LEAF_NAMES = {
    "kernel": ("weight", True),
    "bias": ("bias", False),
    "scale": ("weight", False),
    "embedding": ("weight", False),
    "freqs": ("freqs.weight", False),
}
# Stacked FourierEmbedding per-dimension parameters -> (key pattern with {i}, transpose?).
_STACKED = {
    "w1": ("mlps.{i}.0.weight", True),
    "b1": ("mlps.{i}.0.bias", False),
    "ln_scale": ("mlps.{i}.1.weight", False),
    "ln_bias": ("mlps.{i}.1.bias", False),
    "w2": ("mlps.{i}.3.weight", True),
    "b2": ("mlps.{i}.3.bias", False),
}
_ALIAS_SRC, _ALIAS_DST = "attn_prenorm_x_src", "attn_prenorm_x_dst"


class _Entry(NamedTuple):
    torch_key: str
    path: tuple  # NNX parameter path
    index: int | None  # slice of a stacked parameter, or None
    transpose: bool
    shape: tuple  # expected PyTorch shape


def _entries(model: nnx.Module) -> tuple[list[_Entry], dict[str, str]]:
    """(entries for every PyTorch key, {alias key: key it aliases})."""
    entries: list[_Entry] = []
    for path, var in nnx.to_flat_state(nnx.state(model, nnx.Param)):
        shape = tuple(var.get_value().shape)
        prefix = ".".join(_MODULE_NAMES.get(str(p), str(p)) for p in path[:-1])
        leaf = str(path[-1])
        if leaf in _STACKED:
            pattern, tr = _STACKED[leaf]
            sub = shape[1:][::-1] if tr else shape[1:]
            for i in range(shape[0]):
                entries.append(_Entry(f"{prefix}.{pattern.format(i=i)}", path, i, tr, sub))
        elif leaf in _LEAF_NAMES:
            name, tr = _LEAF_NAMES[leaf]
            entries.append(_Entry(f"{prefix}.{name}", path, None, tr, shape[::-1] if tr else shape))
        else:
            raise InteropError(f"interop: no PyTorch name for parameter {'/'.join(map(str, path))}")
    keys = {e.torch_key for e in entries}
    aliases = {}
    for e in entries:
        if f".{_ALIAS_SRC}." in e.torch_key:
            dst = e.torch_key.replace(f".{_ALIAS_SRC}.", f".{_ALIAS_DST}.")
            if dst not in keys:  # self-attention layer: one LN under two names
                aliases[dst] = e.torch_key
    return entries, aliases


def expected_torch_keys(model: nnx.Module) -> dict[str, tuple[int, ...]]:
    """Every key (ALIAS keys included) of the reference state dict for this model, with its shape."""
    entries, aliases = _entries(model)
    out = {e.torch_key: e.shape for e in entries}
    for dst, src in aliases.items():
        out[dst] = out[src]
    return dict(sorted(out.items()))


def _is_floating(dtype: np.dtype) -> bool:
    """float16/32/64 (and ml_dtypes' bfloat16, what a bfloat16 JAX or torch array becomes)."""
    return dtype.kind == "f" or dtype.name == "bfloat16"


def _check(state_dict: Mapping[str, np.ndarray], model: nnx.Module, where: str):
    expected = expected_torch_keys(model)
    missing = sorted(set(expected) - set(state_dict))
    unexpected = sorted(set(state_dict) - set(expected))
    problems = []
    if missing:
        problems.append(f"{len(missing)} missing key(s): {missing[:10]}")
    if unexpected:
        problems.append(f"{len(unexpected)} unexpected key(s): {unexpected[:10]}")
    shapes = [
        f"{k}: got {tuple(np.shape(state_dict[k]))}, expected {s}"
        for k, s in expected.items()
        if k in state_dict and tuple(np.shape(state_dict[k])) != s
    ]
    if shapes:
        problems.append(f"{len(shapes)} wrongly shaped key(s): {shapes[:10]}")
    # Integer / bool / complex values would be cast (truncated) silently: parameters are floats.
    dtypes = [
        f"{k}: {np.asarray(v).dtype}"
        for k, v in state_dict.items()
        if k in expected and not _is_floating(np.asarray(v).dtype)
    ]
    if dtypes:
        problems.append(f"{len(dtypes)} non-floating key(s): {dtypes[:10]}")
    if problems:
        raise InteropError(f"{where}: state dict does not match the model: " + "; ".join(problems))


def load_torch_state_dict(
    model: nnx.Module, state_dict: Mapping[str, np.ndarray], where: str = "state_dict"
) -> None:
    """Loads the reference's parameters into ``model`` in place.

    Args:
      model: an ``EPDiffuser`` (or any sub-module built from epd_jax.layers) whose config matches.
      state_dict: PyTorch key -> array (numpy or anything ``np.asarray`` accepts), 458 keys for the
        released config (6 of them ALIAS keys).
      where: name of the source for error messages (e.g. the file).

    Raises:
      InteropError: missing, unexpected or misshaped keys, values of a non-floating dtype (integer,
        bool, complex: never cast), non-finite values, or ALIAS keys whose values differ from the
        LayerNorm they alias.
    """
    _check({k: np.asarray(v) for k, v in state_dict.items()}, model, where)
    sd = {k: np.asarray(v, dtype=np.float32) for k, v in state_dict.items()}
    entries, aliases = _entries(model)
    for dst, src in aliases.items():
        if not np.array_equal(sd[dst], sd[src]):
            raise InteropError(
                f"{where}: {dst} should be an alias of {src} (one shared LayerNorm in "
                "a self-attention layer) but the values differ"
            )
    bad = [k for k, v in sd.items() if not np.all(np.isfinite(v))]
    if bad:
        raise InteropError(f"{where}: non-finite values in {bad[:10]}")
    parts: dict[tuple, dict] = {}
    for e in entries:
        arr = sd[e.torch_key].T if e.transpose else sd[e.torch_key]
        parts.setdefault(e.path, {})[e.index] = arr
    flat = []
    for path, var in nnx.to_flat_state(nnx.state(model, nnx.Param)):
        got = parts[path]
        value = np.stack([got[i] for i in range(len(got))]) if None not in got else got[None]
        if value.shape != var.get_value().shape:  # guarded by _check; kept as an invariant
            raise InteropError(f"{where}: internal shape mismatch at {path}")
        flat.append((path, var.replace(jnp.asarray(value))))
    nnx.update(model, nnx.from_flat_state(flat))


def read_state_dict(
    path: str | pathlib.Path, *, trust_pickle: bool = False
) -> dict[str, np.ndarray]:
    """Reads a reference state dict from an ``.npz`` (same keys) or a PyTorch/Lightning checkpoint.

    Args:
      path: ``.npz`` or ``.ckpt``/``.pt``/``.pth`` (a Lightning checkpoint keeps the parameters under
        ``state_dict``). Reading a PyTorch file needs ``torch`` (imported only here).
      trust_pickle: allow arbitrary pickled objects in the checkpoint (``torch.load(weights_only=
        False)``); only for files you trust.

    Returns:
      key -> numpy array as stored (``load_torch_state_dict`` checks dtypes and casts to float32).

    Raises:
      InteropError: no such file, an unknown suffix, an ``.npz`` that is not a zip archive of
        ``.npy`` arrays (object arrays are never unpickled), or an unreadable PyTorch file.
    """
    path = pathlib.Path(path)
    if not path.is_file():
        raise InteropError(f"{path}: no such file")
    if path.suffix == ".npz":
        return _read_npz(path)
    if path.suffix not in (".ckpt", ".pt", ".pth"):
        raise InteropError(
            f"{path}: unknown state-dict format {path.suffix!r} (expected .npz, .ckpt, .pt or .pth)"
        )
    try:
        import torch  # noqa: PLC0415  (optional dependency, imported lazily)
    except ImportError as err:
        raise InteropError(
            f"{path}: reading a PyTorch checkpoint needs torch (pip install "
            "epd-jax[torch]), or convert it to .npz first"
        ) from err
    try:
        obj = torch.load(path, map_location="cpu", weights_only=not trust_pickle)
    except Exception as err:  # torch raises various types for unpicklable content
        raise InteropError(
            f"{path}: torch.load failed ({err}); if the file is trusted, retry with "
            "trust_pickle=True (--trust-pickle)"
        ) from err
    if isinstance(obj, Mapping) and "state_dict" in obj:
        obj = obj["state_dict"]
    if not isinstance(obj, Mapping):
        raise InteropError(f"{path}: expected a state dict (mapping), got {type(obj).__name__}")
    return {
        str(k): v.detach().cpu().numpy() if hasattr(v, "detach") else np.asarray(v)
        for k, v in obj.items()
    }


def _read_npz(path: pathlib.Path) -> dict[str, np.ndarray]:
    """The arrays of an ``.npz``; anything else (text, a lone .npy, pickles) -> ``InteropError``."""
    if not zipfile.is_zipfile(path):
        raise InteropError(f"{path}: not an .npz archive (no zip structure)")
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: np.asarray(z[k]) for k in z.files}
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as err:
        # ValueError: a member that is not a .npy array, or an object (pickled) array.
        raise InteropError(f"{path}: unreadable .npz archive ({err})") from None


def to_torch_state_dict(model: nnx.Module) -> dict[str, np.ndarray]:
    """The inverse of ``load_torch_state_dict``: the model's parameters under the reference's keys
    (ALIAS keys included), PyTorch layouts, float32 numpy."""
    entries, aliases = _entries(model)
    values = {
        path: np.asarray(var.get_value())
        for path, var in nnx.to_flat_state(nnx.state(model, nnx.Param))
    }
    out = {}
    for e in entries:
        arr = values[e.path] if e.index is None else values[e.path][e.index]
        out[e.torch_key] = np.ascontiguousarray(arr.T if e.transpose else arr, dtype=np.float32)
    for dst, src in aliases.items():
        out[dst] = out[src].copy()
    return out
