"""Building blocks of EP-Diffuser in Flax NNX (reference-notes §3): FourierEmbedding, MLPLayer and the
QCNet-style AttentionLayer, in a dense, masked form.

Initialisation follows the PyTorch reference (§3.4), not the Flax defaults: Xavier-uniform Linear
weights with zero biases, N(0, 0.02) embedding and frequency tables, LayerNorm eps 1e-5 with an exact
(two-pass) variance.

Dropout takes an explicit PRNG key (``key=None`` or ``deterministic=True``: no dropout), so the
model stays a pure function of (params, inputs, key) under ``jit``/``vmap``.

Attention is dense: destination tokens (..., N_dst, D) attend to source tokens (..., N_src, D) (or a
shared (N_src, D) set) through edge embeddings (N_dst, N_src, D) and a boolean mask (N_dst, N_src)
[dst, src]. Leading axes ``...`` are samples (reference-notes §5): edges and masks are shared by them.
"""

from __future__ import annotations

import functools
import math
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from epd_jax import representation

xavier_uniform = jax.nn.initializers.xavier_uniform
zeros = jax.nn.initializers.zeros
EMBED_INIT = jax.nn.initializers.normal(stddev=0.02)


def linear(din: int, dout: int, *, rngs: nnx.Rngs, use_bias: bool = True) -> nnx.Linear:
    """``nnx.Linear`` initialised like ``torch.nn.Linear`` in the reference (Xavier-uniform, bias 0)."""
    return nnx.Linear(
        din, dout, use_bias=use_bias, kernel_init=xavier_uniform(), bias_init=zeros, rngs=rngs
    )


def layer_norm(dim: int, eps: float, *, rngs: nnx.Rngs) -> nnx.LayerNorm:
    """``nnx.LayerNorm`` with PyTorch's epsilon and an exact variance (``E[(x - mean)^2]``)."""
    return nnx.LayerNorm(dim, epsilon=eps, use_fast_variance=False, rngs=rngs)


def embed(num: int, dim: int, *, rngs: nnx.Rngs) -> nnx.Embed:
    """Categorical embedding table initialised N(0, 0.02)."""
    return nnx.Embed(num, dim, embedding_init=EMBED_INIT, rngs=rngs)


def dropout(x, rate: float, key):
    """Inverted dropout; identity when ``key`` is None or ``rate`` is 0."""
    if key is None or rate <= 0.0:
        return x
    keep = jax.random.bernoulli(key, 1.0 - rate, x.shape)
    return jnp.where(keep, x / (1.0 - rate), jnp.zeros_like(x))


# Cody-Waite split of pi/2 (the first two parts have few significant bits, so q * part is exact
# for |q| < 2^16) and minimax coefficients on [-pi/4, pi/4] (Cephes sinf / cosf).
_PIO2 = (1.5703125, 4.837512969970703125e-4, 7.54978995489188216e-8)
_SIN_C = (-1.6666654611e-1, 8.3321608736e-3, -1.9515295891e-4)
_COS_C = (4.166664568298827e-2, -1.388731625493765e-3, 2.443315711809948e-5)


@jax.custom_jvp
def sincos(x):
    """(sin x, cos x) of a float32 array from one shared range reduction.

    Elementwise mul/add/select only, so XLA fuses and vectorises it; on this CPU it measured ~4x
    faster than ``jnp.sin`` + ``jnp.cos`` (which do not vectorise there) and those dominate the
    dense edge Fourier embeddings. Absolute error < 1e-7 for |x| < 1e5 rad (measured 9e-8 vs
    3e-8 for jnp); beyond that the reduction error grows like ulp(x), i.e. like the rounding of
    the float32 angle itself. Differentiable (the quadrant index is piecewise constant).
    """
    dt = x.dtype
    q = jnp.round(x * jnp.asarray(2.0 / math.pi, dt))
    r = x
    for part in _PIO2:
        r = r - q * jnp.asarray(part, dt)
    z = r * r
    s = r + r * z * (_SIN_C[0] + z * (_SIN_C[1] + z * _SIN_C[2]))
    c = (1.0 - 0.5 * z) + z * z * (_COS_C[0] + z * (_COS_C[1] + z * _COS_C[2]))
    quad = q.astype(jnp.int32) & 3
    sin = jnp.where(quad == 0, s, jnp.where(quad == 1, c, jnp.where(quad == 2, -s, -c)))
    cos = jnp.where(quad == 0, c, jnp.where(quad == 1, -s, jnp.where(quad == 2, -c, s)))
    return sin, cos


@sincos.defjvp
def _sincos_jvp(primals, tangents):
    # The closed-form derivative: differentiating the range reduction and the selects instead
    # measured ~8x slower in the backward pass of the edge embeddings.
    (x,), (dx,) = primals, tangents
    sin, cos = sincos(x)
    return (sin, cos), (cos * dx, -sin * dx)


