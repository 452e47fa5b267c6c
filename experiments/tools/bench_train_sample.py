"""Benchmark the sampler and the train step of the production model on the current machine.

    python -m experiments.tools.bench_train_sample [--reps 5] [--skip-train] [--skip-sampler]
        [--json OUT] [--micro-batch 4] [--set KEY=VALUE ...]

* Sampler latency for one scene of 50 agents and 150 map elements (the paper's benchmark size,
  parity scene S1): 6 samples x 5 DDIM steps and 32 x 10; the encoder (encode + prepare) is timed
  on its own, the DDIM loop is the difference.
* Train step at batch 32 with the production config (scene S1 padded to 64 agents / 160 map
  elements, 32 copies): step time, scenes/s.
* Compile times (lower + compile), XLA memory analysis, peak RSS; for the sampler the XLA
  cost-analysis FLOPs of encode + prepare and of one DDIM step compiled without loops
  (``loop_free_flops``), encode + K steps over the measured time, as a fraction of the measured
  2048 x 2048 fp32 matmul rate.

Medians of ``--reps`` timed runs after one warm-up call. Random weights (timing does not depend on
them). (Written as ``bench_model.py`` by the train-sample helper; renamed because another helper's
encoder/denoiser micro-benchmark took that name.)
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from epd_jax import features, layers, sampler, train
from epd_jax import model as model_lib
from epd_jax.config import Config, replace
from epd_jax.schema import SceneSizes, empty_record
from epd_jax.timing import matmul_gflops, median_time


def compiled_flops(compiled) -> float:
    """XLA cost-analysis FLOPs of a compiled executable (NaN when the backend gives none)."""
    ca = compiled.cost_analysis()
    ca = ca[0] if isinstance(ca, (list, tuple)) else ca
    return float(ca.get("flops", float("nan")))


def _compile(fn, *args):
    t0 = time.perf_counter()
    lowered = fn.lower(*args)
    t1 = time.perf_counter()
    compiled = lowered.compile()
    t2 = time.perf_counter()
    info = {"lower_s": t1 - t0, "compile_s": t2 - t1}
    try:
        ma = compiled.memory_analysis()
        info["memory_bytes"] = {
            k: int(getattr(ma, k))
            for k in (
                "argument_size_in_bytes",
                "output_size_in_bytes",
                "temp_size_in_bytes",
                "generated_code_size_in_bytes",
            )
            if hasattr(ma, k)
        }
    except Exception as e:  # memory analysis is backend dependent
        info["memory_bytes"] = f"unavailable: {e}"
    try:
        info["flops"] = compiled_flops(compiled)
    except Exception as e:
        info["flops"] = f"unavailable: {e}"
    return compiled, info


def parity_scene_record(sizes: SceneSizes):
    """Parity scene S1 (50 agents, 150 map elements): (unpadded record, record padded to sizes)."""
    from epd_jax.parity import parity_record

    src = parity_record("S1")
    rec = empty_record(sizes)
    for k, v in src.items():
        v = np.asarray(v)
        if v.ndim == 0 or k.startswith("global"):
            rec[k] = v.astype(rec[k].dtype)
        else:
            rec[k][: v.shape[0]] = v.astype(rec[k].dtype)
    return src, rec


def encode_prepare_fn(gd, rest):
    """``(params, batch) -> DenoiserCache`` of every scene: encode + prepare, vmapped (not jitted)."""

    def enc_fn(p, b):
        def one(inp):
            m = nnx.merge(gd, p, rest)
            return m.prepare(m.encode(inp, deterministic=True))

        return jax.vmap(one)(b)

    return enc_fn


def loop_free_flops(gd, params, rest, batch, samples: int) -> tuple[float, float]:
    """XLA cost-analysis FLOPs of (encode + prepare, one cached DDIM step at ``samples``) for
    ``batch``, each compiled (not run) WITHOUT loops: XLA counts a loop body once, so the sampler's
    ``lax.scan`` over steps and the Fourier MLPs' scan over input dimensions would be undercounted.
    The Fourier MLPs are traced with their all-dimensions-at-once form (same matmuls, same FLOPs).
    The DDIM update's few elementwise ops per step are not included."""
    enc_fn = encode_prepare_fn(gd, rest)
    saved = layers._FOURIER_VECTORISE_ROWS
    layers._FOURIER_VECTORISE_ROWS = 1 << 62  # read at trace time; fresh lambdas retrace
    try:
        enc = compiled_flops(jax.jit(lambda p, b: enc_fn(p, b)).lower(params, batch).compile())
        cache = jax.eval_shape(enc_fn, params, batch)
        nb, na, nx = batch["x0"].shape
        x = jax.ShapeDtypeStruct((nb, samples, na, nx), jnp.float32)
        t = jax.ShapeDtypeStruct((nb, samples, na), jnp.int32)

        def step(p, c, x, t):
            m = nnx.merge(gd, p, rest)
            return jax.vmap(m.denoise_cached)(c, x, t)

        stp = compiled_flops(jax.jit(step).lower(params, cache, x, t).compile())
    finally:
        layers._FOURIER_VECTORISE_ROWS = saved
    return enc, stp


