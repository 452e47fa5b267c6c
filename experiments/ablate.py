"""Ablations: train and evaluate a list of variants with the same data, seeds, budget and evaluation.

    python -m experiments.ablate --spec FILE.json [--only NAME[/seed_S],...] [--status] [--quiet]

Spec (JSON)::

    {"out": "ablations/run1",                 # results folder (relative to the spec file)
     "train_shards": "shards/train", "eval_shards": "shards/val",
     "extra_eval": {"sensor": "shards/sensor", "womd": "shards/womd"},  # optional
     "config": "base",                        # experiments/configs name
     "set": {"train.max_steps": 2000, "train.batch_size": 32},   # shared overrides (the budget)
     "seed": 2024,                            # forced on every variant (train.seed) ...
     "seeds": [0, 1, 2],                      # ... or every variant once per seed (not both)
     "eval": {"samples": 32, "ddim_steps": 10, "subset": "all", "batch_size": 8,
              "config": "2024", "postprocess": true},
     "ddim_sweep": [1, 2, 5, 10, 20, 50],     # optional: every run swept over K (main set)
     "_comment": "keys starting with '_' are notes, ignored (in variants too)",
     "variants": [
        {"name": "polynomial"},
        {"name": "sequence", "set": {"model.representation": "sequence"}},
        {"name": "sequence_wide", "set": {"model.representation": "sequence",
                                          "model.seq_embed_hidden": 1600}},
        {"name": "fut_degree_7", "set": {"model.fut_degree": 7},
         "train_shards": "shards_deg7/train", "eval_shards": "shards_deg7/val",
         "extra_eval": {"sensor": "shards_deg7/sensor", "womd": null}},
        {"name": "fut_degree_6", "same_as": "../other/variants/polynomial"}]}

A variant may name its own shards (a degree change needs shards prepared with that degree, the
evaluation sets included; the manifest is checked against the variant's model config and a
mismatch is an error naming the fields) and its own ``extra_eval`` entries (merged over the spec's;
``null`` drops a set for that variant). Everything else (seeds, step budget, batch size,
evaluation scenes, S, K, WOSAC config) is shared; a variant may not set ``train.seed``, ``seed``
or ``seeds``. ``data.*`` overrides must agree with the training shards' manifest (the model trains
at the sizes of its training shards). The evaluation shards may be padded to other sizes than the
training shards (``epd_jax.evaluate.check_shards_for_model``): nothing forces the training sizes
onto them.

A variant with ``"same_as"`` (a variant folder of another spec's results, relative to this spec)
is that variant, run once for both specs: its runs live in that folder (trained, resumed and
evaluated there by whichever spec gets to them first), and a rerun refuses, naming the fields, when
the run there was trained under other settings (``config.json``: model, objective, optimizer, data
sizes, seed) or evaluated on other shards or with other evaluation settings than this spec's.
(Issue #18: the degree ablation's degree 6 is the representation ablation's polynomial model.)

A run is one (variant, seed). Its folder is ``out/variants/<name>/`` with ``"seed"`` and
``out/variants/<name>/seed_<s>/`` with ``"seeds"``: ``config.json``, ``metrics.jsonl`` (train
loss), ``checkpoints/``, ``params/`` (the exported weights with the whole config, usable by
``experiments.eval`` and ``experiments.sweep``), ``eval.json``, ``eval_rows.jsonl``,
``extra/<set>/{eval.json,eval_rows.jsonl}`` and ``result.json`` (the main evaluation's metrics and,
under ``extra``, those of every extra evaluation set). A run with a ``result.json`` is finished and
not retrained; an unfinished one resumes from its latest checkpoint (``loop.train_and_evaluate``
with ``resume``: exact continuation; from scratch when it has none): rerun the same command after an
interruption, in as many sessions as it takes. Runs go seed-major (every variant's seed 0, then
seed 1, ...), so a partial run already compares all variants. A finished run that lacks an extra
evaluation set of the spec (added later, or its shards were not there yet) is evaluated on it from
its ``params/`` without retraining; an extra set whose shards do not exist yet is skipped with a
warning and picked up by a later rerun. ``--status`` lists every run as finished (and which extra
sets it has), in progress (latest checkpoint step) or not started, and runs nothing.

With ``"ddim_sweep"``, every finished run is also evaluated on its main set at each K (the other
evaluation settings as above; ``result.json`` under ``ddim_sweep``, rewritten after each K), while
its weights are there: the comparison gets a table per (variant, K) over the runs and
``ddim_sweep.png`` (realism meta and sampling time against K). Weights are not committed, so add
the key before the runs train (a finished run without ``params/`` is skipped with a line).

``out/comparison.{md,json,png}`` compare the variants: realism meta and its three parts, minADE
(WOSAC and conventional), coverage, parameters, train time (compile excluded and reported apart),
sampling time per scene. With ``"seeds"``: one row per (variant, seed) and one aggregated row per
variant (mean ± sample standard deviation over the seeds of the per-seed scene means, and their
min–max), and per extra set a table of aggregated rows; the plot shows the per-variant means with
the spread as error bars and every seed as a dot. The comparison is rewritten after every run.
"""

from __future__ import annotations

import argparse
import json
import math
import pathlib
import shutil
import sys
from typing import Any, Mapping, Sequence

import numpy as np

from epd_jax import cli

COLUMNS = (
    ("realism_meta_metric", "Realism meta", 4),
    ("kinematic_metrics", "Kinematic", 4),
    ("interactive_metrics", "Interactive", 4),
    ("map_based_metrics", "Map", 4),
    ("min_average_displacement_error", "minADE (WOSAC, m)", 3),
    ("min_ade", "minADE (m)", 3),
    ("coverage", "Coverage (m)", 3),
)
SPEC_KEYS = {
    "out",
    "train_shards",
    "eval_shards",
    "extra_eval",
    "config",
    "set",
    "seed",
    "seeds",
    "eval",
    "ddim_sweep",
    "variants",
}
VARIANT_KEYS = {"name", "set", "train_shards", "eval_shards", "extra_eval", "same_as"}
EVAL_KEYS = {"samples", "ddim_steps", "subset", "batch_size", "config", "postprocess"}


class AblationError(RuntimeError):
    """Bad spec or variant; the message names the spec file and the problem."""


def _notes(keys) -> set:
    """Keys starting with "_" are notes ("_comment"), never settings."""
    return {k for k in keys if isinstance(k, str) and k.startswith("_")}


# --------------------------------------------------------------------------------------------
# Spec
# --------------------------------------------------------------------------------------------