def _fourier_dim_hidden(u, freqs, w1, b1, ln_s, ln_b, eps: float):
    """One input dimension's Fourier features through Linear -> LayerNorm (pre-ReLU).

    Args: u (N, 1); freqs (F,); w1 (2F+1, H); b1, ln_s, ln_b (H,).
    Returns: sin, cos (N, F); normalised zn (N, H); rstd (N, 1); y = zn ln_s + ln_b (N, H).
    """
    nf = freqs.shape[0]
    sin, cos = sincos((2.0 * math.pi) * u * freqs[None, :])
    z = cos @ w1[:nf] + sin @ w1[nf : 2 * nf] + u * w1[2 * nf][None, :] + b1[None, :]
    zc = z - jnp.mean(z, axis=-1, keepdims=True)
    rstd = jax.lax.rsqrt(jnp.mean(jnp.square(zc), axis=-1, keepdims=True) + eps)
    zn = zc * rstd
    return sin, cos, zn, rstd, zn * ln_s[None, :] + ln_b[None, :]


# Up to this many (row, dimension) pairs the Fourier MLPs run for all dimensions at once.
_FOURIER_VECTORISE_ROWS = 8192


@functools.partial(jax.custom_vjp, nondiff_argnums=(8,))
def fourier_mlp_sum(x, freqs, w1, b1, ln_s, ln_b, w2, b2, eps: float):
    """Sum over input dimensions d of MLP_d([cos(2 pi x_d F_d), sin(2 pi x_d F_d), x_d]).

    MLP_d: Linear(2F+1 -> H) -> LayerNorm -> ReLU -> Linear(H -> H), weights stacked on a leading
    D axis. Dimensions run one at a time (``lax.scan``): only one dimension's (N, 2F+1) features
    are alive (the memory peak of the dense edge tensors); up to ``_FOURIER_VECTORISE_ROWS``
    (row, dimension) pairs they run all at once instead. The backward pass is written out and
    recomputes each dimension's activations instead of storing them: it keeps no (D, N, H)
    residuals, and measured ~2x faster than autodiff of the forward scan on CPU.

    Args:
      x: (N, D); freqs (D, F); w1 (D, 2F+1, H); b1, ln_s, ln_b, b2 (D, H); w2 (D, H, H).

    Returns:
      (N, H).
    """
    xd = jnp.moveaxis(x, -1, 0)[..., None]  # (D, N, 1)
    if x.shape[0] * x.shape[1] <= _FOURIER_VECTORISE_ROWS:
        # Few rows (the per-step sample embedding: S A rows): all dimensions at once, as batched
        # matmuls; a scan of D tiny matmuls is bound by per-iteration overhead there.
        *_, y = jax.vmap(_fourier_dim_hidden, in_axes=(0,) * 6 + (None,))(
            xd, freqs, w1, b1, ln_s, ln_b, eps
        )
        # sum_d h_d W2_d as ONE (N, D H) x (D H, H) product.
        d, n, h = y.shape
        hid = jnp.transpose(jax.nn.relu(y), (1, 0, 2)).reshape(n, d * h)
        return hid @ w2.reshape(d * h, -1) + jnp.sum(b2, axis=0)[None, :]

    def one_dim(total, p):
        u, fr, a1, c1, s1, t1, a2, c2 = p
        *_, y = _fourier_dim_hidden(u, fr, a1, c1, s1, t1, eps)
        return total + jax.nn.relu(y) @ a2 + c2[None, :], None

    init = jnp.zeros((x.shape[0], w2.shape[-1]), x.dtype)
    total, _ = jax.lax.scan(one_dim, init, (xd, freqs, w1, b1, ln_s, ln_b, w2, b2))
    return total


@functools.lru_cache(maxsize=None)
def _pair_index(n: int):
    """Unordered pairs of an (n, n) grid: rows, cols of ``np.triu_indices(n)`` (diagonal included)
    and the (n, n) int32 position of pair (min(i, j), max(i, j)) in that enumeration."""
    rows, cols = np.triu_indices(n)
    pos = np.empty((n, n), np.int32)
    pos[rows, cols] = np.arange(rows.size, dtype=np.int32)
    pos[cols, rows] = np.arange(rows.size, dtype=np.int32)
    return rows, cols, pos


@functools.partial(jax.custom_vjp, nondiff_argnums=(1,))
def mirror_pairs(y_pairs, n: int):
    """(n (n + 1) / 2, H) values of the unordered pairs i <= j (``np.triu_indices`` order) ->
    (n, n, H) with [i, j] = [j, i] = the pair's value (a gather XLA fuses into its consumer)."""
    pos = _pair_index(n)[2]
    return jnp.take(y_pairs, jnp.asarray(pos.reshape(-1)), axis=0).reshape((n, n, -1))


def _mirror_pairs_fwd(y_pairs, n):
    return mirror_pairs(y_pairs, n), None


def _mirror_pairs_bwd(n, _, g):
    # Pair (i, j), i < j, is read at [i, j] and [j, i], the diagonal once: the cotangent is a gather
    # of g + g^T (halved on the diagonal), not the scatter-add autodiff would emit.
    rows, cols, _ = _pair_index(n)
    half = jnp.asarray(np.where(rows == cols, 0.5, 1.0), g.dtype)[:, None]
    return ((g + jnp.swapaxes(g, 0, 1))[rows, cols] * half,)


