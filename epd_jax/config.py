"""Frozen configuration dataclasses: model, diffusion, training, evaluation, data.

Every shape constant comes from one ``Config``; the shard manifest is checked against ``Config.data``.
Named variants live in ``experiments/configs``; ``replace`` derives small test configs.
``Config.to_dict`` / ``Config.from_dict`` are what checkpoints and exports store and read back.
"""

from __future__ import annotations

import ast
import dataclasses
from typing import Any, Iterable, Mapping

from epd_jax.schema import SceneSizes

PREDICTIONS = ("eps", "v")  # meanings of the network output (ModelConfig.prediction)


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """EP-Diffuser network (reference-notes §3-5, §8). Defaults = the released model (3,000,780 params)."""

    hidden: int = 128
    num_heads: int = 8
    num_freq_bands: int = 64
    num_encoder_layers: int = 1  # map-map attention layers
    num_denoiser_layers: int = 2  # each = pl2a + a2a attention
    dropout: float = 0.1
    ff_multiplier: int = 4
    num_agent_types: int = 10
    num_map_types: int = 4
    hist_degree: int = 5
    fut_degree: int = 6
    map_degree: int = 3
    radius: float = 150.0  # graph radius (m) for pl2a, a2a, pl2pl
    pl2pl_max_neighbors: int = 151  # cap incl. self, then self dropped (reference-notes §4 item 5)
    pl2pl_cap_mode: str = "original"  # "original" (151 incl. self) | "fixed" (exactly 150)
    layer_norm_eps: float = 1e-5
    representation: str = (
        "polynomial"  # "polynomial" | "sequence" (Seq-Diffuser, reference-notes §11)
    )
    fut_steps: int = 60  # steps of the predicted trajectory (0.1 .. 6.0 s)
    hist_steps: int = 50
    # Sequence representation only (reference-notes §11): centreline points per map element, and the
    # width of the first hidden layer of the three flat sequence input embeddings (None: hidden).
    seq_map_points: int = 10
    seq_embed_hidden: int | None = None
    # Units of the diffused variable: the network diffuses x0 / x0_scale and every sample is scaled
    # back. 1.0 = the original (metres, no normalisation anywhere, reference-notes §1.3). The schedule is
    # designed for unit-variance data; a scale near the data's displacement RMS (3.1 m on SUMO)
    # puts it there (EDM's sigma_data). An option of ours; it lives here because it is part of what the trained
    # weights mean (checkpoint metadata carries the model config).
    x0_scale: float = 1.0
    # What the network's output means: "eps" (the original) or "v" (v = sqrt(abar) eps -
    # sqrt(1 - abar) x0; trained on the cumulative MSE of v instead of eps). Ours, as an option: an
    # eps head must reproduce x_t -> eps almost exactly near t = T, where any error reaches the x0
    # estimate divided by sqrt(abar_T) = 0.027 (BENCHMARKS, "Why the short runs were dispersed").
    prediction: str = "eps"

    def __post_init__(self):
        if self.prediction not in PREDICTIONS:
            raise ValueError(
                f"ModelConfig.prediction must be one of {PREDICTIONS}, got {self.prediction!r}"
            )
        if not (self.x0_scale > 0 and self.x0_scale < float("inf")):
            raise ValueError(
                f"ModelConfig.x0_scale must be a positive finite number of metres, "
                f"got {self.x0_scale!r}"
            )

    # Sizes depend on the representation: ``epd_jax.representation`` decides them (imported here,
    # not at the top, because it imports the feature code that imports this module).
    @property
    def x_dim(self) -> int:
        """Size of the diffused variable per agent (12 polynomial at degree 6, 120 sequence)."""
        from epd_jax import representation

        return representation.of(self).x_dim

    @property
    def hist_input_dim(self) -> int:
        """Size of the history input per agent (10 polynomial, 98 sequence)."""
        from epd_jax import representation

        return representation.of(self).hist_input_dim

    @property
    def map_input_dim(self) -> int:
        """Size of the map input per element (6 polynomial, 18 sequence)."""
        from epd_jax import representation

        return representation.of(self).map_input_dim