def load_spec(path) -> dict:
    """Reads and validates a spec; relative paths are resolved against the spec's folder.

    The returned dict carries ``_path`` (the spec file) and ``_seeds`` (the seeds of ``"seeds"``,
    or None for a single-seed spec); keys starting with "_" in the file are dropped."""
    path = pathlib.Path(path)
    try:
        spec = json.loads(path.read_text())
    except FileNotFoundError:
        raise AblationError(f"{path}: spec file not found") from None
    except json.JSONDecodeError as e:
        raise AblationError(f"{path}: invalid JSON ({e})") from e
    if not isinstance(spec, dict):
        raise AblationError(f"{path}: a spec is a JSON object")
    spec = {k: v for k, v in spec.items() if k not in _notes(spec)}
    unknown = sorted(set(spec) - SPEC_KEYS)
    if unknown:
        raise AblationError(f"{path}: unknown keys {unknown} (allowed {sorted(SPEC_KEYS)})")
    for key in ("out", "train_shards", "eval_shards", "variants"):
        if key not in spec:
            raise AblationError(f"{path}: missing {key!r}")
    bad_eval = sorted(set(spec.get("eval", {})) - EVAL_KEYS)
    if bad_eval:
        raise AblationError(f"{path}: unknown eval keys {bad_eval} (allowed {sorted(EVAL_KEYS)})")
    ks = spec.get("ddim_sweep")
    if ks is not None and (
        not isinstance(ks, list)
        or not ks
        or any(not isinstance(k, int) or isinstance(k, bool) or k < 1 for k in ks)
        or len(set(ks)) != len(ks)
    ):
        raise AblationError(f"{path}: 'ddim_sweep' must be a list of distinct positive integers")
    seeds = None
    if "seed" in spec and "seeds" in spec:
        raise AblationError(f"{path}: give 'seed' or 'seeds', not both")
    if "seeds" in spec:
        seeds = spec["seeds"]
        if (
            not isinstance(seeds, list)
            or not seeds
            or any(not isinstance(s, int) or isinstance(s, bool) for s in seeds)
        ):
            raise AblationError(f"{path}: 'seeds' must be a non-empty list of integers")
        if len(set(seeds)) != len(seeds):
            raise AblationError(f"{path}: duplicate seeds {seeds}")
    variants = spec["variants"]
    if not isinstance(variants, list) or any(not isinstance(v, dict) for v in variants):
        raise AblationError(f"{path}: 'variants' must be a list of objects")
    variants = [{k: x for k, x in v.items() if k not in _notes(v)} for v in variants]
    names = [v.get("name") for v in variants]
    if not names or any(not isinstance(n, str) or not n or "/" in n for n in names):
        raise AblationError(f"{path}: every variant needs a non-empty 'name' without '/'")
    if len(set(names)) != len(names):
        raise AblationError(f"{path}: duplicate variant names {names}")
    for v in variants:
        if "seed" in v or "seeds" in v:
            raise AblationError(
                f"{path}: variant {v['name']!r} sets its own seed(s); the seeds are shared "
                "(spec 'seed' / 'seeds')"
            )
        extra = sorted(set(v) - VARIANT_KEYS)
        if extra:
            raise AblationError(f"{path}: variant {v['name']!r} has unknown keys {extra}")
        if "train.seed" in v.get("set", {}):
            raise AblationError(
                f"{path}: variant {v['name']!r} sets train.seed; the seed is shared (spec 'seed')"
            )
        if "same_as" in v and not (isinstance(v["same_as"], str) and v["same_as"]):
            raise AblationError(
                f"{path}: variant {v['name']!r}: 'same_as' is a variant folder of another spec's "
                "results (a path)"
            )
    base = path.parent

    def res(p):
        return str((base / p).resolve()) if p is not None else None

    def res_extra(d, where: str, nulls: bool) -> dict:
        if not isinstance(d, dict):
            raise AblationError(f"{path}: {where} 'extra_eval' must map set names to shard folders")
        out = {}
        for k, p in d.items():
            if not isinstance(k, str) or not k or "/" in k:
                raise AblationError(f"{path}: {where} extra_eval name {k!r}: non-empty, no '/'")
            if p is None and nulls:
                out[k] = None
            elif isinstance(p, str) and p:
                out[k] = res(p)
            else:
                raise AblationError(f"{path}: {where} extra_eval {k!r}: a shard folder path")
        return out

    spec = dict(spec)
    spec["out"] = res(spec["out"])
    spec["train_shards"], spec["eval_shards"] = res(spec["train_shards"]), res(spec["eval_shards"])
    spec["extra_eval"] = res_extra(spec.get("extra_eval", {}), "spec", nulls=False)
    spec["variants"] = [
        dict(
            v,
            train_shards=res(v.get("train_shards")),
            eval_shards=res(v.get("eval_shards")),
            extra_eval=res_extra(v.get("extra_eval", {}), f"variant {v['name']!r}", nulls=True),
            **({"same_as": res(v["same_as"])} if "same_as" in v else {}),
        )
        for v in variants
    ]
    own = (pathlib.Path(spec["out"]) / "variants").resolve()
    for v in spec["variants"]:
        if "same_as" in v and pathlib.Path(v["same_as"]).parent == own:
            raise AblationError(
                f"{path}: variant {v['name']!r}: 'same_as' {v['same_as']} is in this spec's own "
                "results; it names another spec's variant folder"
            )
    spec["_path"] = str(path)
    spec["_seeds"] = seeds
    return spec


def extra_sets(spec: Mapping[str, Any], variant: Mapping[str, Any]) -> dict[str, str]:
    """{set name: shard folder} of a variant's extra evaluation sets (spec order, then its own)."""
    sets = dict(spec.get("extra_eval", {}))
    for k, p in variant.get("extra_eval", {}).items():
        if p is None:
            sets.pop(k, None)
        else:
            sets[k] = p
    return sets


def all_extra_names(spec: Mapping[str, Any]) -> list[str]:
    names: list[str] = []
    for v in spec["variants"]:
        names += [k for k in extra_sets(spec, v) if k not in names]
    return names


def run_seeds(spec: Mapping[str, Any]) -> list[int | None]:
    """The seeds every variant runs with: the ``"seeds"`` list, or ``[None]`` for a single-seed
    spec (its ``"seed"``, else the config's ``train.seed``)."""
    return list(spec["_seeds"]) if spec.get("_seeds") else [None]


def run_dir(spec: Mapping[str, Any], name: str, seed: int | None) -> pathlib.Path:
    """A run's folder: ``out/variants/<name>[/seed_<s>]``, or under the variant's ``same_as``."""
    shared = next((v.get("same_as") for v in spec["variants"] if v["name"] == name), None)
    d = pathlib.Path(shared) if shared else pathlib.Path(spec["out"]) / "variants" / name
    return d if seed is None else d / f"seed_{seed}"


