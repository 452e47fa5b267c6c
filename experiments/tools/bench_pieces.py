"""Times the model's hot pieces under ``jax.jit`` against their plain alternatives, in one process
(so the ratios hold on a noisy machine):

    python -m experiments.tools.bench_pieces [--repeats 9]

* the per-dimension Fourier MLPs of one edge embedding (``layers.fourier_mlp_sum``, hand-written
  backward) vs autodiff of a plain-jnp version, forward and forward + backward, at 25,600 rows
  (the pl2pl edges of one scene padded to 160 map elements);
* an attention layer with one sample (training / encoder) through the reassociated edge terms
  (``attend_edges``) vs projecting every edge (``project_edges`` + ``attend``), forward + backward;
* the cached per-edge contractions at 6 and 32 samples: broadcast-reduce vs batched matmul with
  normalised weights vs the sampler's form (``layers._softmax_numerators``: normalisation deferred
  to the messages, each dot in its natural output order).

Prints medians (ms) and the 2048^2 fp32 matmul rate measured at the start.
"""

from __future__ import annotations

import argparse
import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from epd_jax import layers
from epd_jax.timing import matmul_gflops, median_time


def plain_fourier_sum(x, freqs, w1, b1, ln_s, ln_b, w2, b2, eps=1e-5):
    """The same function as ``layers.fourier_mlp_sum`` in plain jnp (left to autodiff)."""
    out = 0.0
    for d in range(x.shape[-1]):
        u = x[:, d : d + 1]
        ang = 2.0 * math.pi * u * freqs[d][None, :]
        z = jnp.concatenate([jnp.cos(ang), jnp.sin(ang), u], axis=-1) @ w1[d] + b1[d][None, :]
        mu = jnp.mean(z, axis=-1, keepdims=True)
        var = jnp.mean(jnp.square(z - mu), axis=-1, keepdims=True)
        y = (z - mu) * jax.lax.rsqrt(var + eps) * ln_s[d][None, :] + ln_b[d][None, :]
        out = out + jax.nn.relu(y) @ w2[d] + b2[d][None, :]
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=9)
    args = ap.parse_args(argv)
    r, rng = args.repeats, np.random.default_rng(0)
    print(f"2048^2 fp32 matmul: {matmul_gflops(2048, r):.1f} GFLOP/s")

    fe = layers.FourierEmbedding(5, 128, 64, 1e-5, rngs=nnx.Rngs(0))
    p = [
        jnp.asarray(getattr(fe, k)[...])
        for k in ("freqs", "w1", "b1", "ln_scale", "ln_bias", "w2", "b2")
    ]
    x = jnp.asarray(rng.normal(0, 1, (25600, 5)), jnp.float32)
    ct = jnp.asarray(rng.normal(0, 1, (25600, 128)), jnp.float32)
    ours = lambda x, *p: layers.fourier_mlp_sum(x, *p, 1e-5)  # noqa: E731
    for name, f in (
        ("fourier_mlp_sum (custom VJP)", ours),
        ("plain jnp + autodiff", plain_fourier_sum),
    ):
        jf = jax.jit(f)
        fwd = 1e3 * median_time(lambda: jf(x, *p), r)[0]
        grad = jax.jit(jax.grad(lambda p, x: jnp.sum(f(x, *p) * ct)))
        print(
            f"edge Fourier MLPs, 25,600 x 5: {name:30s} fwd {fwd:7.1f} ms   "
            f"fwd+bwd {1e3 * median_time(lambda: grad(p, x), r)[0]:7.1f} ms"
        )

    for bip, nd, ns in ((False, 160, 160), (True, 64, 160)):
        m = layers.AttentionLayer(128, 8, 0.1, 4, 1e-5, bipartite=bip, rngs=nnx.Rngs(0))
        gd, st = nnx.split(m)
        xd = jnp.asarray(rng.normal(size=(1, nd, 128)), jnp.float32)
        xs = jnp.asarray(rng.normal(size=(ns, 128)), jnp.float32) if bip else None
        rr = jnp.asarray(rng.normal(size=(nd, ns, 128)), jnp.float32)
        mk = jnp.asarray(rng.random((nd, ns)) < 0.9)
        key = jax.random.key(0)

        def loss(st, xd, rr, reassociate):
            mm = nnx.merge(gd, st)
            k, v = mm.project_src(xd if xs is None else xs)
            if reassociate:
                y = mm.attend_edges(xd, k, v, rr, mk, key=key)
            else:
                y = mm.attend(xd, k, v, *mm.project_edges(rr), mk, key=key)
            return jnp.sum(y**2)

        for reassociate in (True, False):
            g = jax.jit(
                jax.grad(lambda st, xd, rr, ra=reassociate: loss(st, xd, rr, ra), argnums=(0, 2))
            )
            print(
                f"attention {nd}x{ns}, 1 sample, fwd+bwd: "
                f"{'reassociated edge terms' if reassociate else 'projected edges':24s} "
                f"{1e3 * median_time(lambda: g(st, xd, rr), r)[0]:7.1f} ms"
            )

    mask = jnp.asarray(rng.random((50, 150)) < 0.9)
    for s in (6, 32):
        q = jnp.asarray(rng.normal(size=(s, 50, 8, 16)), jnp.float32)
        kf = jnp.asarray(rng.normal(size=(50, 8, 150, 16)), jnp.float32)

        def bcast(q, kf):
            lg = jnp.sum(jnp.transpose(q, (1, 2, 0, 3))[:, :, :, None, :] * kf[:, :, None], axis=-1)
            al = layers._masked_softmax(lg, mask[:, None, None, :])
            return jnp.transpose(jnp.sum(al[..., None] * kf[:, :, None], axis=-2), (2, 0, 1, 3))

        def gemm(q, kf):  # normalised weights, messages einsum'd straight into (S, i, h, d)
            al = layers._masked_softmax(
                jnp.einsum("sihd,ihjd->ihsj", q, kf), mask[:, None, None, :]
            )
            return jnp.einsum("ihsj,ihjd->sihd", al, kf)

        def deferred(q, kf):  # the sampler's form: unnormalised weights, natural dot order
            e, scale = layers._softmax_numerators(layers._edge_logits(q, kf), mask)
            return layers._sample_major(layers._edge_messages(e, kf) * scale)

        for name, f in (
            ("broadcast-reduce", bcast),
            ("batched matmul", gemm),
            ("deferred softmax", deferred),
        ):
            jf = jax.jit(f)
            print(
                f"cached pl2a logits + softmax + messages, {s:2d} samples: {name:18s} "
                f"{1e3 * median_time(lambda: jf(q, kf), r)[0]:7.2f} ms"
            )


if __name__ == "__main__":
    main()
