"""FourierEmbedding, MLPLayer, AttentionLayer against independent numpy references; init (§3.4)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from epd_jax.layers import AttentionLayer, FourierEmbedding, MLPLayer, dropout, embed
from epd_jax.model import count_params

EPS = 1e-5


def _np_ln(x, scale, bias):
    mu = x.mean(-1, keepdims=True)
    var = ((x - mu) ** 2).mean(-1, keepdims=True)
    return (x - mu) / np.sqrt(var + EPS) * scale + bias


def _np(v):
    return np.asarray(v[...], dtype=np.float64)


def _perturb(module, seed):
    """Random non-trivial values for every parameter (LN scales/biases and zero biases included)."""
    rng = np.random.default_rng(seed)
    state = nnx.state(module, nnx.Param)
    new = jax.tree.map(lambda p: jnp.asarray(rng.normal(0, 0.3, p.shape), jnp.float32), state)
    nnx.update(module, new)
    return module


def np_fourier(m: FourierEmbedding, x, cats):
    """Independent reference: concatenated [cos, sin, u] features through per-dimension MLPs."""
    x = np.asarray(x, np.float64)
    freqs = _np(m.freqs)
    total = 0.0
    for i in range(x.shape[-1]):
        u = x[..., i : i + 1]
        feat = np.concatenate(
            [np.cos(2 * np.pi * u * freqs[i]), np.sin(2 * np.pi * u * freqs[i]), u], axis=-1
        )
        h = feat @ _np(m.w1)[i] + _np(m.b1)[i]
        h = np.maximum(_np_ln(h, _np(m.ln_scale)[i], _np(m.ln_bias)[i]), 0)
        total = total + h @ _np(m.w2)[i] + _np(m.b2)[i]
    for c in cats:
        total = total + np.asarray(c, np.float64)
    z = np.maximum(_np_ln(total, _np(m.out_norm.scale), _np(m.out_norm.bias)), 0)
    return z @ _np(m.out_proj.kernel) + _np(m.out_proj.bias)


def test_fourier_embedding_matches_numpy():
    m = _perturb(FourierEmbedding(3, 8, 4, EPS, rngs=nnx.Rngs(0)), 1)
    x = np.random.default_rng(2).normal(0, 3, (2, 5, 3)).astype(np.float32)
    cat = np.random.default_rng(3).normal(size=(2, 5, 8)).astype(np.float32)
    got = nnx.jit(lambda mod, a, c: mod(a, [c]))(m, jnp.asarray(x), jnp.asarray(cat))
    assert got.shape == (2, 5, 8)
    np.testing.assert_allclose(np.asarray(got), np_fourier(m, x, [cat]), atol=2e-4, rtol=1e-4)
    with pytest.raises(ValueError, match="expected 3 inputs"):
        m(jnp.zeros((4, 2)))


def test_mlp_layer_matches_numpy():
    m = _perturb(MLPLayer(3, 6, 5, EPS, rngs=nnx.Rngs(0)), 4)
    x = np.random.default_rng(5).normal(size=(7, 3)).astype(np.float32)
    h = x @ _np(m.lin1.kernel) + _np(m.lin1.bias)
    h = _np_ln(h, _np(m.norm.scale), _np(m.norm.bias))
    h = h / (1 + np.exp(-h))
    ref = h @ _np(m.lin2.kernel) + _np(m.lin2.bias)
    got = nnx.jit(lambda mod, a: mod(a))(m, jnp.asarray(x))
    np.testing.assert_allclose(np.asarray(got), ref, atol=1e-4, rtol=1e-4)


def np_attention(m: AttentionLayer, x_dst, x_src, r, edges):
    """Sparse per-edge reference (reference-notes §3.3) for one sample: edges = list of (src j, dst i)."""
    hcount, hd = m.num_heads, m.head_dim

    def lin(mod, x):
        out = x @ _np(mod.kernel)
        return out + _np(mod.bias) if mod.bias is not None else out

    def ln(mod, x):
        return _np_ln(x, _np(mod.scale), _np(mod.bias))

    xs = ln(m.prenorm_src, x_src)
    xd = ln(m.prenorm_dst if m.bipartite else m.prenorm_src, x_dst)
    q = lin(m.to_q, xd).reshape(-1, hcount, hd)
    msg = np.zeros((x_dst.shape[0], hcount, hd))
    for i in range(x_dst.shape[0]):
        srcs = [j for j, ii in edges if ii == i]
        if not srcs:
            continue
        rn = np.stack([ln(m.prenorm_r, r[i, j]) for j in srcs])
        k = (lin(m.to_k, xs[srcs]) + lin(m.to_k_r, rn)).reshape(-1, hcount, hd)
        v = (lin(m.to_v, xs[srcs]) + lin(m.to_v_r, rn)).reshape(-1, hcount, hd)
        logit = np.einsum("hd,ehd->eh", q[i], k) / math.sqrt(hd)
        a = np.exp(logit - logit.max(0))
        a = a / a.sum(0)
        msg[i] = np.einsum("eh,ehd->hd", a, v)
    msg = msg.reshape(x_dst.shape[0], -1)
    g = 1 / (1 + np.exp(-lin(m.to_g, np.concatenate([msg, xd], -1))))
    o = msg + g * (lin(m.to_s, xd) - msg)
    x = x_dst + ln(m.postnorm, lin(m.to_out, o))
    ff = lin(m.ff2, np.maximum(lin(m.ff1, ln(m.ff_prenorm, x)), 0))
    return x + ln(m.ff_postnorm, ff)


@pytest.mark.parametrize("bipartite", [False, True])
def test_attention_matches_sparse_reference(bipartite):
    h, nd = 8, 5
    ns = 4 if bipartite else nd
    m = _perturb(AttentionLayer(h, 2, 0.1, 4, EPS, bipartite=bipartite, rngs=nnx.Rngs(0)), 6)
    rng = np.random.default_rng(7)
    x_dst = rng.normal(size=(3, nd, h)).astype(np.float32)  # 3 samples
    x_src = rng.normal(size=(ns, h)).astype(np.float32) if bipartite else None
    r = rng.normal(size=(nd, ns, h)).astype(np.float32)
    mask = rng.random((nd, ns)) < 0.6
    mask[2] = False  # a destination without sources: zero message, no NaN
    if not bipartite:
        np.fill_diagonal(mask, False)
    src_in = jnp.asarray(x_src if bipartite else x_dst)

    @nnx.jit
    def run(mod, xd, xs, rr, mk):
        full = mod(xd, rr, mk, x_src=xs if bipartite else None)
        k, v = mod.project_src(xs)
        kr, vr = mod.project_edges(rr)
        if bipartite:  # the sampler's fast paths (deferred softmax normalisation, cached layout)
            fast = mod.attend_fused(xd, *mod.fuse_shared_src(k, v, kr, vr), mk)
        else:
            fast = mod.attend_self_cached(xd, mod.edge_major(kr), mod.edge_major(vr), mk)
        return full, mod.attend(xd, k, v, kr, vr, mk), fast

    got, again, fast = run(m, jnp.asarray(x_dst), src_in, jnp.asarray(r), jnp.asarray(mask))
    got = np.asarray(got)
    assert np.all(np.isfinite(got))
    edges = [(j, i) for i in range(nd) for j in range(ns) if mask[i, j]]
    for s in range(3):
        src = x_src if bipartite else x_dst[s]
        ref = np_attention(m, x_dst[s].astype(np.float64), src.astype(np.float64), r, edges)
        np.testing.assert_allclose(got[s], ref, atol=2e-4, rtol=1e-4)
    # Cached form (precomputed projections) and the sampler's fast path give the same result,
    # including the destination without sources.
    np.testing.assert_allclose(np.asarray(again), got, atol=1e-6)
    np.testing.assert_allclose(np.asarray(fast), got, atol=1e-5)


def test_softmax_numerators_match_masked_softmax():
    """e * scale == _masked_softmax, with an all-masked row (weights exactly 0) and large logits."""
    from epd_jax.layers import _masked_softmax, _softmax_numerators

    rng = np.random.default_rng(3)
    logits = (rng.normal(size=(4, 2, 3, 6)) * 30).astype(np.float32)  # (dst, head, sample, src)
    mask = rng.random((4, 6)) < 0.5
    mask[1] = False
    mask[2] = True
    e, scale = _softmax_numerators(jnp.asarray(logits), jnp.asarray(mask))
    want = np.asarray(_masked_softmax(jnp.asarray(logits), jnp.asarray(mask)[:, None, None, :]))
    got = np.asarray(e * scale)
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-7)
    assert np.all(got[1] == 0) and np.all(
        got[~np.broadcast_to(mask[:, None, None, :], got.shape)] == 0
    )
    # Independent check: numpy softmax of the valid entries of one row.
    row = logits[0, 1, 2][mask[0]].astype(np.float64)
    np.testing.assert_allclose(
        got[0, 1, 2][mask[0]], np.exp(row - row.max()) / np.exp(row - row.max()).sum(), rtol=1e-5
    )


def test_attention_dropout_and_gradients_finite():
    h, n = 8, 4
    m = _perturb(AttentionLayer(h, 2, 0.5, 4, EPS, bipartite=False, rngs=nnx.Rngs(0)), 8)
    x = jnp.asarray(np.random.default_rng(9).normal(size=(n, h)), jnp.float32)
    r = jnp.ones((n, n, h))
    mask = jnp.zeros((n, n), bool)  # no edges at all

    @nnx.jit
    def run(mod, key):
        def loss(mm):
            return jnp.sum(mm(x, r, mask, key=key) ** 2)

        return mod(x, r, mask), mod(x, r, mask, key=key), nnx.grad(loss)(mod)

    a, b, _ = run(m, jax.random.key(0))
    _, c, grads = run(m, jax.random.key(0))
    assert np.all(np.isfinite(np.asarray(b)))
    np.testing.assert_array_equal(np.asarray(b), np.asarray(c))  # same key, same mask
    assert not np.allclose(np.asarray(a), np.asarray(b))  # FF dropout active with a key
    assert all(np.all(np.isfinite(np.asarray(g))) for g in jax.tree.leaves(grads))


def test_dropout_function():
    x = jnp.ones((2000,))
    assert dropout(x, 0.1, None) is x
    y = np.asarray(dropout(x, 0.25, jax.random.key(1)))
    assert np.all((y == 0) | np.isclose(y, 1.0 / 0.75))
    assert abs((y == 0).mean() - 0.25) < 0.04


def test_param_counts_released_sizes():
    def count(f):
        return count_params(nnx.eval_shape(f))

    assert count(lambda: FourierEmbedding(5, 128, 64, EPS, rngs=nnx.Rngs(0))) == 33_472 * 5 + 16_768
    assert count(lambda: FourierEmbedding(12, 128, 64, EPS, rngs=nnx.Rngs(0))) == 418_432
    assert (
        count(lambda: AttentionLayer(128, 8, 0.1, 4, EPS, bipartite=False, rngs=nnx.Rngs(0)))
        == 281_216
    )
    assert (
        count(lambda: AttentionLayer(128, 8, 0.1, 4, EPS, bipartite=True, rngs=nnx.Rngs(0)))
        == 281_472
    )
    assert count(lambda: MLPLayer(2, 128, 128, EPS, rngs=nnx.Rngs(0))) == 17_152
    assert count(lambda: MLPLayer(128, 128, 12, EPS, rngs=nnx.Rngs(0))) == 18_316


def test_initialisation_like_pytorch():
    att = AttentionLayer(128, 8, 0.1, 4, EPS, bipartite=True, rngs=nnx.Rngs(0))
    w = np.asarray(att.to_g.kernel[...])  # 256 -> 128
    bound = math.sqrt(6 / (256 + 128))
    assert np.abs(w).max() <= bound and np.abs(w).max() > 0.95 * bound
    assert abs(w.std() - bound / math.sqrt(3)) < 0.03 * bound
    assert np.all(np.asarray(att.to_g.bias[...]) == 0) and att.to_k.bias is None
    assert att.prenorm_dst.epsilon == 1e-5 and not att.prenorm_dst.use_fast_variance
    assert np.all(np.asarray(att.postnorm.scale[...]) == 1)
    fe = FourierEmbedding(5, 128, 64, EPS, rngs=nnx.Rngs(1))
    freqs = np.asarray(fe.freqs[...])
    assert freqs.shape == (5, 64) and abs(freqs.std() - 0.02) < 0.003 and abs(freqs.mean()) < 0.003
    w1 = np.asarray(fe.w1[...])  # per-dimension Linear(129 -> 128)
    b1 = math.sqrt(6 / (129 + 128))
    assert np.abs(w1).max() <= b1 and abs(w1[3].std() - b1 / math.sqrt(3)) < 0.03 * b1
    assert np.all(np.asarray(fe.b1[...]) == 0) and np.all(np.asarray(fe.ln_scale[...]) == 1)
    e = np.asarray(embed(10, 128, rngs=nnx.Rngs(2)).embedding[...])
    assert abs(e.std() - 0.02) < 0.003


def _autodiff_fourier_sum(x, freqs, w1, b1, ln_s, ln_b, w2, b2):
    """Plain-jnp reference of ``fourier_mlp_sum`` (jnp.sin/cos, two-pass LN), left to autodiff."""
    out = 0.0
    for d in range(x.shape[-1]):
        u = x[:, d : d + 1]
        ang = 2.0 * math.pi * u * freqs[d][None, :]
        feat = jnp.concatenate([jnp.cos(ang), jnp.sin(ang), u], axis=-1)
        z = feat @ w1[d] + b1[d][None, :]
        mu = jnp.mean(z, axis=-1, keepdims=True)
        var = jnp.mean(jnp.square(z - mu), axis=-1, keepdims=True)
        y = (z - mu) / jnp.sqrt(var + EPS) * ln_s[d][None, :] + ln_b[d][None, :]
        out = out + jax.nn.relu(y) @ w2[d] + b2[d][None, :]
    return out


@pytest.mark.parametrize("rows", [37, 2800])
def test_fourier_mlp_sum_handwritten_backward_matches_autodiff(rows):
    """The custom VJP (recomputing each dimension) against autodiff of a plain reference, for every
    argument (inputs included), under vmap as in training; 37 rows take the all-dimensions-at-once
    forward, 2800 x 3 the per-dimension scan."""
    from epd_jax.layers import _FOURIER_VECTORISE_ROWS, fourier_mlp_sum

    assert 37 * 3 <= _FOURIER_VECTORISE_ROWS < 2800 * 3

    m = _perturb(FourierEmbedding(3, 16, 4, EPS, rngs=nnx.Rngs(0)), 11)
    params = [
        jnp.asarray(getattr(m, k)[...])
        for k in ("freqs", "w1", "b1", "ln_scale", "ln_bias", "w2", "b2")
    ]
    params[0] = params[0] * 40.0  # frequencies of a trained model, not the N(0, 0.02) init
    rng = np.random.default_rng(3)
    x = jnp.asarray(rng.normal(0, 2.0, (2, rows, 3)), jnp.float32)  # 2 "scenes"
    ct = jnp.asarray(rng.normal(0, 1.0, (2, rows, 16)), jnp.float32)

    def loss(f):
        return lambda x, *p: jnp.sum(jax.vmap(lambda xs: f(xs, *p))(x) * ct)

    ours = jax.jit(
        jax.grad(loss(lambda xs, *p: fourier_mlp_sum(xs, *p, EPS)), argnums=tuple(range(8)))
    )(x, *params)
    ref = jax.jit(jax.grad(loss(_autodiff_fourier_sum), argnums=tuple(range(8))))(x, *params)
    fwd = jax.vmap(lambda xs: fourier_mlp_sum(xs, *params, EPS))(x)
    np.testing.assert_allclose(
        fwd, jax.vmap(lambda xs: _autodiff_fourier_sum(xs, *params))(x), rtol=1e-4, atol=1e-4
    )
    names = ("x", "freqs", "w1", "b1", "ln_scale", "ln_bias", "w2", "b2")
    for name, a, b in zip(names, ours, ref):
        scale = float(jnp.max(jnp.abs(b)))
        assert scale > 0, name
        np.testing.assert_allclose(a, b, rtol=0, atol=2e-4 * scale, err_msg=name)


def test_pairwise_embedding_matches_dense_with_gradients():
    """embed_dims_pairwise (symmetric dims on the unordered pairs, mirrored) equals embed_dims on
    symmetric inputs, forward and parameter gradients under vmap; wrong shapes are refused."""
    from epd_jax.layers import mirror_pairs

    m = _perturb(FourierEmbedding(5, 16, 4, EPS, rngs=nnx.Rngs(0)), 5)
    gd, st = nnx.split(m)
    rng = np.random.default_rng(0)
    n = 7
    a = rng.normal(0, 2.0, (2, n, n, 5)).astype(np.float32)  # 2 "scenes"
    a[..., 0] = a[..., 0] + np.swapaxes(a[..., 0], 1, 2)  # dims 0 and 3 symmetric, others not
    a[..., 3] = np.cos(a[..., 3] + np.swapaxes(a[..., 3], 1, 2))
    x = jnp.asarray(a)
    ct = jnp.asarray(rng.normal(size=(2, n, n, 16)), jnp.float32)

    def loss(pairwise):
        def f(s, xs):
            mod = nnx.merge(gd, s)
            out = mod.embed_dims_pairwise(xs, (3, 0)) if pairwise else mod.embed_dims(xs)
            return out

        return lambda s: jnp.sum(jax.vmap(lambda xs: f(s, xs))(x) * ct), jax.vmap(
            lambda xs: f(st, xs)
        )(x)

    (l_pair, y_pair), (l_dense, y_dense) = loss(True), loss(False)
    np.testing.assert_allclose(np.asarray(y_pair), np.asarray(y_dense), rtol=1e-5, atol=1e-5)
    g_pair = jax.jit(jax.grad(l_pair))(st)
    g_dense = jax.jit(jax.grad(l_dense))(st)
    for gp, gdn in zip(jax.tree.leaves(g_pair), jax.tree.leaves(g_dense)):
        scale = float(np.max(np.abs(np.asarray(gdn)))) + 1e-12
        assert float(np.max(np.abs(np.asarray(gp) - np.asarray(gdn)))) <= 1e-4 * scale
    # mirror_pairs by hand: (n(n+1)/2, H) unordered-pair values -> symmetric grid; its custom
    # backward equals autodiff of the plain gather.
    yp = jnp.asarray(
        rng.normal(size=(6, 2)), jnp.float32
    )  # n = 3: (0,0),(0,1),(0,2),(1,1),(1,2),(2,2)
    grid = np.asarray(mirror_pairs(yp, 3))
    np.testing.assert_array_equal(grid[2, 1], np.asarray(yp)[4])
    np.testing.assert_array_equal(grid[1, 2], np.asarray(yp)[4])
    np.testing.assert_array_equal(grid[1, 1], np.asarray(yp)[3])
    pos = jnp.asarray([[0, 1, 2], [1, 3, 4], [2, 4, 5]])
    w = jnp.asarray(rng.normal(size=(3, 3, 2)), jnp.float32)
    np.testing.assert_allclose(
        jax.grad(lambda y: jnp.sum(mirror_pairs(y, 3) * w))(yp),
        jax.grad(lambda y: jnp.sum(y[pos] * w))(yp),
        rtol=1e-6,
    )
    with pytest.raises(ValueError, match="pairwise inputs"):
        m.embed_dims_pairwise(jnp.zeros((3, 4, 5)), (0,))