def check_shared_run(spec: Mapping[str, Any], variant: Mapping[str, Any], seed: int | None) -> None:
    """For a ``same_as`` variant: refuses (``AblationError`` naming the fields) a run folder whose
    run was trained under other settings than this spec's variant, or whose results were
    evaluated on other shards or with other evaluation settings (its metrics would not compare
    with this spec's other variants, and this spec's evaluations would overwrite the other's).
    Nothing to check for a run that has not started."""
    if not variant.get("same_as"):
        return
    from epd_jax import data, loop
    from epd_jax.schema import SceneSizes

    workdir = run_dir(spec, variant["name"], seed)
    label = run_label(variant["name"], seed)
    where = f"{spec['_path']}: variant {label!r} is the run in {workdir}"
    train_shards = variant.get("train_shards") or spec["train_shards"]
    problems = []
    try:
        saved = loop.read_run_config(workdir)
    except loop.TrainError as e:
        raise AblationError(f"{where}: {e}") from e
    if saved is not None:
        sizes = SceneSizes.from_dict(data.read_manifest(train_shards)["sizes"])
        cfg = variant_config(spec, variant, sizes, seed)
        problems += [
            f"{k} {o!r} (there) vs {n!r} (here)"
            for k, (o, n) in loop.config_changes(saved, cfg).items()
            if k not in loop.RESUMABLE_CHANGES
        ]
    done = workdir / "result.json"
    if done.is_file():
        r = json.loads(done.read_text())
        fields = eval_fields(spec, seed)
        want = {
            "train_shards": train_shards,
            "eval_shards": variant.get("eval_shards") or spec["eval_shards"],
            "samples": fields["num_samples"],
            "ddim_steps": fields["ddim_steps"],
        }
        problems += [
            f"{k} {r.get(k)!r} (there) vs {v!r} (here)" for k, v in want.items() if r.get(k) != v
        ]
        stored = r.get("eval_settings")
        if stored is not None and stored != fields:
            problems.append(f"eval settings {stored} (there) vs {fields} (here)")
        for ename, shards in extra_sets(spec, variant).items():
            have = (r.get("extra") or {}).get(ename)
            if have is not None and have.get("shards") != shards:
                problems.append(
                    f"extra set {ename!r} on {have.get('shards')} (there) vs {shards} (here)"
                )
        sweep = r.get("ddim_sweep")
        settings = _sweep_settings(fields)
        if (
            spec.get("ddim_sweep")
            and sweep
            and (sweep.get("shards") != want["eval_shards"] or sweep.get("settings") != settings)
        ):
            problems.append("its DDIM sweep has other shards or settings")
    if problems:
        raise AblationError(f"{where}, which differs: " + "; ".join(problems))


def run_label(name: str, seed: int | None) -> str:
    return name if seed is None else f"{name}/seed_{seed}"


def variant_config(spec: Mapping[str, Any], variant: Mapping[str, Any], sizes, seed=None):
    """The variant's Config: named config + shared overrides + variant overrides, the seed
    (``seed``, else the spec's ``"seed"``, else the config's), and the data sizes of its training
    shards (``data.*`` overrides must agree with them)."""
    from epd_jax.config import replace
    from experiments.configs.base import get_config

    overrides = {**spec.get("set", {}), **variant.get("set", {})}
    try:
        cfg = get_config(spec.get("config", "base"), **overrides)
    except (TypeError, ValueError, KeyError) as e:  # ConfigError is a ValueError
        raise AblationError(
            f"{spec['_path']}: variant {variant['name']!r}: bad override ({e})"
        ) from e
    bad = [
        f"{k}={v!r} (shards: {getattr(sizes, k[5:], None)!r})"
        for k, v in overrides.items()
        if k.startswith("data.") and getattr(sizes, k[5:], None) != v
    ]
    if bad:
        raise AblationError(
            f"{spec['_path']}: variant {variant['name']!r}: {', '.join(bad)} disagree with the "
            "training shards' manifest (the model trains at its training shards' sizes)"
        )
    if seed is None:
        seed = spec.get("seed", cfg.train.seed)
    return replace(cfg, **{"train.seed": int(seed)}, data=sizes)


def eval_fields(spec: Mapping[str, Any], seed: int | None) -> dict:
    """``eval.*`` settings of every evaluation of a run (main and extra sets)."""
    e = dict(spec.get("eval", {}))
    return {
        "num_samples": int(e.get("samples", 32)),
        "ddim_steps": int(e.get("ddim_steps", 10)),
        "subset": e.get("subset", "all"),
        "batch_size": int(e.get("batch_size", 8)),
        "wosac_config": str(e.get("config", "2024")),
        "postprocess": bool(e.get("postprocess", True)),
        "seed": int(seed if seed is not None else spec.get("seed", 0)),
    }


# --------------------------------------------------------------------------------------------
# One run (variant, seed)
# --------------------------------------------------------------------------------------------


def checkpoint_step(workdir: pathlib.Path) -> int | None:
    """The latest complete checkpoint step of a run folder (None: none), read from the folder
    names only (nothing is opened)."""
    d = pathlib.Path(workdir) / "checkpoints"
    steps = (
        [int(p.name) for p in d.glob("*") if p.is_dir() and p.name.isdigit()] if d.is_dir() else []
    )
    return max(steps) if steps else None


def evaluate_on(model, shards, ecfg, model_cfg) -> dict:
    """One evaluation pass (``epd_jax.evaluate.timed_pass``) of ``model`` on ``shards``. The shards
    may be padded to other sizes than the training shards; schema, degrees and history steps
    must match the model."""
    from epd_jax import evaluate as ev_lib

    return ev_lib.timed_pass(model, ev_lib.SceneSet(shards, ecfg, model_cfg), ecfg)


def _metrics(res: Mapping[str, Any]) -> dict:
    from epd_jax import evaluate as ev_lib

    return {
        f: res["predictors"][ev_lib.MODEL].get(f, {"mean": math.nan, "std": math.nan})
        for f, _, _ in COLUMNS
    }


def _train_sessions(workdir: pathlib.Path, tr, resumed_from: int | None) -> list[dict]:
    """The training sessions of a run that ended (``train_sessions.json``), this one appended:
    from / to step, updates run, their time (compile excluded) and the first update's. A session
    killed before its end is not in it (its updates after the last checkpoint are redone; those
    before it are not timed). A run that starts from scratch starts the list anew."""
    from epd_jax import outputs

    path = workdir / "train_sessions.json"
    sessions = []
    if resumed_from is not None and path.is_file():
        try:
            sessions = [x for x in json.loads(path.read_text()) if x["to"] <= resumed_from]
        except (ValueError, KeyError, TypeError):
            sessions = []
    sessions.append(
        {
            "from": resumed_from or 0,
            "to": tr.steps,
            "steps_run": tr.steps_run,
            "train_s": tr.train_s,
            "first_step_s": tr.first_step_s,
            # How much of the machine the timed updates had (epd_jax.timing.MachineShare).
            "machine": tr.machine,
        }
    )
    outputs.write_json(path, sessions, sort_keys=False)
    return sessions


def _final_loss(workdir: pathlib.Path, tr) -> float:
    """Mean of the last 10 training losses; from ``metrics.jsonl`` when this call trained none
    (a resume after the last update)."""
    if tr.losses:
        return tr.final_loss
    losses = []
    path = workdir / "metrics.jsonl"
    if path.is_file():
        for line in path.read_text().splitlines():
            try:
                row = json.loads(line)
            except json.JSONDecodeError:
                continue
            if isinstance(row, dict) and isinstance(row.get("loss"), (int, float)):
                losses.append(float(row["loss"]))
    return float(np.mean(losses[-10:])) if losses else math.nan