mirror_pairs.defvjp(_mirror_pairs_fwd, _mirror_pairs_bwd)


def _fourier_mlp_sum_fwd(x, freqs, w1, b1, ln_s, ln_b, w2, b2, eps):
    out = fourier_mlp_sum(x, freqs, w1, b1, ln_s, ln_b, w2, b2, eps)
    return out, (x, freqs, w1, b1, ln_s, ln_b, w2)


def _fourier_mlp_sum_bwd(eps, res, g):
    x, freqs, w1, b1, ln_s, ln_b, w2 = res
    nf = freqs.shape[-1]
    two_pi = 2.0 * math.pi

    def one_dim(_, p):
        u, fr, a1, c1, s1, t1, a2 = p
        sin, cos, zn, rstd, y = _fourier_dim_hidden(u, fr, a1, c1, s1, t1, eps)
        h = jax.nn.relu(y)
        dw2 = h.T @ g
        dy = jnp.where(y > 0, g @ a2.T, jnp.zeros_like(y))
        d_ln_s, d_ln_b = jnp.sum(dy * zn, axis=0), jnp.sum(dy, axis=0)
        gn = dy * s1[None, :]
        dz = rstd * (
            gn
            - jnp.mean(gn, axis=-1, keepdims=True)
            - zn * jnp.mean(gn * zn, axis=-1, keepdims=True)
        )
        dw1 = jnp.concatenate([cos.T @ dz, sin.T @ dz, jnp.sum(u * dz, axis=0)[None, :]], axis=0)
        d_cos, d_sin = dz @ a1[:nf].T, dz @ a1[nf : 2 * nf].T
        d_ang = d_sin * cos - d_cos * sin  # (N, F), d/d(2 pi u F)
        d_fr = two_pi * jnp.sum(d_ang * u, axis=0)
        du = dz @ a1[2 * nf] + two_pi * (d_ang @ fr)
        return None, (du, d_fr, dw1, jnp.sum(dz, axis=0), d_ln_s, d_ln_b, dw2)

    xd = jnp.moveaxis(x, -1, 0)[..., None]
    _, (du, d_fr, dw1, db1, d_ln_s, d_ln_b, dw2) = jax.lax.scan(
        one_dim, None, (xd, freqs, w1, b1, ln_s, ln_b, w2)
    )
    db2 = jnp.broadcast_to(jnp.sum(g, axis=0), (x.shape[-1], g.shape[-1]))
    return jnp.moveaxis(du, 0, -1), d_fr, dw1, db1, d_ln_s, d_ln_b, dw2, db2


fourier_mlp_sum.defvjp(_fourier_mlp_sum_fwd, _fourier_mlp_sum_bwd)


def _masked_softmax(logits, m):
    """Softmax over the last (source) axis restricted to ``m`` (broadcastable bool).

    Masked entries get exactly zero weight; rows without any source get all-zero weights, hence a
    zero message (no NaNs).
    """
    logits = jnp.where(m, logits, jnp.full_like(logits, -1e30))
    lmax = jax.lax.stop_gradient(jnp.max(logits, axis=-1, keepdims=True))
    e = jnp.where(m, jnp.exp(logits - lmax), jnp.zeros_like(logits))
    den = jnp.sum(e, axis=-1, keepdims=True)
    return e / jnp.where(den > 0, den, jnp.ones_like(den))


def _edge_logits(q, kf):
    """Per-edge query-key products of the cached layout: q (S, N_dst, H, hd), kf (N_dst, H, N_src,
    hd) -> (N_dst, H, S, N_src), one batched matmul over (N_dst, H). (A broadcast multiply-reduce
    form measured 3x slower at 6 samples and 20x at 32:
    ``python -m experiments.tools.bench_pieces``.)"""
    return jnp.einsum("sihd,ihjd->ihsj", q, kf)


def _edge_messages(weights, vf):
    """Weighted per-edge values in the cached layout: weights (N_dst, H, S, N_src), vf (N_dst, H,
    N_src, hd) -> (N_dst, H, S, hd), the dot's natural output order (no transposed output)."""
    return jnp.einsum("ihsj,ihjd->ihsd", weights, vf)


def _softmax_numerators(logits, mask):
    """Deferred-normalisation softmax of the cached layout.

    Args:
      logits: (N_dst, H, S, N_src) scaled logits; mask: (N_dst, N_src) bool edges.

    Returns:
      e (N_dst, H, S, N_src) unnormalised weights and scale (N_dst, H, S, 1) such that
      ``e * scale`` equals ``_masked_softmax(logits, mask)`` (rows without a source: scale 0).
      Callers contract ``e`` with the values and scale the (much smaller) messages instead of
      normalising every edge weight; the mask enters as an additive -1e30 (exp underflows to an
      exact 0). Together with ``_edge_messages``' output order this measured 3-4x faster than
      ``_masked_softmax`` + a transposed message einsum
      (``python -m experiments.tools.bench_pieces``).
    """
    lg = logits + jnp.where(mask, 0.0, -1e30).astype(logits.dtype)[:, None, None, :]
    e = jnp.exp(lg - jax.lax.stop_gradient(jnp.max(lg, axis=-1, keepdims=True)))
    has_src = jnp.any(mask, axis=-1)[:, None, None, None].astype(logits.dtype)
    return e, has_src / jnp.sum(e, axis=-1, keepdims=True)


