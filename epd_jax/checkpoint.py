"""Checkpoints through Orbax (the only module that imports it): train state + data cursor + metadata.

Layout of a run's checkpoint directory (``<workdir>/checkpoints``), one sub-folder per step:

    <step>/state/    the TrainState as a nested dict of arrays (Orbax StandardSave, OCDBT)
    <step>/cursor/   the data cursor (``epd_jax.data.Cursor.to_dict()``) as JSON
    <step>/meta/     JSON metadata (config name, RNG seed, wall time, ...)

Atomicity: Orbax writes each step into a temporary folder (``<step>.orbax-checkpoint-tmp-*``) and
renames it when every item is complete; incomplete folders are never listed as steps, so a crash
mid-save leaves the previous checkpoint as the latest one. ``keep`` bounds the number of steps
kept (oldest deleted first).

States are always restored into an abstract target (``jax.eval_shape`` of the init function, with
shardings where the arrays should land), never "as saved". Trees are stored as nested dicts whose
keys are the pytree path names, so any pytree of arrays (nnx.State, optax states, dataclasses)
round-trips through the target's own tree structure.
"""

from __future__ import annotations

import pathlib
from typing import Any, Mapping

import jax
import numpy as np
import orbax.checkpoint as ocp

__all__ = ["Checkpointer", "save_params", "restore_params", "tree_to_nested", "nested_to_tree",
           "CheckpointError"]


class CheckpointError(RuntimeError):
    """A checkpoint is missing or does not match the restore target."""


def _entry_name(entry) -> str:
    for attr in ("key", "name", "idx"):
        if hasattr(entry, attr):
            return str(getattr(entry, attr))
    raise CheckpointError(f"unsupported pytree path entry {entry!r}")


def tree_to_nested(tree) -> dict:
    """Any pytree of arrays -> nested dict keyed by path names (leaves unchanged)."""
    out: dict = {}
    for path, leaf in jax.tree_util.tree_leaves_with_path(tree):
        names = [_entry_name(e) for e in path] or ["_root"]
        node = out
        for n in names[:-1]:
            node = node.setdefault(n, {})
        if names[-1] in node:
            raise CheckpointError(f"duplicate pytree path {'/'.join(names)}")
        node[names[-1]] = leaf
    return out


def nested_to_tree(nested: Mapping, target):
    """Inverse of ``tree_to_nested``: arrays of ``nested`` placed into ``target``'s structure."""
    leaves = []
    paths, treedef = jax.tree_util.tree_flatten_with_path(target)
    for path, _ in paths:
        names = [_entry_name(e) for e in path] or ["_root"]
        node = nested
        for n in names:
            if not isinstance(node, Mapping) or n not in node:
                raise CheckpointError(f"checkpoint has no entry {'/'.join(names)} of the target")
            node = node[n]
        leaves.append(node)
    return jax.tree_util.tree_unflatten(treedef, leaves)


def _abstract(target):
    """ShapeDtypeStructs (with shardings where known) of an array / abstract tree."""
    def one(x):
        if isinstance(x, jax.ShapeDtypeStruct):
            return x
        sharding = getattr(x, "sharding", None)
        return jax.ShapeDtypeStruct(np.shape(x), x.dtype, sharding=sharding)
    return jax.tree.map(one, target)


def _check_shapes(restored, target, where: str):
    for (path, r), t in zip(jax.tree_util.tree_leaves_with_path(restored), jax.tree.leaves(target)):
        if tuple(r.shape) != tuple(t.shape) or r.dtype != t.dtype:
            raise CheckpointError(f"{where}: {jax.tree_util.keystr(path)} is {r.shape} {r.dtype}, "
                                  f"the target expects {t.shape} {t.dtype}")