def run_variant(
    spec: Mapping[str, Any], variant: Mapping[str, Any], progress: bool, seed: int | None = None
) -> dict:
    """Trains (``epd_jax.loop``; resuming from the run's latest checkpoint), exports and evaluates
    (``epd_jax.evaluate``) one run (variant, seed) on the main and the extra evaluation sets;
    writes and returns its result."""
    from epd_jax import checkpoint, data, loop, outputs
    from epd_jax.config import replace
    from epd_jax.schema import SceneSizes

    name = variant["name"]
    label = run_label(name, seed)
    workdir = run_dir(spec, name, seed)
    resumed_from = checkpoint_step(workdir)
    shutil.rmtree(workdir / "params", ignore_errors=True)  # re-exported from the final state
    train_shards = variant.get("train_shards") or spec["train_shards"]
    eval_shards = variant.get("eval_shards") or spec["eval_shards"]
    sizes = SceneSizes.from_dict(data.read_manifest(train_shards)["sizes"])
    cfg = variant_config(spec, variant, sizes, seed)
    if progress:
        how = f"resuming from step {resumed_from}" if resumed_from else "training"
        print(f"[{label}] {how} ({cfg.model.representation}, {train_shards})", file=sys.stderr)
    try:
        tr = loop.train_and_evaluate(
            cfg,
            train_shards,
            None,
            workdir,
            resume=True,
            export_to=workdir / "params",
            progress=False,
            log=_logger(progress, label),
        )
    except loop.TrainError as e:
        if resumed_from is not None and "other settings" in str(e):
            raise AblationError(
                f"{e} [ablate: the spec changed since {label} started; delete {workdir} to "
                "restart it from scratch]"
            ) from e
        raise
    sessions = _train_sessions(workdir, tr, resumed_from)
    timed = [x for x in sessions if x["steps_run"] > 0]
    train_s = float(sum(x["train_s"] for x in timed))
    n_timed = sum(max(x["steps_run"] - 1, 0) for x in timed)
    model = checkpoint.load_model(tr.export)
    ecfg = replace(
        model.config, **{f"eval.{k}": v for k, v in eval_fields(spec, seed).items()}
    ).eval
    if progress:
        print(
            f"[{label}] evaluating ({eval_shards}, S={ecfg.num_samples}, K={ecfg.ddim_steps})",
            file=sys.stderr,
        )
    res = evaluate_on(model, eval_shards, ecfg, cfg.model)
    outputs.write_jsonl(workdir / "eval_rows.jsonl", res["rows"])
    result = {
        "name": name,
        "seed": cfg.train.seed,
        "representation": cfg.model.representation,
        "degrees": {
            "hist": cfg.model.hist_degree,
            "fut": cfg.model.fut_degree,
            "map": cfg.model.map_degree,
        },
        "overrides": variant.get("set", {}),
        "train_shards": train_shards,
        "eval_shards": eval_shards,
        "num_params": tr.num_params,
        "steps": tr.steps,
        "steps_run": sum(x["steps_run"] for x in sessions),
        "resumed_from_step": resumed_from,
        "train_sessions": sessions,
        "train_s": train_s,
        "train_s_per_step": train_s / n_timed if n_timed else math.nan,
        "first_step_s": timed[0]["first_step_s"] if timed else math.nan,
        "final_loss": _final_loss(workdir, tr),
        "weights": model.source,
        "sample_s_per_scene": res["sample_s_per_scene"],
        "compile_sampler_s": res["compile_s"],
        "compiles_during_timing": res["compiles_during_timing"],
        "sample_machine": res["machine"],
        "num_eval_scenes": res["num_scenes"],
        "samples": ecfg.num_samples,
        "ddim_steps": ecfg.ddim_steps,
        "metrics": _metrics(res),
        "eval_settings": eval_fields(spec, seed),
        "extra": {},
    }
    outputs.write_json(workdir / "eval.json", {k2: v for k2, v in res.items() if k2 != "rows"})
    # result.json (whole, renamed into place): its presence marks the run finished (trained and
    # evaluated on the main set); the extra sets are added to it one by one.
    outputs.write_json(workdir / "result.json", result)
    result = complete_extras(spec, variant, seed, result, progress, model=model)
    return complete_ddim_sweep(spec, variant, seed, result, progress, model=model)


def _run_weights(workdir: pathlib.Path, label: str, what: str):
    """The exported weights of a finished run, or None after a line saying ``what`` is skipped
    (weights are not committed with the results: a fresh checkout has none)."""
    from epd_jax import checkpoint

    if not (workdir / "params").is_dir():
        print(
            f"[{label}] {what} skipped: no exported weights at {workdir / 'params'} (a fresh "
            "checkout keeps results, not weights); retrain the run (delete its result.json) to "
            "do it",
            file=sys.stderr,
        )
        return None
    return checkpoint.load_model(workdir / "params")


def complete_extras(
    spec: Mapping[str, Any],
    variant: Mapping[str, Any],
    seed: int | None,
    result: dict,
    progress: bool,
    model=None,
) -> dict:
    """Evaluates a finished run on every extra set of its variant it has no result for (or had
    on other shards), with the spec's evaluation settings; rewrites its ``result.json`` after
    each. Sets whose shards do not exist (yet) are skipped with a warning."""
    from epd_jax import data, outputs
    from epd_jax.config import replace

    workdir = run_dir(spec, variant["name"], seed)
    label = run_label(variant["name"], seed)
    done = result.setdefault("extra", {})
    for ename, shards in extra_sets(spec, variant).items():
        if done.get(ename, {}).get("shards") == shards:
            continue
        if not (pathlib.Path(shards) / data.MANIFEST_NAME).is_file():
            print(
                f"[{label}] extra evaluation {ename!r} skipped: no shards at {shards} (yet); "
                "rerun to evaluate it",
                file=sys.stderr,
            )
            continue
        model = model or _run_weights(workdir, label, f"extra evaluation {ename!r}")
        if model is None:
            continue
        fields = eval_fields(spec, seed)
        ecfg = replace(model.config, **{f"eval.{k}": v for k, v in fields.items()}).eval
        if progress:
            print(f"[{label}] extra evaluation {ename!r} ({shards})", file=sys.stderr)
        res = evaluate_on(model, shards, ecfg, model.config.model)
        edir = workdir / "extra" / ename
        outputs.write_jsonl(edir / "eval_rows.jsonl", res["rows"])
        outputs.write_json(edir / "eval.json", {k: v for k, v in res.items() if k != "rows"})
        done[ename] = {
            "shards": shards,
            "num_eval_scenes": res["num_scenes"],
            "sample_s_per_scene": res["sample_s_per_scene"],
            "compiles_during_timing": res["compiles_during_timing"],
            "sample_machine": res["machine"],
            "samples": ecfg.num_samples,
            "ddim_steps": ecfg.ddim_steps,
            "metrics": _metrics(res),
        }
        outputs.write_json(workdir / "result.json", result)
    return result


def _sweep_settings(fields: Mapping[str, Any]) -> dict:
    """The evaluation settings a DDIM sweep is stored with: ``eval_fields`` without K."""
    return {k: v for k, v in fields.items() if k != "ddim_steps"}


