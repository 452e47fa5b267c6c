"""The one-command demo: ``python -m experiments.demo [--out DIR] [--scenes N] [--steps N]
[--model smoke|small|full] [--priors DIR] [--tiny]``, or ``python -m experiments.demo --pretrained
NAME [--out DIR] [--priors DIR]`` to evaluate a shipped model (``models/NAME``) without training.

Without downloading any dataset it runs the whole pipeline on a laptop-sized budget (default:
about 10 minutes on an idle 2-core machine, BENCHMARKS "The demo"; ``--tiny``: the test
configuration, 2-3 CPU-minutes, nearly all of it XLA compiles):

  1. sumo-train / sumo-val  SUMO traffic simulations -> A2 scenario folders (``data_prep.sumo``);
                            training and validation on different networks (grid / spider) and seeds.
  2. sensor                 the AV2 sensor logs of ``shared/data/real`` -> A2 scenario folders
                            (``data_prep.readers.av2_sensor``); skipped when the shared data is absent.
  3. priors                 trajectory priors estimated from the training scenes
                            (``data_prep.priors_estimate``), or ``--priors DIR`` as given.
  4. shards                 every split prepared into shards with the ``python -m data_prep av2``
                            code (``data_prep.__main__.run_av2``: shards, executor, scene builder).
  5. train                  ``epd_jax.loop.train_and_evaluate`` (reduced size and steps, printed).
  6. eval                   32 DDIM futures per scene, scored with ``epd_jax.evaluate.evaluate``
                            against the constant-velocity and logged-replay baselines, on the SUMO
                            validation scenes, the sensor-log scenes and the real A2 scenario.
  7. report                 ``report.md`` (+ the eval helper's PNG plots) under ``--out``.

With ``--pretrained NAME`` (a shipped model, ``epd_jax.checkpoint.shipped_models()``, or the path
of an export) the stages sumo-train and train are skipped; the priors are ``--priors DIR`` or the
published ones (``shared/data/priors``, never estimated); only the evaluation splits are prepared,
at the model's own record caps; the eval scores the shipped weights (about two minutes in all).

Every stage writes into its own folder and finishes by writing ``DONE.json`` holding its *key* (its
settings plus the keys of the stages it reads). A rerun skips a stage whose ``DONE.json`` key matches,
reruns a stage whose key changed (its folder is cleared first) and resumes an interrupted stage (the
stage tools resume themselves: complete SUMO folders, shards and sensor scenes are kept).
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import math
import os
import pathlib
import shutil
import sys
import time
from typing import Any, Callable

from epd_jax import cli

REPO = pathlib.Path(__file__).resolve().parents[1]
SHARED = pathlib.Path(os.environ.get("EPD_SHARED", REPO.parent / "shared"))
SENSOR_LOGS = SHARED / "data" / "real" / "argoverse2" / "sensor_logs"
A2_REAL = SHARED / "data" / "real" / "argoverse2" / "motion_forecasting"
DONE = "DONE.json"
PREPARE = "data_prep.scene:prepare_scenario"


class DemoError(RuntimeError):
    """A stage failed or a piece it needs is missing; the message names the stage and the call."""


# --------------------------------------------------------------------------------------------
# Settings
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class DemoSettings:
    """Everything a demo run depends on (the stage keys are built from these).

    Attributes:
      out: output root.
      train_scenes / val_scenes: SUMO scenes per split.
      train_network / val_network: SUMO networks (``data_prep.sumo.network``) of the two splits.
      seed: SUMO seed of the training split (validation uses ``seed + 1``).
      model: ``smoke`` (width 16), ``small`` (config ``S``, width 64) or ``full`` (the released
        architecture, width 128).
      steps: training updates.
      batch_size: training batch.
      priors: a priors root (``<root>/argoverse2/<family>/...``) to use instead of estimating.
      prior_steps: Adam steps of the prior estimation (``FitSettings.steps``).
      max_agents / max_map_elements: record caps (smaller than A2's 64 / 160 to fit the budget).
      sensor_logs / sensor_stride / sensor_limit: AV2 sensor logs to convert (None: skip).
      a2_real: folder of real A2 scenario folders (None: skip).
      num_samples / ddim_steps: futures per scene and DDIM steps.
      workers: processes for SUMO and the shard preparation.
      eval_batch_size / plots: scenes per sampler call / scenes drawn per split.
      val_during_training: pass the SUMO validation shards to the training loop (its monitor).
      progress: the tools' progress bars (stderr).
      tiny: the test configuration (recorded in the report).
      pretrained: a shipped model's name (``models/<name>``) or an export's path: no training,
        the model's own record caps, published priors unless ``priors`` (see ``run_demo``).
    """

    out: pathlib.Path = pathlib.Path("demo_out")
    train_scenes: int = 48
    val_scenes: int = 12
    train_network: str = "grid"
    val_network: str = "spider"
    seed: int = 0
    model: str = "smoke"
    steps: int = 600
    batch_size: int = 8
    priors: pathlib.Path | None = None
    prior_steps: int = 200
    max_agents: int = 32
    max_map_elements: int = 96
    sensor_logs: pathlib.Path | None = SENSOR_LOGS
    sensor_stride: int = 20
    sensor_limit: int | None = None
    a2_real: pathlib.Path | None = A2_REAL
    num_samples: int = 32
    ddim_steps: int = 10
    workers: int = 2
    eval_batch_size: int = 4
    plots: int = 2
    val_during_training: bool = True
    progress: bool = True
    tiny: bool = False
    pretrained: str | None = None


TINY = dict(
    train_scenes=4,
    val_scenes=2,
    steps=3,
    batch_size=2,
    model="smoke",
    prior_steps=20,
    max_agents=16,
    max_map_elements=32,
    sensor_stride=100,
    sensor_limit=1,
    num_samples=32,
    ddim_steps=5,
    workers=1,
    eval_batch_size=1,
    plots=1,
    val_during_training=False,
    progress=False,
)


# The released architecture costs ~12x the smoke model per step on CPU (6.1 vs 0.51 CPU-s at batch
# 8, 32 agents, 96 map elements): its default step count keeps the run near the same budget.
FULL_DEFAULT_STEPS = 60
# Metres per diffusion unit for the demo's models: the RMS of the displacement vectors of SUMO
# training scenes is 3.15 m (240 grid scenes, 32 agents; BENCHMARKS).
DEMO_X0_SCALE = 3.0


def _jsonable(v):
    if isinstance(v, pathlib.Path):
        return str(v.resolve())
    return v


def _digest(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


# --------------------------------------------------------------------------------------------
# Stage runner
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass
class StageResult:
    name: str
    folder: pathlib.Path
    key: dict
    info: dict
    seconds: float
    skipped: bool
    cpu_seconds: float = 0.0

    @property
    def digest(self) -> str:
        return _digest(self.key)


def _cpu_seconds() -> float:
    """User + system CPU time of this process and its finished children (SUMO, prep workers)."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


class Runner:
    """Runs stages in order, skipping the complete ones, and prints progress per stage."""

    def __init__(self, out: pathlib.Path, num_stages: int, log: Callable[[str], None] = print):
        self.out = out
        self.num_stages = num_stages
        self.results: dict[str, StageResult] = {}
        self.log = log
        self._k = 0

    def stage(
        self, name: str, key: dict, fn: Callable[[pathlib.Path], dict], needs: tuple[str, ...] = ()
    ) -> StageResult:
        """Runs ``fn(folder) -> info`` unless ``folder/DONE.json`` holds the same key.

        ``key`` is extended with the digests of the stages in ``needs``, so a changed input
        reruns everything downstream of it.
        """
        self._k += 1
        key = dict(key, inputs={n: self.results[n].digest for n in needs})
        folder = self.out / name
        done = folder / DONE
        head = f"[{self._k}/{self.num_stages}] {name}"
        if done.is_file():
            prev = json.loads(done.read_text())
            if prev.get("key") == json.loads(json.dumps(key, default=str)):
                res = StageResult(
                    name,
                    folder,
                    key,
                    prev["info"],
                    prev["seconds"],
                    True,
                    prev.get("cpu_seconds", 0.0),
                )
                self.results[name] = res
                self.log(f"{head}: complete, skipped ({prev['info'].get('summary', '')})")
                return res
            self.log(f"{head}: settings or inputs changed since the last run, redoing it")
            shutil.rmtree(folder)
        elif folder.exists():
            self.log(f"{head}: resuming an interrupted run")
        folder.mkdir(parents=True, exist_ok=True)
        self.log(f"{head}: running ...")
        t0, c0 = time.perf_counter(), _cpu_seconds()
        try:
            info = fn(folder)
        except DemoError:
            raise
        except Exception as e:  # name the stage: the tools' own messages say what went wrong
            raise DemoError(f"stage {name!r} failed: {type(e).__name__}: {e}") from e
        seconds, cpu = time.perf_counter() - t0, _cpu_seconds() - c0
        tmp = folder / (DONE + ".tmp")
        tmp.write_text(
            json.dumps(
                {"key": key, "info": info, "seconds": seconds, "cpu_seconds": cpu},
                indent=1,
                default=str,
            )
        )
        tmp.replace(done)
        res = StageResult(name, folder, key, info, seconds, False, cpu)
        self.results[name] = res
        self.log(
            f"{head}: done in {seconds:.1f} s wall, {cpu:.1f} s CPU ({info.get('summary', '')})"
        )
        return res


# --------------------------------------------------------------------------------------------
# Data stages
# --------------------------------------------------------------------------------------------


def _complete_scenarios(folder: pathlib.Path) -> list[pathlib.Path]:
    return sorted(
        p
        for p in folder.iterdir()
        if p.is_dir()
        and not p.name.startswith(".")
        and any(p.glob("scenario_*.parquet"))
        and any(p.glob("log_map_archive_*.json"))
    )


def stage_sumo(s: DemoSettings, split: str) -> tuple[dict, Callable]:
    n = s.train_scenes if split == "train" else s.val_scenes
    network = s.train_network if split == "train" else s.val_network
    seed = s.seed if split == "train" else s.seed + 1
    key = {"scenes": n, "network": network, "seed": seed}

    def run(folder: pathlib.Path) -> dict:
        from data_prep.sumo.generate import JobSettings, generate

        raw = folder / "raw"
        res = generate(raw, n, seed, s.workers, JobSettings(network=network), progress=s.progress)
        got = _complete_scenarios(raw)
        if len(got) != n:
            raise DemoError(
                f"sumo-{split}: {len(got)} complete scenario folders in {raw}, expected {n}"
            )
        return {
            "raw": str(raw),
            "scenes": len(res["scenarios"]),
            "network": network,
            "seed": seed,
            "cpu_seconds": res["cpu_seconds"],
            "summary": f"{n} SUMO scenes on {network!r}, seed {seed}",
        }

    return key, run


def stage_sensor(s: DemoSettings) -> tuple[dict, Callable]:
    key = {"logs": _jsonable(s.sensor_logs), "stride": s.sensor_stride, "limit": s.sensor_limit}

    def run(folder: pathlib.Path) -> dict:
        from data_prep.readers import av2_sensor

        raw = folder / "raw"
        summ = av2_sensor.convert_logs(
            s.sensor_logs, raw, stride=s.sensor_stride, limit=s.sensor_limit
        )
        if not summ.folders:
            raise DemoError(f"sensor: no scene from {s.sensor_logs} ({summ.skipped})")
        return {
            "raw": str(raw),
            "scenes": len(summ.folders),
            "skipped": summ.skipped,
            "sweep_dt": summ.sweep_dt,
            "summary": f"{len(summ.folders)} scenes from {len(summ.sweep_dt)} sensor logs",
        }

    return key, run


def stage_priors(s: DemoSettings, train_raw: pathlib.Path) -> tuple[dict, Callable]:
    key = {"priors": _jsonable(s.priors), "prior_steps": None if s.priors else s.prior_steps}

    def run(folder: pathlib.Path) -> dict:
        from data_prep.priors import FAMILIES, load_priors

        if s.priors is not None:
            pri = load_priors(s.priors, "argoverse2")
            return {
                "root": str(pathlib.Path(s.priors).resolve()),
                "sha256": pri.sha256,
                "estimated": False,
                "summary": f"given: {s.priors}",
            }
        from data_prep import priors_estimate as pe

        out = folder / "argoverse2"
        settings = pe.FitSettings(steps=s.prior_steps, batch_size=512)
        # Degrees 1..6: the loader reads entry d-1 of degree d (5 for 5 s, 6 for 6 s).
        pe.estimate_dataset(
            train_raw, out, "sumo-demo", degrees=range(1, 7), settings=settings, progress=s.progress
        )
        missing = [
            f for f in FAMILIES for k in (5, 6) if not (out / f / f"{f}_{k}s.json").is_file()
        ]
        if missing:
            raise DemoError(
                f"priors: the training scenes have no windows for {sorted(set(missing))}"
                f" (data_prep.priors_estimate.estimate_dataset wrote none); use more "
                f"--scenes or --priors DIR"
            )
        pri = load_priors(folder, "argoverse2")
        return {
            "root": str(folder),
            "sha256": pri.sha256,
            "estimated": True,
            "summary": f"estimated from {train_raw} ({s.prior_steps} Adam steps)",
        }

    return key, run


def stage_shards(
    s: DemoSettings, splits: dict[str, tuple[pathlib.Path, str]], priors_root: pathlib.Path
) -> tuple[dict, Callable]:
    """Shards of every split with the ``python -m data_prep av2`` command (``run_av2``)."""
    from data_prep import scene, shards

    code = shards.code_version(scene.prepare_scenario)["source_sha256"]
    key = {
        "max_agents": s.max_agents,
        "max_map_elements": s.max_map_elements,
        "code": code,
        "splits": sorted(splits),
    }

    def run(folder: pathlib.Path) -> dict:
        from data_prep.__main__ import main as prep_main
        from epd_jax.data import read_manifest

        info = {}
        for name, (raw, split) in splits.items():
            out = folder / name
            argv = [
                "av2",
                "--raw",
                str(raw),
                "--out",
                str(out),
                "--priors",
                str(priors_root),
                "--split",
                split,
                "--workers",
                str(s.workers),
                "--max-agents",
                str(s.max_agents),
                "--max-map-elements",
                str(s.max_map_elements),
                "--shard-size",
                "64",
                "--compression",  # explicit: val / test shards default to zstd (data_prep av2)
                "none",
                "--no-progress",
                "--prepare",
                PREPARE,
            ]
            rc = prep_main(argv)
            if rc != 0:
                raise DemoError(f"shards: `python -m data_prep {' '.join(argv)}` exited with {rc}")
            m = read_manifest(out)
            info[name] = {"dir": str(out), "scenes": m["num_scenes"], "skipped": m["num_skipped"]}
        info["summary"] = ", ".join(f"{k}: {v['scenes']}" for k, v in info.items())
        return info

    return key, run


# --------------------------------------------------------------------------------------------
# Model stages
# --------------------------------------------------------------------------------------------


def config_overrides(s: DemoSettings) -> tuple[str, dict[str, Any]]:
    """The demo's training config: ``smoke``, ``S`` (``small``) or ``base`` (``full``) of
    ``experiments.configs``
    with the demo's record caps, steps, batch, schedule and sampler (dotted overrides)."""
    name = {"smoke": "smoke", "small": "S", "full": "base"}[s.model]
    steps_per_epoch = max(1, s.train_scenes // s.batch_size)
    return name, {
        "data.max_agents": s.max_agents,
        "data.max_map_elements": s.max_map_elements,
        "train.max_steps": s.steps,
        "train.batch_size": s.batch_size,
        "train.steps_per_epoch": steps_per_epoch,
        "train.epochs": max(1, -(-s.steps // steps_per_epoch)),
        "train.warmup_epochs": 1,
        "train.log_every": max(1, min(25, s.steps // 10)),
        "train.eval_every": max(1, s.steps // 4),
        # A few checkpoints (each save costs ~1 s): the last step always saves.
        "train.checkpoint_every": max(1, s.steps // 4) if s.steps >= 8 else s.steps,
        "eval.num_samples": s.num_samples,
        "eval.ddim_steps": s.ddim_steps,
        # The short-budget recipe of BENCHMARKS ("Why the short runs were dispersed"): unit-RMS
        # diffusion units (3 m ~ the RMS of SUMO displacements), v-prediction, and EMA weights
        # for sampling with a horizon of ~1/6 of the run (init weight 0.25 % at 600+ steps).
        "model.x0_scale": DEMO_X0_SCALE,
        "model.prediction": "v",
        "train.ema_decay": ema_decay_for(s.steps),
    }


def ema_decay_for(steps: int) -> float:
    """EMA decay ``1 - 6 / steps`` clipped to [0.9, 0.999] (0.99 at 600 steps, 0.998 at 3000)."""
    return float(min(0.999, max(0.9, 1.0 - 6.0 / steps)))


def model_config(s: DemoSettings):
    from experiments.configs.base import get_config

    name, overrides = config_overrides(s)
    return get_config(name, **overrides)


# --pretrained: a shipped model instead of training one

PUBLISHED_PRIORS = SHARED / "data" / "priors"  # the A2 priors the shipped models were trained with
TRAINING_FLAGS = (
    "--scenes",
    "--steps",
    "--model",
)  # they configure training: not with --pretrained


def pretrained_folder(name: str) -> pathlib.Path:
    """The export folder of ``--pretrained NAME``: a shipped model (``models/NAME``,
    ``epd_jax.checkpoint.resolve``) or the path of an exported model (a folder with ``params/``).

    Raises:
      DemoError: one line naming ``name`` and the shipped models.
    """
    from epd_jax import checkpoint

    path = checkpoint.resolve(name)
    if not (path / "params").is_dir():
        names = ", ".join(checkpoint.shipped_models()) or "none"
        raise DemoError(
            f"--pretrained {name}: not a shipped model nor an exported model's folder (shipped "
            f"models in {checkpoint.MODELS_DIR}: {names})"
        )
    return path


def params_sha256(folder: pathlib.Path) -> str:
    """sha256 of the files of an export's ``params/`` (names and bytes), read without JAX: the
    eval's key, so a replaced model is evaluated again."""
    h = hashlib.sha256()
    root = pathlib.Path(folder) / "params"
    for f in sorted(q for q in root.rglob("*") if q.is_file()):
        h.update(f.relative_to(root).as_posix().encode() + b"\0")
        with open(f, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 24), b""):
                h.update(block)
        h.update(b"\0")
    return h.hexdigest()


def prep_degrees() -> dict[str, int]:
    """The polynomial degrees ``python -m data_prep av2`` prepares shards with when none is given
    (the demo gives none): {hist_degree, fut_degree, map_degree}."""
    from data_prep.__main__ import add_degree_args

    p = argparse.ArgumentParser(add_help=False)
    add_degree_args(p)
    return dict(vars(p.parse_args([])))


def pretrained_settings(s: DemoSettings) -> tuple[DemoSettings, pathlib.Path]:
    """``s`` with the pretrained model's record caps and the priors to prepare its shards with
    (``--priors`` or the published ones), and the model's export folder. Reads the model's saved
    config only (no array).

    Raises:
      DemoError: an unknown model, a model whose polynomial degrees are not the shards', or no
        priors.
    """
    from epd_jax import checkpoint

    folder = pretrained_folder(s.pretrained)
    try:
        cfg = checkpoint.saved_config(folder)
    except checkpoint.CheckpointError as e:
        raise DemoError(f"--pretrained {s.pretrained}: {e}") from e
    for field, degree in prep_degrees().items():
        got = getattr(cfg.model, field)
        if got != degree:
            raise DemoError(
                f"--pretrained {s.pretrained}: the model's model.{field} is {got}, the demo's "
                f"shards are prepared at degree {degree} (`python -m data_prep av2`'s default): "
                f"evaluate it with `python -m experiments.eval` on shards prepared with "
                f"--{field.replace('_', '-')} {got}"
            )
    if s.priors is not None and not pathlib.Path(s.priors).is_dir():
        raise DemoError(f"priors: --priors {s.priors} does not exist")
    priors = s.priors if s.priors is not None else PUBLISHED_PRIORS
    if not pathlib.Path(priors).is_dir():
        raise DemoError(
            f"priors: --pretrained {s.pretrained} prepares its shards with the published A2 "
            f"priors, and {PUBLISHED_PRIORS} does not exist (set EPD_SHARED or give --priors DIR, "
            f"a priors root holding argoverse2/<family>/...)"
        )
    s = dataclasses.replace(
        s,
        priors=pathlib.Path(priors),
        max_agents=cfg.data.max_agents,
        max_map_elements=cfg.data.max_map_elements,
    )
    return s, folder


def model_summary(name: str, folder: pathlib.Path, model) -> dict[str, Any]:
    """What the report says about a pretrained model (from its loaded weights and config)."""
    import jax
    import numpy as np

    from epd_jax import checkpoint

    cfg, m = model.config, model.config.model
    num_params = int(sum(np.size(x) for x in jax.tree.leaves(model.params)))
    readme = pathlib.Path(folder) / "README.md"
    try:  # a shipped model: models/<name>/README.md as written in the repository
        rel = pathlib.Path(folder).resolve().relative_to(checkpoint.MODELS_DIR.resolve().parent)
        where = rel.as_posix()
    except ValueError:
        where = str(folder)
    trained = f", {model.step} steps" if model.step is not None else ""
    return {
        "name": name,
        "folder": str(folder),
        "card": f"{where}/README.md" if readme.is_file() else where,
        "num_params": num_params,
        "config": f"config `{cfg.name}`: width {m.hidden}, {m.num_encoder_layers} map / "
        f"{m.num_denoiser_layers} denoiser layers, {m.representation} representation, "
        f"{m.prediction}-prediction, diffusion units of {m.x0_scale:g} m; trained at "
        f"{cfg.data.max_agents} agents / {cfg.data.max_map_elements} map elements{trained}",
    }


# --------------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------------


def settings_from_args(argv=None) -> DemoSettings:
    p = build_parser()
    return settings_from_namespace(p, p.parse_args(argv))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m experiments.demo", description=__doc__.split("\n\n")[0]
    )
    p.add_argument(
        "--out",
        type=pathlib.Path,
        default=None,
        help="output root (default demo_out; with --pretrained NAME demo_NAME); rerun with the "
        "same --out to resume",
    )
    p.add_argument(
        "--pretrained",
        default=None,
        metavar="NAME",
        help="evaluate a shipped model (models/NAME, e.g. sumo-ref-s) or an exported model's "
        "folder instead of training one: no sumo-train / train stages, published priors unless "
        "--priors, shards at the model's record caps",
    )
    p.add_argument(
        "--scenes",
        type=int,
        default=None,
        help=f"SUMO training scenes (default {DemoSettings.train_scenes}; validation: a "
        f"quarter, at least 2)",
    )
    p.add_argument(
        "--steps",
        type=int,
        default=None,
        help=f"training updates (default {DemoSettings.steps} smoke, {FULL_DEFAULT_STEPS} full)",
    )
    p.add_argument(
        "--model",
        choices=("smoke", "small", "full"),
        default=None,
        help="smoke: width 16; small: width 64 (config S); full: the released "
        "architecture (width 128)",
    )
    p.add_argument(
        "--priors",
        type=pathlib.Path,
        default=None,
        help="priors root (<root>/argoverse2/<family>/...) instead of estimating them (with "
        "--pretrained: instead of the published ones, shared/data/priors)",
    )
    p.add_argument(
        "--workers",
        type=int,
        default=None,
        help=f"processes for SUMO and shard preparation (default {DemoSettings.workers})",
    )
    p.add_argument("--seed", type=int, default=0, help="SUMO seed of the training split")
    p.add_argument(
        "--tiny",
        action="store_true",
        help="the test configuration (4 + 2 scenes, 3 steps; ~2-3 CPU-minutes, nearly "
        "all of it XLA compiles)",
    )
    return cli.add_common_args(p)


def settings_from_namespace(p: argparse.ArgumentParser, a: argparse.Namespace) -> DemoSettings:
    """The settings of parsed arguments (usage errors through ``p.error``). ``--pretrained`` is
    not looked up here (``pretrained_settings`` does it, in ``main`` / ``run_demo``)."""
    if a.pretrained is not None:
        given = [f for f in TRAINING_FLAGS if getattr(a, f[2:]) is not None]
        if given:
            p.error(
                f"--pretrained does not train: {', '.join(given)} configure training "
                f"(--pretrained takes --out, --priors, --workers, --seed and --tiny)"
            )
        if not a.pretrained.strip():
            p.error("--pretrained: expected a model name")
    kw: dict[str, Any] = dict(TINY) if a.tiny else {}
    if a.out is not None:
        out = a.out
    elif a.pretrained is not None:  # not demo_out: a trained demo's stages stay as they are
        out = pathlib.Path(f"demo_{pathlib.Path(a.pretrained).name}")
    else:
        out = pathlib.Path("demo_out")
    kw.update(out=out, seed=a.seed, priors=a.priors, tiny=a.tiny, pretrained=a.pretrained)
    if a.scenes is not None:
        kw.update(train_scenes=a.scenes, val_scenes=max(2, a.scenes // 4))
    for name in ("steps", "model", "workers"):
        if getattr(a, name) is not None:
            kw[name] = getattr(a, name)
    if kw.get("model") == "full" and a.steps is None and not a.tiny:
        kw["steps"] = FULL_DEFAULT_STEPS  # ~6 CPU-s per step at batch 8 (BENCHMARKS below)
    s = DemoSettings(**kw)
    if s.train_scenes < 1 or s.steps < 1:
        p.error("--scenes and --steps must be >= 1")
    return s


def stage_train(
    s: DemoSettings, train_shards: pathlib.Path, val_shards: pathlib.Path
) -> tuple[dict, Callable]:
    """``epd_jax.loop.train_and_evaluate`` on the demo shards (resumes from its own checkpoints)."""
    base, overrides = config_overrides(s)
    key = {"model": s.model, "config": overrides, "val": s.val_during_training}

    def run(folder: pathlib.Path) -> dict:
        from epd_jax import loop

        cfg = model_config(s)
        # The tiny run skips validation during training: one compile less.
        res = loop.train_and_evaluate(
            cfg,
            train_shards,
            val_shards if s.val_during_training else None,
            folder,
            resume=True,
            progress=s.progress,
        )
        metrics = [json.loads(line) for line in (folder / "metrics.jsonl").read_text().splitlines()]
        losses = [m for m in metrics if "loss" in m]
        vals = [m for m in metrics if "val_loss" in m]
        info = {
            "workdir": str(folder),
            "export": str(res.export),
            "config": base,
            "params": res.num_params,
            "steps": s.steps,
            "batch_size": s.batch_size,
            "first_loss": losses[0]["loss"] if losses else None,
            "last_loss": losses[-1]["loss"] if losses else None,
            "last_val": vals[-1] if vals else None,
            "summary": f"{base} model ({res.num_params:,} parameters, width "
            f"{cfg.model.hidden}), {s.steps} steps of batch {s.batch_size}",
        }
        return info

    return key, run


def stage_eval(
    s: DemoSettings,
    export: pathlib.Path,
    shard_dirs: dict[str, pathlib.Path],
    pretrained: str | None = None,
) -> tuple[dict, Callable]:
    """``epd_jax.evaluate.evaluate`` of the trained model (its exported weights and settings), or
    of the ``pretrained`` model at ``export``, and the constant-velocity and logged-replay
    baselines on every evaluation split."""
    key: dict[str, Any] = {
        "num_samples": s.num_samples,
        "ddim_steps": s.ddim_steps,
        "splits": sorted(shard_dirs),
    }
    if pretrained is not None:  # a replaced model (other weights, same name) is evaluated again
        key.update(pretrained=pretrained, params_sha256=params_sha256(export))

    def run(folder: pathlib.Path) -> dict:
        from epd_jax import checkpoint, outputs, plots
        from epd_jax import evaluate as ev_lib
        from epd_jax.config import replace

        model = checkpoint.load_model(export)
        ecfg = replace(
            model.config.eval,
            baselines=("cv", "replay"),
            batch_size=s.eval_batch_size,
            seed=s.seed,
            plots=s.plots,
        )
        info: dict[str, Any] = {"params": {"params": str(export), "from": model.source}}
        if pretrained is not None:
            info["model"] = model_summary(pretrained, export, model)
        for name, shards_dir in shard_dirs.items():
            t0 = time.perf_counter()
            summary = ev_lib.evaluate(
                shards_dir,
                model,
                ecfg,
                out=folder / name,
                progress=s.progress,
                plot=plots.plot_predictions,
            )
            outputs.write_text(folder / name / "report.md", ev_lib.markdown(summary))
            summary.pop("rows", None)
            info[name] = {
                "dir": str(folder / name),
                "num_scenes": summary["num_scenes"],
                "predictors": summary["predictors"],
                "seconds": time.perf_counter() - t0,
            }
        info["summary"] = ", ".join(f"{n}: {info[n]['num_scenes']} scenes" for n in shard_dirs)
        return info

    return key, run


def _fmt(stat: dict | None, digits: int = 3) -> str:
    mean = (stat or {}).get("mean")
    if not isinstance(mean, (int, float)) or not math.isfinite(mean):
        return "–"
    return f"{mean:.{digits}f} ± {stat['std']:.{digits}f}"


REPORT_FIELDS = (
    ("realism_meta_metric", "Realism meta"),
    ("kinematic_metrics", "Kinematic"),
    ("interactive_metrics", "Interactive"),
    ("map_based_metrics", "Map"),
    ("min_ade", "minADE (m)"),
    ("min_fde", "minFDE (m)"),
)
SPLIT_TITLES = {
    "sumo-val": "SUMO validation (unseen network)",
    "sensor": "AV2 sensor logs (real, converted)",
    "a2-real": "Real Argoverse 2 scenario",
}


def write_report(s: DemoSettings, r: "Runner", folder: pathlib.Path) -> pathlib.Path:
    """``folder/report.md``: settings, stages, training, one results table per split, plots."""
    from epd_jax import outputs

    res = r.results
    ev = res["eval"].info
    tr = res["train"].info if "train" in res else {}  # none with --pretrained
    pm = ev.get("model") if s.pretrained else None
    if pm is not None:
        configuration = (
            f"Configuration: pretrained `{s.pretrained}`, no training"
            f"{' (tiny evaluation settings)' if s.tiny else ''}; SUMO {s.val_scenes} validation "
            f"scenes on `{s.val_network}` (seed {s.seed + 1}); record caps {s.max_agents} agents "
            f"/ {s.max_map_elements} map elements (the model's)."
        )
    else:
        configuration = (
            f"Configuration: {'tiny (test)' if s.tiny else 'default'}; SUMO "
            f"{s.train_scenes} training scenes on `{s.train_network}` (seed {s.seed}), "
            f"{s.val_scenes} validation scenes on `{s.val_network}` (seed {s.seed + 1}); record "
            f"caps {s.max_agents} agents / {s.max_map_elements} map elements."
        )
    lines = [
        "# EP-Diffuser demo report",
        "",
        configuration,
        "",
        "## Stages",
        "",
        "| Stage | Wall (s) | CPU (s) | This run | What |",
        "|---|---|---|---|---|",
    ]
    for name, st in res.items():
        if name == "report":
            continue
        lines.append(
            f"| {name} | {st.seconds:.1f} | {st.cpu_seconds:.1f} | "
            f"{'reused' if st.skipped else 'ran'} | {st.info.get('summary', '')} |"
        )
    pri = res["priors"].info
    lines += ["", "## Model", ""]
    if pm is not None:
        lines += [
            f"- pretrained `{pm['name']}` (from {pm['card']}): {pm['num_params']:,} parameters, "
            f"{pm['config']}. Not trained by this run (the stages sumo-train and train were "
            f"skipped).",
        ]
    elif tr:
        lines += [
            f"- {tr['summary']}. This is a reduced budget (the paper trains the width-128 model "
            f"for 64 epochs on 200k scenes): expect a model that has learned the scale of "
            f"motion, not a competitive one.",
            f'- Recipe (options of ours, README "Training"): v-prediction, diffusion units of '
            f"{DEMO_X0_SCALE:g} m, EMA decay {ema_decay_for(s.steps):g} (EMA weights sampled); "
            f"the loss below is the cumulative MSE of v.",
            f"- Training loss {tr['first_loss']:.4f} (first logged step) -> "
            f"{tr['last_loss']:.4f} (last)."
            if tr.get("first_loss") is not None
            else "- Training loss: not logged.",
        ]
    lines += [
        f"- Priors: {'estimated from the SUMO training scenes' if pri['estimated'] else 'given'}"
        f" (`{pri['root']}`, sha256 {pri['sha256'][:12]}).",
        f"- Evaluation: {s.num_samples} DDIM samples ({s.ddim_steps} steps) per scene, "
        f"post-processed, WOSAC 2024 metric; baselines constant velocity and logged replay "
        f"(references, not bounds: a model can score above the replay).",
        "",
    ]
    if tr.get("last_val"):
        lv = tr["last_val"]
        lines.append(
            "- Last validation monitor: "
            + ", ".join(f"{k} {v:.3f}" for k, v in lv.items() if k != "step")
            + f" (step {lv.get('step')})."
        )
        lines.append("")
    lines += ["## Results", ""]
    for split in (n for n in ("sumo-val", "sensor", "a2-real") if n in ev):
        e = ev[split]
        lines += [
            f"### {SPLIT_TITLES[split]}",
            "",
            f"{e['num_scenes']} scenes; full per-scene rows: `{e['dir']}/per_scenario.jsonl`,"
            f" the eval helper's table: `{e['dir']}/report.md`.",
            "",
            "| Method | " + " | ".join(h for _, h in REPORT_FIELDS) + " |",
            "|---" * (len(REPORT_FIELDS) + 1) + "|",
        ]
        for pred in ("model", "constant_velocity", "logged_replay"):
            if pred in e["predictors"]:
                p = e["predictors"][pred]
                lines.append(
                    f"| {pred} | " + " | ".join(_fmt(p.get(f)) for f, _ in REPORT_FIELDS) + " |"
                )
        pngs = sorted(pathlib.Path(e["dir"]).glob("plots/*.png"))
        if pngs:
            lines += [""] + [f"![{p.stem}]({os.path.relpath(p, folder)})" for p in pngs]
        lines.append("")
    weights = (
        f"- Training curve: `{tr['workdir']}/metrics.jsonl`; checkpoints: "
        f"`{tr['workdir']}/checkpoints/`; exported weights: `{ev['params']['params']}`."
        if tr
        else f"- Weights: `{ev['params']['params']}`."
    )
    raws = [res[n].info["raw"] for n in ("sumo-train", "sumo-val", "sensor") if n in res]
    lines += [
        "## Where to look",
        "",
        f"- Plots: `{res['eval'].folder}/<split>/plots/` (scene overlays and focal-agent "
        f"kinematics of the first scenes of each split).",
        weights,
        "- Scenario folders (A2 format): " + ", ".join(f"`{x}`" for x in raws) + ".",
        f"- Shards and their manifests (skips, fit errors): `{res['shards'].folder}/<split>/`.",
        "- Rerun the same command to reuse every complete stage; change a setting and only "
        "the stages it affects rerun.",
        "",
    ]
    path = folder / "report.md"
    outputs.write_text(path, "\n".join(lines))
    return path


def stage_report(s: DemoSettings, r: "Runner") -> tuple[dict, Callable]:
    key: dict[str, Any] = {"tiny": s.tiny}
    if s.pretrained is not None:
        key["pretrained"] = s.pretrained

    def run(folder: pathlib.Path) -> dict:
        path = write_report(s, r, folder)
        return {"report": str(path), "summary": str(path)}

    return key, run


# --------------------------------------------------------------------------------------------
# Orchestration
# --------------------------------------------------------------------------------------------

STAGES = ("sumo-train", "sumo-val", "sensor", "priors", "shards", "train", "eval", "report")


def run_demo(s: DemoSettings, log: Callable[[str], None] = print) -> dict[str, StageResult]:
    """Runs (or resumes) every stage; returns the stage results by name.

    With ``s.pretrained`` the model is that one (``pretrained_settings``): sumo-train and train
    are skipped, the priors are given, the shards are the evaluation splits' at the model's caps.
    """
    export = None
    if s.pretrained is not None:  # before any work: an unknown model, no priors
        s, export = pretrained_settings(s)
    out = pathlib.Path(s.out)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    if export is not None:
        log(
            f"demo: output in {out.resolve()} (pretrained model {s.pretrained} from {export}: no "
            f"training; {s.val_scenes} validation SUMO scenes, record caps {s.max_agents} agents "
            f"/ {s.max_map_elements} map elements{', tiny evaluation' if s.tiny else ''})"
        )
    else:
        log(
            f"demo: output in {out.resolve()} ({'tiny test configuration' if s.tiny else 'default'}"
            f"; {s.train_scenes} training / {s.val_scenes} validation SUMO scenes, {s.model} "
            f"model, {s.steps} steps)"
        )
    r = Runner(out, len(STAGES), log)

    def skip(name: str, why: str) -> None:
        r._k += 1
        log(f"[{r._k}/{r.num_stages}] {name}: {why}, skipped")

    if export is None:
        r.stage("sumo-train", *stage_sumo(s, "train"))
    else:
        skip("sumo-train", f"pretrained model {s.pretrained}")
    r.stage("sumo-val", *stage_sumo(s, "val"))
    eval_splits = {"sumo-val": (pathlib.Path(r.results["sumo-val"].info["raw"]), "val")}
    have_sensor = s.sensor_logs is not None and pathlib.Path(s.sensor_logs).is_dir()
    if have_sensor:
        r.stage("sensor", *stage_sensor(s))
        eval_splits["sensor"] = (pathlib.Path(r.results["sensor"].info["raw"]), "val")
    else:
        skip("sensor", f"no sensor logs at {s.sensor_logs}")
    if s.a2_real is not None and pathlib.Path(s.a2_real).is_dir():
        eval_splits["a2-real"] = (pathlib.Path(s.a2_real), "val")
    else:
        log(f"  (no real A2 scenario at {s.a2_real}: it is left out of the evaluation)")
    if export is None:
        train_raw = pathlib.Path(r.results["sumo-train"].info["raw"])
        r.stage("priors", *stage_priors(s, train_raw), needs=("sumo-train",))
        splits = {"train": (train_raw, "train"), **eval_splits}
    else:  # given priors (the published ones by default): nothing is estimated
        r.stage("priors", *stage_priors(s, pathlib.Path()))
        splits = dict(eval_splits)
    priors_root = pathlib.Path(r.results["priors"].info["root"])
    r.stage(
        "shards",
        *stage_shards(s, splits, priors_root),
        needs=tuple(n for n in ("sumo-train", "sumo-val", "sensor", "priors") if n in r.results),
    )
    sh = r.results["shards"].info
    eval_dirs = {n: pathlib.Path(sh[n]["dir"]) for n in eval_splits}
    if export is None:
        r.stage(
            "train",
            *stage_train(s, pathlib.Path(sh["train"]["dir"]), pathlib.Path(sh["sumo-val"]["dir"])),
            needs=("shards",),
        )
        r.stage(
            "eval",
            *stage_eval(s, pathlib.Path(r.results["train"].info["export"]), eval_dirs),
            needs=("shards", "train"),
        )
    else:
        skip("train", f"pretrained model {s.pretrained}")
        r.stage("eval", *stage_eval(s, export, eval_dirs, s.pretrained), needs=("shards",))
    r.stage("report", *stage_report(s, r), needs=tuple(r.results))
    log(
        f"demo: finished in {time.perf_counter() - t_start:.1f} s; report: "
        f"{(out / 'report' / 'report.md').resolve()}"
    )
    return r.results


def main(argv=None) -> int:
    p = build_parser()
    args = p.parse_args(argv)
    s = settings_from_namespace(p, args)
    cli.setup(args)  # the persistent compilation cache: a rerun or a second demo compiles little
    if s.pretrained is not None:
        try:  # a bad name is a bad argument: one line, exit 2, before any work
            pretrained_folder(s.pretrained)
        except DemoError as e:
            return cli.fail("demo", e, args)
    try:
        run_demo(s)
    except DemoError as e:
        cli.fail("demo", e, args)
        return 1  # a stage failed (its message names it and says why), not a bad argument
    except KeyboardInterrupt:
        print(
            "interrupted: complete stages are kept; rerun the same command to resume",
            file=sys.stderr,
        )
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
