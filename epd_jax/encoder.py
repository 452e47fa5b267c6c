"""EP-Diffuser encoder (reference-notes §4): map tokens with one map-map attention layer, agent condition
tokens (plain embeddings, no attention) and the three relative-pose edge embeddings.

The node-input embeddings follow ``cfg.representation`` (``layers.input_embedding``): Fourier for
the polynomial model, flat MLPs for the Seq-Diffuser ablation (reference-notes §11); all else is shared.

Dense form for ONE scene: edges are (N_dst, N_src) masks with (N_dst, N_src, D) embeddings.
"""

from __future__ import annotations

from typing import Any, Mapping, NamedTuple

import jax
from flax import nnx

from epd_jax import features
from epd_jax.config import ModelConfig
from epd_jax.layers import AttentionLayer, FourierEmbedding, MLPLayer, embed, input_embedding


class EncoderOutput(NamedTuple):
    """Everything the denoiser needs, computed once per scene (a pytree).

    map_tokens (M, D); agent_cond (A, D); r_pl2a (A, M, D) with pl2a_mask (A, M) [dst agent, src map];
    r_a2a (A, A, D) with a2a_mask (A, A) [dst, src].
    """

    map_tokens: jax.Array
    agent_cond: jax.Array
    r_pl2a: jax.Array
    pl2a_mask: jax.Array
    r_a2a: jax.Array
    a2a_mask: jax.Array


class Encoder(nnx.Module):
    """Module names mirror the PyTorch reference (``encoder.*`` in metrics-and-formats-notes torch layout)."""

    def __init__(self, cfg: ModelConfig, *, rngs: nnx.Rngs):
        h, f, eps = cfg.hidden, cfg.num_freq_bands, cfg.layer_norm_eps
        self.cfg = cfg
        self.type_pl_emb = embed(cfg.num_map_types, h, rngs=rngs)
        # Node inputs: Fourier (polynomial) or flat MLP (sequence) embedding, by config.
        self.x_pl_emb = input_embedding(cfg.map_input_dim, cfg, rngs=rngs)
        self.r_pl2pl_emb = FourierEmbedding(5, h, f, eps, rngs=rngs)
        self.r_pl2a_emb = FourierEmbedding(5, h, f, eps, rngs=rngs)
        self.r_a2a_emb = FourierEmbedding(5, h, f, eps, rngs=rngs)
        self.type_a_emb = embed(cfg.num_agent_types, h, rngs=rngs)
        self.x_a_time_emb = MLPLayer(2, h, h, eps, rngs=rngs)
        self.x_a_emb = input_embedding(cfg.hist_input_dim, cfg, rngs=rngs)
        self.pl2pl_layers = nnx.List(
            [
                AttentionLayer(
                    h,
                    cfg.num_heads,
                    cfg.dropout,
                    cfg.ff_multiplier,
                    eps,
                    bipartite=False,
                    rngs=rngs,
                )
                for _ in range(cfg.num_encoder_layers)
            ]
        )

    def map_tokens_pre_attn(self, inputs: Mapping[str, Any]):
        """(M, D) map tokens before the map-map attention."""
        return self.x_pl_emb(inputs["map_input"], [self.type_pl_emb(inputs["map_type"])])

    def agent_condition(self, inputs: Mapping[str, Any]):
        """(A, D) agent condition tokens C_a (history, time window and type embeddings)."""
        cats = [self.x_a_time_emb(inputs["time_window"]), self.type_a_emb(inputs["agent_type"])]
        return self.x_a_emb(inputs["hist_input"], cats)

    def __call__(self, inputs: Mapping[str, Any], *, key=None) -> EncoderOutput:
        """Encodes one scene.

        Args:
          inputs: ``features.model_inputs`` of one scene.
          key: dropout PRNG key, or None for evaluation mode.

        Returns:
          EncoderOutput.
        """
        edges = features.edge_features(inputs, self.cfg)
        x_pl = self.map_tokens_pre_attn(inputs)
        # Map-map and agent-agent features are square: their symmetric dimensions run on the
        # unordered pairs only (FourierEmbedding.embed_dims_pairwise, ~20 % fewer FLOPs).
        sym = features.SYMMETRIC_EDGE_DIMS
        r_pl2pl = self.r_pl2pl_emb.pairwise(edges["pl2pl_feat"], sym)
        keys = [None] * len(self.pl2pl_layers)
        if key is not None:
            keys = list(jax.random.split(key, len(self.pl2pl_layers)))
        for layer, k in zip(self.pl2pl_layers, keys):
            x_pl = layer(x_pl, r_pl2pl, edges["pl2pl_mask"], key=k)
        return EncoderOutput(
            map_tokens=x_pl,
            agent_cond=self.agent_condition(inputs),
            r_pl2a=self.r_pl2a_emb(edges["pl2a_feat"]),
            pl2a_mask=edges["pl2a_mask"],
            r_a2a=self.r_a2a_emb.pairwise(edges["a2a_feat"], sym),
            a2a_mask=edges["a2a_mask"],
        )
