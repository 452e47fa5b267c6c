"""How much of the encoder's dense edge work a scene needs: ``python -m
experiments.tools.edge_density --shards DIR [DIR ...] [--radius 150] [--out FILE.json]``.

The encoder embeds and attends over three dense pair blocks per scene (reference-notes §4 items
3-5): agent <- map element (pl2a, A x M), agent <- agent (a2a, A x A), map <- map (pl2pl, M x M).
For every scene of the given shard folders this counts, per block:

* ``padded``: the pairs of the padded block at the shard caps (what one padded shape computes);
* ``real``: the pairs between the scene's real nodes (valid agents and map elements, no self
  pairs), what a bucket that fits the scene exactly computes;
* ``edges``: the pairs the model's masks keep (``epd_jax.features.edge_features``: within the
  radius; pl2a / a2a only between current-observed agents; the pl2pl neighbour cap), what an
  edge list of the masked pairs would compute.

So ``edges / real`` is what an edge list restricted to the masks (the radius and the rest) would
keep of an exact bucket's work (issue #19, part 2: exact, since masked pairs contribute nothing),
and ``real / padded`` what removing padding keeps of one padded shape's. Printed per folder as a
table; ``--out`` writes the totals and the per-scene counts as JSON.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
from typing import Any, Mapping, Sequence

import numpy as np

from epd_jax import cli

BLOCKS = ("pl2a", "a2a", "pl2pl")


def scene_counts(record: Mapping[str, Any], model_cfg) -> dict[str, dict[str, int]]:
    """Per block: padded, real and in-mask (edge) pair counts of one record (numpy)."""
    from epd_jax import features

    inputs = features.model_inputs(record, model_cfg.representation)
    inputs = {k: np.asarray(v) for k, v in inputs.items()}
    masks = features.edge_features(inputs, model_cfg)
    aval = inputs["agent_valid"].astype(bool)
    mval = inputs["map_valid"].astype(bool)
    a, m = len(aval), len(mval)
    na, nm = int(aval.sum()), int(mval.sum())
    return {
        "pl2a": {"padded": a * m, "real": na * nm, "edges": int(masks["pl2a_mask"].sum())},
        "a2a": {
            "padded": a * a,
            "real": na * (na - 1),
            "edges": int(masks["a2a_mask"].sum()),
        },
        "pl2pl": {
            "padded": m * m,
            "real": nm * (nm - 1),
            "edges": int(masks["pl2pl_mask"].sum()),
        },
    }


def folder_counts(shard_dir, model_cfg) -> dict[str, Any]:
    """Totals over a shard folder's scenes and the per-scene counts."""
    from epd_jax import data

    ds = data.ShardDataset(shard_dir)
    per_scene = []
    for rec in ds.records():
        per_scene.append(
            {"scenario_id": str(rec.get("scenario_id", "")), **scene_counts(rec, model_cfg)}
        )
    totals = {
        b: {k: int(sum(s[b][k] for s in per_scene)) for k in ("padded", "real", "edges")}
        for b in BLOCKS
    }
    totals["all"] = {k: int(sum(totals[b][k] for b in BLOCKS)) for k in ("padded", "real", "edges")}
    return {
        "shards": str(shard_dir),
        "caps": [ds.sizes.max_agents, ds.sizes.max_map_elements],
        "num_scenes": len(per_scene),
        "totals": totals,
        "scenes": per_scene,
    }


def _ratio(x: int, y: int) -> str:
    return f"{x / y:.3f}" if y else "–"


def markdown(results: Sequence[Mapping[str, Any]], radius: float) -> str:
    lines = [
        f"Pairs of the encoder's dense blocks (radius {radius:g} m): real / padded is what exact "
        "buckets keep, edges / real what an edge list of the masked pairs (radius, "
        "current-observed agents, pl2pl cap) would keep of that.",
        "",
        "| shards | caps | scenes | block | padded | real | kept by the masks (edges) | real / padded | edges / real |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        caps = f"{r['caps'][0]} / {r['caps'][1]}"
        for b in (*BLOCKS, "all"):
            t = r["totals"][b]
            lines.append(
                f"| {r['shards']} | {caps} | {r['num_scenes']} | {b} | {t['padded']:,} | "
                f"{t['real']:,} | {t['edges']:,} | {_ratio(t['real'], t['padded'])} | "
                f"{_ratio(t['edges'], t['real'])} |"
            )
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m experiments.tools.edge_density", description=__doc__.split("\n\n")[0]
    )
    p.add_argument("--shards", required=True, nargs="+", help="shard folders (data_prep output)")
    p.add_argument("--radius", type=float, default=150.0, help="graph radius (m); model default")
    p.add_argument("--out", default=None, help="JSON file for the totals and per-scene counts")
    cli.add_common_args(p)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from epd_jax import data, outputs
    from epd_jax.config import ModelConfig

    try:
        if args.out is not None:
            outputs.check_writable(pathlib.Path(args.out).parent)
        if not args.radius > 0:
            raise ValueError(f"--radius must be > 0, got {args.radius}")
        model_cfg = ModelConfig(radius=float(args.radius))
        results = [folder_counts(d, model_cfg) for d in args.shards]
    except (data.ShardFormatError, OSError, ValueError) as e:
        return cli.fail("edge_density", e, args)
    print(markdown(results, args.radius))
    if args.out is not None:
        outputs.write_json(args.out, {"radius": args.radius, "folders": results})
    return 0


if __name__ == "__main__":
    sys.exit(main())
