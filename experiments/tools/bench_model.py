"""Times the encoder and one denoiser call of the released model at the paper's benchmark shape
(50 agents, 150 map elements, 6 samples; reference-notes §13) under jit, on the default JAX device.

    python -m experiments.tools.bench_model [--repeats 7] [--agents 50] [--map 150] [--samples 6]

Prints compile times and the median / min wall time of each call (block_until_ready).
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from epd_jax.config import ModelConfig
from epd_jax.model import EPDiffuser
from epd_jax.timing import median_time


def synthetic_inputs(a: int, m: int, seed: int = 0) -> dict:
    """A dense synthetic scene (everything within ~100 m: nearly complete graphs, the worst case)."""
    rng = np.random.default_rng(seed)
    f32 = np.float32
    return {
        "agent_pos": rng.uniform(-50, 50, (a, 2)).astype(f32),
        "agent_heading": rng.uniform(-np.pi, np.pi, a).astype(f32),
        "agent_valid": np.ones(a, bool),
        "agent_current": np.ones(a, bool),
        "agent_type": rng.integers(0, 10, a).astype(np.int32),
        "time_window": np.tile(np.array([0.0, 4.9], f32), (a, 1)),
        "hist_input": rng.normal(0, 5, (a, 10)).astype(f32),
        "map_pos": rng.uniform(-60, 60, (m, 2)).astype(f32),
        "map_heading": rng.uniform(-np.pi, np.pi, m).astype(f32),
        "map_valid": np.ones(m, bool),
        "map_type": rng.integers(0, 4, m).astype(np.int32),
        "map_input": rng.normal(0, 3, (m, 6)).astype(f32),
    }


def main(argv=None) -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--agents", type=int, default=50)
    ap.add_argument("--map", type=int, default=150)
    ap.add_argument("--samples", type=int, default=6)
    args = ap.parse_args(argv)
    model = EPDiffuser(ModelConfig(), nnx.Rngs(0))
    graphdef, state = nnx.split(model)
    inp = jax.tree.map(jnp.asarray, synthetic_inputs(args.agents, args.map))
    x_t = jnp.asarray(
        np.random.default_rng(1).normal(size=(args.samples, args.agents, 12)), jnp.float32
    )
    t = jnp.full((args.samples, args.agents), 500, jnp.int32)

    @jax.jit
    def encode(state, inp):
        return nnx.merge(graphdef, state).encode(inp, deterministic=True)

    @jax.jit
    def denoise(state, enc, x_t, t):
        return nnx.merge(graphdef, state).denoise(enc, x_t, t, deterministic=True)

    @jax.jit
    def prepare(state, enc):
        return nnx.merge(graphdef, state).prepare(enc)

    @jax.jit
    def denoise_cached(state, cache, x_t, t):
        return nnx.merge(graphdef, state).denoise_cached(cache, x_t, t)

    print(f"device: {jax.devices()[0].device_kind}; A={args.agents} M={args.map} S={args.samples}")
    t0 = time.perf_counter()
    enc = jax.block_until_ready(encode(state, inp))
    t1 = time.perf_counter()
    jax.block_until_ready(denoise(state, enc, x_t, t))
    t2 = time.perf_counter()
    cache = jax.block_until_ready(prepare(state, enc))
    jax.block_until_ready(denoise_cached(state, cache, x_t, t))
    t3 = time.perf_counter()
    print(
        f"compile+first call: encode {t1 - t0:.1f} s, denoise {t2 - t1:.1f} s, "
        f"prepare+denoise_cached {t3 - t2:.1f} s"
    )
    for name, fn in (
        ("encode", lambda: encode(state, inp)),
        ("denoise", lambda: denoise(state, enc, x_t, t)),
        ("prepare", lambda: prepare(state, enc)),
        ("denoise_cached", lambda: denoise_cached(state, cache, x_t, t)),
    ):
        med, ts = median_time(fn, args.repeats, warmup=0)  # warmed up by the first calls above
        print(
            f"{name:15s} median {1e3 * med:8.2f} ms   min {1e3 * min(ts):8.2f} ms   (n={len(ts)})"
        )


if __name__ == "__main__":
    main()
