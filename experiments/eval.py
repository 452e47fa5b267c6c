"""Evaluation: shards -> samples -> post-processing -> WOSAC realism + displacement report.

    python -m experiments.eval --checkpoint DIR|none --shards DIR [--subset all|R20P|C500|FILE]
        [--samples 32] [--ddim-steps 10] [--config 2024|2025] [--no-postprocess]
        [--baselines cv,replay,noise] [--batch-size 8] [--seed 0] [--plots 2] [--out DIR]

Pipeline per scene (REFERENCE §9): the model's S samples come from ONE jitted sampler
(``epd_jax.sampler.make_sample_fn``) over a batch of scenes, go through ``epd_jax.postprocess``
(unless ``--no-postprocess``) and are scored with the WOSAC metric (``epd_jax.metrics``) on the
scene's metric scene (``epd_jax.metric_scene``), rollouts matched by object id. The baselines
(``epd_jax.baselines``: constant velocity, logged replay, logged replay + 0.5 m noise) go through
the same scoring path and are always reported beside the model; ``--checkpoint none`` runs only
them. Homogenized WOMD shards are accepted: their metric layout is 49 / 41 / 91, so the first 41
of the model's 60 predicted steps are scored (the paper's 4.1 s protocol).

Subsets: ``all``; ``R20P`` (seeded 20 %); ``C500``: the 500 (or fewer) scenes of the selection
where constant velocity has the lowest realism meta metric (computed here first); or a file of
scenario ids (e.g. ``shared/data/subsets/500C_A2.txt``; ids absent from the shards are counted
and reported, not an error).

Outputs in ``--out``: ``per_scenario.jsonl`` (one line per scene and predictor: every WOSAC field,
``min_ade`` / ``min_fde`` (conventional, future steps, per-agent min over samples, mean over
evaluated agents) and ``coverage`` (REFERENCE §9.6)), ``summary.json`` (mean, std, n per field and
predictor) and ``report.md`` (the paper's results-table layout, mean ± std over scenes), plus PNG
figures of the first ``--plots`` scenes (``epd_jax.plots``).

Model checkpoints: a ``checkpoint.save_params`` folder (``params/`` + ``meta/``; e.g. written by
``experiments.import_torch``) whose metadata holds ``model_config`` (a ``ModelConfig`` dict).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import pathlib
import sys
import time
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from epd_jax import baselines as baselines_mod
from epd_jax import metric_scene as ms
from epd_jax import subsets as subsets_mod
from epd_jax.data import ShardDataset
from epd_jax.metrics import displacement, score_scenario

BASELINES = {"cv": "constant_velocity", "replay": "logged_replay", "noise": "logged_with_noise"}
MODEL = "model"
# Columns of the report table: (field, header, digits).
TABLE = (
    ("realism_meta_metric", "Realism meta", 3), ("kinematic_metrics", "Kinematic", 3),
    ("interactive_metrics", "Interactive", 3), ("map_based_metrics", "Map", 3),
    ("min_average_displacement_error", "minADE (WOSAC, m)", 3), ("min_ade", "minADE (m)", 3),
    ("min_fde", "minFDE (m)", 3), ("coverage", "Coverage (m)", 3),
)


class EvalError(RuntimeError):
    """Bad evaluation input (checkpoint, subset, options); the message names it."""


# --------------------------------------------------------------------------------------------
# Model
# --------------------------------------------------------------------------------------------

@dataclasses.dataclass
class LoadedModel:
    graphdef: Any
    params: Any  # (params, rest)
    config: Any  # epd_jax.config.Config
    path: str


def resolve_weights(path: pathlib.Path) -> pathlib.Path:
    """A weights checkpoint, or a training workdir: then its newest ``export/step_<N>``."""
    exports = sorted((path / "export").glob("step_*")) if (path / "export").is_dir() else []
    if not (path / "params").is_dir() and exports:
        return exports[-1]
    return path


def load_model(path: str | pathlib.Path) -> LoadedModel:
    """Restores a ``save_params`` checkpoint; the model config comes from its metadata."""
    import jax
    from flax import nnx

    from epd_jax import checkpoint, train
    from epd_jax.config import Config, ModelConfig
    from epd_jax.model import EPDiffuser

    path = resolve_weights(pathlib.Path(path))
    if not (path / "params").is_dir():
        raise EvalError(f"{path}: not a params checkpoint (expected {path / 'params'}; write one "
                        f"with epd_jax.checkpoint.save_params or experiments.import_torch, or pass a "
                        f"training workdir that has export/step_<N>)")
    meta = checkpoint.read_params_meta(path)
    mc = meta.get("model_config")
    if mc is None and isinstance(meta.get("config"), Mapping):
        mc = meta["config"].get("model")
    if not isinstance(mc, Mapping):
        raise EvalError(f"{path}: checkpoint metadata has no model_config, so the network size "
                        f"is unknown (metadata keys: {sorted(meta)})")
    fields = {f.name for f in dataclasses.fields(ModelConfig)}
    unknown = sorted(set(mc) - fields)
    if unknown:
        raise EvalError(f"{path}: model_config has unknown fields {unknown}")
    mcfg = ModelConfig(**dict(mc))
    cfg = Config(model=mcfg)
    # The structure comes from an abstract model (eager construction of the full network costs
    # seconds of op dispatch); the values come from the checkpoint.
    graphdef, params, rest = train.split_model(
        nnx.eval_shape(lambda: EPDiffuser(mcfg, nnx.Rngs(0))))
    if jax.tree.leaves(rest):  # non-parameter state (none in EPDiffuser today) needs real values
        graphdef, _, rest = train.split_model(EPDiffuser(mcfg, nnx.Rngs(0)))
    params = checkpoint.restore_params(path, params)
    return LoadedModel(graphdef, (params, rest), cfg, str(path))


class ModelSampler:
    """One jitted sampler for fixed (batch size, S, K); post-processing per scene on the host."""

    def __init__(self, model: LoadedModel, num_samples: int, ddim_steps: int, batch_size: int,
                 postprocess: bool, seed: int):
        import jax

        from epd_jax import sampler
        from epd_jax.postprocess import PostprocessConfig

        self.model = model
        self.batch_size = batch_size
        self.fn = sampler.make_sample_fn(model.graphdef, model.config, num_samples, ddim_steps)
        # Seq-Diffuser samples have no control points: finite-difference headings (REFERENCE §9.2).
        self.sequence = model.config.model.representation == "sequence"
        self.pp = PostprocessConfig(enabled=postprocess, heading_source=(
            "finite_difference" if self.sequence else "derivative"))
        self.key = jax.random.key(seed)
        self.calls = 0

    def __call__(self, records: Sequence[Mapping[str, Any]]) -> list[dict[str, np.ndarray]]:
        """Global futures (S, A, 60, 2) / (S, A, 60) of each record (batch padded by repetition)."""
        import jax

        from epd_jax import features, geometry, train
        from epd_jax.postprocess import postprocess

        recs = list(records) + [records[-1]] * (self.batch_size - len(records))
        batch = train.batch_from_records(recs, monitor=False,
                                         representation=self.model.config.model.representation)
        key = jax.random.fold_in(self.key, self.calls)
        self.calls += 1
        out = jax.device_get(self.fn(self.model.params, batch, key))
        results = []
        for b, rec in enumerate(records):
            tb = features.target_builder(rec)
            ctrl = None if self.sequence else out["cps"][b]
            fut = postprocess(out["traj_agent"][b], ctrl, tb["agent_origin"],
                              tb["agent_theta"], np.zeros(2, np.float32), np.float32(0.0), self.pp)
            # The scene -> global step in float64 (city coordinates reach ~1e4 m); headings
            # include global_theta.
            scene_xy = np.asarray(fut.scene_xy, np.float64)
            theta = float(rec["global_theta"])
            gxy = geometry.from_frame(scene_xy, np.asarray(rec["global_origin"], np.float64),
                                      theta)
            gh = geometry.wrap_angle(np.asarray(fut.global_heading, np.float64) + theta)
            results.append({"global_xy": gxy, "global_heading": gh,
                            "stationary_fraction": float(np.mean(np.asarray(fut.stationary)))})
        return results


# --------------------------------------------------------------------------------------------
# Scoring
# --------------------------------------------------------------------------------------------

def prepare_scene(record: Mapping[str, Any]):
    """(padded MetricScene, StepConfig, max_eval) of a record; padding keeps recompiles rare."""
    scene = ms.metric_scene_from_record(record)
    scene = ms.pad_scene(scene, n_agents=ms.bucket(len(record["agent_ids"])))
    n_eval = int(np.sum(scene.eval_mask))
    return scene, ms.steps_for_record(record), max(16, ms.bucket(n_eval))


def displacement_metrics(scene, rollouts, steps) -> dict[str, float]:
    """Conventional minADE / minFDE over the future steps (per evaluated agent with a valid
    future, min over samples, then the mean over agents) and coverage (REFERENCE §9.6)."""
    c = steps.current_index
    idx = np.flatnonzero(np.asarray(scene.eval_mask))
    pred = np.asarray(rollouts)[:, idx, :, :2]
    log = np.asarray(scene.xyzh)[idx, c + 1:, :2]
    valid = np.asarray(scene.valid)[idx, c + 1:]
    ade, fde, ok = (np.asarray(v) for v in displacement.min_ade_fde(pred, log, valid))
    cov = float(displacement.coverage(pred, np.ones(len(idx), bool)))
    out = {"min_ade": float(ade[ok].mean()) if ok.any() else math.nan,
           "min_fde": float(fde[ok].mean()) if ok.any() else math.nan,
           "coverage": cov, "num_evaluated": int(len(idx))}
    return out


def score_futures(record, futures: Mapping[str, np.ndarray], config: str, prepared=None) -> dict:
    """All report fields of one scene and predictor (WOSAC fields + displacement metrics)."""
    scene, steps, max_eval = prepared or prepare_scene(record)
    rollouts = ms.rollouts_from_futures(record, futures["global_xy"], futures["global_heading"],
                                        scene=scene)
    out = score_scenario(scene, rollouts, config, steps, max_eval)
    out.update(displacement_metrics(scene, rollouts, steps))
    return out


def baseline_futures(name: str, record, num_samples: int, seed: int = 0) -> dict:
    fn = baselines_mod.BASELINES[BASELINES[name]]
    if name == "noise":
        return fn(record, num_samples, seed=seed)
    return fn(record, num_samples)


# --------------------------------------------------------------------------------------------
# Reports
# --------------------------------------------------------------------------------------------

def summarize(rows: Iterable[Mapping[str, Any]]) -> dict[str, dict[str, dict[str, float]]]:
    """predictor -> field -> {mean, std, n} over scenes (population std; NaNs skipped)."""
    by: dict[str, dict[str, list[float]]] = {}
    for r in rows:
        d = by.setdefault(r["predictor"], {})
        for k, v in r.items():
            if k in ("predictor", "scenario_id") or not isinstance(v, (int, float)):
                continue
            d.setdefault(k, []).append(float(v))
    out = {}
    for pred, fields in by.items():
        out[pred] = {}
        for k, vals in fields.items():
            a = np.asarray(vals, np.float64)
            a = a[np.isfinite(a)]
            out[pred][k] = {"mean": float(a.mean()) if a.size else math.nan,
                            "std": float(a.std()) if a.size else math.nan, "n": int(a.size)}
    return out


def markdown(summary: Mapping[str, Any], title: str = "Evaluation") -> str:
    """The paper's results-table layout: one row per predictor, mean ± std over scenes."""
    preds = summary["predictors"]
    order = [p for p in (MODEL, *BASELINES.values()) if p in preds]
    lines = [f"# {title}", ""]
    info = summary["run"]
    model = (f"{info['ddim_steps']} DDIM steps, post-processing "
             f"{'on' if info['postprocess'] else 'off'}, checkpoint `{info['checkpoint']}`"
             if info["checkpoint"] != "none" else "baselines only")
    lines.append(f"Shards `{info['shards']}`, subset `{info['subset']}` ({summary['num_scenes']} "
                 f"scenes), WOSAC config {info['config']}, {info['samples']} samples, {model}.")
    if info.get("subset_missing"):
        lines.append(f"{info['subset_missing']} ids of the subset list are not in the shards.")
    lines += ["", "| Method | " + " | ".join(h for _, h, _ in TABLE) + " |",
              "|---" * (len(TABLE) + 1) + "|"]
    for p in order:
        cells = []
        for field, _, dig in TABLE:
            s = preds[p].get(field)
            cells.append("–" if s is None or not np.isfinite(s["mean"])
                         else f"{s['mean']:.{dig}f} ± {s['std']:.{dig}f}")
        lines.append(f"| {p} | " + " | ".join(cells) + " |")
    lines += ["", "minADE (WOSAC): scene-level min over samples of the mean ADE over evaluated "
              "agents, history steps in the denominator (REFERENCE §9.5). minADE / minFDE: future "
              "steps only, per-agent min over samples. Coverage: mean pairwise distance of the "
              "samples' final positions (REFERENCE §9.6).", ""]
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------
# Driver
# --------------------------------------------------------------------------------------------