def complete_ddim_sweep(
    spec: Mapping[str, Any],
    variant: Mapping[str, Any],
    seed: int | None,
    result: dict,
    progress: bool,
    model=None,
) -> dict:
    """The spec's DDIM step sweep (``"ddim_sweep"``: K values) of a finished run on its main
    evaluation set, with the spec's other evaluation settings (``epd_jax.evaluate.timed_pass`` per
    K over one scene set); stored in ``result.json`` under ``ddim_sweep`` (rewritten after each
    K, so an interrupted sweep resumes at the next K). A run without its weights is skipped with
    a line. Nothing to do without ``"ddim_sweep"`` or when the result has every K on these
    shards."""
    from epd_jax import evaluate as ev_lib
    from epd_jax import outputs
    from epd_jax.config import replace

    ks = spec.get("ddim_sweep")
    if not ks:
        return result
    workdir = run_dir(spec, variant["name"], seed)
    label = run_label(variant["name"], seed)
    shards = variant.get("eval_shards") or spec["eval_shards"]
    fields = eval_fields(spec, seed)
    have = result.get("ddim_sweep") or {}
    settings = _sweep_settings(fields)
    if have.get("shards") != shards or have.get("settings") != settings:
        have = {}
    rows = {int(r["ddim_steps"]): r for r in have.get("rows", [])}
    todo = [k for k in ks if k not in rows]
    if not todo:
        return result
    model = model or _run_weights(workdir, label, "DDIM sweep")
    if model is None:
        return result
    ecfg = replace(model.config, **{f"eval.{k}": v for k, v in fields.items()}).eval
    scenes = ev_lib.SceneSet(shards, ecfg, model.config.model)
    for k in todo:
        if progress:
            print(f"[{label}] DDIM sweep K={k} ({shards})", file=sys.stderr)
        res = ev_lib.timed_pass(model, scenes, replace(ecfg, ddim_steps=k))
        rows[k] = {
            "ddim_steps": k,
            "sample_s_per_scene": res["sample_s_per_scene"],
            "compiles_during_timing": res["compiles_during_timing"],
            "sample_machine": res["machine"],
            "metrics": _metrics(res),
        }
        result["ddim_sweep"] = {
            "shards": shards,
            "settings": settings,
            "num_eval_scenes": len(scenes.records),
            "rows": [rows[x] for x in ks if x in rows],
        }
        outputs.write_json(workdir / "result.json", result)
    return result


def _logger(progress: bool, name: str):
    def log(msg: str) -> None:
        if progress:
            print(f"  [{name}] {msg}", file=sys.stderr)

    return log


# --------------------------------------------------------------------------------------------
# Driver, status
# --------------------------------------------------------------------------------------------


def _selection(spec: Mapping[str, Any], only: Sequence[str] | None):
    """(variant, seed) pairs ``--only`` names (variant names or ``name/seed_S`` labels); None:
    all."""
    if not only:
        return None
    pairs = {(v["name"], s) for v in spec["variants"] for s in run_seeds(spec)}
    labels = {run_label(n, s): (n, s) for n, s in pairs}
    picked, unknown = set(), []
    for item in only:
        if item in labels:
            picked.add(labels[item])
        elif any(n == item for n, _ in pairs):
            picked |= {(n, s) for n, s in pairs if n == item}
        else:
            unknown.append(item)
    if unknown:
        raise AblationError(
            f"{spec['_path']}: --only names unknown variants {sorted(unknown)} "
            f"(variants {[v['name'] for v in spec['variants']]}, or NAME/seed_S)"
        )
    return picked


def _as_variant(result: Mapping[str, Any], variant: Mapping[str, Any]) -> dict:
    """A run's result under this spec's variant name (a ``same_as`` run's file may carry the
    other spec's name; the file is not changed), with ``same_as`` noted."""
    out = dict(result, name=variant["name"])
    if variant.get("same_as"):
        out["same_as"] = variant["same_as"]
    return out


def ablate(spec_path, only: Sequence[str] | None = None, progress: bool = True) -> dict:
    """Runs every unfinished (variant, seed) of the spec (seed-major), completes the extra
    evaluations of finished ones, and writes the comparison after each run.

    Returns:
      the summary (``summarize``): {"spec", "results" (per run, spec order), "aggregates"
      (per variant, with seeds), "ran" (labels run now), ...}.
    """
    spec = load_spec(spec_path)
    out = pathlib.Path(spec["out"])
    out.mkdir(parents=True, exist_ok=True)
    picked = _selection(spec, only)
    seeds = run_seeds(spec)
    results: dict[tuple[str, int | None], dict] = {}
    ran: list[str] = []
    summary, reported = None, 0
    for s in seeds:  # seed-major: a partial run already compares every variant
        for v in spec["variants"]:
            key = (v["name"], s)
            done = run_dir(spec, *key) / "result.json"
            chosen = picked is None or key in picked
            if chosen or done.is_file():
                check_shared_run(spec, v, s)
            if done.is_file():
                result = json.loads(done.read_text())
                if progress:
                    print(f"[{run_label(*key)}] finished earlier, kept ({done})", file=sys.stderr)
                if chosen:
                    result = complete_extras(spec, v, s, result, progress)
                    result = complete_ddim_sweep(spec, v, s, result, progress)
                results[key] = _as_variant(result, v)
                continue
            if not chosen:
                continue
            results[key] = _as_variant(run_variant(spec, v, progress, seed=s), v)
            ran.append(run_label(*key))
            # after every run (an interruption keeps it)
            summary, reported = write_reports(spec, results, ran), len(results)
    if summary is None or reported != len(results):
        summary = write_reports(spec, results, ran)
    return summary


def status(spec_path) -> list[dict]:
    """Every (variant, seed) of the spec: finished (with its extra sets), in progress (latest
    checkpoint step) or not started; reads folder names and result files only."""
    spec = load_spec(spec_path)
    rows = []
    for v in spec["variants"]:
        sets = extra_sets(spec, v)
        for s in run_seeds(spec):
            d = run_dir(spec, v["name"], s)
            row = {"label": run_label(v["name"], s), "dir": str(d)}
            if v.get("same_as"):
                row["same_as"] = v["same_as"]
            if (d / "result.json").is_file():
                r = json.loads((d / "result.json").read_text())
                have = r.get("extra", {})
                row.update(
                    state="finished",
                    steps=r.get("steps"),
                    extra_done=[k for k, p in sets.items() if have.get(k, {}).get("shards") == p],
                    extra_missing=[
                        k for k, p in sets.items() if have.get(k, {}).get("shards") != p
                    ],
                    ddim=[x["ddim_steps"] for x in (r.get("ddim_sweep") or {}).get("rows", [])],
                    ddim_total=len(spec.get("ddim_sweep") or []),
                )
            elif d.is_dir():
                row.update(state="in progress", step=checkpoint_step(d), total=_total_steps(d))
            else:
                row.update(state="not started")
            rows.append(row)
    return rows