def bench_sampler(cfg, reps, out):
    src, _ = parity_scene_record(cfg.data)
    model = model_lib.EPDiffuser(cfg.model, nnx.Rngs(0))
    gd, params, rest = train.split_model(model)
    fields = jax.device_put(features.stack_fields([src]))  # what the sampler takes
    batch = jax.device_put(features.host_inputs(fields, cfg.model))  # model inputs: the encoder's
    key = jax.random.key(0)

    enc_fn = encode_prepare_fn(gd, rest)
    enc_c, enc_info = _compile(jax.jit(enc_fn), params, batch)
    t_enc, _ = median_time(lambda: enc_c(params, batch), reps)
    out["encoder"] = {"median_ms": 1e3 * t_enc, **enc_info}
    print(f"encoder: {1e3 * t_enc:.1f} ms, compile {enc_info['compile_s']:.1f} s", flush=True)
    for s, k in ((6, 5), (32, 10)):
        fn = sampler.make_sample_fn(gd, cfg, s, k)
        c, info = _compile(fn, (params, rest), fields, key)
        t, ts = median_time(lambda: c((params, rest), fields, key), reps)
        enc_flops, step_flops = loop_free_flops(gd, params, rest, batch, s)
        total = enc_flops + k * step_flops
        info["flops_as_compiled"] = info.pop("flops")  # loops counted once: not the work done
        out[f"sample_S{s}_K{k}"] = {
            "median_ms": 1e3 * t,
            "runs_ms": [1e3 * x for x in ts],
            "ddim_loop_ms": 1e3 * (t - t_enc),
            **info,
            "gflop_encode_prepare": enc_flops / 1e9,
            "gflop_per_step": step_flops / 1e9,
            "gflop_total": total / 1e9,
            "gflops_per_s": total / t / 1e9,
        }
        print(
            f"sample S={s} K={k}: {1e3 * t:.1f} ms (encoder {1e3 * t_enc:.1f} ms, loop "
            f"{1e3 * (t - t_enc):.1f} ms), compile {info['compile_s']:.1f} s; "
            f"{total / 1e9:.1f} GFLOP (encode + prepare {enc_flops / 1e9:.2f}, step "
            f"{step_flops / 1e9:.2f}) = {total / t / 1e9:.0f} GFLOP/s",
            flush=True,
        )


def bench_train(cfg, reps, out, micro_batch):
    _, rec = parity_scene_record(cfg.data)
    model = model_lib.EPDiffuser(cfg.model, nnx.Rngs(0))
    gd, _, _ = train.split_model(model)
    tx = train.make_optimizer(cfg.train, 6248)
    state = train.init_state(model, tx, cfg)
    bs = cfg.train.batch_size
    batch = jax.device_put(features.stack_fields([rec] * bs, frames=False))
    key = jax.random.key(0)
    step = train.make_train_step(gd, tx, cfg, micro_batch=micro_batch)
    c, info = _compile(step, state, batch, key)
    holder = {"s": state}

    def run():
        holder["s"], m = c(holder["s"], batch, key)
        return m["loss"]

    t, ts = median_time(run, reps)
    # The step's loops (micro-batch chunks, the Fourier MLPs' backward over dimensions) are each
    # counted once by XLA's cost analysis, so no FLOP rate is derived from it.
    info["flops_as_compiled"] = info.pop("flops")
    out[f"train_step_B{bs}_micro{micro_batch}"] = {
        "median_s": t,
        "runs_s": ts,
        "scenes_per_s": bs / t,
        **info,
    }
    print(
        f"train step B={bs}: {t:.2f} s ({bs / t:.1f} scenes/s), compile {info['compile_s']:.1f} s",
        flush=True,
    )


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--reps", type=int, default=5)
    p.add_argument("--skip-train", action="store_true")
    p.add_argument("--skip-sampler", action="store_true")
    p.add_argument("--json", default=None)
    p.add_argument("--micro-batch", type=int, default=4, help="train step gradient chunk (scenes)")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="config override on the released config, e.g. train.noise_draws=8",
    )
    args = p.parse_args(argv)
    import flax
    import optax

    from epd_jax.config import parse_overrides as _overrides

    overrides = _overrides(args.set)
    cfg = replace(Config(), **overrides)
    out = {
        "overrides": {k: repr(v) for k, v in overrides.items()},
        "machine": {
            "platform": platform.platform(),
            "processor": platform.processor(),
            "cpu_count": os.cpu_count(),
            "device": str(jax.devices()[0]),
            "jax": jax.__version__,
            "flax": flax.__version__,
            "optax": optax.__version__,
            "load_avg_start": os.getloadavg(),
        },
    }
    gflops = matmul_gflops(2048, args.reps)
    out["matmul_2048_fp32_gflops"] = gflops
    print(f"2048^2 fp32 matmul: {gflops:.1f} GFLOP/s", flush=True)
    if not args.skip_sampler:
        bench_sampler(cfg, args.reps, out)
    if not args.skip_train:
        bench_train(cfg, args.reps, out, args.micro_batch)
    out["peak_rss_gib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    out["machine"]["load_avg_end"] = os.getloadavg()
    for v in out.values():
        if isinstance(v, dict) and isinstance(v.get("gflops_per_s"), float):
            v["fraction_of_matmul_rate"] = v["gflops_per_s"] / out["matmul_2048_fp32_gflops"]
    print(json.dumps(out, indent=1))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