def _sample_major(msg):
    """(N_dst, H, S, hd) -> (S, N_dst, H, hd)."""
    return jnp.transpose(msg, (2, 0, 1, 3))


def _expand_to(x, ndim: int):
    """Prepends singleton axes so ``x`` has ``ndim`` axes (explicit broadcasting)."""
    return x.reshape((1,) * (ndim - x.ndim) + x.shape)


class _EmbeddingHead:
    """What the input embeddings share: per-dimension (or flat) features from ``embed_dims``, plus
    the categorical embeddings, through the head LayerNorm -> ReLU -> Linear (``out_norm``,
    ``out_proj``; reference-notes §3.1)."""

    def head(self, z):
        """Output head LayerNorm -> ReLU -> Linear on (..., H)."""
        return self.out_proj(jax.nn.relu(self.out_norm(z)))

    def __call__(self, x, categorical: Sequence[jax.Array] = ()):
        """(..., D) inputs and (..., H) categorical embeddings -> (..., H)."""
        z = self.embed_dims(x)
        for c in categorical:
            z = z + c
        return self.head(z)


class FourierEmbedding(_EmbeddingHead, nnx.Module):
    """Per-dimension Fourier-feature MLPs, summed, plus categorical embeddings, then a head (§3.1).

    For each input scalar u_i: ``[cos(2 pi u_i F_i), sin(2 pi u_i F_i), u_i]`` (129) -> Linear(129->H)
    -> LayerNorm -> ReLU -> Linear(H->H). The D per-dimension MLPs have separate weights, stored
    stacked along a leading D axis and applied one dimension at a time (the (..., 129) features of one
    dimension are the memory peak for dense edge tensors, reference-notes §14).
    Parameters: 33,472 D + 16,768 for H = 128, 64 bands.
    """

    def __init__(
        self, input_dim: int, hidden: int, num_freq_bands: int, eps: float, *, rngs: nnx.Rngs
    ):
        d, h, f = input_dim, hidden, num_freq_bands
        self.input_dim, self.eps = d, eps
        self.freqs = nnx.Param(EMBED_INIT(rngs.params(), (d, f)))
        stacked = xavier_uniform(in_axis=-2, out_axis=-1, batch_axis=(0,))
        self.w1 = nnx.Param(stacked(rngs.params(), (d, 2 * f + 1, h)))
        self.b1 = nnx.Param(jnp.zeros((d, h)))
        self.ln_scale = nnx.Param(jnp.ones((d, h)))
        self.ln_bias = nnx.Param(jnp.zeros((d, h)))
        self.w2 = nnx.Param(stacked(rngs.params(), (d, h, h)))
        self.b2 = nnx.Param(jnp.zeros((d, h)))
        self.out_norm = layer_norm(h, eps, rngs=rngs)
        self.out_proj = linear(h, h, rngs=rngs)

    def embed_dims(self, x):
        """Sum of the per-dimension MLP outputs, before categorical inputs and the head.

        Args:
          x: (..., D) continuous inputs.

        Returns:
          (..., H).
        """
        if x.shape[-1] != self.input_dim:
            raise ValueError(f"FourierEmbedding: expected {self.input_dim} inputs, got {x.shape}")
        lead = x.shape[:-1]
        total = fourier_mlp_sum(x.reshape((-1, self.input_dim)), *self._stacked(), self.eps)
        return total.reshape(lead + (total.shape[-1],))

    def _stacked(self, dims=None):
        """(freqs, w1, b1, ln_scale, ln_bias, w2, b2), optionally of the given dimensions only."""
        ps = (
            self.freqs[...],
            self.w1[...],
            self.b1[...],
            self.ln_scale[...],
            self.ln_bias[...],
            self.w2[...],
            self.b2[...],
        )
        return ps if dims is None else tuple(p[np.asarray(dims)] for p in ps)

    def embed_dims_pairwise(self, x, symmetric_dims: Sequence[int]):
        """``embed_dims`` of square pairwise inputs whose ``symmetric_dims`` do not change when the
        two ends swap (x[i, j, d] = x[j, i, d]): those dimensions' MLPs run on the n (n + 1) / 2
        unordered pairs only and are mirrored (``mirror_pairs``), the rest on all n^2 pairs.

        For the relative-pose edges (|d| and cos dpsi are symmetric, ``features.SYMMETRIC_EDGE_DIMS``)
        this is 2 of 5 dimensions at half the rows: ~20 % fewer FLOPs in the map-map and
        agent-agent edge embeddings. Equal to ``embed_dims`` up to float rounding: [j, i] uses the
        features computed at [i, j] (|d| is bitwise symmetric, cos dpsi to the rounding of wrap).

        Args:
          x: (n, n, D); symmetric_dims: dimension indices.

        Returns:
          (n, n, H).
        """
        n = x.shape[0]
        if x.shape != (n, n, self.input_dim):
            raise ValueError(
                f"FourierEmbedding.embed_dims_pairwise: expected ({n}, {n}, "
                f"{self.input_dim}) pairwise inputs, got {x.shape}"
            )
        sym = sorted(set(int(d) for d in symmetric_dims))
        rest = [d for d in range(self.input_dim) if d not in sym]
        if not sym:
            return self.embed_dims(x)
        rows, cols, _ = _pair_index(n)
        pairs = x[rows, cols][:, np.asarray(sym)]  # (n (n + 1) / 2, len(sym))
        total = mirror_pairs(fourier_mlp_sum(pairs, *self._stacked(sym), self.eps), n)
        if rest:
            flat = x.reshape((n * n, self.input_dim))[:, np.asarray(rest)]
            total = total + fourier_mlp_sum(flat, *self._stacked(rest), self.eps).reshape(
                (n, n, -1)
            )
        return total

    def pairwise(self, x, symmetric_dims: Sequence[int]):
        """``self(x)`` (no categorical inputs) through ``embed_dims_pairwise``: (n, n, D) -> (n, n, H)."""
        return self.head(self.embed_dims_pairwise(x, symmetric_dims))


