"""EP-Diffuser denoiser (reference-notes §5): step + sample embedding fused with the agent condition token,
then ``num_denoiser_layers`` x (map->agent, agent->agent) attention, then the output MLP.

S samples of one scene share the map tokens, edge embeddings and masks (leading sample axis).
``prepare`` / ``call_cached`` precompute everything that is constant over samples and DDIM steps.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import nnx

from epd_jax.config import ModelConfig
from epd_jax.encoder import EncoderOutput
from epd_jax.layers import AttentionLayer, MLPLayer, input_embedding, project_edges_shared


class DenoiserCache(NamedTuple):
    """Per-scene constants of the denoiser (pytree; tuples have one entry per denoiser layer).

    agent_cond (A, D); pl2a_kf, pl2a_vf: (A, H, M, hd) map-token keys/values plus the edge terms
    (``AttentionLayer.fuse_shared_src``); a2a_kr, a2a_vr: (A, H, A, hd) edge projections
    (``AttentionLayer.edge_major`` layout); pl2a_mask (A, M), a2a_mask (A, A).
    """

    agent_cond: jax.Array
    pl2a_kf: tuple
    pl2a_vf: tuple
    a2a_kr: tuple
    a2a_vr: tuple
    pl2a_mask: jax.Array
    a2a_mask: jax.Array


class Denoiser(nnx.Module):
    """Module names mirror the PyTorch reference (``denoiser.*`` in metrics-and-formats-notes torch layout)."""

    def __init__(self, cfg: ModelConfig, *, rngs: nnx.Rngs):
        h, eps = cfg.hidden, cfg.layer_norm_eps
        self.num_train_timesteps = 1000.0  # t is fed as t / 1000 (reference-notes §5 item 1)
        self.t_embed = MLPLayer(1, h, h, eps, rngs=rngs)
        self.sample_embed = input_embedding(cfg.x_dim, cfg, rngs=rngs)  # Fourier or flat MLP

        def attn(bipartite):
            return AttentionLayer(
                h,
                cfg.num_heads,
                cfg.dropout,
                cfg.ff_multiplier,
                eps,
                bipartite=bipartite,
                rngs=rngs,
            )

        self.pl2a_attn_layers = nnx.List([attn(True) for _ in range(cfg.num_denoiser_layers)])
        self.a2a_attn_layers = nnx.List([attn(False) for _ in range(cfg.num_denoiser_layers)])
        self.output_layer = MLPLayer(h, h, cfg.x_dim, eps, rngs=rngs)

    def step_embedding(self, t):
        """(S, A) integer steps -> (S, A, D)."""
        tt = t.astype(jnp.float32)[..., None] / self.num_train_timesteps
        return self.t_embed(tt)

    def embed(self, x_t, t, agent_cond):
        """Fused input tokens: FourierEmbedding(x_t; [step emb]) + C_a -> (S, A, D)."""
        y = self.sample_embed(x_t, [self.step_embedding(t)])
        return y + agent_cond[None]

    def __call__(self, enc: EncoderOutput, x_t, t, *, key=None):
        """Predicted noise.

        Args:
          enc: encoder output of the scene.
          x_t: (S, A, X) noisy diffused variable; t: (S, A) integer steps.
          key: dropout PRNG key or None (evaluation mode).

        Returns:
          (S, A, X) predicted noise.
        """
        n = len(self.pl2a_attn_layers)
        keys = [None] * (2 * n)
        if key is not None:
            keys = list(jax.random.split(key, 2 * n))
        y = self.embed(x_t, t, enc.agent_cond)
        for l in range(n):
            y = self.pl2a_attn_layers[l](
                y, enc.r_pl2a, enc.pl2a_mask, x_src=enc.map_tokens, key=keys[2 * l]
            )
            y = self.a2a_attn_layers[l](y, enc.r_a2a, enc.a2a_mask, key=keys[2 * l + 1])
        return self.output_layer(y)

    def prepare(self, enc: EncoderOutput) -> DenoiserCache:
        """Precomputes the sample- and step-independent projections (evaluation mode)."""
        pk, pv, akr, avr = [], [], [], []
        pl2a_edges = project_edges_shared(list(self.pl2a_attn_layers), enc.r_pl2a)
        a2a_edges = project_edges_shared(list(self.a2a_attn_layers), enc.r_a2a)
        for pl2a, a2a, (pkr, pvr), (kr, vr) in zip(
            self.pl2a_attn_layers, self.a2a_attn_layers, pl2a_edges, a2a_edges
        ):
            kf, vf = pl2a.fuse_shared_src(*pl2a.project_src(enc.map_tokens), pkr, pvr)
            pk.append(kf), pv.append(vf)
            akr.append(a2a.edge_major(kr)), avr.append(a2a.edge_major(vr))
        return DenoiserCache(
            enc.agent_cond,
            tuple(pk),
            tuple(pv),
            tuple(akr),
            tuple(avr),
            enc.pl2a_mask,
            enc.a2a_mask,
        )

    def call_cached(self, cache: DenoiserCache, x_t, t):
        """Same as ``__call__`` in evaluation mode, from a ``prepare``d cache. (S, A, X) -> (S, A, X)."""
        y = self.embed(x_t, t, cache.agent_cond)
        for l, (pl2a, a2a) in enumerate(zip(self.pl2a_attn_layers, self.a2a_attn_layers)):
            y = pl2a.attend_fused(y, cache.pl2a_kf[l], cache.pl2a_vf[l], cache.pl2a_mask)
            y = a2a.attend_self_cached(y, cache.a2a_kr[l], cache.a2a_vr[l], cache.a2a_mask)
        return self.output_layer(y)
