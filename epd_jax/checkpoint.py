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

import dataclasses
import json
import pathlib
from typing import Any, Mapping

import jax
import numpy as np
import orbax.checkpoint as ocp
from flax import nnx

from epd_jax.config import Config, ConfigError, ModelConfig

__all__ = [
    "Checkpointer",
    "save_params",
    "restore_params",
    "tree_to_nested",
    "nested_to_tree",
    "CheckpointError",
    "LoadedModel",
    "load_model",
    "export_model",
]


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
            raise CheckpointError(
                f"{where}: {jax.tree_util.keystr(path)} is {r.shape} {r.dtype}, "
                f"the target expects {t.shape} {t.dtype}"
            )


class Checkpointer:
    """Keep-N, atomic checkpoints of (state, data cursor, metadata) in one directory.

    Args:
      directory: checkpoint root (created).
      keep: number of most recent steps kept.
      async_save: let saves run in the background (``wait()`` before reading them back).
    """

    def __init__(self, directory: str | pathlib.Path, keep: int = 3, async_save: bool = False):
        self.directory = pathlib.Path(directory).absolute()
        opts = ocp.CheckpointManagerOptions(
            max_to_keep=keep, create=True, enable_async_checkpointing=async_save
        )
        self._mngr = ocp.CheckpointManager(
            self.directory,
            options=opts,
            item_handlers={
                "state": ocp.StandardCheckpointHandler(),
                "cursor": ocp.JsonCheckpointHandler(),
                "meta": ocp.JsonCheckpointHandler(),
            },
        )

    def save(
        self,
        step: int,
        state,
        cursor: Mapping[str, Any] | None = None,
        meta: Mapping[str, Any] | None = None,
        force: bool = True,
    ) -> None:
        """Saves ``state`` (any pytree of arrays) with the cursor dict and metadata at ``step``."""
        if hasattr(cursor, "to_dict"):
            cursor = cursor.to_dict()
        self._mngr.save(
            int(step),
            args=ocp.args.Composite(
                state=ocp.args.StandardSave(tree_to_nested(state)),
                cursor=ocp.args.JsonSave(dict(cursor or {})),
                meta=ocp.args.JsonSave(dict(meta or {})),
            ),
            force=force,
        )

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
            raise CheckpointError(
                f"{self.directory}: no checkpoint at step {step} (have {self.steps()})"
            )
        abstract = _abstract(target)
        out = self._mngr.restore(
            step,
            args=ocp.args.Composite(
                state=ocp.args.StandardRestore(tree_to_nested(abstract)),
                cursor=ocp.args.JsonRestore(),
                meta=ocp.args.JsonRestore(),
            ),
        )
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
        ckpt.save(
            path,
            args=ocp.args.Composite(
                params=ocp.args.StandardSave(tree_to_nested(params)),
                meta=ocp.args.JsonSave(dict(meta or {})),
            ),
        )


def restore_params(path: str | pathlib.Path, target):
    """Restores a ``save_params`` checkpoint into ``target``'s structure (abstract or concrete).

    For weights of a train-state checkpoint, restore the state with ``Checkpointer.restore`` (into
    ``jax.eval_shape`` of the init) and take its ``params`` / ``ema_params``."""
    path = pathlib.Path(path).absolute()
    if not (path / "params").exists():
        raise CheckpointError(f"{path}: not a params checkpoint (written by save_params)")
    abstract = _abstract(target)
    with ocp.Checkpointer(ocp.CompositeCheckpointHandler()) as ckpt:
        out = ckpt.restore(
            path,
            args=ocp.args.Composite(
                params=ocp.args.StandardRestore(tree_to_nested(abstract)),
                meta=ocp.args.JsonRestore(),
            ),
        )
    params = nested_to_tree(out["params"], abstract)
    _check_shapes(params, abstract, str(path))
    return params


def read_params_meta(path: str | pathlib.Path) -> dict:
    """The JSON metadata saved by ``save_params``."""
    path = pathlib.Path(path).absolute()
    with ocp.Checkpointer(ocp.CompositeCheckpointHandler()) as ckpt:
        out = ckpt.restore(path, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))
    return dict(out["meta"] or {})


# ----------------------------------------------------------------------------------------------
# Models: one way to export and one way to load (every command uses these)
# ----------------------------------------------------------------------------------------------

WEIGHTS = ("ema", "raw")