class SequenceEmbedding(_EmbeddingHead, nnx.Module):
    """Flat MLP input embedding of a whole sequence vector (Seq-Diffuser proposal, reference-notes §11).

    ``FourierEmbedding`` with its per-dimension Fourier MLPs swapped for ONE MLP of the whole
    vector: Linear(D->H1) -> LayerNorm -> ReLU -> Linear(H1->H), plus categorical embeddings, then
    the same LayerNorm -> ReLU -> Linear(H->H) head. Parameters: (D + 3) H1 + H1 H + H + 16,896 for
    H = 128 (128 D + 33,664 with H1 = H).
    """

    def __init__(
        self,
        input_dim: int,
        hidden: int,
        eps: float,
        *,
        first_hidden: int | None = None,
        rngs: nnx.Rngs,
    ):
        h1 = hidden if first_hidden is None else int(first_hidden)
        self.input_dim = input_dim
        self.mlp_in = linear(input_dim, h1, rngs=rngs)
        self.mlp_norm = layer_norm(h1, eps, rngs=rngs)
        self.mlp_out = linear(h1, hidden, rngs=rngs)
        self.out_norm = layer_norm(hidden, eps, rngs=rngs)
        self.out_proj = linear(hidden, hidden, rngs=rngs)

    def embed_dims(self, x):
        """(..., D) -> (..., H): the flat MLP, before categorical inputs and the head."""
        if x.shape[-1] != self.input_dim:
            raise ValueError(
                f"SequenceEmbedding: expected {self.input_dim} inputs, got {x.shape} "
                "(model inputs built for another representation or degree?)"
            )
        return self.mlp_out(jax.nn.relu(self.mlp_norm(self.mlp_in(x))))


def input_embedding(input_dim: int, cfg, *, rngs: nnx.Rngs):
    """The node-input embedding chosen by ``cfg.representation`` (a ``ModelConfig``).

    "polynomial": ``FourierEmbedding(input_dim)``; "sequence": ``SequenceEmbedding(input_dim)``
    with first hidden width ``cfg.seq_embed_hidden`` (default ``cfg.hidden``). Relative-pose edge
    embeddings are not built here: they stay Fourier in both representations.
    """
    if representation.of(cfg).embedding == "fourier":
        return FourierEmbedding(
            input_dim, cfg.hidden, cfg.num_freq_bands, cfg.layer_norm_eps, rngs=rngs
        )
    return SequenceEmbedding(
        input_dim, cfg.hidden, cfg.layer_norm_eps, first_hidden=cfg.seq_embed_hidden, rngs=rngs
    )