def _total_steps(workdir: pathlib.Path) -> int | None:
    """The step budget of a run from its ``config.json`` (None when it depends on the data)."""
    try:
        t = json.loads((workdir / "config.json").read_text())["train"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    if not t.get("steps_per_epoch"):
        return None
    total = int(t["epochs"]) * int(t["steps_per_epoch"])
    return min(total, int(t["max_steps"])) if t.get("max_steps") is not None else total


def status_text(rows: Sequence[Mapping[str, Any]]) -> str:
    lines = []
    w = max((len(r["label"]) for r in rows), default=0)
    for r in rows:
        if r["state"] == "finished":
            what = f"finished ({r['steps']} steps)"
            if r["extra_done"]:
                what += f"; extra: {', '.join(r['extra_done'])}"
            if r["extra_missing"]:
                what += f"; extra not evaluated yet: {', '.join(r['extra_missing'])}"
            if r.get("ddim_total"):
                what += f"; DDIM sweep {len(r['ddim'])}/{r['ddim_total']} K"
        elif r["state"] == "in progress":
            if r["step"] is None:
                what = "in progress (no checkpoint yet: restarts from scratch)"
            else:
                tot = f" of {r['total']}" if r.get("total") else ""
                what = f"in progress (checkpoint step {r['step']}{tot})"
        else:
            what = "not started"
        if r.get("same_as"):
            what += f" [same_as: {r['dir']}]"
        lines.append(f"{r['label']:<{w}}  {what}")
    n = {s: sum(r["state"] == s for r in rows) for s in ("finished", "in progress", "not started")}
    lines.append(
        f"{n['finished']} finished, {n['in progress']} in progress, "
        f"{n['not started']} not started (of {len(rows)})"
    )
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------
# Aggregation and reports
# --------------------------------------------------------------------------------------------


def _num(x) -> float:
    """A metric value read back from JSON (null: NaN)."""
    return math.nan if x is None else float(x)


def spread(values: Sequence[float]) -> dict:
    """{mean, std (sample standard deviation, n - 1; NaN for one value), min, max, n} of the finite
    values."""
    a = np.asarray([_num(v) for v in values], np.float64)
    a = a[np.isfinite(a)]
    if not a.size:
        return {"mean": math.nan, "std": math.nan, "min": math.nan, "max": math.nan, "n": 0}
    return {
        "mean": float(a.mean()),
        "std": float(a.std(ddof=1)) if a.size > 1 else math.nan,
        "min": float(a.min()),
        "max": float(a.max()),
        "n": int(a.size),
    }


def aggregate(name: str, runs: Sequence[Mapping[str, Any]], extra: str | None = None) -> dict:
    """The aggregated row of one variant over its finished seeds: the metrics (``spread`` of the
    per-seed scene means), parameters, steps, times. ``extra``: of that extra set's results (the
    seeds evaluated on it)."""
    first = runs[0]
    if extra is not None:
        evals = [r["extra"][extra] for r in runs]
    else:
        evals = runs
    out = {
        "name": name,
        "seeds": [r.get("seed") for r in runs],
        "num_seeds": len(runs),
        "representation": first["representation"],
        "degrees": first["degrees"],
        "num_params": first["num_params"],
        "metrics": {
            f: spread([e["metrics"].get(f, {}).get("mean") for e in evals]) for f, _, _ in COLUMNS
        },
        "sample_s_per_scene": spread([e["sample_s_per_scene"] for e in evals]),
        "num_eval_scenes": [e["num_eval_scenes"] for e in evals],
    }
    if extra is None:
        out.update(
            steps=[r["steps"] for r in runs],
            train_s=spread([r["train_s"] for r in runs]),
            train_s_per_step=spread([r["train_s_per_step"] for r in runs]),
            final_loss=spread([r["final_loss"] for r in runs]),
        )
    return out


def summarize(
    spec: Mapping[str, Any], results: Mapping[tuple[str, int | None], Mapping], ran: Sequence[str]
) -> dict:
    """The comparison's content: per-run results in spec order (variant, then seed) and, with
    seeds, per-variant aggregates for the main and every extra set."""
    seeds = run_seeds(spec)
    ordered = [
        results[(v["name"], s)]
        for v in spec["variants"]
        for s in seeds
        if (v["name"], s) in results
    ]
    summary = {
        "spec": spec["_path"],
        "eval": spec.get("eval", {}),
        "set": spec.get("set", {}),
        "seed": spec.get("seed"),
        "seeds": spec.get("_seeds"),
        "extra_eval": {
            name: {v["name"]: extra_sets(spec, v).get(name) for v in spec["variants"]}
            for name in all_extra_names(spec)
        },
        "results": ordered,
        "ran": list(ran),
    }
    if spec.get("_seeds"):
        agg, extra_agg = [], {name: [] for name in all_extra_names(spec)}
        for v in spec["variants"]:
            runs = [results[(v["name"], s)] for s in seeds if (v["name"], s) in results]
            if runs:
                agg.append(aggregate(v["name"], runs))
            for name in extra_agg:
                with_it = [r for r in runs if name in r.get("extra", {})]
                if with_it:
                    extra_agg[name].append(aggregate(v["name"], with_it, extra=name))
        summary["aggregates"] = agg
        summary["extra_aggregates"] = extra_agg
    if spec.get("ddim_sweep"):
        summary["ddim_sweep"] = ddim_aggregates(spec, results)
    return summary


def ddim_aggregates(spec: Mapping[str, Any], results: Mapping[tuple[str, int | None], Mapping]):
    """Per variant and K of the spec's ``ddim_sweep``: the ``spread`` over the runs (seeds) that
    have that K of every ``COLUMNS`` metric and of the sampling time per scene."""
    out = []
    for v in spec["variants"]:
        runs = [results[(v["name"], s)] for s in run_seeds(spec) if (v["name"], s) in results]
        for k in spec["ddim_sweep"]:
            rows = [
                (r.get("seed"), x)
                for r in runs
                for x in (r.get("ddim_sweep") or {}).get("rows", [])
                if x["ddim_steps"] == k
            ]
            if not rows:
                continue
            out.append(
                {
                    "name": v["name"],
                    "ddim_steps": k,
                    "seeds": [sd for sd, _ in rows],
                    "num_seeds": len(rows),
                    "metrics": {
                        f: spread([x["metrics"].get(f, {}).get("mean") for _, x in rows])
                        for f, _, _ in COLUMNS
                    },
                    "sample_s_per_scene": spread([x["sample_s_per_scene"] for _, x in rows]),
                }
            )
    return out


def write_reports(spec, results, ran) -> dict:
    """``out/comparison.{json,md,png}`` of the finished runs; returns the summary."""
    from epd_jax import outputs

    out = pathlib.Path(spec["out"])
    summary = summarize(spec, results, ran)
    outputs.write_json(out / "comparison.json", summary)
    outputs.write_text(out / "comparison.md", markdown(summary))
    if summary["results"]:
        plot(summary, out / "comparison.png")
    if summary.get("ddim_sweep"):
        plot_ddim(summary, out / "ddim_sweep.png")
    return summary


def _cell(m: Mapping[str, Any], dig: int) -> str:
    mean, std = _num(m.get("mean")), _num(m.get("std"))
    if not np.isfinite(mean):
        return "–"
    return f"{mean:.{dig}f} ± {std:.{dig}f}" if np.isfinite(std) else f"{mean:.{dig}f}"


def _agg_cell(m: Mapping[str, Any], dig: int) -> str:
    mean, std = _num(m.get("mean")), _num(m.get("std"))
    if not np.isfinite(mean):
        return "–"
    sd = f" ± {std:.{dig}f}" if np.isfinite(std) else ""
    lo, hi = _num(m.get("min")), _num(m.get("max"))
    return f"{mean:.{dig}f}{sd} [{lo:.{dig}f}–{hi:.{dig}f}]"


def _share_text(machines: Sequence[Mapping[str, Any] | None]) -> str:
    """ "; CPU/wall 1.62 of 2 cores" over the timed stretches that recorded their machine share
    (``timing.MachineShare``; older results have none: "")."""
    known = [m for m in machines if m]
    wall = sum(m["wall_s"] for m in known)
    if not known or wall <= 0:
        return ""
    return f"; CPU/wall {sum(m['process_cpu_s'] for m in known) / wall:.2f} of {known[0]['cores']}"


def _train_cell(r: Mapping[str, Any]) -> str:
    steps, run = r["steps"], r.get("steps_run", r["steps"])
    share = _share_text([x.get("machine") for x in r.get("train_sessions", [])])
    if run == steps and len(r.get("train_sessions", [None])) <= 1:
        return f"{r['train_s']:.1f} ({steps} steps{share})"
    return f"{r['train_s']:.1f} ({run} of {steps} steps timed, resumed{share})"


def _sample_cell(r: Mapping[str, Any]) -> str:
    share = _share_text([r.get("sample_machine")])
    return _ms(r["sample_s_per_scene"]) + (f" ({share[2:]})" if share else "")


def _ms(x) -> str:
    x = _num(x)
    return f"{1e3 * x:.1f}" if np.isfinite(x) else "–"


def markdown(summary: Mapping[str, Any]) -> str:
    e = summary.get("eval", {})
    seeds = summary.get("seeds")
    seed_text = f"seeds {', '.join(map(str, seeds))}" if seeds else f"seed {summary.get('seed')}"
    head = (
        " | ".join(h for _, h, _ in COLUMNS)
        + " | Train (s) | Train compile+1st (s) | Sampling (ms/scene) |"
    )
    lines = [
        "# Ablations",
        "",
        f"Spec `{summary['spec']}`: shared overrides `{json.dumps(summary.get('set', {}))}`, "
        f"{seed_text}, evaluation S = {e.get('samples', 32)}, "
        f"K = {e.get('ddim_steps', 10)}, subset `{e.get('subset', 'all')}`.",
        "",
    ]
    if seeds:
        lines += ["## Per seed", ""]
        lines += [
            "| Variant | Seed | Repr. | Degrees h/f/m | Params | " + head,
            "|---" * (len(COLUMNS) + 8) + "|",
        ]
    else:
        lines += [
            "| Variant | Repr. | Degrees h/f/m | Params | " + head,
            "|---" * (len(COLUMNS) + 7) + "|",
        ]
    for r in summary["results"]:
        d = r["degrees"]
        cells = [_cell(r["metrics"].get(f, {}), dig) for f, _, dig in COLUMNS]
        seed_cell = f" {r.get('seed')} |" if seeds else ""
        lines.append(
            f"| {r['name']} |{seed_cell} {r['representation']} | {d['hist']}/{d['fut']}/{d['map']} "
            f"| {r['num_params']:,} | "
            + " | ".join(cells)
            + f" | {_train_cell(r)} | {_num(r['first_step_s']):.1f} "
            f"| {_sample_cell(r)} |"
        )
    lines += [
        "",
        "Mean ± std over evaluation scenes. Train time: updates after the first "
        "(compile + first update reported apart; a resumed run: the sessions that ended, "
        "`train_sessions.json`). Sampling: compiled sampler per scene. CPU/wall: this process's "
        "CPU seconds per wall second over the timed stretch, against the cores "
        "(`epd_jax.timing.MachineShare`): below what the run reaches alone, the machine was "
        "shared or the run paused, and its times do not compare.",
        "",
    ]
    if seeds:
        n_all = len(seeds)
        agg_head = "| Variant | Seeds | Repr. | Degrees h/f/m | Params | " + " | ".join(
            h for _, h, _ in COLUMNS
        )
        lines += [
            "## Over seeds",
            "",
            agg_head + " | Train (ms/step) | Sampling (ms/scene) |",
            "|---" * (len(COLUMNS) + 7) + "|",
        ]
        for a in summary.get("aggregates", []):
            d = a["degrees"]
            cells = [_agg_cell(a["metrics"][f], dig) for f, _, dig in COLUMNS]
            tps, sps = a["train_s_per_step"], a["sample_s_per_scene"]
            lines.append(
                f"| {a['name']} | {a['num_seeds']}/{n_all} | {a['representation']} "
                f"| {d['hist']}/{d['fut']}/{d['map']} | {a['num_params']:,} | "
                + " | ".join(cells)
                + f" | {_ms(tps['mean'])} | {_ms(sps['mean'])} |"
            )
        lines += ["", _AGG_NOTE, ""]
    if "ddim_sweep" in summary:
        n_runs = len(seeds) if seeds else 1
        lines += [
            "## DDIM steps (main evaluation set)",
            "",
            "| Variant | K | Runs | "
            + " | ".join(h for _, h, _ in COLUMNS)
            + " | Sampling (ms/scene) |",
            "|---" * (len(COLUMNS) + 4) + "|",
        ]
        for a in summary["ddim_sweep"]:
            cells = [_agg_cell(a["metrics"][f], dig) for f, _, dig in COLUMNS]
            t = a["sample_s_per_scene"]
            lines.append(
                f"| {a['name']} | {a['ddim_steps']} | {a['num_seeds']}/{n_runs} | "
                + " | ".join(cells)
                + f" | {_ms(t['mean'])} [{_ms(t['min'])}–{_ms(t['max'])}] |"
            )
        if not summary["ddim_sweep"]:
            lines.append("| (no run swept yet) |")
        lines += ["", _AGG_NOTE.replace("Seeds:", "Runs:"), ""]
    sets = summary.get("extra_eval", {})
    for name, by_variant in sets.items():
        paths = sorted({p for p in by_variant.values() if p})
        lines += [f"## Extra evaluation set `{name}`", "", f"Shards: {', '.join(paths)}.", ""]
        evaluated = [r for r in summary["results"] if name in r.get("extra", {})]
        if not evaluated:
            lines += ["Not evaluated yet (its shards are not there, or no run has finished).", ""]
            continue
        if seeds:
            rows = summary.get("extra_aggregates", {}).get(name, [])
            lines += [
                "| Variant | Seeds | " + " | ".join(h for _, h, _ in COLUMNS) + " | Scenes |",
                "|---" * (len(COLUMNS) + 3) + "|",
            ]
            for a in rows:
                cells = [_agg_cell(a["metrics"][f], dig) for f, _, dig in COLUMNS]
                lines.append(
                    f"| {a['name']} | {a['num_seeds']}/{len(seeds)} | "
                    + " | ".join(cells)
                    + f" | {a['num_eval_scenes'][0]} |"
                )
            lines += ["", _AGG_NOTE, ""]
        else:
            lines += [
                "| Variant | " + " | ".join(h for _, h, _ in COLUMNS) + " | Scenes |",
                "|---" * (len(COLUMNS) + 2) + "|",
            ]
            for r in summary["results"]:
                x = r.get("extra", {}).get(name)
                if x is None:
                    continue
                cells = [_cell(x["metrics"].get(f, {}), dig) for f, _, dig in COLUMNS]
                lines.append(
                    f"| {r['name']} | " + " | ".join(cells) + f" | {x['num_eval_scenes']} |"
                )
            lines += ["", "Mean ± std over evaluation scenes.", ""]
    return "\n".join(lines)


_AGG_NOTE = (
    "Over seeds: mean ± sample standard deviation (n − 1 in the denominator) over the seeds of "
    "the per-seed means over scenes, [min–max] over the seeds; Seeds: finished / in the spec."
)


def plot(summary: Mapping[str, Any], path: pathlib.Path) -> None:
    """Single seed: bar panels per variant (realism meta, minADE, train time, sampling time).
    Seeds: per-variant means with the sample standard deviation as error bars and every seed as a
    dot, for realism meta on the main and every extra set, minADE, train and sampling time."""
    import matplotlib

    from epd_jax import outputs

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if summary.get("seeds"):
        fig = _plot_seeds(summary, plt)
    else:
        fig = _plot_single(summary, plt)
    fig.tight_layout()
    outputs.write_with(path, lambda p: fig.savefig(p, dpi=120))
    plt.close(fig)


def _plot_single(summary, plt):
    res = summary["results"]
    names = [r["name"] for r in res]
    panels = [
        (
            "realism meta",
            [_num(r["metrics"]["realism_meta_metric"]["mean"]) for r in res],
            [_num(r["metrics"]["realism_meta_metric"]["std"]) for r in res],
        ),
        (
            "minADE (WOSAC, m)",
            [_num(r["metrics"]["min_average_displacement_error"]["mean"]) for r in res],
            [_num(r["metrics"]["min_average_displacement_error"]["std"]) for r in res],
        ),
        ("train time (s)", [r["train_s"] for r in res], None),
        ("sampling (ms/scene)", [1e3 * _num(r["sample_s_per_scene"]) for r in res], None),
    ]
    fig, axes = plt.subplots(1, len(panels), figsize=(3.2 * len(panels), 3.4))
    x = np.arange(len(names))
    for ax, (title, vals, err) in zip(axes, panels):
        ax.bar(x, vals, yerr=err, color="tab:blue", alpha=0.8, capsize=3)
        ax.set_xticks(x, names, rotation=30, ha="right")
        ax.set_title(title)
        ax.grid(True, axis="y", alpha=0.3)
    return fig


def _plot_seeds(summary, plt):
    res = summary["results"]
    names = [a["name"] for a in summary["aggregates"]]

    def seed_vals(getter, rows):
        return {n: [getter(r) for r in rows if r["name"] == n] for n in names}

    def meta(e):
        return _num(e["metrics"]["realism_meta_metric"]["mean"])

    panels = [("realism meta (main)", seed_vals(meta, res))]
    for name in summary.get("extra_eval", {}):
        rows = [r for r in res if name in r.get("extra", {})]
        if not rows:  # not evaluated yet
            continue
        panels.append(
            (f"realism meta ({name})", seed_vals(lambda r, n=name: meta(r["extra"][n]), rows))
        )
    panels += [
        (
            "minADE (WOSAC, m)",
            seed_vals(lambda r: _num(r["metrics"]["min_average_displacement_error"]["mean"]), res),
        ),
        ("train (ms/step)", seed_vals(lambda r: 1e3 * _num(r["train_s_per_step"]), res)),
        ("sampling (ms/scene)", seed_vals(lambda r: 1e3 * _num(r["sample_s_per_scene"]), res)),
    ]
    cols = min(4, len(panels))
    nrows = math.ceil(len(panels) / cols)
    fig, axes = plt.subplots(nrows, cols, figsize=(3.2 * cols, 3.4 * nrows), squeeze=False)
    x = np.arange(len(names))
    for ax, (title, by) in zip(axes.flat, panels):
        for i, n in enumerate(names):
            v = np.asarray([y for y in by[n] if np.isfinite(y)], np.float64)
            if not v.size:
                continue
            jitter = np.linspace(-0.12, 0.12, v.size) if v.size > 1 else np.zeros(1)
            ax.scatter(i + jitter, v, s=14, color="tab:gray", alpha=0.8, zorder=3)
            sd = float(v.std(ddof=1)) if v.size > 1 else 0.0
            ax.errorbar(i, float(v.mean()), yerr=sd, fmt="o", color="tab:blue", capsize=4, zorder=4)
        ax.set_xticks(x, names, rotation=30, ha="right")
        ax.set_xlim(-0.6, len(names) - 0.4)
        ax.set_title(title)
        ax.grid(True, axis="y", alpha=0.3)
    for ax in list(axes.flat)[len(panels) :]:
        ax.set_visible(False)
    return fig


def plot_ddim(summary: Mapping[str, Any], path: pathlib.Path) -> None:
    """Realism meta and sampling time per scene against K (log axis), one line per variant: the
    mean over the runs with the sample standard deviation as a band."""
    import matplotlib

    from epd_jax import outputs

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = summary["ddim_sweep"]
    names = list(dict.fromkeys(a["name"] for a in rows))
    fig, (ax_m, ax_t) = plt.subplots(1, 2, figsize=(9.0, 3.6))
    for n in names:
        mine = sorted((a for a in rows if a["name"] == n), key=lambda a: a["ddim_steps"])
        ks = np.asarray([a["ddim_steps"] for a in mine], np.float64)
        for ax, get, scale in (
            (ax_m, lambda a: a["metrics"]["realism_meta_metric"], 1.0),
            (ax_t, lambda a: a["sample_s_per_scene"], 1e3),
        ):
            mean = np.asarray([scale * _num(get(a)["mean"]) for a in mine])
            sd = np.nan_to_num(np.asarray([scale * _num(get(a)["std"]) for a in mine]))
            runs = max(a["num_seeds"] for a in mine)
            ax.plot(ks, mean, "o-", label=f"{n} ({runs} run{'s' if runs > 1 else ''})")
            ax.fill_between(ks, mean - sd, mean + sd, alpha=0.2)
    for ax, title in ((ax_m, "realism meta metric"), (ax_t, "sampling (ms per scene)")):
        ax.set_xscale("log")
        ax.set_xlabel("DDIM steps K")
        ax.set_title(title)
        ax.grid(True, alpha=0.3)
    ax_m.legend(fontsize=8)
    fig.tight_layout()
    outputs.write_with(path, lambda p: fig.savefig(p, dpi=120))
    plt.close(fig)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m experiments.ablate", description=__doc__.split("\n\n")[0]
    )
    ap.add_argument("--spec", required=True, help="ablation spec (JSON)")
    ap.add_argument(
        "--only",
        default=None,
        help="comma list: run only these variants (NAME: all its seeds; NAME/seed_S: one) now",
    )
    ap.add_argument(
        "--status",
        action="store_true",
        help="list every (variant, seed) as finished / in progress / not started; run nothing",
    )
    ap.add_argument("--quiet", action="store_true")
    return cli.add_common_args(ap)


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    cli.setup(args)
    only = [s.strip() for s in args.only.split(",")] if args.only else None
    try:
        if args.status:
            print(status_text(status(args.spec)))
            return 0
        summary = ablate(args.spec, only, progress=not args.quiet)
    except cli.known_errors(AblationError) as e:
        return cli.fail("ablate", e, args)
    print(markdown(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
