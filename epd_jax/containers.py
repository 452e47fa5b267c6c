"""Typed containers of what the compiled functions pass around: the model inputs they build and the
sampler's outputs.

Both are ``flax.struct`` dataclasses (pytrees: they go through ``jit``, ``vmap``, ``device_get``
as they are), with every field's shape in its comment; ``...`` is the leading scene axis (B) of a
batch, absent for one scene. Optional fields are None when absent. Read access by name is kept
(``x["agent_pos"]``, ``"cps" in x``, ``x.get(k)``, ``x.items()``) because the network, the metrics
and the tests read these by name; the names are the fields. ``ModelInputs.check`` asserts every
shape and dtype with chex (at trace time inside jit).

Dimension letters: A agents, M map elements, S samples, P future control points, T future steps,
TF logged future steps, K DDIM steps, X diffused size (``ModelConfig.x_dim``).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import chex
import flax.struct
import jax.numpy as jnp


class _ByName:
    """Read access by field name; None fields count as absent."""

    def __getitem__(self, key: str):
        value = getattr(self, key, None) if key in self.names() else None
        if value is None:
            raise KeyError(key)
        return value

    def get(self, key: str, default=None):
        value = getattr(self, key, None) if key in self.names() else None
        return default if value is None else value

    def __contains__(self, key) -> bool:
        return key in self.names() and getattr(self, key) is not None

    def keys(self) -> list[str]:
        return [n for n in self.names() if getattr(self, n) is not None]

    def items(self) -> list[tuple[str, Any]]:
        return [(k, getattr(self, k)) for k in self.keys()]

    def to_dict(self) -> dict[str, Any]:
        return dict(self.items())

    @classmethod
    def names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in dataclasses.fields(cls))


@flax.struct.dataclass
class ModelInputs(_ByName):
    """Network inputs and diffusion targets (``features.model_inputs`` keys; scene frame)."""

    agent_pos: Any  # (..., A, 2) f32 measured current position
    agent_heading: Any  # (..., A) f32 measured current heading
    agent_valid: Any  # (..., A) bool slot holds an agent
    agent_current: Any  # (..., A) bool valid and observed at the current step
    agent_type: Any  # (..., A) int32 AGENT_TYPES index (padding 0)
    time_window: Any  # (..., A, 2) f32 first / last observed history time
    hist_input: Any  # (..., A, hist_input_dim) f32 agent-frame history differences
    map_pos: Any  # (..., M, 2) f32 element reference position
    map_heading: Any  # (..., M) f32 element reference heading
    map_valid: Any  # (..., M) bool
    map_type: Any  # (..., M) int32 MAP_TYPES index (padding 0)
    map_input: Any  # (..., M, map_input_dim) f32 element-frame centreline differences
    x0: Any  # (..., A, X) f32 the diffused variable (agent frame, metres)
    loss_mask: Any  # (..., A) bool current, fully observed future, valid
    fut_target: Any = None  # (..., A, TF, 2) f32 agent-frame logged future (monitor only)
    fut_mask: Any = None  # (..., A, TF) bool (monitor only)
    is_focal: Any = None  # (..., A) bool (monitor only)
    global_origin: Any = None  # (..., 2) f32 scene -> global translation (sampler only)
    global_theta: Any = None  # (...) f32 scene -> global rotation (sampler only)

    def check(self, model_cfg) -> None:
        """chex shape and dtype assertions of a batch (leading B) against the model's sizes; a
        mismatch (inputs built for another representation or degree) raises naming the field."""
        b, a = self.agent_pos.shape[:2]
        m = self.map_pos.shape[1]
        f32, i32, bl = jnp.float32, jnp.int32, jnp.bool_
        spec = {
            "agent_pos": ((b, a, 2), f32),
            "agent_heading": ((b, a), f32),
            "agent_valid": ((b, a), bl),
            "agent_current": ((b, a), bl),
            "agent_type": ((b, a), i32),
            "time_window": ((b, a, 2), f32),
            "hist_input": ((b, a, model_cfg.hist_input_dim), f32),
            "map_pos": ((b, m, 2), f32),
            "map_heading": ((b, m), f32),
            "map_valid": ((b, m), bl),
            "map_type": ((b, m), i32),
            "map_input": ((b, m, model_cfg.map_input_dim), f32),
            "x0": ((b, a, model_cfg.x_dim), f32),
            "loss_mask": ((b, a), bl),
        }
        for key, (shape, dtype) in spec.items():
            try:
                chex.assert_shape(getattr(self, key), shape)
                chex.assert_type(getattr(self, key), dtype)
            except AssertionError as e:
                raise AssertionError(f"model input {key!r}: {e}") from None


@flax.struct.dataclass
class SampleOutputs(_ByName):
    """Sampled futures in three frames (``sampler.make_sample_fn``; leading (B, S) in a batch)."""

    traj_agent: Any  # (..., A, T, 2) f32 positions in each agent's frame
    vel_agent: Any  # (..., A, T, 2) f32 m/s
    heading_agent: Any  # (..., A, T) f32 rad
    traj_scene: Any  # (..., A, T, 2) f32 scene frame
    vel_scene: Any  # (..., A, T, 2)
    heading_scene: Any  # (..., A, T)
    traj_global: Any  # (..., A, T, 2) f32 global frame (float32: use evaluate for float64)
    vel_global: Any  # (..., A, T, 2)
    heading_global: Any  # (..., A, T)
    x0: Any  # (..., A, X) f32 sampled diffused variable (metres)
    cps: Any = None  # (..., A, P, 2) f32 agent-frame control points, c0 = 0 (polynomial only)
    trace: Any = None  # dict of (B, K, ...) t, t_prev, x_in, eps, x_out (``trace=True`` only)
