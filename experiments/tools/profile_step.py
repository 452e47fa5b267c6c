"""Where the time of one compiled piece goes, op by op, from a ``jax.profiler`` trace.

    python -m experiments.tools.profile_step [--what step|encode] [--samples 32] [--calls 5]
        [--top 30]

Compiles one cached DDIM step (``denoise_cached``, S samples) or the encoder of the released model
on a dense synthetic scene of 50 agents / 150 map elements (``experiments.tools.bench_model``),
traces ``--calls`` calls and prints, per call: the summed time of every executed XLA op (thunk) by
the operation it came from (``op_name`` metadata of the optimised HLO: e.g. ``dot_general`` for the
matmuls, ``while/body/...`` for ops inside a ``lax.scan``), then the ``--top`` single ops with
their output shapes. XLA:CPU runs one op at a time here, so the op times add up to the call's wall
time (up to dispatch); use it to find what to optimise, and ``bench_train_sample`` for timings.
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import re
import sys
import tempfile

import jax
import jax.numpy as jnp
from flax import nnx

from epd_jax.config import ModelConfig
from epd_jax.model import EPDiffuser
from experiments.tools.bench_model import synthetic_inputs

# Trace events that are not XLA ops: runtime bookkeeping and the Python frames of this script.
_NOT_OPS = ("ThunkExecutor", "SlinkyThreadPool", "ParseArguments", "Pjit", "PjRt", "Execute")


def _op_table(hlo_text: str) -> dict:
    """Optimised-HLO instruction name -> (output shape, op_name metadata)."""
    table = {}
    for line in hlo_text.splitlines():
        m = re.match(r"\s*(?:ROOT )?%?([\w.\-]+) = (\S+) [a-z\-]+\(", line)
        if m:
            k = re.search(r'op_name="([^"]+)"', line)
            table[m.group(1)] = (m.group(2), k.group(1) if k else "")
    return table


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--what", choices=("step", "encode"), default="step")
    ap.add_argument("--samples", type=int, default=32)
    ap.add_argument("--calls", type=int, default=5)
    ap.add_argument("--top", type=int, default=30)
    args = ap.parse_args(argv)

    model = EPDiffuser(ModelConfig(), nnx.Rngs(0))
    gd, st = nnx.split(model)
    inp = jax.tree.map(jnp.asarray, synthetic_inputs(50, 150))
    encode = jax.jit(lambda s, i: nnx.merge(gd, s).encode(i, deterministic=True))
    if args.what == "encode":
        fn, fargs = encode, (st, inp)
    else:
        enc = encode(st, inp)
        cache = jax.jit(lambda s, e: nnx.merge(gd, s).prepare(e))(st, enc)
        x = jax.random.normal(jax.random.key(1), (args.samples, 50, 12))
        t = jnp.full((args.samples, 50), 500, jnp.int32)
        fn = jax.jit(lambda s, c, x, t: nnx.merge(gd, s).denoiser.call_cached(c, x, t))
        fargs = (st, cache, x, t)
    compiled = fn.lower(*fargs).compile()  # the executable traced below and whose HLO names ops
    for _ in range(3):  # warm up outside the trace
        jax.block_until_ready(compiled(*fargs))
    with tempfile.TemporaryDirectory() as d:
        with jax.profiler.trace(d, create_perfetto_trace=True):
            for _ in range(args.calls):
                jax.block_until_ready(compiled(*fargs))
        files = glob.glob(f"{d}/**/*perfetto_trace.json.gz", recursive=True)
        if not files:
            raise SystemExit(f"profile_step: no perfetto trace written under {d}")
        events = json.load(gzip.open(files[0]))
    events = events["traceEvents"] if isinstance(events, dict) else events
    per_op = collections.Counter()
    count = collections.Counter()
    for e in events:
        name = e.get("name", "")
        if e.get("ph") != "X" or "dur" not in e or name.startswith("$"):
            continue
        if any(name.startswith(p) for p in _NOT_OPS):
            continue
        per_op[name] += e["dur"] / 1e3 / args.calls  # ms per call
        count[name] += 1
    table = _op_table(compiled.as_text())
    by_source = collections.Counter()
    for name, ms in per_op.items():
        src = table.get(name, ("", "(runtime: " + name + ")"))[1]
        by_source[re.sub(r"^jit\([^)]*\)/", "", src) or name] += ms
    total = sum(per_op.values())
    print(
        f"{args.what} (samples {args.samples if args.what == 'step' else '-'}): "
        f"{total:.2f} ms of ops per call"
    )
    print("by source operation:")
    for src, ms in by_source.most_common(25):
        print(f"  {ms:8.2f} ms {100 * ms / total:5.1f} %  {src[:100]}")
    print(f"top {args.top} ops:")
    for name, ms in per_op.most_common(args.top):
        shape, src = table.get(name, ("", ""))
        print(
            f"  {ms:8.2f} ms x{count[name] // args.calls:<3d} {name:28s} {shape:34s} "
            f"{re.sub(r'^jit[(][^)]*[)]/', '', src)[-60:]}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
