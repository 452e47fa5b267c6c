"""The EP-Diffuser network (reference-notes §3-5, §8): ``EPDiffuser(cfg, rngs)`` with ``encode`` /
``denoise`` for one scene, and ``prepare`` / ``denoise_cached`` for the fast sampler.

Callers vmap over scenes and jit (train.py, sampler.py). Dropout keys: pass a PRNG key (one per
scene under vmap) or an ``nnx.Rngs``; ``deterministic=True`` disables dropout.
"""

from __future__ import annotations

from typing import Any, Mapping

import jax
from flax import nnx

from epd_jax.config import ModelConfig
from epd_jax.denoiser import Denoiser, DenoiserCache
from epd_jax.encoder import Encoder, EncoderOutput

__all__ = ["EPDiffuser", "EncoderOutput", "DenoiserCache", "count_params"]


def _dropout_key(deterministic: bool, rate: float, rngs, where: str):
    """The dropout key for one call, or None in evaluation mode."""
    if deterministic or rate <= 0.0:
        return None
    if rngs is None:
        raise ValueError(
            f"EPDiffuser.{where}: deterministic=False needs rngs (a PRNG key or nnx.Rngs)"
        )
    if isinstance(rngs, nnx.Rngs):
        return rngs.dropout() if "dropout" in rngs else rngs()
    return rngs


class EPDiffuser(nnx.Module):
    """EP-Diffuser: encoder + denoiser (3,000,780 parameters with the default ModelConfig)."""

    def __init__(self, cfg: ModelConfig, rngs: nnx.Rngs):
        self.cfg = cfg
        self.encoder = Encoder(cfg, rngs=rngs)
        self.denoiser = Denoiser(cfg, rngs=rngs)

    def encode(
        self,
        inputs: Mapping[str, Any],
        *,
        deterministic: bool,
        rngs: nnx.Rngs | jax.Array | None = None,
    ) -> EncoderOutput:
        """Encodes one scene (``features.model_inputs`` output) -> EncoderOutput."""
        key = _dropout_key(deterministic, self.cfg.dropout, rngs, "encode")
        return self.encoder(inputs, key=key)

    def denoise(
        self,
        enc: EncoderOutput,
        x_t,
        t,
        *,
        deterministic: bool,
        rngs: nnx.Rngs | jax.Array | None = None,
    ):
        """Predicted noise (S, A, X) for x_t (S, A, X) at integer steps t (S, A)."""
        key = _dropout_key(deterministic, self.cfg.dropout, rngs, "denoise")
        return self.denoiser(enc, x_t, t, key=key)

    def prepare(self, enc: EncoderOutput) -> DenoiserCache:
        """Denoiser constants over samples and DDIM steps (evaluation mode)."""
        return self.denoiser.prepare(enc)

    def denoise_cached(self, cache: DenoiserCache, x_t, t):
        """``denoise(enc, x_t, t, deterministic=True)`` from a ``prepare``d cache."""
        return self.denoiser.call_cached(cache, x_t, t)


def count_params(module: nnx.Module) -> int:
    """Number of scalar parameters of a module."""
    return sum(int(p.size) for p in jax.tree.leaves(nnx.state(module, nnx.Param)))