def project_edges_shared(layers: Sequence["AttentionLayer"], r):
    """``[l.project_edges(r) for l in layers]`` from ONE normalisation and ONE matmul.

    Layers that read the same edges differ only in their LayerNorm affine and projections:
    LN_l(r) W = n (scale_l * W) + bias_l W with n the normalised r, so the statistics are taken
    once and every layer's keys and values come from one (E, D) x (D, 2 L D) product (one pass
    over the big edge tensor instead of 3 L passes).

    Args:
      layers: attention layers with the same width, heads and LayerNorm epsilon.
      r: (N_dst, N_src, D) edge embeddings.

    Returns:
      list of (k_r, v_r) pairs, each (N_dst, N_src, H, hd).
    """
    eps = {l.prenorm_r.epsilon for l in layers}
    if len(eps) != 1:
        raise ValueError(f"project_edges_shared: layers disagree on the LayerNorm epsilon {eps}")
    mean = jnp.mean(r, axis=-1, keepdims=True)
    n = (r - mean) * jax.lax.rsqrt(
        jnp.mean(jnp.square(r - mean), axis=-1, keepdims=True) + eps.pop()
    )
    ws, bs = [], []
    for l in layers:
        g, b = l.prenorm_r.scale[...], l.prenorm_r.bias[...]
        wk, wv = l.to_k_r.kernel[...], l.to_v_r.kernel[...]
        ws += [g[:, None] * wk, g[:, None] * wv]
        bs += [b @ wk, b @ wv + l.to_v_r.bias[...]]
    y = n @ jnp.concatenate(ws, axis=1) + _expand_to(jnp.concatenate(bs), n.ndim)
    d = layers[0].hidden
    parts = [layers[0]._heads(y[..., i * d : (i + 1) * d]) for i in range(len(ws))]
    return [(parts[2 * i], parts[2 * i + 1]) for i in range(len(layers))]


class MLPLayer(nnx.Module):
    """Linear -> LayerNorm -> SiLU -> Linear (§3.2)."""

    def __init__(self, din: int, hidden: int, dout: int, eps: float, *, rngs: nnx.Rngs):
        self.lin1 = linear(din, hidden, rngs=rngs)
        self.norm = layer_norm(hidden, eps, rngs=rngs)
        self.lin2 = linear(hidden, dout, rngs=rngs)

    def __call__(self, x):
        """(..., din) -> (..., dout)."""
        return self.lin2(jax.nn.silu(self.norm(self.lin1(x))))


