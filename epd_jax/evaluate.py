"""The evaluation driver: records -> sampled futures -> post-processing -> scores (reference-notes §9).

One path from scene records to scored futures, used by ``experiments.sample``, ``eval``, ``sweep``,
``ablate`` and the demo:

* ``ModelSampler``: ONE compiled sampler per (batch size, S, K); a batch of records is padded to
  the batch size by repeating its last record (one padding policy: every compiled call sees the
  same shapes, and padded rows are real scenes, so nothing degenerate runs); batch i of a pass uses
  the key ``fold_in(key(seed), i)``, so the same scenes, batch size, seed, S and K give the same
  futures in every command.
* ``futures_of``: the one post-processing path (``epd_jax.postprocess``) and the one float64 host
  step from the scene frame to the global frame (city coordinates reach ~1e4 m).
* ``score_futures``: WOSAC realism (``epd_jax.metrics.score_scenario``) plus the registered
  displacement metrics (``epd_jax.metrics.get_metric``: min_ade, min_fde, coverage).
* ``evaluate``: the driver over a shard directory, with the baselines beside the model.

Dimension names: S samples, A agents, T future steps (60), N scenes.
"""

from __future__ import annotations

import dataclasses
import json
import math
import pathlib
import sys
import time
from typing import Any, Callable, Iterable, Iterator, Mapping, Sequence

import jax
import numpy as np

from epd_jax import baselines as baselines_mod
from epd_jax import data, features, geometry, outputs, representation, sampler, timing
from epd_jax import guidance as guidance_mod
from epd_jax import subsets as subsets_mod
from epd_jax.checkpoint import CheckpointError, LoadedModel
from epd_jax.config import Config, ConfigError, EvalConfig, ModelConfig
from epd_jax.metrics import get_metric, score_scenario
from epd_jax.metrics import scene as ms
from epd_jax.metrics.types import MetricSceneError
from epd_jax.postprocess import PostprocessConfig, postprocess

MODEL = "model"
BASELINES = {"cv": "constant_velocity", "replay": "logged_replay", "noise": "logged_with_noise"}
DISPLACEMENT_METRICS = ("min_ade", "min_fde", "coverage")  # registry names (metrics.registry)
MODEL_GUIDED = "model_guided"  # the guided sampler's predictor name in reports
GUIDE = "guide"  # host-batch key of a guided sampler's GuideInputs


class EvalError(RuntimeError):
    """Bad evaluation input (checkpoint, shards, subset, options); the message names it."""


def input_errors() -> tuple[type[BaseException], ...]:
    """The known bad-input errors of loading a model, reading shards and scoring them: the
    commands print these in one line (exit 2); anything else is a bug and keeps its traceback."""
    return (
        EvalError,
        CheckpointError,
        ConfigError,
        MetricSceneError,
        outputs.OutputError,
        data.ManifestMismatchError,
        data.ShardFormatError,
        guidance_mod.GuidanceError,
        FileNotFoundError,
    )


# --------------------------------------------------------------------------------------------
# Shards against the model
# --------------------------------------------------------------------------------------------


def check_shards_for_model(dataset: data.ShardDataset, model_cfg: ModelConfig) -> None:
    """Shards to sample and score must match the model's schema, degrees and history steps; their
    padding sizes may differ, and they may log fewer future steps than the model predicts
    (homogenized WOMD: the first 41 of the 60 predicted steps are scored).

    Raises:
      data.ManifestMismatchError: naming the manifest and every field.
    """
    data.check_manifest(
        dataset.manifest, Config(model=model_cfg), str(dataset.manifest_path), scoring=True
    )


# --------------------------------------------------------------------------------------------
# Sampling and post-processing
# --------------------------------------------------------------------------------------------


def postprocess_config(model_cfg: ModelConfig, enabled: bool) -> PostprocessConfig:
    """reference-notes §9.2, with the headings of the representation (Seq-Diffuser samples have no
    control points: finite differences)."""
    return PostprocessConfig(
        enabled=enabled, heading_source=representation.of(model_cfg).heading_source
    )


def futures_of(
    out: Mapping[str, np.ndarray],
    b: int,
    record: Mapping[str, Any],
    model_cfg: ModelConfig,
    pp: PostprocessConfig,
) -> dict[str, Any]:
    """Post-processed global futures of scene ``b`` of a (host) sampler output.

    Returns:
      dict: global_xy (S, A, T, 2) float64, global_heading (S, A, T) float64,
      stationary_fraction (float).
    """
    tb = features.target_builder(record)
    cps = out["cps"][b] if representation.of(model_cfg).has_control_points else None
    fut = postprocess(
        out["traj_agent"][b],
        cps,
        tb["agent_origin"],
        tb["agent_theta"],
        np.zeros(2, np.float32),
        np.float32(0.0),
        pp,
    )
    scene_xy = np.asarray(fut.scene_xy, np.float64)
    theta = float(record["global_theta"])
    gxy = geometry.from_frame(scene_xy, np.asarray(record["global_origin"], np.float64), theta)
    gh = geometry.wrap_angle(np.asarray(fut.global_heading, np.float64) + theta)
    return {
        "global_xy": gxy,
        "global_heading": gh,
        "stationary_fraction": float(np.mean(np.asarray(fut.stationary))),
    }