@dataclasses.dataclass(frozen=True)
class DiffusionConfig:
    """Noise schedule and sampler (reference-notes §6)."""

    num_train_timesteps: int = 1000  # schedule has num_train_timesteps + 1 entries, indexed by t
    beta_start: float = 1e-4
    beta_end: float = 0.02
    schedule: str = "scaled_linear"  # "scaled_linear" (code) | "paper_linear" (paper table)
    train_t_min: int = 1
    train_t_max: int = 999  # inclusive
    eta: float = 0.0
    sampler: str = "ddim"  # "ddim" | "ddpm"


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Optimisation (reference-notes §7)."""

    batch_size: int = 32
    epochs: int = 64
    steps_per_epoch: int | None = None  # None: derived from the dataset size
    # Size buckets (epd_jax.buckets): at most this many padded shapes chosen from the training
    # data, one compile each; None: every batch at the shard caps (the original's single shape).
    size_buckets: int | None = None
    max_steps: int | None = None  # stop early (smoke runs, benchmarks)
    lr: float = 5e-4
    warmup_epochs: int = 10
    warmup_start_factor: float = 0.1
    lr_floor: float = 1e-8
    weight_decay: float = 0.0
    b1: float = 0.9
    b2: float = 0.999
    adam_eps: float = 1e-8
    schedule_granularity: str = "epoch"  # "epoch" (original) | "step"
    ema_decay: float | None = None  # None: no EMA (the original)
    # (t, eps) draws per agent sharing one encoder pass (1: the original; train.scene_loss_terms)
    noise_draws: int = 1
    seed: int = 2024
    log_every: int = 50
    eval_every: int | None = None  # steps; None: once per epoch
    checkpoint_every: int = 1000
    keep_checkpoints: int = 3


WOSAC_CONFIGS = ("2024", "2025")  # realism metric configurations (epd_jax.metrics.config)
BASELINE_NAMES = ("cv", "replay", "noise")  # epd_jax.baselines: constant velocity, log, log + noise


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """Sampling and scoring settings of evaluation, sweeps, ablations and the demo (reference-notes §9).

    Attributes:
      num_samples: S futures per scene (WOSAC scores 32).
      ddim_steps: K reverse steps (a divisor of ``num_train_timesteps``).
      postprocess: reference-notes §9.2 post-processing of the model's samples.
      wosac_config: realism metric configuration, "2024" (the paper's) or "2025".
      subset: "all", "R20P", "C500" or an id-list file.
      baselines: reference predictors scored beside the model (names of ``BASELINE_NAMES``).
      batch_size: scenes per sampler call.
      seed: sampler / noise-baseline / R20P seed.
      plots: scenes drawn (the first ones).
    """

    num_samples: int = 32
    ddim_steps: int = 10
    postprocess: bool = True
    wosac_config: str = "2024"
    subset: str = "all"
    baselines: tuple[str, ...] = BASELINE_NAMES
    batch_size: int = 8
    seed: int = 0
    plots: int = 2
    # Size buckets for sampling (epd_jax.buckets): each batch padded to the smallest of at most
    # this many shapes chosen from the evaluated scenes; a scene's samples do not depend on it
    # (per-agent noise). None: every batch at the shard caps.
    size_buckets: int | None = 4

    def __post_init__(self):
        if isinstance(self.baselines, str):  # "--set eval.baselines=cv,replay"
            object.__setattr__(
                self, "baselines", tuple(b.strip() for b in self.baselines.split(",") if b.strip())
            )
        else:
            object.__setattr__(self, "baselines", tuple(self.baselines))
        unknown = sorted(set(self.baselines) - set(BASELINE_NAMES))
        if unknown:
            raise ValueError(
                f"EvalConfig.baselines: unknown {unknown}; choose from {list(BASELINE_NAMES)}"
            )
        if str(self.wosac_config) not in WOSAC_CONFIGS:
            raise ValueError(
                f"EvalConfig.wosac_config must be one of {WOSAC_CONFIGS}, got {self.wosac_config!r}"
            )
        object.__setattr__(self, "wosac_config", str(self.wosac_config))
        if self.num_samples < 1 or self.ddim_steps < 1 or self.batch_size < 1:
            raise ValueError("EvalConfig: num_samples, ddim_steps and batch_size must be >= 1")


class ConfigError(ValueError):
    """A config dict does not match the config classes (unknown or mistyped field, named)."""


@dataclasses.dataclass(frozen=True)
class Config:
    """Everything a run is: the model, the diffusion process, training, evaluation and the scene
    sizes. Saved with every checkpoint and export (``to_dict``) and read back whole
    (``from_dict``), so a loaded model is sampled and scored with the settings it was trained with.
    """

    name: str = "base"
    model: ModelConfig = ModelConfig()
    diffusion: DiffusionConfig = DiffusionConfig()
    train: TrainConfig = TrainConfig()
    eval: EvalConfig = EvalConfig()
    data: SceneSizes = SceneSizes()

    def to_dict(self) -> dict[str, Any]:
        """Nested plain dict (JSON-able: tuples become lists)."""
        return json_safe(dataclasses.asdict(self))

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], where: str = "config") -> "Config":
        """Inverse of ``to_dict``. Missing fields take their defaults; an unknown field anywhere is
        refused with a ``ConfigError`` naming it and ``where`` (the file it came from)."""
        return _from_dict(cls, d, where)


def json_safe(obj):
    """Tuples -> lists, recursively (what JSON gives back)."""
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    return obj


def _from_dict(cls, d, where: str):
    if not isinstance(d, Mapping):
        raise ConfigError(f"{where}: expected a mapping for {cls.__name__}, got {type(d).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - set(fields))
    if unknown:
        raise ConfigError(
            f"{where}: unknown {cls.__name__} field(s) {unknown} (known: {sorted(fields)})"
        )
    kwargs = {}
    for name, value in d.items():
        default = fields[name].default
        if dataclasses.is_dataclass(default):
            kwargs[name] = _from_dict(type(default), value, f"{where}: {name}")
        elif isinstance(default, tuple) and isinstance(value, list):
            kwargs[name] = tuple(value)
        else:
            kwargs[name] = value
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{where}: {e}") from e


def replace(cfg, **changes):
    """``dataclasses.replace`` that also accepts dotted keys: ``replace(cfg, **{"model.hidden": 16})``."""
    nested: dict[str, dict[str, Any]] = {}
    flat: dict[str, Any] = {}
    for key, value in changes.items():
        if "." in key:
            head, rest = key.split(".", 1)
            nested.setdefault(head, {})[rest] = value
        else:
            flat[key] = value
    for head, sub in nested.items():
        if not hasattr(cfg, head) or not dataclasses.is_dataclass(getattr(cfg, head)):
            raise ConfigError(
                f"unknown config section {head!r} in override {head}.{next(iter(sub))}"
            )
        flat[head] = replace(getattr(cfg, head), **sub)
    known = {f.name for f in dataclasses.fields(cfg)}
    unknown = sorted(set(flat) - known)
    if unknown:
        raise ConfigError(f"unknown {type(cfg).__name__} field(s) {unknown}")
    try:
        return dataclasses.replace(cfg, **flat)
    except (TypeError, ValueError) as e:
        if isinstance(e, ConfigError):
            raise
        raise ConfigError(str(e)) from e


def parse_overrides(items: Iterable[str]) -> dict[str, Any]:
    """``["train.lr=1e-3", "model.representation=sequence"]`` -> dotted-key overrides for ``replace``.

    Values are Python literals when they parse as one (numbers, None, True, tuples), else strings.

    Raises:
      ConfigError: an item without ``=``.
    """
    out: dict[str, Any] = {}
    for item in items:
        if "=" not in item:
            raise ConfigError(f"--set expects KEY=VALUE, got {item!r}")
        k, v = item.split("=", 1)
        try:
            out[k.strip()] = ast.literal_eval(v)
        except (ValueError, SyntaxError):
            out[k.strip()] = v
    return out


def eval_overrides(flags: Mapping[str, Any], set_items: Iterable[str]) -> dict[str, Any]:
    """EvalConfig field overrides of a command: its flags (``None``: not given) and its
    ``--set eval.KEY=VALUE`` items. Anything but ``eval.*`` is refused: a loaded model keeps the
    settings it was trained with.

    Returns:
      {field: value} (without the ``eval.`` prefix), flags first, ``--set`` last.

    Raises:
      ConfigError: a ``--set`` key outside ``eval``.
    """
    extra = parse_overrides(set_items)
    bad = sorted(k for k in extra if not k.startswith("eval."))
    if bad:
        raise ConfigError(
            f"--set {bad}: evaluation overrides only (eval.*); the model's other settings are "
            "those it was trained with"
        )
    out = {k: v for k, v in flags.items() if v is not None}
    out.update({k.split(".", 1)[1]: v for k, v in extra.items()})
    return out


def overrides_line(prog: str, over: Mapping[str, Any]) -> str | None:
    """The line a command prints when it overrides the saved evaluation settings (None: none)."""
    if not over:
        return None
    items = ", ".join(f"{k}={v!r}" for k, v in over.items())
    return f"{prog}: overriding the saved evaluation settings: {items}"
