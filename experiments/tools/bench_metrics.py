"""Benchmark of the JAX WOSAC scorer: scenarios/s for 32 rollouts, compile time, memory.

Scenes:
  * womd: synthetic WOMD-like scene, 50 sim agents (8 evaluated), 91 steps (10 / 80), 28 dense
    road-edge polylines (0.5 m spacing, up to 726 points) -> configs 2024 and 2025.
  * a2: synthetic A2-like scene, 50 agents, 110 steps (49 / 60), one closed CCW road-edge ring
    from ``a2_road_edges`` -> config 2024.
  * real_womd (if ../shared is present): the real WOMD test scenario, constant-velocity rollouts.

Run on one core (the target is <= 2 s per WOMD scenario after compilation):
  taskset -c 0 .venv/bin/python -m experiments.tools.bench_metrics [--runs 5] [--json out.json]
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import pathlib
import platform
import time

os.environ.setdefault(
    "XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from epd_jax.metrics import StepConfig, a2_road_edges, make_metric_scene, make_scorer, synthetic  # noqa: E402
from epd_jax.timing import median_time  # noqa: E402

R = 32


def womd_like():
    st = StepConfig.womd()
    sc = synthetic.synthetic_scene(
        50, st, n_eval=8, seed=0, edge_spacing=0.5, edge_points=726, n_side_streets=22
    )
    return "womd", st, sc


def a2_like():
    st = StepConfig.a2()
    sc = synthetic.synthetic_scene(50, st, n_eval=8, seed=1)
    x_max = float(np.abs(np.asarray(sc.xyzh)[..., 0]).max()) + 20
    # drivable areas: overlapping road rectangles plus a side street, merged into one CCW ring
    xs = np.linspace(-x_max, x_max, 9)
    areas = [np.array([[a, -7], [b + 1, -7], [b + 1, 7], [a, 7]]) for a, b in zip(xs[:-1], xs[1:])]
    areas.append(np.array([[20, 6], [30, 6], [30, 60], [20, 60]]))
    ring = a2_road_edges(areas)[0]
    # densify the ring to ~1 m spacing, like AV2 drivable-area boundaries
    seg = np.linalg.norm(np.diff(ring[:, :2], axis=0), axis=1)
    s = np.r_[0, np.cumsum(seg)]
    u = np.linspace(0, s[-1], int(s[-1]) + 1)
    dense = np.stack(
        [np.interp(u, s, ring[:, 0]), np.interp(u, s, ring[:, 1]), np.zeros_like(u)], 1
    )
    sc = make_metric_scene(
        xyzh=np.asarray(sc.xyzh) * np.array([1, 1, 0, 1], np.float32),
        valid=sc.valid,
        box=sc.box,
        object_type=sc.object_type,
        object_id=sc.object_id,
        eval_mask=sc.eval_mask,
        current_index=st.current_index,
        road_edges=[dense],
    )
    return "a2", st, sc


def real_womd():
    paths = sorted(
        glob.glob(
            str(
                pathlib.Path(__file__).resolve().parents[3]
                / "shared/data/real/womd/scenario_proto/*.tfrecord"
            )
        )
    )
    if not paths:
        return None
    from data_prep import waymo
    from epd_jax.metrics.scene import metric_scene_from_scenario

    _, msg = next(waymo.read_scenarios(paths[0]))
    return "real_womd", StepConfig.womd(), metric_scene_from_scenario(msg, StepConfig.womd())


def bench(name, st, sc, cfg, runs):
    rolls = jnp.asarray(synthetic.constant_velocity_rollouts(sc, st, R, speed_noise=0.15))
    scene = jax.tree_util.tree_map(jnp.asarray, sc)
    n_eval = int(np.sum(np.asarray(sc.eval_mask)))
    fn = make_scorer(cfg, st, max(n_eval, 1))
    t0 = time.perf_counter()
    compiled = fn.lower(scene, rolls).compile()
    t_compile = time.perf_counter() - t0
    mem = compiled.memory_analysis()
    temp_mb = getattr(mem, "temp_size_in_bytes", 0) / 2**20 if mem is not None else float("nan")
    jax.block_until_ready(compiled(scene, rolls))
    inputs = jax.block_until_ready([rolls + jnp.float32(0.01 * i) for i in range(runs)])
    outs = []

    def score_next():  # new inputs each run
        outs.append(compiled(scene, inputs[len(outs)]))
        return outs[-1]

    med, _ = median_time(score_next, runs, warmup=0)
    out = outs[-1]
    res = dict(
        scene=name,
        config=cfg,
        agents=int(np.sum(np.asarray(sc.sim_mask))),
        evaluated=n_eval,
        steps=f"{st.current_index}/{st.n_sim}/{st.n_total}",
        road_edge=list(np.shape(sc.road_edge)),
        compile_s=round(t_compile, 2),
        median_s=round(med, 3),
        scenarios_per_s=round(1 / med, 2),
        temp_memory_mb=round(temp_mb, 1),
        meta=round(float(out["realism_meta_metric"]), 4),
    )
    print(json.dumps(res))
    return res


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--json", default="")
    args = ap.parse_args()
    print(
        json.dumps(
            dict(
                jax=jax.__version__,
                device=str(jax.devices()[0]),
                cpu=platform.processor() or platform.machine(),
                affinity=len(os.sched_getaffinity(0)),
            )
        )
    )
    results = []
    name, st, sc = womd_like()
    for cfg in ("2024", "2025"):
        results.append(bench(name, st, sc, cfg, args.runs))
    name, st, sc = a2_like()
    results.append(bench(name, st, sc, "2024", args.runs))
    real = real_womd()
    if real is not None:
        results.append(bench(*real, "2025", args.runs))
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
