"""Config.to_dict / from_dict: round trips of every config class, refusal of unknown fields
(naming them), dotted overrides and the KEY=VALUE parser."""

from __future__ import annotations

import dataclasses
import json

import pytest

from epd_jax.config import (
    Config,
    ConfigError,
    DiffusionConfig,
    EvalConfig,
    ModelConfig,
    TrainConfig,
    parse_overrides,
    replace,
)
from epd_jax.schema import SceneSizes
from experiments.configs.base import NAMES, get_config

SECTIONS = {
    "model": ModelConfig,
    "diffusion": DiffusionConfig,
    "train": TrainConfig,
    "eval": EvalConfig,
    "data": SceneSizes,
}


def _non_default(cls):
    """An instance of ``cls`` with every scalar field changed from its default."""
    changes = {}
    for f in dataclasses.fields(cls):
        v = f.default
        if isinstance(v, bool):
            changes[f.name] = not v
        elif isinstance(v, int):
            changes[f.name] = v + 1
        elif isinstance(v, float):
            changes[f.name] = v * 1.5 + 0.25
    special = {
        "representation": "sequence",
        "prediction": "v",
        "schedule": "paper_linear",
        "sampler": "ddpm",
        "pl2pl_cap_mode": "fixed",
        "schedule_granularity": "step",
        "wosac_config": "2025",
        "subset": "R20P",
        "baselines": ("cv",),
        "seq_embed_hidden": 96,
        "ema_decay": 0.99,
        "max_steps": 7,
        "steps_per_epoch": 3,
        "eval_every": 11,
    }
    changes.update(
        {k: v for k, v in special.items() if k in {f.name for f in dataclasses.fields(cls)}}
    )
    return cls(**changes)


@pytest.mark.parametrize("name", list(SECTIONS))
def test_every_section_round_trips_through_json(name):
    section = _non_default(SECTIONS[name])
    assert section != SECTIONS[name]()  # the test changes something
    cfg = dataclasses.replace(Config(name="x"), **{name: section})
    back = Config.from_dict(json.loads(json.dumps(cfg.to_dict())))
    assert back == cfg and getattr(back, name) == section


@pytest.mark.parametrize("name", NAMES)
def test_named_configs_round_trip(name):
    cfg = get_config(name)
    assert Config.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg


def test_unknown_fields_are_refused_by_name():
    d = Config().to_dict()
    d["diffusion"]["ddim_steps"] = 10  # a removed field (it was never read)
    with pytest.raises(
        ConfigError,
        match=r"run.json: diffusion: unknown DiffusionConfig "
        r"field\(s\) \['ddim_steps'\]",
    ):
        Config.from_dict(d, "run.json")
    with pytest.raises(ConfigError, match=r"unknown Config field\(s\) \['sample'\]"):
        Config.from_dict({**Config().to_dict(), "sample": {}})
    with pytest.raises(ConfigError, match="prediction must be one of"):
        Config.from_dict({"model": {"prediction": "x"}})


def test_missing_fields_take_defaults():
    assert Config.from_dict({"model": {"hidden": 16}}) == Config(model=ModelConfig(hidden=16))


def test_dotted_overrides_and_parser():
    over = parse_overrides(
        ["train.lr=1e-3", "eval.baselines=cv,replay", "model.prediction=v", "train.ema_decay=None"]
    )
    assert over == {
        "train.lr": 1e-3,
        "eval.baselines": "cv,replay",
        "model.prediction": "v",
        "train.ema_decay": None,
    }
    cfg = replace(Config(), **over)
    assert cfg.eval.baselines == ("cv", "replay") and cfg.train.lr == 1e-3
    with pytest.raises(ConfigError, match="KEY=VALUE"):
        parse_overrides(["train.lr"])
    with pytest.raises(ConfigError, match=r"unknown TrainConfig field\(s\) \['lrr'\]"):
        replace(Config(), **{"train.lrr": 1.0})
    with pytest.raises(ConfigError, match="unknown config section 'sample'"):
        replace(Config(), **{"sample.num_samples": 4})
    with pytest.raises(ConfigError, match=r"unknown \['zzz'\]"):
        replace(Config(), **{"eval.baselines": "zzz"})