class AttentionLayer(nnx.Module):
    """Graph attention with edge features, gated update, post-norm residuals and a FF block (§3.3).

    ``bipartite=True`` gives separate source/destination pre-norms (pl2a); otherwise one pre-norm
    serves both (self attention: pl2pl, a2a). Parameters: 281,216 (self) / 281,472 (bipartite).
    """

    def __init__(
        self,
        hidden: int,
        num_heads: int,
        dropout_rate: float,
        ff_multiplier: int,
        eps: float,
        *,
        bipartite: bool,
        rngs: nnx.Rngs,
    ):
        if hidden % num_heads:
            raise ValueError(f"AttentionLayer: hidden {hidden} not divisible by {num_heads} heads")
        h = hidden
        self.hidden, self.num_heads, self.head_dim = h, num_heads, h // num_heads
        self.dropout_rate, self.bipartite = float(dropout_rate), bipartite
        self.to_q = linear(h, h, rngs=rngs)
        self.to_k = linear(h, h, use_bias=False, rngs=rngs)
        self.to_v = linear(h, h, rngs=rngs)
        self.to_k_r = linear(h, h, use_bias=False, rngs=rngs)
        self.to_v_r = linear(h, h, rngs=rngs)
        self.to_s = linear(h, h, rngs=rngs)
        self.to_g = linear(2 * h, h, rngs=rngs)
        self.to_out = linear(h, h, rngs=rngs)
        self.ff1 = linear(h, ff_multiplier * h, rngs=rngs)
        self.ff2 = linear(ff_multiplier * h, h, rngs=rngs)
        self.prenorm_src = layer_norm(h, eps, rngs=rngs)
        if bipartite:
            self.prenorm_dst = layer_norm(h, eps, rngs=rngs)
        self.prenorm_r = layer_norm(h, eps, rngs=rngs)
        self.postnorm = layer_norm(h, eps, rngs=rngs)
        self.ff_prenorm = layer_norm(h, eps, rngs=rngs)
        self.ff_postnorm = layer_norm(h, eps, rngs=rngs)

    def _heads(self, x):
        """(..., H*hd) -> (..., H, hd), head-major channels (c = hd * h + d)."""
        return x.reshape(x.shape[:-1] + (self.num_heads, self.head_dim))

    def norm_dst(self, x_dst):
        return (self.prenorm_dst if self.bipartite else self.prenorm_src)(x_dst)

    def project_src(self, x_src):
        """Source keys/values from raw source tokens (..., N_src, D) -> 2 x (..., N_src, H, hd)."""
        xs = self.prenorm_src(x_src)
        return self._heads(self.to_k(xs)), self._heads(self.to_v(xs))

    def project_edges(self, r):
        """Per-edge key/value terms from raw edge embeddings (N_dst, N_src, D) -> 2 x (.., H, hd)."""
        rn = self.prenorm_r(r)
        return self._heads(self.to_k_r(rn)), self._heads(self.to_v_r(rn))

    def attend(self, x_dst, k, v, k_r, v_r, mask, *, key=None):
        """The layer given precomputed source and edge projections.

        Args:
          x_dst: (..., N_dst, D) raw destination tokens.
          k, v: (..., N_src, H, hd) or shared (N_src, H, hd) source projections.
          k_r, v_r: (N_dst, N_src, H, hd) edge projections.
          mask: (N_dst, N_src) bool edges [dst, src].
          key: dropout PRNG key or None (no dropout).

        Returns:
          (..., N_dst, D) updated destination tokens.
        """
        k_attn = k_ff = None
        if key is not None:
            k_attn, k_ff = jax.random.split(key)
        xd = self.norm_dst(x_dst)
        q = self._heads(self.to_q(xd))
        src = "...jhd" if k.ndim == q.ndim else "jhd"
        logits = (
            jnp.einsum(f"...ihd,{src}->...hij", q, k) + jnp.einsum("...ihd,ijhd->...hij", q, k_r)
        ) / math.sqrt(self.head_dim)
        alpha = _masked_softmax(logits, _expand_to(mask, logits.ndim))
        alpha = dropout(alpha, self.dropout_rate, k_attn)
        msg = jnp.einsum(f"...hij,{src}->...ihd", alpha, v) + jnp.einsum(
            "...hij,ijhd->...ihd", alpha, v_r
        )
        return self._update(x_dst, xd, msg, k_ff)

    def _update(self, x_dst, xd, msg, k_ff=None):
        """Gated update, output projection, post-norm residual and FF block.

        Args:
          x_dst: (..., N_dst, D) raw and xd (..., N_dst, D) normalised destination tokens;
          msg: (..., N_dst, H, hd) aggregated messages; k_ff: FF dropout key or None.
        """
        msg = msg.reshape(msg.shape[:-2] + (self.hidden,))
        gate = jax.nn.sigmoid(self.to_g(jnp.concatenate([msg, xd], axis=-1)))
        out = msg + gate * (self.to_s(xd) - msg)
        x = x_dst + self.postnorm(self.to_out(out))
        hdn = dropout(jax.nn.relu(self.ff1(self.ff_prenorm(x))), self.dropout_rate, k_ff)
        return x + self.ff_postnorm(self.ff2(hdn))

    # --- Evaluation-mode fast path (sampler; no dropout) -------------------------------------
    # Layouts put the per-destination (i, h) axes first so every per-edge contraction is one
    # batched dot_general with the samples as rows (batch (i, h): (S, hd) x (hd, N_src)), with no
    # per-step transpose of the (N_dst, N_src, H, hd) edge tensors (they are stored transposed).

    @staticmethod
    def edge_major(k_r):
        """(N_dst, N_src, H, hd) -> (N_dst, H, N_src, hd), the cached per-edge layout."""
        return jnp.transpose(k_r, (0, 2, 1, 3))

    def fuse_shared_src(self, k, v, k_r, v_r):
        """Source + edge keys/values of a source set shared by all samples (pl2a map tokens).

        q.k + q.k_r = q.(k + k_r) and alpha v + alpha v_r = alpha (v + v_r): the sums are done once.

        Args:
          k, v: (N_src, H, hd); k_r, v_r: (N_dst, N_src, H, hd).

        Returns:
          kf, vf: (N_dst, H, N_src, hd).
        """
        return (
            self.edge_major(_expand_to(k, k_r.ndim) + k_r),
            self.edge_major(_expand_to(v, v_r.ndim) + v_r),
        )

    def attend_fused(self, x_dst, kf, vf, mask):
        """``attend`` (evaluation mode) from ``fuse_shared_src`` keys/values.

        Args:
          x_dst: (S, N_dst, D); kf, vf: ``fuse_shared_src`` outputs; mask: (N_dst, N_src) bool.

        Returns:
          (S, N_dst, D).
        """
        q, s, gx = self._dst_proj(self.norm_dst(x_dst), (self.to_q, self.to_s))
        logits = _edge_logits(self._heads(q), kf) * (1.0 / math.sqrt(self.head_dim))
        e, scale = _softmax_numerators(logits, mask)
        return self._update_cached(x_dst, _sample_major(_edge_messages(e, vf) * scale), s, gx)

    def attend_self_cached(self, x_dst, kr_t, vr_t, mask):
        """``__call__`` (self attention, evaluation mode) from ``edge_major`` edge projections.

        Args:
          x_dst: (S, N, D); kr_t, vr_t: (N, H, N, hd) [dst, head, src] (``edge_major``);
          mask: (N, N) bool.

        Returns:
          (S, N, D).
        """
        if self.bipartite:
            raise ValueError("AttentionLayer.attend_self_cached: needs a self-attention layer")
        # Self attention: destination and source share prenorm_src, so q, k, v, s and the x part
        # of the gate come from one matmul.
        q, k, v, s, gx = self._dst_proj(
            self.prenorm_src(x_dst), (self.to_q, self.to_k, self.to_v, self.to_s)
        )
        q, k, v = self._heads(q), self._heads(k), self._heads(v)
        # Token terms batch over (sample, head), edge terms over (destination, head); each einsum
        # keeps its dot's natural output order and the (small) transposes are explicit.
        tok = jnp.transpose(jnp.einsum("sihd,sjhd->shij", q, k), (2, 1, 0, 3))
        logits = (tok + _edge_logits(q, kr_t)) * (1.0 / math.sqrt(self.head_dim))
        e, scale = _softmax_numerators(logits, mask)
        msg_tok = jnp.einsum("shij,sjhd->sihd", jnp.transpose(e, (2, 1, 0, 3)), v)
        msg = msg_tok * _sample_major(scale) + _sample_major(_edge_messages(e, vr_t) * scale)
        return self._update_cached(x_dst, msg, s, gx)

    def _dst_proj(self, xd, linears):
        """The given Linear layers of ``xd`` plus ``xd``'s part of the gate, as ONE matmul.

        (Fewer, wider matmuls run closer to peak on CPU; each output column is the same dot
        product as in the separate layers.)

        Returns:
          a tuple of (..., D) arrays: one per layer in ``linears``, then ``xd W_g[D:] + b_g``.
        """
        h = self.hidden
        zero = jnp.zeros((h,), xd.dtype)
        ws = [l.kernel[...] for l in linears] + [self.to_g.kernel[...][h:]]
        bs = [l.bias[...] if l.bias is not None else zero for l in linears] + [self.to_g.bias[...]]
        y = xd @ jnp.concatenate(ws, axis=1) + _expand_to(jnp.concatenate(bs), xd.ndim)
        return tuple(y[..., i * h : (i + 1) * h] for i in range(len(ws)))

    def _update_cached(self, x_dst, msg, s, gx):
        """``_update`` (evaluation mode) given ``s = to_s(xd)`` and ``gx`` from ``_dst_proj``."""
        msg = msg.reshape(msg.shape[:-2] + (self.hidden,))
        gate = jax.nn.sigmoid(msg @ self.to_g.kernel[...][: self.hidden] + gx)
        out = msg + gate * (s - msg)
        x = x_dst + self.postnorm(self.to_out(out))
        return x + self.ff_postnorm(self.ff2(jax.nn.relu(self.ff1(self.ff_prenorm(x)))))

    def attend_edges(self, x_dst, k, v, r, mask, *, key=None):
        """``attend`` from raw edge embeddings, without materialising the per-edge projections.

        The edge terms are linear in the normalised edges rn = prenorm_r(r), so they reassociate:
        q_ih . (rn_ij W_k,h) = (W_k,h q_ih) . rn_ij and sum_j a_hij (rn_ij W_v,h + b_v,h) =
        (sum_j a_hij rn_ij) W_v,h + (sum_j a_hij) b_v,h. That costs 2 S H D per edge instead of
        the 4 D^2 of projecting every edge (S samples, H heads, width D): 16x fewer for one sample
        at D = 128, H = 8, and no (N_dst, N_src, D) key/value tensors kept for the backward pass.
        Same arguments as ``attend`` with ``r`` (N_dst, N_src, D) in place of ``k_r, v_r``.
        """
        k_attn = k_ff = None
        if key is not None:
            k_attn, k_ff = jax.random.split(key)
        h, hd = self.num_heads, self.head_dim
        rn = self.prenorm_r(r)
        wk = self.to_k_r.kernel[...].reshape(self.hidden, h, hd)
        wv = self.to_v_r.kernel[...].reshape(self.hidden, h, hd)
        bv = self.to_v_r.bias[...].reshape(h, hd)
        xd = self.norm_dst(x_dst)
        q = self._heads(self.to_q(xd))
        src = "...jhd" if k.ndim == q.ndim else "jhd"
        q_r = jnp.einsum("...ihd,chd->...ihc", q, wk)
        logits = (
            jnp.einsum(f"...ihd,{src}->...hij", q, k) + jnp.einsum("...ihc,ijc->...hij", q_r, rn)
        ) / math.sqrt(hd)
        alpha = _masked_softmax(logits, _expand_to(mask, logits.ndim))
        alpha = dropout(alpha, self.dropout_rate, k_attn)
        a_r = jnp.einsum("...hij,ijc->...ihc", alpha, rn)
        msg = (
            jnp.einsum(f"...hij,{src}->...ihd", alpha, v)
            + jnp.einsum("...ihc,chd->...ihd", a_r, wv)
            + jnp.swapaxes(jnp.sum(alpha, axis=-1), -1, -2)[..., None] * _expand_to(bv, q.ndim)
        )
        return self._update(x_dst, xd, msg, k_ff)

    def __call__(self, x_dst, r, mask, x_src=None, *, key=None):
        """Full layer: ``x_src=None`` means self attention over ``x_dst``.

        Args:
          x_dst: (..., N_dst, D); x_src: (..., N_src, D), (N_src, D) or None;
          r: (N_dst, N_src, D) edge embeddings; mask: (N_dst, N_src) bool; key: dropout key or None.

        Returns:
          (..., N_dst, D).
        """
        k, v = self.project_src(x_dst if x_src is None else x_src)
        samples = math.prod(x_dst.shape[:-2])
        if samples * self.num_heads < self.hidden:  # reassociated edge terms are cheaper
            return self.attend_edges(x_dst, k, v, r, mask, key=key)
        k_r, v_r = self.project_edges(r)
        return self.attend(x_dst, k, v, k_r, v_r, mask, key=key)
