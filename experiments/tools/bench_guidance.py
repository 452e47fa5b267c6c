"""Sampling time of the guided sampler against the unguided one, alternated in one process (the
issue's target: at 32 samples x 10 DDIM steps on the parity scene S1, guidance in x0 mode costs
at most 1.5x the unguided sampler, full mode at most 3x).

    python -m experiments.tools.bench_guidance [--config base|S|smoke | --checkpoint PATH]
        [--parity DIR] [--shards DIR --scene-index N] [--samples 32] [--ddim-steps 10]
        [--rounds 5] [--out FILE.json]

Three compiled samplers (``epd_jax.sampler.make_sample_fn``) on one scene (batch of 1):
``unguided``; ``x0`` (``GuidanceConfig(costs=("collision", "offroad"), mode="x0")``, both weights
1, every step guided, one inner step, default clip); ``full`` (the same in ``mode="full"``: the
gradient through the denoiser). Each is lowered and compiled ahead of time (compile seconds
reported apart, never in the timings; loads from the persistent compilation cache when it holds
them, ``--no-compile-cache`` for cold compiles), called once untimed (warm-up), then timed: every round
calls each variant once (``block_until_ready``), the order rotated round to round, so slow drifts
of the machine hit all three alike. Reported per variant: median, min, max seconds per call, and
the ratio of its median to the unguided median.

The model: ``--checkpoint`` (``epd_jax.checkpoint.load_model``), else random weights of a named
config (``experiments.configs.base``; default ``base``, the released 3.0 M-parameter model; the
time does not depend on the weights, only on the config). The scene: the parity scene S1
(``epd_jax.parity.parity_record``; its agent ids are the row numbers, its focal agent and AV the
npz's ``agent_agent_index`` / ``agent_av_index``). S1 has no ``map_features``, hence no road edges:
``guidance.guide_inputs`` then pads no segment and the offroad cost is a constant 0 (time a
shard scene for its cost). ``--shards DIR --scene-index N`` times scene
N of a shard directory instead (road edges from its map features), cut to its valid agents and map
elements.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time

from epd_jax import cli

VARIANTS = ("unguided", "x0", "full")
COSTS = ("collision", "offroad")
TARGETS = {"x0": 1.5, "full": 3.0}  # the bound on the median ratio to unguided


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m experiments.tools.bench_guidance", description=__doc__.split("\n\n")[0]
    )
    src = p.add_mutually_exclusive_group()
    src.add_argument(
        "--config",
        default=None,
        help="random weights of this named config (experiments.configs.base; default base)",
    )
    src.add_argument("--checkpoint", default=None, help="a model (epd_jax.checkpoint.load_model)")
    p.add_argument("--parity", default="../shared/data/parity", help="folder of scene_S1.npz")
    p.add_argument("--scene", default="S1", help="parity scene name (S1 or S2)")
    p.add_argument("--shards", default=None, help="time a shard scene instead of the parity one")
    p.add_argument("--scene-index", type=int, default=0, help="scene number in --shards")
    p.add_argument(
        "--max-agents", type=int, default=None, help="keep the parity scene's first N agents"
    )
    p.add_argument(
        "--max-map", type=int, default=None, help="keep the parity scene's first M map elements"
    )
    p.add_argument("--samples", type=int, default=32)
    p.add_argument("--ddim-steps", type=int, default=10)
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--weight", type=float, default=1.0, help="weight of both costs")
    p.add_argument(
        "--guide-last-steps", type=int, default=None, help="guide the last k steps (default all)"
    )
    p.add_argument("--guide-inner-steps", type=int, default=1, help="corrections per step")
    p.add_argument(
        "--guide-param",
        action="append",
        default=[],
        metavar="COST.KEY=VALUE",
        help="static cost parameter over guidance.DEFAULT_PARAMS (repeatable)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="JSON summary (written atomically)")
    return cli.add_common_args(p)


def parity_scene(name: str, folder, max_agents=None, max_map=None) -> dict:
    """The parity scene as a record with what ``guidance.guide_inputs`` reads besides the model
    fields: agent ids (row numbers), focal / AV rows (from the npz) and the scenario id;
    optionally cut to its first agents / map elements (focal and AV rows must stay)."""
    import pathlib

    import numpy as np

    from epd_jax import parity

    rec = parity.parity_record(name, max_agents, max_map, folder=folder)
    z = np.load(pathlib.Path(folder) / f"scene_{name}.npz")
    a = len(rec["agent_valid"])
    focal, av = int(z["agent_agent_index"]), int(z["agent_av_index"])
    if max(focal, av) >= a:
        raise ValueError(f"--max-agents {a} drops the focal agent (row {focal}) or AV (row {av})")
    rec.setdefault("agent_ids", np.array([str(i) for i in range(a)]))
    rec.setdefault("focal_index", np.int32(focal))
    rec.setdefault("av_index", np.int32(av))
    rec.setdefault("scenario_id", f"parity_{name}")
    return rec


def shard_scene(shards, index: int) -> dict:
    """Scene ``index`` of a shard directory, cut to its last valid agent and map element."""
    import numpy as np

    from epd_jax import buckets, data

    ds = data.ShardDataset(shards)
    if not 0 <= index < ds.num_scenes:
        raise ValueError(f"{shards}: --scene-index {index} not in [0, {ds.num_scenes})")
    for i, rec in enumerate(ds.records()):
        if i == index:
            na = int(np.flatnonzero(rec["agent_valid"])[-1]) + 1
            nm = int(np.flatnonzero(rec["map_valid"])[-1]) + 1 if np.any(rec["map_valid"]) else 1
            return buckets.slice_to(rec, (na, nm), batched=False)
    raise AssertionError("unreachable")


def _stats(times: list[float], base: float | None) -> dict:
    med = statistics.median(times)
    out = {"median_s": med, "min_s": min(times), "max_s": max(times), "runs_s": list(times)}
    if base is not None:
        out["ratio_to_unguided"] = med / base
    return out


def markdown(summary: dict) -> str:
    run = summary["run"]
    lines = [
        f"Guided sampling time, {run['samples']} samples x {run['ddim_steps']} DDIM steps, scene "
        f"{run['scene']} ({run['num_agents']} agents, {run['num_map_elements']} map elements, "
        f"{run['road_edge_segments']} road-edge segments, padded to {run['padded_segments']}), "
        f"model {run['model']} ({run['num_params']:,} parameters), {run['rounds']} rounds "
        f"alternated",
        "",
        "| variant | compile (s) | median (s) | min (s) | max (s) | median / unguided | target |",
        "|---|---:|---:|---:|---:|---:|---|",
    ]
    for v in VARIANTS:
        r = summary["variants"][v]
        ratio = r.get("ratio_to_unguided", 1.0)
        target = (
            f"<= {TARGETS[v]}x: {'met' if ratio <= TARGETS[v] else 'MISSED'}"
            if v in TARGETS
            else ""
        )
        lines.append(
            f"| {v} | {r['compile_s']:.1f} | {r['median_s']:.4f} | {r['min_s']:.4f} | "
            f"{r['max_s']:.4f} | {ratio:.2f} | {target} |"
        )
    m = summary["machine"]
    last = run.get("last_steps")
    steps = "every step" if not last else f"the last {last} steps"
    params = run["guidance"]["x0"]["cost_params"]
    lines += [
        "",
        f"Machine: jax {m['jax']}, device {m['device']}, os.cpu_count() {m['cpu_count']}, "
        f"load average {m['load_average']} (before the run), {m['processor']}.",
        f"Guidance: costs {', '.join(COSTS)}, weight {run['weight']:g} each, {steps}, "
        f"{run.get('inner_steps', 1)} inner step(s), clip {run['max_step']} m; cost "
        f"parameters {params}.",
    ]
    if run["road_edge_segments"] == 0:
        lines.append(
            "Note: the scene has no road edges (no map_features): no segment is padded in and "
            "the offroad cost compiles to a constant 0 (guidance.guide_inputs)."
        )
    lines += [
        "Sanity: max |x0 - x0_unguided| (m): "
        + ", ".join(f"{v} {summary['variants'][v]['max_x0_change_m']:.3g}" for v in VARIANTS[1:])
        + "; mean collision / offroad cost per sample: "
        + ", ".join(
            f"{v} {summary['variants'][v]['collision_cost']:.4g} / "
            f"{summary['variants'][v]['offroad_cost']:.4g}"
            for v in VARIANTS
        )
        + ".",
        "Compile seconds include tracing and lowering; with a warm persistent compilation cache "
        "they are cache loads (--no-compile-cache for a cold compile).",
    ]
    return "\n".join(lines)


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    cli.setup(args)
    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    import jax
    import jax.numpy as jnp
    import numpy as np
    from flax import nnx

    from epd_jax import checkpoint, features, guidance, guidance_costs, outputs, sampler, train
    from epd_jax import model as model_lib

    try:
        if args.checkpoint is not None:
            loaded = checkpoint.load_model(args.checkpoint)
            cfg, gd = loaded.config, loaded.graphdef
            variables = loaded.variables
            model_name = loaded.source
        else:
            from experiments.configs.base import get_config

            name = args.config or "base"
            cfg = get_config(name)
            gd, params, rest = train.split_model(
                model_lib.EPDiffuser(cfg.model, nnx.Rngs(args.seed))
            )
            variables = (params, rest)
            model_name = f"config {name}, random weights"
        if args.shards is not None:
            rec = shard_scene(args.shards, args.scene_index)
            scene_name = f"{args.shards}[{args.scene_index}] ({rec['scenario_id']})"
        else:
            rec = parity_scene(args.scene, args.parity, args.max_agents, args.max_map)
            scene_name = f"parity {args.scene}"
        params = cli.parse_guide_params(args.guide_param)
    except (*cli.known_errors(), FileNotFoundError, ValueError) as e:
        return cli.fail("bench_guidance", e, args)
    num_params = int(sum(np.size(x) for x in jax.tree.leaves(variables[0])))
    s, k = args.samples, args.ddim_steps
    fields = jax.device_put(features.stack_fields([rec]))
    variables = jax.device_put(variables)
    key = jax.random.key(args.seed)
    gcfgs = {
        v: guidance.GuidanceConfig(
            costs=COSTS,
            mode=v,
            last_steps=args.guide_last_steps,
            inner_steps=args.guide_inner_steps,
            cost_params=params,
        )
        for v in VARIANTS[1:]
    }
    spec = guidance.GuidanceSpec(gcfgs["x0"], {c: args.weight for c in COSTS})
    guide = jax.device_put(guidance.guide_inputs([rec], spec, cfg.model))
    n_edges = int(np.sum(np.asarray(guide.scene.edge_valid)))
    padded = int(np.shape(guide.scene.edge_valid)[-1])

    fns, compile_s, lower_s = {}, {}, {}
    for v in VARIANTS:
        g = gcfgs.get(v)
        fn = jax.jit(sampler.make_sample_fn(gd, cfg, s, k, jit=False, guidance=g))
        call_args = (variables, fields, key) if g is None else (variables, fields, key, None, guide)
        t0 = time.perf_counter()
        lowered = fn.lower(*call_args)
        t1 = time.perf_counter()
        exe = lowered.compile()
        compile_s[v] = time.perf_counter() - t0
        lower_s[v] = t1 - t0
        fns[v] = (exe, call_args)
        print(
            f"compiled {v} in {compile_s[v]:.1f} s (trace + lower {lower_s[v]:.1f} s)",
            file=sys.stderr,
            flush=True,
        )

    outs = {}
    for v in VARIANTS:  # warm-up, untimed; kept for the sanity columns
        exe, call_args = fns[v]
        outs[v] = jax.device_get(jax.block_until_ready(exe(*call_args)))
    times: dict[str, list[float]] = {v: [] for v in VARIANTS}
    for r in range(args.rounds):
        order = VARIANTS[r % 3 :] + VARIANTS[: r % 3]
        for v in order:
            exe, call_args = fns[v]
            t0 = time.perf_counter()
            jax.block_until_ready(exe(*call_args))
            times[v].append(time.perf_counter() - t0)
        print(
            f"round {r}: " + ", ".join(f"{v} {times[v][-1]:.4f} s" for v in VARIANTS),
            file=sys.stderr,
            flush=True,
        )

    scene = jax.tree.map(lambda x: jnp.asarray(x[0]), guide.scene)

    @jax.jit
    def costs_of(out):  # mean cost per sample of scene 0 (one compile for all three variants)
        futs = guidance_costs.scene_futures(out)
        return [jnp.mean(guidance_costs.COSTS[c](futs, scene)) for c in COSTS]

    base = statistics.median(times["unguided"])
    variants = {}
    for v in VARIANTS:
        one = {f: outs[v][f][0] for f in ("traj_scene", "heading_scene", "vel_scene")}
        coll, offr = (float(c) for c in costs_of(one))
        change = float(np.max(np.abs(np.asarray(outs[v]["x0"]) - outs["unguided"]["x0"])))
        variants[v] = {
            **_stats(times[v], None if v == "unguided" else base),
            "compile_s": compile_s[v],  # trace + lower + compile
            "lower_s": lower_s[v],
            "collision_cost": coll,
            "offroad_cost": offr,
            "max_x0_change_m": change,
        }
        if v in TARGETS:
            variants[v]["target_ratio"] = TARGETS[v]
            variants[v]["meets_target"] = bool(variants[v]["ratio_to_unguided"] <= TARGETS[v])
    dev = jax.devices()[0]
    summary = {
        "run": {
            "model": model_name,
            "num_params": num_params,
            "scene": scene_name,
            "num_agents": int(np.sum(rec["agent_valid"])),
            "num_map_elements": int(np.sum(rec["map_valid"])),
            "road_edge_segments": n_edges,
            "padded_segments": padded,
            "samples": s,
            "ddim_steps": k,
            "rounds": args.rounds,
            "order": "rotated each round: (unguided, x0, full), (x0, full, unguided), ...",
            "costs": list(COSTS),
            "weight": args.weight,
            "max_step": gcfgs["x0"].max_step,
            "last_steps": args.guide_last_steps,
            "inner_steps": args.guide_inner_steps,
            "guidance": {v: g.to_dict() for v, g in gcfgs.items()},
        },
        "machine": {
            "jax": jax.__version__,
            "device": f"{dev.platform} {getattr(dev, 'device_kind', '')}".strip(),
            "device_count": jax.device_count(),
            "cpu_count": os.cpu_count(),
            "load_average": None if load is None else [round(x, 2) for x in load],
            "processor": platform.processor() or platform.machine(),
            "python": platform.python_version(),
        },
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "variants": variants,
    }
    print(markdown(summary))
    if args.out:
        outputs.write_json(args.out, summary)
    return 0


if __name__ == "__main__":
    sys.exit(main())