@dataclasses.dataclass
class LoadedModel:
    """A restored model with everything it was trained with.

    Attributes:
      graphdef: the ``EPDiffuser`` graph definition (``nnx.split``).
      params: nnx.State of its ``nnx.Param`` variables (host arrays).
      rest: nnx.State of its other variables (empty for EP-Diffuser).
      config: the WHOLE ``Config`` saved with the weights (model, diffusion, train, eval, data).
      source: what was loaded, for reports (path, step, EMA or raw).
      step: training step of the weights (None when unknown, e.g. imported weights).
      weights: "ema", "raw", or "export" (a weights-only checkpoint: whatever was exported).
    """

    graphdef: Any
    params: Any
    rest: Any
    config: Config
    source: str
    step: int | None = None
    weights: str = "export"

    @property
    def variables(self) -> tuple[Any, Any]:
        """``(params, rest)``: the first argument of the compiled sampler."""
        return self.params, self.rest

    @property
    def num_params(self) -> int:
        """Number of parameters (entries of every ``nnx.Param`` array)."""
        return int(sum(np.size(x) for x in jax.tree.leaves(self.params)))


def _abstract_model(cfg: Config):
    from epd_jax import model as model_lib
    from epd_jax import train

    abstract = nnx.eval_shape(lambda: model_lib.EPDiffuser(cfg.model, nnx.Rngs(0)))
    return train.split_model(abstract)


def export_model(
    path: str | pathlib.Path, params, cfg: Config, meta: Mapping[str, Any] | None = None
) -> pathlib.Path:
    """Weights-only checkpoint that carries the whole config (``load_model`` reads it back).

    Args:
      path: output folder (must not exist; Orbax writes a temporary folder and renames it).
      params: nnx.State of the parameters (device or host).
      cfg: the run's Config.
      meta: extra JSON metadata (step, source, ...).
    """
    with jax.transfer_guard("allow"):
        host = jax.device_get(params)
    # model_config repeats config["model"] for readers that need only the network's shape.
    save_params(
        path,
        host,
        meta={**dict(meta or {}), "config": cfg.to_dict(), "model_config": cfg.to_dict()["model"]},
    )
    return pathlib.Path(path)


def _config_of_export(path: pathlib.Path, meta: Mapping[str, Any]) -> tuple[Config, str]:
    if isinstance(meta.get("config"), Mapping):
        return Config.from_dict(meta["config"], f"{path}/meta config"), ""
    mc = meta.get("model_config")
    if isinstance(mc, Mapping):  # weights without a run (imported torch weights, old exports)
        try:
            model_cfg = ModelConfig(**dict(mc))
        except TypeError as e:
            raise CheckpointError(f"{path}: model_config: {e}") from e
        return Config(model=model_cfg), " (model config only: diffusion/eval settings are defaults)"
    raise CheckpointError(
        f"{path}: checkpoint metadata has neither 'config' nor 'model_config', so "
        f"the model is unknown (metadata keys: {sorted(meta)})"
    )


def _load_export(path: pathlib.Path) -> LoadedModel:
    meta = read_params_meta(path)
    try:
        cfg, note = _config_of_export(path, meta)
    except ConfigError as e:
        raise CheckpointError(str(e)) from e
    graphdef, a_params, rest = _abstract_model(cfg)
    params = restore_params(path, a_params)
    step = meta.get("step")
    return LoadedModel(
        graphdef,
        params,
        rest,
        cfg,
        f"{path}{note}",
        int(step) if step is not None else None,
        "export",
    )


def _run_config(workdir: pathlib.Path) -> Config:
    cfg_path = workdir / "config.json"
    if not cfg_path.is_file():
        raise CheckpointError(f"{workdir}: has checkpoints/ but no config.json")
    try:
        return Config.from_dict(json.loads(cfg_path.read_text()), str(cfg_path))
    except (json.JSONDecodeError, ConfigError) as e:
        raise CheckpointError(f"{cfg_path}: {e}") from e


def _load_train_state(workdir: pathlib.Path, weights: str, step: int | None) -> LoadedModel:
    from epd_jax import model as model_lib
    from epd_jax import train

    cfg = _run_config(workdir)
    graphdef, _, _ = _abstract_model(cfg)
    tx = train.make_optimizer(cfg.train, 1)  # the optimizer state's structure, not its schedule
    abstract = jax.eval_shape(
        lambda: train.init_state(model_lib.EPDiffuser(cfg.model, nnx.Rngs(0)), tx, cfg)
    )
    with Checkpointer(workdir / "checkpoints") as ck:
        if ck.latest_step() is None:
            raise CheckpointError(f"{workdir}/checkpoints: no complete checkpoint")
        with jax.transfer_guard("allow"):
            state, _, _ = ck.restore(abstract, step=step)
    use_ema = weights == "ema" and state.ema_params is not None
    params = state.ema_params if use_ema else state.params
    got = int(np.asarray(state.step))
    kind = "EMA" if use_ema else ("raw; the run kept no EMA" if weights == "ema" else "raw")
    return LoadedModel(
        graphdef,
        params,
        state.rest,
        cfg,
        f"{workdir}/checkpoints/{got} ({kind})",
        got,
        "ema" if use_ema else "raw",
    )


