"""When and how sampled vehicles leave the road: ``python -m experiments.tools.offroad_onsets
--checkpoint MODEL --shards DIR [--subset FILE] [--samples 32] [--ddim-steps 10] [--seed 0]
[guidance flags] [--out DIR]``.

For every evaluated vehicle of every scene and every sample (the agents of WOSAC's
``vehicle_offroad_rate``), from the post-processed futures the metric scores: the WOSAC road-edge
distance of the box at each future step (``epd_jax.metrics.features.distance_to_road_edge``, > 0:
off the road), whether the sample leaves the road, the first step it does (its *onset*), its
largest distance, and the turn of the box between the current step and the first future step
(a box that sets off sideways sweeps its corners over the edge at once). Printed as a table of
the unguided sampler and, with guidance flags (``epd_jax.cli.add_guidance_args``), the guided one
beside it: the off-road rate, onsets by time window, the median largest distance, and the share of
off-road samples whose first future step turns the box by more than ``TURN_DEG``.

Outputs in ``--out``: ``offroad_onsets.json`` (the summary) and ``offroad_onsets.png`` (the onset
times of both samplers as histograms).
"""

from __future__ import annotations

import argparse
import pathlib
import sys
from typing import Any, Mapping, Sequence

import numpy as np

from epd_jax import cli

VEHICLE = 1  # WOMD object type of vehicles (the metric's vehicle rates)
TURN_DEG = 30.0  # a first future step turning the box more than this "sets off sideways"
WINDOWS_S = ((0.0, 0.5), (0.5, 2.0), (2.0, 4.0), (4.0, float("inf")))  # onset windows (s after now)
DT = 0.1


def scene_onsets(scene, rollouts: np.ndarray, current_index: int) -> dict[str, np.ndarray]:
    """Per (sample, evaluated vehicle) of one scene.

    Args:
      scene: padded ``MetricScene`` (``epd_jax.evaluate.prepare_scene``).
      rollouts: (R, N, F, 4) x, y, z, heading of the simulated future steps.
      current_index: the scene's current step.

    Returns:
      off (R, E) bool, onset (R, E) first off-road step (-1: never), max_d (R, E) largest
      distance (m), turn (R, E) |heading of future step 0 - current heading| (deg).
    """
    import jax.numpy as jnp

    from epd_jax.metrics import features

    ev = np.flatnonzero(np.asarray(scene.eval_mask) & (np.asarray(scene.object_type) == VEHICLE))
    r = rollouts.shape[0]
    if ev.size == 0:
        empty = np.zeros((r, 0))
        return {
            "off": empty.astype(bool),
            "onset": empty.astype(int),
            "max_d": empty,
            "turn": empty,
        }
    seg = features.road_edge_segments(
        jnp.asarray(scene.road_edge, jnp.float32), scene.road_edge_valid
    )
    roll = jnp.asarray(rollouts[:, ev], jnp.float32)  # (R, E, F, 4)
    box = jnp.broadcast_to(jnp.asarray(scene.box, jnp.float32)[ev], roll.shape[:-2] + (3,))
    d = np.asarray(
        features.distance_to_road_edge(roll, box, jnp.ones(roll.shape[:-1], bool), seg, prune=False)
    )  # (R, E, F)
    off = (d > 0).any(-1)
    onset = np.where(off, np.argmax(d > 0, axis=-1), -1)
    h0 = np.asarray(scene.xyzh)[ev, current_index, 3]
    turn = np.abs((np.asarray(rollouts)[:, ev, 0, 3] - h0[None] + np.pi) % (2 * np.pi) - np.pi)
    return {"off": off, "onset": onset, "max_d": d.max(-1), "turn": np.degrees(turn)}


def _window(lo: float, hi: float) -> str:
    return f"{lo:g}-{hi:g} s" if np.isfinite(hi) else f"> {lo:g} s"


def summarize(parts: Sequence[Mapping[str, np.ndarray]]) -> dict[str, Any]:
    """The table row of one sampler from its scenes' ``scene_onsets``."""
    off = np.concatenate([p["off"].ravel() for p in parts])
    onset = np.concatenate([p["onset"].ravel() for p in parts])[off]
    max_d = np.concatenate([p["max_d"].ravel() for p in parts])[off]
    turn = np.concatenate([p["turn"].ravel() for p in parts])
    t = (onset + 1) * DT  # step k is (k + 1) * 0.1 s after now
    out: dict[str, Any] = {
        "vehicle_samples": int(off.size),
        "offroad": int(off.sum()),
        "offroad_fraction": float(off.mean()) if off.size else float("nan"),
        "onsets": {_window(lo, hi): int(((t > lo) & (t <= hi)).sum()) for lo, hi in WINDOWS_S},
        "onset_s": [float(x) for x in t],
        "median_max_distance_m": float(np.median(max_d)) if max_d.size else float("nan"),
        "turned_offroad_fraction": float((turn[off] > TURN_DEG).mean())
        if off.any()
        else float("nan"),
        "turned_onroad_fraction": float((turn[~off] > TURN_DEG).mean())
        if (~off).any()
        else float("nan"),
    }
    return out