class Checkpointer:
    """Keep-N, atomic checkpoints of (state, data cursor, metadata) in one directory.

    Args:
      directory: checkpoint root (created).
      keep: number of most recent steps kept.
      async_save: let saves run in the background (``wait()`` before reading them back).
    """

    def __init__(self, directory: str | pathlib.Path, keep: int = 3, async_save: bool = False):
        self.directory = pathlib.Path(directory).absolute()
        opts = ocp.CheckpointManagerOptions(max_to_keep=keep, create=True,
                                            enable_async_checkpointing=async_save)
        self._mngr = ocp.CheckpointManager(
            self.directory, options=opts,
            item_handlers={"state": ocp.StandardCheckpointHandler(),
                           "cursor": ocp.JsonCheckpointHandler(),
                           "meta": ocp.JsonCheckpointHandler()})

    def save(self, step: int, state, cursor: Mapping[str, Any] | None = None,
             meta: Mapping[str, Any] | None = None, force: bool = True) -> None:
        """Saves ``state`` (any pytree of arrays) with the cursor dict and metadata at ``step``."""
        if hasattr(cursor, "to_dict"):
            cursor = cursor.to_dict()
        self._mngr.save(int(step), args=ocp.args.Composite(
            state=ocp.args.StandardSave(tree_to_nested(state)),
            cursor=ocp.args.JsonSave(dict(cursor or {})),
            meta=ocp.args.JsonSave(dict(meta or {}))), force=force)

    def wait(self) -> None:
        self._mngr.wait_until_finished()

    def steps(self) -> list[int]:
        return sorted(self._mngr.all_steps())

    def latest_step(self) -> int | None:
        return self._mngr.latest_step()

    def restore(self, target, step: int | None = None) -> tuple[Any, dict, dict]:
        """Restores into ``target`` (abstract or concrete tree of the state's structure).

        Returns:
          (state, cursor dict, meta dict).
        """
        self.wait()
        step = self.latest_step() if step is None else int(step)
        if step is None:
            raise CheckpointError(f"{self.directory}: no checkpoint to restore")
        if step not in self._mngr.all_steps():
            raise CheckpointError(f"{self.directory}: no checkpoint at step {step} "
                                  f"(have {self.steps()})")
        abstract = _abstract(target)
        out = self._mngr.restore(step, args=ocp.args.Composite(
            state=ocp.args.StandardRestore(tree_to_nested(abstract)),
            cursor=ocp.args.JsonRestore(), meta=ocp.args.JsonRestore()))
        state = nested_to_tree(out["state"], abstract)
        _check_shapes(state, abstract, f"{self.directory}/{step}")
        return state, dict(out["cursor"] or {}), dict(out["meta"] or {})

    def close(self) -> None:
        self.wait()
        self._mngr.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def save_params(path: str | pathlib.Path, params, meta: Mapping[str, Any] | None = None) -> None:
    """Weights-only checkpoint (e.g. imported torch weights, EMA params for the sampler).

    ``path`` must not exist yet (Orbax refuses to overwrite a finished checkpoint)."""
    path = pathlib.Path(path).absolute()
    with ocp.Checkpointer(ocp.CompositeCheckpointHandler()) as ckpt:
        ckpt.save(path, args=ocp.args.Composite(
            params=ocp.args.StandardSave(tree_to_nested(params)),
            meta=ocp.args.JsonSave(dict(meta or {}))))


def restore_params(path: str | pathlib.Path, target):
    """Restores a ``save_params`` checkpoint into ``target``'s structure (abstract or concrete).

    For weights of a train-state checkpoint, restore the state with ``Checkpointer.restore`` (into
    ``jax.eval_shape`` of the init) and take its ``params`` / ``ema_params``."""
    path = pathlib.Path(path).absolute()
    if not (path / "params").exists():
        raise CheckpointError(f"{path}: not a params checkpoint (written by save_params)")
    abstract = _abstract(target)
    with ocp.Checkpointer(ocp.CompositeCheckpointHandler()) as ckpt:
        out = ckpt.restore(path, args=ocp.args.Composite(
            params=ocp.args.StandardRestore(tree_to_nested(abstract)), meta=ocp.args.JsonRestore()))
    params = nested_to_tree(out["params"], abstract)
    _check_shapes(params, abstract, str(path))
    return params


def read_params_meta(path: str | pathlib.Path) -> dict:
    """The JSON metadata saved by ``save_params``."""
    path = pathlib.Path(path).absolute()
    with ocp.Checkpointer(ocp.CompositeCheckpointHandler()) as ckpt:
        out = ckpt.restore(path, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))
    return dict(out["meta"] or {})