def load_model(
    path: str | pathlib.Path, weights: str = "ema", step: int | None = None
) -> LoadedModel:
    """Loads a model with its whole config, from any of the three places weights live.

    * a weights-only checkpoint (``export_model`` / ``save_params`` folder with ``params/``);
    * a training workdir with ``checkpoints/`` and ``config.json``: the train state at ``step``
      (default the latest); ``weights="ema"`` takes the EMA weights when the run kept them (the
      raw ones otherwise, and ``source`` says so), ``"raw"`` the raw parameters (an
      ``experiments.ablate`` run folder is one too; once its checkpoints are gone, its
      ``params/`` export is loaded);
    * a workdir with only ``export/step_<N>`` folders: the newest export (or ``step``'s);
    * the name of a model shipped in the repository (``models/<name>``, ``shipped_models()``).

    Raises:
      CheckpointError: naming the path and what is missing or inconsistent.
    """
    if weights not in WEIGHTS:
        raise CheckpointError(f"weights must be one of {WEIGHTS}, got {weights!r}")
    kind, where = _locate(path, step)
    if kind == "export":
        return _load_export(where)
    return _load_train_state(where, weights, step)


MODELS_DIR = pathlib.Path(__file__).resolve().parent.parent / "models"  # shipped models


def shipped_models() -> list[str]:
    """Names of the models shipped in the repository's ``models/`` (``models/<name>/params``)."""
    if not MODELS_DIR.is_dir():
        return []
    return sorted(p.name for p in MODELS_DIR.iterdir() if (p / "params").is_dir())


def resolve(path: str | pathlib.Path) -> pathlib.Path:
    """A ``load_model`` argument as a folder: an existing path as it is, else the name of a
    shipped model (``models/<name>``; e.g. ``sumo-ref-s``)."""
    p = pathlib.Path(path)
    if p.exists() or len(p.parts) != 1:
        return p
    named = MODELS_DIR / p.name
    return named if (named / "params").is_dir() else p


def _is_export(path: pathlib.Path) -> bool:
    """A ``save_params`` folder: its ``params`` and ``meta`` items. (An ``experiments.ablate`` run
    folder holds one as ``params/`` beside ``checkpoints/``: that folder is a run, not an
    export.)"""
    return (path / "params").is_dir() and (path / "meta").is_dir()


def _locate(path: str | pathlib.Path, step: int | None) -> tuple[str, pathlib.Path]:
    """("export", folder) or ("run", workdir) for a ``load_model`` path (the rules there)."""
    path = resolve(path)
    if not path.exists():
        names = ", ".join(shipped_models()) or "none"
        raise CheckpointError(
            f"{path}: not a params checkpoint, training run or shipped model name (no such "
            f"folder; shipped models: {names})"
        )
    if _is_export(path):
        return "export", path
    if (path / "checkpoints").is_dir() and any((path / "checkpoints").iterdir()):
        return "run", path
    if _is_export(path / "params"):  # an experiments.ablate run folder whose checkpoints are gone
        return "export", path / "params"
    exports = sorted((path / "export").glob("step_*")) if (path / "export").is_dir() else []
    if step is not None:
        exports = [e for e in exports if e.name == f"step_{int(step):08d}"]
    if exports:
        return "export", exports[-1]
    at = f" at step {step}" if step is not None else ""
    raise CheckpointError(
        f"{path}: not a params checkpoint (no params/) nor a training run (no "
        f"checkpoints/ or export/step_<N>{at})"
    )


def saved_config(path: str | pathlib.Path, step: int | None = None) -> Config:
    """The whole Config saved with the weights at ``path`` (any ``load_model`` path), read
    without restoring an array: what a command starts from before its explicit overrides.

    Raises:
      CheckpointError: as ``load_model``.
    """
    kind, where = _locate(path, step)
    if kind == "export":
        try:
            return _config_of_export(where, read_params_meta(where))[0]
        except ConfigError as e:
            raise CheckpointError(str(e)) from e
    return _run_config(where)