def run(model, scenes, ecfg, guidance=None) -> dict[str, Any]:
    """{"unguided": row, "guided": row (with guidance)} over a ``epd_jax.evaluate.SceneSet``
    (its metric scenes are prepared once and shared by both samplers)."""
    from epd_jax import evaluate as ev_lib
    from epd_jax.metrics import scene as ms

    bs, records = scenes.batch_size, scenes.records
    samplers = {"unguided": ev_lib.ModelSampler.for_eval(model, ecfg, bs, records)}
    if guidance is not None:
        samplers["guided"] = ev_lib.ModelSampler.for_eval(
            model, ecfg, bs, records, guidance=guidance
        )
    parts: dict[str, list] = {k: [] for k in samplers}
    for index, recs in enumerate(scenes.chunks):
        prepared = scenes.prepared[index * bs : index * bs + len(recs)]
        for name, smp in samplers.items():
            _, futs = smp(recs, index)
            for rec, fut, (scene, steps, _) in zip(recs, futs, prepared):
                roll = ms.rollouts_from_futures(
                    rec, fut["global_xy"], fut["global_heading"], scene=scene
                )
                parts[name].append(scene_onsets(scene, np.asarray(roll), steps.current_index))
    return {name: summarize(p) for name, p in parts.items()}


def markdown(summary: Mapping[str, Any]) -> str:
    names = list(summary["samplers"])
    rows = [
        ("vehicle samples", lambda r: f"{r['vehicle_samples']}"),
        ("off-road (fraction)", lambda r: f"{r['offroad']} ({r['offroad_fraction']:.3f})"),
        *[
            (f"onset {w}", lambda r, w=w: f"{r['onsets'][w]}")
            for w in summary["samplers"][names[0]]["onsets"]
        ],
        ("median largest distance (m)", lambda r: f"{r['median_max_distance_m']:.2f}"),
        (
            f"off-road samples turned > {TURN_DEG:g} deg at the first step",
            lambda r: f"{r['turned_offroad_fraction']:.3f}",
        ),
        (
            f"on-road samples turned > {TURN_DEG:g} deg at the first step",
            lambda r: f"{r['turned_onroad_fraction']:.3f}",
        ),
    ]
    lines = [
        f"Off-road onsets of evaluated vehicles: `{summary['checkpoint']}` on `{summary['shards']}` "
        f"({summary['num_scenes']} scenes), {summary['samples']} samples x {summary['ddim_steps']} "
        f"DDIM steps, seed {summary['seed']}.",
        "",
        "| | " + " | ".join(names) + " |",
        "|---" * (len(names) + 1) + "|",
    ]
    for label, get in rows:
        lines.append(
            f"| {label} | " + " | ".join(get(summary["samplers"][n]) for n in names) + " |"
        )
    return "\n".join(lines) + "\n"


def plot(summary: Mapping[str, Any], path: pathlib.Path) -> None:
    import matplotlib

    from epd_jax import outputs

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    bins = np.arange(0.0, 6.0 + 1e-9, 0.25)
    for name, row in summary["samplers"].items():
        ax.hist(
            row["onset_s"], bins=bins, histtype="step", lw=1.5, label=f"{name} ({row['offroad']})"
        )
    ax.set_xlabel("first off-road time (s after the current step)")
    ax.set_ylabel("off-road (sample, vehicle) pairs")
    ax.set_title("When sampled vehicles leave the road")
    ax.legend()
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    outputs.write_with(path, lambda p: fig.savefig(p, dpi=120))
    plt.close(fig)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m experiments.tools.offroad_onsets", description=__doc__.split("\n\n")[0]
    )
    p.add_argument("--checkpoint", required=True, help="a model (epd_jax.checkpoint.load_model)")
    p.add_argument("--shards", required=True)
    p.add_argument("--subset", default="all")
    p.add_argument("--samples", type=int, default=32)
    p.add_argument("--ddim-steps", type=int, default=10)
    p.add_argument("--batch-size", type=int, default=4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="folder for offroad_onsets.{json,png}")
    cli.add_guidance_args(p)
    cli.add_common_args(p)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    cli.setup(args)
    from epd_jax import checkpoint, outputs
    from epd_jax import evaluate as ev_lib
    from epd_jax.config import replace

    try:
        if args.out is not None:
            outputs.check_writable(args.out)
        model = checkpoint.load_model(args.checkpoint)
        spec = cli.guidance_from_args(args)
        ecfg = replace(
            model.config,
            **{
                "eval.num_samples": args.samples,
                "eval.ddim_steps": args.ddim_steps,
                "eval.batch_size": args.batch_size,
                "eval.seed": args.seed,
                "eval.subset": args.subset,
            },
        ).eval
        scenes = ev_lib.SceneSet(args.shards, ecfg, model.config.model)
        samplers = run(model, scenes, ecfg, spec)
    except (*cli.known_errors(), ev_lib.EvalError, ValueError) as e:
        return cli.fail("offroad_onsets", e, args)
    summary = {
        "checkpoint": model.source,
        "shards": str(args.shards),
        "subset": args.subset,
        "num_scenes": len(scenes.records),
        "samples": args.samples,
        "ddim_steps": args.ddim_steps,
        "seed": args.seed,
        "guidance": None if spec is None else ev_lib.guidance_summary(spec),
        "samplers": samplers,
    }
    text = markdown(summary)
    print(text)
    if args.out is not None:
        out = pathlib.Path(args.out)
        outputs.write_json(out / "offroad_onsets.json", summary)
        outputs.write_text(out / "offroad_onsets.md", text)
        plot(summary, out / "offroad_onsets.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
