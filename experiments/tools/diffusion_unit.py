"""The scale of the diffused variable on a shard set: the number ``model.x0_scale`` is set from.

    python -m experiments.tools.diffusion_unit --shards runs/ref/shards/train-32x96 \
        [--set model.representation=sequence] [--limit 150] [--out unit.json]

The model diffuses x0 / ``model.x0_scale`` (``train.scene_loss_terms``): the unit should be the
scale of x0 itself, or its signal sits above or below the unit-variance noise (issue #18: the
sequence model trained in the polynomial's 3 m unit reached realism 0.211). x0 is what the model's
representation makes of each record (``representation.of(cfg.model).inputs``): the polynomial's
differences of agent-frame future control points (2 x future degree numbers), or the sequence
model's per-step future displacements (2 x 60). Over the supervised agents (``loss_mask``) of the
first ``--limit`` scenes in storage order, it reports the root mean square of the elements (the
rule the reference recipe's 3 m and the sequence variant's 0.22 m follow), the largest absolute
element and percentiles of the per-agent rms. Numbers only: no model, no accelerator.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
from typing import Sequence

import numpy as np

from epd_jax import cli  # the rest inside the functions: --help does not import jax


def unit_stats(records, model_cfg) -> dict:
    """rms, max |x0| and per-agent rms percentiles of x0 over the supervised agents of ``records``.

    Args:
      records: scene records (``data.ShardDataset.records()``).
      model_cfg: a ``ModelConfig`` (its representation and degrees decide x0).

    Returns:
      dict: representation, x_dim, scenes, agents (supervised), rms (m), max_abs (m),
      agent_rms_percentiles {5, 50, 95} (m).
    """
    from epd_jax import representation

    rep = representation.of(model_cfg)
    sq_sum, n_agents, max_abs, per_agent, n_scenes, x_dim = 0.0, 0, 0.0, [], 0, None
    for rec in records:
        inp = rep.inputs(rec)
        x0 = np.asarray(inp["x0"], np.float64)  # (A, X)
        keep = np.asarray(inp["loss_mask"], bool)  # (A,)
        x_dim = x0.shape[1]
        n_scenes += 1
        if not keep.any():
            continue
        x = x0[keep]
        sq_sum += float(np.sum(x * x))
        n_agents += int(keep.sum())
        max_abs = max(max_abs, float(np.max(np.abs(x))))
        per_agent.append(np.sqrt(np.mean(x * x, axis=1)))
    if n_agents == 0:
        raise ValueError("no supervised agent (loss_mask) in these scenes")
    pa = np.concatenate(per_agent)
    return {
        "representation": rep.name,
        "x_dim": int(x_dim),
        "scenes": n_scenes,
        "agents": n_agents,
        "rms": float(np.sqrt(sq_sum / (n_agents * x_dim))),
        "max_abs": max_abs,
        "agent_rms_percentiles": {str(q): float(np.percentile(pa, q)) for q in (5, 50, 95)},
    }


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m experiments.tools.diffusion_unit", description=__doc__.split("\n\n")[0]
    )
    p.add_argument("--shards", required=True, help="shard folder (training shards)")
    p.add_argument("--config", default="base", help="named config (its model settings)")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="config override, e.g. --set model.representation=sequence (repeatable)",
    )
    p.add_argument("--limit", type=int, default=150, help="first N scenes (default 150)")
    p.add_argument("--out", default=None, help="write the numbers as JSON here")
    cli.add_common_args(p)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from epd_jax import data, outputs
    from epd_jax.config import ConfigError, parse_overrides
    from experiments.configs.base import get_config

    try:
        if args.out is not None:
            outputs.check_writable(pathlib.Path(args.out).parent)
        if args.limit < 1:
            raise ValueError(f"--limit must be >= 1, got {args.limit}")
        cfg = get_config(args.config, **parse_overrides(args.set))
        ds = data.ShardDataset(args.shards)
        problems = data.model_mismatches(ds.manifest["sizes"], cfg.model)
        if problems:
            raise data.ManifestMismatchError(f"{ds.manifest_path}: " + "; ".join(problems))
        records = (r for _, r in zip(range(args.limit), ds.records()))
        stats = unit_stats(records, cfg.model)
    except (ConfigError, data.ShardFormatError, OSError, ValueError) as e:
        return cli.fail("diffusion_unit", e, args)
    stats["shards"] = str(args.shards)
    print(
        f"{stats['representation']} x0 ({stats['x_dim']} per agent) over {stats['agents']} "
        f"supervised agents of {stats['scenes']} scenes: rms {stats['rms']:.3f} m, largest "
        f"|x0| {stats['max_abs']:.2f} m (model.x0_scale is {cfg.model.x0_scale:g} in this config)"
    )
    if args.out is not None:
        outputs.write_json(args.out, stats)
    return 0


if __name__ == "__main__":
    sys.exit(main())
