"""Named configurations: ``get_config(name)`` -> ``epd_jax.config.Config``.

* ``base``: the paper's / released model as trained (reference-notes §7): width 128, 8 heads, 64 bands,
  1 encoder + 2 denoiser layers (3,000,780 parameters), batch 32, 64 epochs, AdamW 5e-4 with the
  per-epoch warmup + cosine schedule, dropout 0.1, no EMA.
* ``S``: a small variant (width 64, 4 heads, 32 bands) for quick experiments.
* ``smoke``: tiny (width 16, 2 heads, 4 bands, 1 denoiser layer), batch 4, 20 steps on any data set (2 epochs of 10 steps), frequent
  logs/checkpoints: for tests and the end-to-end demo; runs in seconds after compiling.

Dotted overrides (``"train.lr": 1e-3``) are applied last: ``get_config("S", **{"train.lr": 1e-3})``.
"""

from __future__ import annotations

from epd_jax.config import Config, replace

_VARIANTS = {
    "base": {},
    "S": {"model.hidden": 64, "model.num_heads": 4, "model.num_freq_bands": 32},
    "smoke": {
        "model.hidden": 16,
        "model.num_heads": 2,
        "model.num_freq_bands": 4,
        "model.num_denoiser_layers": 1,
        "train.batch_size": 4,
        # 20 updates whatever the data size (2 epochs of 10 steps; the data cycles as needed).
        "train.steps_per_epoch": 10,
        "train.epochs": 2,
        "train.warmup_epochs": 1,
        "train.max_steps": 20,
        "train.log_every": 5,
        "train.checkpoint_every": 10,
        "train.keep_checkpoints": 2,
        "eval.num_samples": 4,
        "eval.ddim_steps": 5,
    },
}

NAMES = tuple(_VARIANTS)


def get_config(name: str = "base", **overrides) -> Config:
    """The named config with dotted-key overrides applied."""
    if name not in _VARIANTS:
        raise ValueError(f"unknown config {name!r}; choose one of {NAMES}")
    cfg = replace(Config(name=name), **_VARIANTS[name])
    return replace(cfg, **overrides) if overrides else cfg