def _select(ds_path, subset: str, config: str, samples: int, seed: int, progress: bool,
            cv_cache: dict):
    """(scenario ids, number of listed ids missing) for the subset spec. C500 scores constant
    velocity with ``samples`` copies (so the cached rows equal the main pass's exactly)."""
    avail = ShardDataset(ds_path).scenario_ids
    if subset.upper() == "C500":
        ds = ShardDataset(ds_path)
        scores = {}
        for rec in _progress(ds.records(), ds.num_scenes, progress, "C500: constant velocity"):
            out = score_futures(rec, baseline_futures("cv", rec, samples), config)
            cv_cache[rec["scenario_id"]] = out
            scores[rec["scenario_id"]] = out["realism_meta_metric"]
        return subsets_mod.c500(scores, 500), 0
    try:
        return subsets_mod.resolve(subset, avail, seed)
    except (FileNotFoundError, ValueError) as e:
        raise EvalError(f"--subset {subset}: {e}") from e


def _progress(it, total, enabled: bool, desc: str):
    if not enabled:
        return it
    from tqdm import tqdm
    return tqdm(it, total=total, desc=desc, unit="scene", file=sys.stderr)


def evaluate(shards: str | pathlib.Path, checkpoint: str | pathlib.Path | None = None, *,
             subset: str = "all", samples: int = 32, ddim_steps: int = 10, config: str = "2024",
             postprocess: bool = True, baselines: Sequence[str] = ("cv", "replay", "noise"),
             out: str | pathlib.Path | None = None, batch_size: int = 8, seed: int = 0,
             plots: int = 2, progress: bool = True) -> dict:
    """Runs the evaluation (module docstring) and returns the summary dict.

    Args:
      shards: shard directory (A2 or homogenized WOMD).
      checkpoint: params checkpoint, or None / "none" for baselines only.
      subset: "all", "R20P", "C500" or an id-list file.
      samples: S per scene (WOSAC needs 32; fewer only for smoke runs).
      ddim_steps: K.
      config: WOSAC config "2024" (paper) or "2025".
      postprocess: apply REFERENCE §9.2 post-processing to the model's samples.
      baselines: subset of ("cv", "replay", "noise").
      out: output folder (None: nothing written).
      batch_size: scenes per sampler call.
      seed: sampler / noise-baseline / R20P seed.
      plots: number of scenes (the first ones) to draw.
      progress: tqdm progress bar on stderr.

    Returns:
      dict with run options, num_scenes, predictors -> field -> {mean, std, n}, rows (per scene).
    """
    t_start = time.perf_counter()
    unknown = sorted(set(baselines) - set(BASELINES))
    if unknown:
        raise EvalError(f"--baselines: unknown {unknown}; choose from {sorted(BASELINES)}")
    if config not in ("2024", "2025"):
        raise EvalError(f"--config {config}: expected 2024 or 2025")
    use_model = checkpoint is not None and str(checkpoint).lower() != "none"
    if not use_model and not baselines:
        raise EvalError("nothing to evaluate: --checkpoint none and no --baselines")
    cv_cache: dict[str, dict] = {}
    ids, missing = _select(shards, subset, config, samples, seed, progress, cv_cache)
    ds = ShardDataset(shards, subset=ids, missing_ok=True)
    # A batch larger than the selection would only sample repeated scenes.
    batch_size = max(1, min(batch_size, ds.num_scenes))
    sampler = None
    if use_model:
        sampler = ModelSampler(load_model(checkpoint), samples, ddim_steps, batch_size,
                               postprocess, seed)
    out_dir = pathlib.Path(out) if out is not None else None
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
    rows: list[dict] = []
    jsonl = open(out_dir / "per_scenario.jsonl", "w") if out_dir is not None else None
    n_plotted = 0
    try:
        pending: list[dict] = []
        bar = _progress(None, ds.num_scenes, progress, "eval") if progress else None

        def flush(batch_recs):
            nonlocal n_plotted
            model_out = sampler(batch_recs) if sampler is not None else [None] * len(batch_recs)
            for rec, mfut in zip(batch_recs, model_out):
                sid = rec["scenario_id"]
                prepared = prepare_scene(rec)
                preds: dict[str, dict] = {}
                if mfut is not None:
                    preds[MODEL] = mfut
                for b in baselines:
                    preds[BASELINES[b]] = baseline_futures(b, rec, samples, seed)
                for name, fut in preds.items():
                    if name == BASELINES["cv"] and sid in cv_cache:
                        res = dict(cv_cache[sid])  # deterministic: identical samples
                    else:
                        res = score_futures(rec, fut, config, prepared)
                    if "stationary_fraction" in fut:
                        res["stationary_fraction"] = fut["stationary_fraction"]
                    row = {"scenario_id": sid, "predictor": name, **res}
                    rows.append(row)
                    if jsonl is not None:
                        jsonl.write(json.dumps(row, sort_keys=True) + "\n")
                if out_dir is not None and n_plotted < plots:
                    _plot(rec, preds, out_dir / "plots")
                    n_plotted += 1
                if bar is not None:
                    bar.update(1)

        for rec in ds.records():
            pending.append(rec)
            if len(pending) == batch_size:
                flush(pending)
                pending = []
        if pending:
            flush(pending)
        if bar is not None:
            bar.close()
    finally:
        if jsonl is not None:
            jsonl.close()
    summary = {
        "run": {"shards": str(shards), "checkpoint": str(checkpoint) if use_model else "none",
                "subset": subset, "subset_missing": int(missing), "samples": samples,
                "ddim_steps": ddim_steps, "config": config, "postprocess": postprocess,
                "baselines": list(baselines), "seed": seed, "batch_size": batch_size,
                "wall_seconds": time.perf_counter() - t_start},
        "num_scenes": len({r["scenario_id"] for r in rows}),
        "predictors": summarize(rows),
    }
    if out_dir is not None:
        (out_dir / "summary.json").write_text(json.dumps(summary, indent=2, sort_keys=True))
        (out_dir / "report.md").write_text(markdown(summary))
    summary["rows"] = rows
    return summary