def chunks(records: Iterable[Mapping[str, Any]], size: int) -> Iterator[list]:
    """Consecutive lists of ``size`` records (the last may be shorter)."""
    chunk: list = []
    for rec in records:
        chunk.append(rec)
        if len(chunk) == size:
            yield chunk
            chunk = []
    if chunk:
        yield chunk


class ModelSampler:
    """One compiled sampler for fixed (batch size, S, K) and the model's own settings.

    Args:
      model: a ``checkpoint.LoadedModel`` (its whole config drives the sampler).
      num_samples, ddim_steps: S and K.
      batch_size: scenes per call.
      seed: batch i uses ``fold_in(key(seed), i)``.
      postprocess: reference-notes §9.2 post-processing in ``futures``.
      buckets: ``epd_jax.buckets.Buckets``: a batch is cut to the smallest bucket holding its
        scenes (one compile per bucket; the samples of a scene do not change, the sampler's noise
        is drawn per agent); None: batches at the shard caps. Outputs are padded back to the caps.
      guidance: a ``guidance.GuidanceSpec``: cost guidance / fixed agents compiled into the
        sampler; each host batch then carries its ``GuideInputs`` under ``GUIDE``. Weights may be
        changed between calls (``set_weights``) without a recompile.
    """

    def __init__(
        self,
        model: LoadedModel,
        num_samples: int,
        ddim_steps: int,
        batch_size: int,
        seed: int = 0,
        postprocess: bool = True,
        buckets=None,
        guidance: "guidance_mod.GuidanceSpec | None" = None,
    ):
        self.model = model
        self.buckets = buckets
        self.guidance = guidance
        self._scene_cache: dict = {}  # scenario -> GuidanceScene, kept across weights
        self.compiled: dict[tuple, Callable] = {}  # AOT executables by (A_b, M_b)
        self.num_samples, self.ddim_steps = int(num_samples), int(ddim_steps)
        self.batch_size = int(batch_size)
        try:
            self.jitted = jax.jit(
                sampler.make_sample_fn(
                    model.graphdef,
                    model.config,
                    self.num_samples,
                    self.ddim_steps,
                    jit=False,
                    guidance=None if guidance is None else guidance.config,
                )
            )
        except ValueError as e:  # e.g. K not a divisor of the schedule length
            raise EvalError(f"sampler (S={num_samples}, K={ddim_steps}): {e}") from e
        self.pp = postprocess_config(model.config.model, postprocess)
        self.key = jax.random.key(seed)
        self.variables = jax.device_put(model.variables)

    def cut(self, records: Sequence[Mapping[str, Any]]) -> list:
        """``records`` padded to the batch size by repeating the last one and cut to the smallest
        bucket that holds them all (as they are sampled)."""
        if not 0 < len(records) <= self.batch_size:
            raise ValueError(f"{len(records)} records for a batch of {self.batch_size}")
        recs = list(records) + [records[-1]] * (self.batch_size - len(records))
        if self.buckets is not None:
            from epd_jax import buckets as buckets_mod

            na = max(int(np.sum(r["agent_valid"])) for r in recs)
            nm = max(int(np.sum(r["map_valid"])) for r in recs)
            shape = self.buckets.shape_for(na, nm)
            recs = [buckets_mod.slice_to(r, shape, batched=False) for r in recs]
        return recs

    def host_batch(self, records: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
        """The sampler's host batch (``features.stack_fields``) of ``records`` (``cut``), with the
        ``GuideInputs`` under ``GUIDE`` when the sampler is guided."""
        recs = self.cut(records)
        batch: dict[str, Any] = features.stack_fields(recs)
        if self.guidance is not None:
            batch[GUIDE] = guidance_mod.guide_inputs(
                recs, self.guidance, self.model.config.model, scene_cache=self._scene_cache
            )
        return batch

    def set_weights(self, weights: Mapping[str, float]) -> None:
        """New guidance weights for the next host batches (same compiled function)."""
        if self.guidance is None:
            raise ValueError("set_weights: this sampler is not guided")
        self.guidance = self.guidance.with_weights(weights)

    @classmethod
    def for_eval(cls, model: LoadedModel, ecfg: EvalConfig, batch_size: int, scenes, guidance=None):
        """The sampler of ``ecfg`` (S, K, seed, post-processing; size buckets chosen from
        ``scenes``, a ``data.ShardDataset`` or a list of records) for batches of ``batch_size``,
        guided by ``guidance`` (a ``guidance.GuidanceSpec``) when given."""
        return cls(
            model,
            ecfg.num_samples,
            ecfg.ddim_steps,
            batch_size,
            ecfg.seed,
            ecfg.postprocess,
            buckets=buckets_for(scenes, ecfg),
            guidance=guidance,
        )

    @staticmethod
    def _shape(batch: Mapping[str, Any]) -> tuple:
        shape = (tuple(batch["agent_valid"].shape), tuple(batch["map_valid"].shape))
        if GUIDE in batch:  # the padded road-edge segments and search tiles also make a shape
            sc = batch[GUIDE].scene
            shape += (tuple(np.shape(sc.edge_valid)), tuple(np.shape(sc.edge_tile_cand)))
        return shape

    @staticmethod
    def _split(batch: Mapping[str, Any]):
        """(fields, guide or None) of a host / device batch."""
        fields = {k: v for k, v in batch.items() if k != GUIDE}
        return fields, batch.get(GUIDE)

    def _args(self, batch, key) -> tuple:
        fields, guide = self._split(batch)
        return (
            (self.variables, fields, key)
            if guide is None
            else (self.variables, fields, key, None, guide)
        )

    def batch_key(self, index: int):
        return jax.random.fold_in(self.key, index)

    def compile(self, batch: Mapping[str, np.ndarray]) -> float:
        """Compiles ahead of time for ``batch``'s shapes (later calls run only that executable);
        returns the compile seconds."""
        t0 = time.perf_counter()
        args = self._args(jax.device_put(batch), self.batch_key(0))
        self.compiled[self._shape(batch)] = self.jitted.lower(*args).compile()
        return time.perf_counter() - t0

    def fn_for(self, batch: Mapping[str, Any]) -> Callable:
        """The AOT executable of this batch's shapes (``compile``), else the jitted function."""
        return self.compiled.get(self._shape(batch), self.jitted)

    def sample(self, batch: Mapping[str, Any], index: int) -> dict[str, Any]:
        """Device outputs of the sampler for batch number ``index`` (not blocked on)."""
        return self.run(batch, self.batch_key(index))

    def run(self, batch: Mapping[str, Any], key) -> dict[str, Any]:
        """Device outputs of the sampler for a (device) batch and a key."""
        return self.fn_for(batch)(*self._args(batch, key))

    def futures(
        self, records: Sequence[Mapping[str, Any]], host_out: Mapping[str, np.ndarray]
    ) -> list[dict[str, Any]]:
        mc = self.model.config.model
        return [futures_of(host_out, b, rec, mc, self.pp) for b, rec in enumerate(records)]

    def __call__(
        self, records: Sequence[Mapping[str, Any]], index: int
    ) -> tuple[dict[str, np.ndarray], list[dict[str, Any]]]:
        """(host sampler outputs of the real rows, post-processed futures) of batch ``index``."""
        out = jax.device_get(self.sample(jax.device_put(self.host_batch(records)), index))
        out = _pad_agents(out, len(records[0]["agent_valid"]))
        n = len(records)
        raw = {k: np.asarray(v)[:n] for k, v in out.items() if not isinstance(v, dict)}
        return raw, self.futures(records, out)


def _pad_agents(out: Mapping[str, Any], num_agents: int) -> dict[str, Any]:
    """Sampler outputs (B, S, A_b, ...) of a bucketed batch padded with zeros to the records'
    A agents (the rows cut off were padding: invalid agents)."""
    padded = {}
    for k, v in out.items():
        v = v if isinstance(v, dict) else np.asarray(v)
        if not isinstance(v, dict) and v.ndim >= 3 and v.shape[2] < num_agents:
            width = [(0, 0)] * v.ndim
            width[2] = (0, num_agents - v.shape[2])
            v = np.pad(v, width)
        padded[k] = v
    return padded


def buckets_for(records_or_ds, ecfg: EvalConfig):
    """The sampling buckets of ``ecfg.size_buckets`` for a ``data.ShardDataset`` or a list of
    records (None when off)."""
    if not ecfg.size_buckets:
        return None
    from epd_jax import buckets as buckets_mod

    if isinstance(records_or_ds, data.ShardDataset):
        return records_or_ds.buckets(ecfg.size_buckets)
    recs = list(records_or_ds)
    na = [int(np.sum(r["agent_valid"])) for r in recs]
    nm = [int(np.sum(r["map_valid"])) for r in recs]
    caps = (len(recs[0]["agent_valid"]), len(recs[0]["map_valid"]))
    return buckets_mod.choose(na, nm, caps, ecfg.size_buckets)


# --------------------------------------------------------------------------------------------
# Scoring
# --------------------------------------------------------------------------------------------


def prepare_scene(record: Mapping[str, Any]):
    """(padded MetricScene, StepConfig, max_eval) of a record.

    The agents are padded to the power of two at or above the scene's own valid agents, not the
    shard's caps: the scored features are quadratic in the padded agents (nearest object, time to
    collision), and scored shards are written at large caps (256 by default) so that nothing is
    dropped; powers of two keep the number of compiles small.
    """
    scene = ms.pad_scene(ms.metric_scene_from_record(record))
    n_eval = int(np.sum(scene.eval_mask))
    return scene, ms.steps_for_record(record), max(16, ms.bucket(n_eval))


def displacement_metrics(scene, rollouts, steps) -> dict[str, float]:
    """The registered displacement metrics (reference-notes §9.6), each the mean over its valid entries:
    minADE / minFDE over the future steps per evaluated agent with a valid future (min over
    samples), and coverage."""
    out: dict[str, float] = {}
    for name in DISPLACEMENT_METRICS:
        res = get_metric(name)(scene, rollouts, current_index=steps.current_index)
        value, valid = np.asarray(res.value, np.float64), np.asarray(res.valid, bool)
        valid = np.broadcast_to(valid, value.shape)
        out[name] = float(value[valid].mean()) if valid.any() else math.nan
    out["num_evaluated"] = int(np.sum(np.asarray(scene.eval_mask)))
    return out


def score_futures(
    record, futures: Mapping[str, np.ndarray], wosac_config: str, prepared=None
) -> dict[str, Any]:
    """All report fields of one scene and predictor (WOSAC fields + displacement metrics)."""
    scene, steps, max_eval = prepared or prepare_scene(record)
    rollouts = ms.rollouts_from_futures(
        record, futures["global_xy"], futures["global_heading"], scene=scene
    )
    out = score_scenario(scene, rollouts, wosac_config, steps, max_eval)
    out.update(displacement_metrics(scene, rollouts, steps))
    if "stationary_fraction" in futures:
        out["stationary_fraction"] = futures["stationary_fraction"]
    return out


def baseline_futures(name: str, record, num_samples: int, seed: int = 0) -> dict:
    """Futures of a reference predictor (``BASELINES`` key)."""
    fn = baselines_mod.BASELINES[BASELINES[name]]
    if name == "noise":
        return fn(record, num_samples, seed=seed)
    return fn(record, num_samples)


def summarize(rows: Iterable[Mapping[str, Any]]) -> dict[str, dict[str, dict[str, float]]]:
    """predictor -> field -> {mean, std, n} over scenes (population std; NaNs skipped)."""
    by: dict[str, dict[str, list[float]]] = {}
    for r in rows:
        d = by.setdefault(r["predictor"], {})
        for k, v in r.items():
            if (
                k in ("predictor", "scenario_id")
                or isinstance(v, bool)
                or not isinstance(v, (int, float))
            ):
                continue
            d.setdefault(k, []).append(float(v))
    out: dict[str, dict[str, dict[str, float]]] = {}
    for pred, fields in by.items():
        out[pred] = {}
        for k, vals in fields.items():
            a = np.asarray(vals, np.float64)
            a = a[np.isfinite(a)]
            out[pred][k] = {
                "mean": float(a.mean()) if a.size else math.nan,
                "std": float(a.std()) if a.size else math.nan,
                "n": int(a.size),
            }
    return out


# --------------------------------------------------------------------------------------------
# Scene selection and the driver
# --------------------------------------------------------------------------------------------


def progress_bar(it, total, enabled: bool, desc: str):
    if not enabled:
        return it
    from tqdm import tqdm

    return tqdm(it, total=total, desc=desc, unit="scene", file=sys.stderr)


def select_scenes(
    shards, ecfg: EvalConfig, progress: bool = False, verify: bool = True
) -> tuple[list[str], int, dict[str, dict]]:
    """(scenario ids, number of listed ids missing, cached constant-velocity rows) of
    ``ecfg.subset``. C500 scores constant velocity with ``ecfg.num_samples`` copies first (the
    cached rows equal the main pass's exactly)."""
    avail = data.ShardDataset(shards, verify=verify).scenario_ids
    cv_cache: dict[str, dict] = {}
    if ecfg.subset.upper() == "C500":
        ds = data.ShardDataset(shards, verify=verify)
        scores = {}
        for rec in progress_bar(ds.records(), ds.num_scenes, progress, "C500: constant velocity"):
            res = score_futures(
                rec, baseline_futures("cv", rec, ecfg.num_samples), ecfg.wosac_config
            )
            cv_cache[rec["scenario_id"]] = res
            scores[rec["scenario_id"]] = res["realism_meta_metric"]
        return subsets_mod.c500(scores, 500), 0, cv_cache
    try:
        ids, missing = subsets_mod.resolve(ecfg.subset, avail, ecfg.seed)
    except (FileNotFoundError, ValueError) as e:
        raise EvalError(f"subset {ecfg.subset}: {e}") from e
    return ids, missing, cv_cache


def open_scenes(
    shards,
    ecfg: EvalConfig,
    model_cfg: ModelConfig | None = None,
    progress: bool = False,
    verify: bool = True,
) -> tuple[data.ShardDataset, int, dict[str, dict]]:
    """The selected scenes of a shard directory, checked against the model when there is one
    (and the shard files against their manifest checksums unless ``verify`` is False)."""
    ids, missing, cv_cache = select_scenes(shards, ecfg, progress, verify)
    ds = data.ShardDataset(shards, subset=ids, missing_ok=True, verify=verify)
    if model_cfg is not None:
        check_shards_for_model(ds, model_cfg)
    return ds, missing, cv_cache


JOURNAL = "per_scenario.partial.jsonl"  # rows of an unfinished run, one line per scene
FINISHED = ("per_scenario.jsonl", "summary.json", "report.md")  # what a finished run leaves


def params_digest(params) -> str:
    """sha256 of the parameter arrays (their bytes in tree order): the weights' identity."""
    import hashlib

    h = hashlib.sha256()
    for leaf in jax.tree.leaves(params):
        h.update(np.ascontiguousarray(np.asarray(leaf)).tobytes())
    return h.hexdigest()


def run_identity(shards, model: LoadedModel | None, ecfg: EvalConfig, guidance=None) -> dict:
    """What makes two evaluation runs the same run: the shards (their manifest's sha256 covers
    every shard's), the weights and their config, the evaluation settings and the guidance."""
    man = pathlib.Path(shards) / data.MANIFEST_NAME
    return outputs.json_clean(
        {
            "shards": str(pathlib.Path(shards).resolve()),
            "manifest_sha256": data.sha256_file(man) if man.is_file() else None,
            "model": None
            if model is None
            else {
                "params_sha256": params_digest(model.params),
                "config": model.config.to_dict(),
            },
            "eval": json.loads(json.dumps(dataclasses.asdict(ecfg))),
            "guidance": None if guidance is None else guidance_summary(guidance),
        }
    )


def guidance_summary(spec) -> dict:
    """A ``guidance.GuidanceSpec`` as JSON-ready settings (reports, journal identity)."""
    fix_from = spec.fix_from if isinstance(spec.fix_from, str) else "file"
    return {
        **spec.config.to_dict(),
        "weights": {k: float(v) for k, v in spec.weights.items()},
        "goals": [dataclasses.asdict(g) for g in spec.goals],
        "fix": list(spec.fix),
        "fix_from": fix_from,
    }


class Journal:
    """The rows of an evaluation as it goes, so an interrupted run resumes where it stopped.

    ``out/per_scenario.partial.jsonl``: a header line with ``run_identity``, then one line per
    finished scene (its rows, every predictor). A rerun with the same identity keeps the scenes
    already scored (a batch is redone unless all its scenes are in, so every sampled batch keeps
    its key and the results equal an uninterrupted run's); a rerun of another run discards the
    journal and says so. Starting a journal removes the finished outputs of an earlier run in the
    folder (they would otherwise sit beside this run's partial results looking current). The
    journal is deleted once the finished outputs are written.
    """

    def __init__(self, folder: pathlib.Path, identity: dict, log: Callable[[str], None]):
        self.path = folder / JOURNAL
        self.done: dict[str, list[dict]] = {}
        header = {"journal": identity}
        if self.path.is_file():
            lines = self.path.read_text().splitlines()
            try:
                same = bool(lines) and json.loads(lines[0]) == json.loads(json.dumps(header))
            except json.JSONDecodeError:
                same = False
            if same:
                for line in lines[1:]:
                    try:
                        entry = json.loads(line)
                    except json.JSONDecodeError:  # the line a kill cut short: redone
                        break
                    self.done[entry["scenario_id"]] = entry["rows"]
                log(f"eval: resuming {self.path}: {len(self.done)} scenes already scored")
            else:
                log(
                    f"eval: {self.path} belongs to another run (other shards, weights or "
                    "settings): starting over"
                )
        if not self.done:
            for name in FINISHED:
                (folder / name).unlink(missing_ok=True)
            self.path.write_text(json.dumps(header) + "\n")
        self._f = self.path.open("a")

    def rows_of(self, scenario_ids: Sequence[str]) -> list[dict] | None:
        """The stored rows of these scenes, in order, if every one of them is in."""
        if not all(sid in self.done for sid in scenario_ids):
            return None
        return [r for sid in scenario_ids for r in self.done[sid]]

    def add(self, scenario_id: str, rows: list[dict]) -> None:
        self._f.write(json.dumps({"scenario_id": scenario_id, "rows": rows}) + "\n")
        self._f.flush()

    def close(self, finished: bool) -> None:
        self._f.close()
        if finished:
            self.path.unlink(missing_ok=True)


def evaluate(
    shards,
    model: LoadedModel | None,
    ecfg: EvalConfig,
    *,
    out: str | pathlib.Path | None = None,
    progress: bool = True,
    plot: Callable[[Mapping, Mapping, pathlib.Path], None] | None = None,
    checkpoint_name: str | None = None,
    verify: bool = True,
    guidance=None,
) -> dict:
    """Samples, post-processes and scores every selected scene; the baselines beside the model.

    Args:
      shards: shard directory (A2 or homogenized WOMD).
      model: the model, or None for baselines only.
      ecfg: samples, steps, post-processing, WOSAC config, subset, baselines, batch size, seed,
        plots.
      out: output folder (``per_scenario.jsonl`` and ``summary.json``, each written whole under a
        temporary name and renamed; the folder is checked for writing first; None: nothing). An
        interrupted run resumes from its ``Journal`` when rerun with the same settings.
      progress: tqdm bar on stderr.
      plot: ``plot(record, predictions, folder)`` for the first ``ecfg.plots`` scenes.
      checkpoint_name: how the report names the model (default its ``source``).
      verify: check the shard files against their manifest checksums.
      guidance: a ``guidance.GuidanceSpec``: the guided sampler (same S, K, seed, buckets) is
        scored beside the unguided one as predictor ``MODEL_GUIDED`` (needs a model).

    Returns:
      dict with the run settings, num_scenes, predictors -> field -> {mean, std, n}, rows.
    """
    t_start = time.perf_counter()
    out_dir = outputs.check_writable(out) if out is not None else None  # before any work
    if model is None and not ecfg.baselines:
        raise EvalError("nothing to evaluate: no model and no baselines")
    ds, missing, cv_cache = open_scenes(
        shards, ecfg, model.config.model if model else None, progress, verify=verify
    )
    batch_size = max(1, min(ecfg.batch_size, ds.num_scenes))  # larger: only repeated scenes
    msampler = gsampler = None
    if model is not None:
        msampler = ModelSampler.for_eval(model, ecfg, batch_size, ds)
    if guidance is not None:
        if model is None:
            raise EvalError("guidance needs a model (--checkpoint)")
        gsampler = ModelSampler.for_eval(model, ecfg, batch_size, ds, guidance=guidance)
    journal = None
    if out_dir is not None:
        journal = Journal(
            out_dir,
            run_identity(shards, model, ecfg, guidance),
            lambda m: print(m, file=sys.stderr),
        )
    rows: list[dict] = []
    n_plotted = 0
    bar = progress_bar(None, ds.num_scenes, progress, "eval") if progress else None
    finished = False
    try:
        for index, recs in enumerate(chunks(ds.records(), batch_size)):
            stored = journal.rows_of([r["scenario_id"] for r in recs]) if journal else None
            if stored is not None:  # scored before the interruption (plots drawn then too)
                rows += stored
                n_plotted = min(ecfg.plots, n_plotted + len(recs))
                if bar is not None:
                    bar.update(len(recs))
                continue
            model_futs = msampler(recs, index)[1] if msampler is not None else [None] * len(recs)
            guided_futs = gsampler(recs, index)[1] if gsampler is not None else [None] * len(recs)
            for rec, mfut, gfut in zip(recs, model_futs, guided_futs):
                sid = rec["scenario_id"]
                prepared = prepare_scene(rec)
                preds: dict[str, dict] = {} if mfut is None else {MODEL: mfut}
                if gfut is not None:
                    preds[MODEL_GUIDED] = gfut
                for b in ecfg.baselines:
                    preds[BASELINES[b]] = baseline_futures(b, rec, ecfg.num_samples, ecfg.seed)
                scene_rows = []
                for name, fut in preds.items():
                    if name == BASELINES["cv"] and sid in cv_cache:
                        res = dict(cv_cache[sid])  # deterministic: identical samples
                    else:
                        res = score_futures(rec, fut, ecfg.wosac_config, prepared)
                    scene_rows.append({"scenario_id": sid, "predictor": name, **res})
                if plot is not None and out_dir is not None and n_plotted < ecfg.plots:
                    plot(rec, preds, out_dir / "plots")
                    n_plotted += 1
                rows += scene_rows
                if journal is not None:
                    journal.add(sid, scene_rows)
                if bar is not None:
                    bar.update(1)
        finished = True
    finally:
        if bar is not None:
            bar.close()
        if journal is not None and not finished:
            journal.close(False)
    summary = {
        "run": {
            "shards": str(shards),
            "checkpoint": (checkpoint_name or model.source) if model is not None else "none",
            "subset": ecfg.subset,
            "subset_missing": int(missing),
            "samples": ecfg.num_samples,
            "ddim_steps": ecfg.ddim_steps,
            "config": ecfg.wosac_config,
            "postprocess": ecfg.postprocess,
            "baselines": list(ecfg.baselines),
            "seed": ecfg.seed,
            "batch_size": batch_size,
            "guidance": None if guidance is None else guidance_summary(guidance),
            "wall_seconds": time.perf_counter() - t_start,
        },
        "num_scenes": len({r["scenario_id"] for r in rows}),
        "predictors": summarize(rows),
    }
    if out_dir is not None:  # written whole at the end; until then only the journal exists
        outputs.write_jsonl(out_dir / "per_scenario.jsonl", rows)
        outputs.write_json(out_dir / "summary.json", summary)
        journal.close(True)
    summary["rows"] = rows
    return summary


# --------------------------------------------------------------------------------------------
# Timed passes over a fixed scene set (sweeps and ablations)
# --------------------------------------------------------------------------------------------


class SceneSet:
    """Selected scenes, their metric scenes and host batches (padded as ``ModelSampler`` pads),
    built once and shared by every K of a sweep."""

    def __init__(self, shards, ecfg: EvalConfig, model_cfg: ModelConfig, verify: bool = True):
        ds, self.missing, _ = open_scenes(shards, ecfg, model_cfg, verify=verify)
        self.records = list(ds.records())
        if not self.records:
            raise EvalError(f"{shards}: no scenes selected (subset {ecfg.subset!r})")
        self.batch_size = max(1, min(ecfg.batch_size, len(self.records)))
        self.prepared = [prepare_scene(r) for r in self.records]
        self.chunks = list(chunks(self.records, self.batch_size))


def timed_pass(
    model: LoadedModel, scenes: SceneSet, ecfg: EvalConfig, msampler: ModelSampler | None = None
) -> dict:
    """Compile once, time the sampling, then post-process and score every scene (the model only).

    The sampler is compiled ahead of time (reported apart), one untimed warm-up call runs, and the
    timed loop calls only that executable over device-resident batches, blocking on each result;
    compiles inside the timed region are counted (0: the timing excludes compilation).

    Returns:
      dict: ddim_steps, compile_s, warmup_s, sample_s_total, sample_s_per_scene,
      sample_s_per_batch (each timed call) with batch_num_scenes (the real scenes in it),
      compiles_during_timing, machine (``timing.MachineShare`` of the timed calls), num_scenes,
      predictors (``summarize`` of the rows), rows.

    ``msampler``: a sampler built for ``ecfg`` and ``scenes`` to reuse (e.g. a guided one across a
    weight sweep): shapes it has compiled already are not compiled again (compile_s counts only
    new ones).
    """
    if msampler is None:
        msampler = ModelSampler.for_eval(model, ecfg, scenes.batch_size, scenes.records)
    host = [msampler.host_batch(c) for c in scenes.chunks]
    first = {}  # one batch per distinct shape (a bucket): compiled and warmed up before timing
    for i, b in enumerate(host):
        first.setdefault(ModelSampler._shape(b), i)
    compile_s = sum(
        msampler.compile(host[i]) for s, i in first.items() if s not in msampler.compiled
    )
    dev = [jax.device_put(b) for b in host]
    t0 = time.perf_counter()
    for i in first.values():  # warm-up (allocations, first run)
        jax.block_until_ready(msampler.sample(dev[i], i))
    warmup_s = time.perf_counter() - t0
    # Keys derived before the timed region (an eager fold_in compiles on first use).
    keys = jax.block_until_ready([msampler.batch_key(i) for i in range(len(dev))])
    outs, per_batch = [], []
    share = timing.MachineShare()
    with timing.count_backend_compiles() as compiles:
        for b, kb in zip(dev, keys):
            t0 = time.perf_counter()
            outs.append(jax.block_until_ready(msampler.run(b, kb)))
            per_batch.append(time.perf_counter() - t0)
        n_compiles = compiles[0]
    machine = share.summary()
    total = float(sum(per_batch))
    rows, j = [], 0
    for recs, out in zip(scenes.chunks, outs):
        host_out = _pad_agents(jax.device_get(out), len(recs[0]["agent_valid"]))
        for rec, fut in zip(recs, msampler.futures(recs, host_out)):
            res = score_futures(rec, fut, ecfg.wosac_config, scenes.prepared[j])
            rows.append({"scenario_id": rec["scenario_id"], "predictor": MODEL, **res})
            j += 1
    n = len(scenes.records)
    return {
        "ddim_steps": ecfg.ddim_steps,
        "compile_s": compile_s,
        "warmup_s": warmup_s,
        "sample_s_total": total,
        "sample_s_per_scene": total / n,
        "sample_s_per_batch": per_batch,
        "batch_num_scenes": [len(c) for c in scenes.chunks],
        "compiles_during_timing": n_compiles,
        "machine": machine,  # the timed region's share of the machine (timing.MachineShare)
        "num_scenes": n,
        "predictors": summarize(rows),
        "rows": rows,
    }


# --------------------------------------------------------------------------------------------
# Report
# --------------------------------------------------------------------------------------------

# Columns of the report table: (field, header, digits).
TABLE = (
    ("realism_meta_metric", "Realism meta", 3),
    ("kinematic_metrics", "Kinematic", 3),
    ("interactive_metrics", "Interactive", 3),
    ("map_based_metrics", "Map", 3),
    ("min_average_displacement_error", "minADE (WOSAC, m)", 3),
    ("min_ade", "minADE (m)", 3),
    ("min_fde", "minFDE (m)", 3),
    ("coverage", "Coverage (m)", 3),
    ("simulated_collision_rate", "Collision rate", 3),
    ("simulated_offroad_rate", "Off-road rate", 3),
    ("vehicle_offroad_rate", "Vehicle off-road rate", 3),
)


def markdown(summary: Mapping[str, Any], title: str = "Evaluation") -> str:
    """The paper's results-table layout: one row per predictor, mean ± std over scenes."""
    preds = summary["predictors"]
    order = [p for p in (MODEL, MODEL_GUIDED, *BASELINES.values()) if p in preds]
    lines = [f"# {title}", ""]
    info = summary["run"]
    model = (
        f"{info['ddim_steps']} DDIM steps, post-processing "
        f"{'on' if info['postprocess'] else 'off'}, checkpoint `{info['checkpoint']}`"
        if info["checkpoint"] != "none"
        else "baselines only"
    )
    lines.append(
        f"Shards `{info['shards']}`, subset `{info['subset']}` ({summary['num_scenes']} "
        f"scenes), WOSAC config {info['config']}, {info['samples']} samples, {model}."
    )
    if info.get("subset_missing"):
        lines.append(f"{info['subset_missing']} ids of the subset list are not in the shards.")
    if info.get("guidance"):
        g = info["guidance"]
        weights = ", ".join(f"{k}={v:g}" for k, v in g["weights"].items()) or "none"
        extra = (f", goals {g['goals']}" if g["goals"] else "") + (
            f", fixed agents {g['fix']} from {g['fix_from']}" if g["fix"] else ""
        )
        lines.append(
            f"{MODEL_GUIDED}: the same sampler with guidance ({weights}; mode {g['mode']}, "
            f"last steps {g['last_steps'] or 'all'}, {g['inner_steps']} inner step(s), clip "
            f"{g['max_step']} m{extra})."
        )
    lines += [
        "",
        "| Method | " + " | ".join(h for _, h, _ in TABLE) + " |",
        "|---" * (len(TABLE) + 1) + "|",
    ]
    for p in order:
        cells = []
        for field, _, dig in TABLE:
            s = preds[p].get(field)
            cells.append(
                "–"
                if s is None or not np.isfinite(s["mean"])
                else f"{s['mean']:.{dig}f} ± {s['std']:.{dig}f}"
            )
        lines.append(f"| {p} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "minADE (WOSAC): scene-level min over samples of the mean ADE over evaluated "
        "agents, history steps in the denominator (reference-notes §9.5). minADE / minFDE: future "
        "steps only, per-agent min over samples. Coverage: mean pairwise distance of the "
        "samples' final positions (reference-notes §9.6).",
        "",
        "Baselines are references, not bounds: constant_velocity keeps each agent's current "
        "velocity; logged_replay scores the log as if it were a simulation (where the log has "
        "gaps, evaluated agents hold their last pose and context agents leave the scene, so the "
        "gaps create no contacts); logged_with_noise adds 0.5 m Gaussian noise to it. A model can "
        "score above logged replay.",
        "",
    ]
    return "\n".join(lines)