def _plot(rec, preds: Mapping[str, Mapping[str, np.ndarray]], folder: pathlib.Path) -> None:
    from epd_jax import plots

    name = MODEL if MODEL in preds else next(iter(preds))
    fut = preds[name]
    sid = rec["scenario_id"]
    plots.plot_scene(rec, fut["global_xy"], path=folder / f"{sid}_{name}_scene.png",
                     title=f"{sid}: {name}")
    plots.plot_kinematics(rec, fut["global_xy"], fut["global_heading"],
                          int(rec["focal_index"]), path=folder / f"{sid}_{name}_kinematics.png",
                          title=f"{sid}: {name}, focal agent "
                                f"{rec['agent_ids'][int(rec['focal_index'])]}")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m experiments.eval",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", required=True, help="params checkpoint folder, or 'none'")
    ap.add_argument("--shards", required=True, help="shard directory (A2 or homogenized WOMD)")
    ap.add_argument("--subset", default="all", help="all | R20P | C500 | id-list file")
    ap.add_argument("--samples", type=int, default=32)
    ap.add_argument("--ddim-steps", type=int, default=10)
    ap.add_argument("--config", default="2024", choices=("2024", "2025"))
    ap.add_argument("--no-postprocess", action="store_true")
    ap.add_argument("--baselines", default="cv,replay,noise",
                    help="comma list of cv, replay, noise ('' for none)")
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--plots", type=int, default=2, help="scenes to draw")
    ap.add_argument("--out", default="eval_out")
    ap.add_argument("--no-progress", action="store_true")
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    bl = [b.strip() for b in args.baselines.split(",") if b.strip()]
    try:
        summary = evaluate(args.shards, args.checkpoint, subset=args.subset, samples=args.samples,
                           ddim_steps=args.ddim_steps, config=args.config,
                           postprocess=not args.no_postprocess, baselines=bl, out=args.out,
                           batch_size=args.batch_size, seed=args.seed, plots=args.plots,
                           progress=not args.no_progress)
    except (EvalError, ms.MetricSceneError, FileNotFoundError) as e:
        print(f"eval: {e}", file=sys.stderr)
        return 2
    print(markdown(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
