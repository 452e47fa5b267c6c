"""Ship a trained model as ``models/<name>/`` with its model card (issue #18).

    python -m experiments.reference.card --export RUN/export/step_N --eval EVAL_DIR --name NAME
        [--train-run RUN] [--notes NOTES.md]

Copies the export (``params/`` with the whole config) into ``models/<name>/``, and writes
``card.json`` (the config, parameter count, size, the training run's summary and every
evaluation set's scores: the ``summary.json`` files of ``experiments/reference/evaluate.sh``) and
``README.md`` (the card: the tables generated from ``card.json``, then ``--notes``: data, recipe,
machine). Every number of the card comes from those files, so the card cannot drift from them.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import shutil
import sys

from epd_jax import cli

SETS = {  # evaluation folder -> (card key, title)
    "val-spider-32x96": (
        "spider_32x96",
        "held-out SUMO, unseen `spider` network (60), 32 / 96 caps",
    ),
    "val-spider": ("spider", "held-out SUMO, unseen `spider` network (60), 64 / 160 caps"),
    "val-mixed": (
        "mixed",
        "held-out SUMO, new seeds of grid / random / braunschweig + unseen berlin (60)",
    ),
    "sensor": ("sensor", "AV2 sensor-log scenes (12)"),
    "a2": ("a2", "real A2 scenario 0a1e6f0a (1)"),
    "womd": ("womd", "WOMD, 2 scenes homogenized, nothing dropped"),
}
FIELDS = (
    ("realism_meta_metric", "realism meta", 3),
    ("kinematic_metrics", "kinematic", 3),
    ("interactive_metrics", "interactive", 3),
    ("map_based_metrics", "map", 3),
    ("min_average_displacement_error", "minADE (WOSAC)", 2),
    ("min_ade", "minADE", 2),
    ("min_fde", "minFDE", 2),
    ("simulated_collision_rate", "collision rate", 3),
    ("simulated_offroad_rate", "off-road rate", 3),
)
PREDICTORS = ("model", "constant_velocity", "logged_replay")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m experiments.reference.card", description=__doc__.split("\n\n")[0]
    )
    p.add_argument("--export", required=True, help="the export folder (holds params/)")
    p.add_argument("--eval", required=True, help="folder of <set>/summary.json (evaluate.sh)")
    p.add_argument("--name", required=True)
    p.add_argument("--train-run", default=None, help="training workdir (metrics.jsonl)")
    p.add_argument("--notes", default=None, help="markdown appended to the card")
    return cli.add_common_args(p)


def _stat(summ: dict, stat: str) -> dict:
    """{predictor: {field: stat}} of an evaluation summary's card fields."""
    preds = summ["predictors"]
    return {
        p: {f: preds[p][f][stat] for f, _, _ in FIELDS if f in preds[p]}
        for p in PREDICTORS
        if p in preds
    }


def _scores(eval_dir: pathlib.Path) -> dict:
    out = {}
    for folder, (key, title) in SETS.items():
        path = eval_dir / folder / "summary.json"
        if not path.is_file():
            continue
        summ = json.loads(path.read_text())
        out[key] = {
            "title": title,
            "num_scenes": summ["num_scenes"],
            "run": summ["run"],
            **_stat(summ, "mean"),
            "std": _stat(summ, "std"),
        }
    return out


def _training(run: pathlib.Path | None) -> dict | None:
    if run is None or not (run / "metrics.jsonl").is_file():
        return None
    rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines() if x.strip()]
    train = [r for r in rows if "loss" in r]
    val = [r for r in rows if "val_loss" in r]
    return {
        "updates": train[-1]["step"] if train else None,
        "wall_s": train[-1].get("wall_s") if train else None,
        "first_loss": train[0]["loss"] if train else None,
        "last_loss": train[-1]["loss"] if train else None,
        "val": val,
    }


def markdown(card: dict) -> str:
    lines = [
        f"# {card['name']}",
        "",
        f"Config `{card['config_name']}`, {card['parameters']:,} parameters, "
        f"{card['size_bytes'] / 2**20:.1f} MiB of weights (EMA). Load it by name: "
        f"`python -m experiments.eval --checkpoint {card['name']} ...`, `experiments.sample`, "
        f"`experiments.sweep`, `python -m experiments.demo --pretrained {card['name']}`.",
        "",
    ]
    tr = card.get("training")
    if tr:
        lines += [
            f"Training: {tr['updates']} updates in {tr['wall_s'] / 60:.1f} min (wall, including "
            f"compiles and validation); v loss {tr['first_loss']:.3f} (first logged) -> "
            f"{tr['last_loss']:.3f} (last)"
            + (f"; validation v loss {tr['val'][-1]['val_loss']:.3f}" if tr["val"] else "")
            + ".",
            "",
        ]
    lines += [
        "## Scores",
        "",
        "32 samples x 10 DDIM steps per scene, seed 0, WOSAC 2024 realism, mean over scenes "
        "(`experiments/reference/evaluate.sh`; card.json has the spread).",
        "",
    ]
    for s in card["scores"].values():
        lines += [
            f"### {s['title']}",
            "",
            "| predictor | " + " | ".join(h for _, h, _ in FIELDS) + " |",
            "|---" * (len(FIELDS) + 1) + "|",
        ]
        for p in PREDICTORS:
            if p in s:
                cells = [
                    f"{s[p][f]:.{d}f}" if f in s[p] and s[p][f] == s[p][f] else "–"
                    for f, _, d in FIELDS
                ]
                name = f"**{p}**" if p == "model" else p
                lines.append(f"| {name} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    cli.setup(args)
    from epd_jax import checkpoint, outputs

    try:
        export = pathlib.Path(args.export)
        model = checkpoint.load_model(export)
        dest = checkpoint.MODELS_DIR / args.name
        tmp = dest.with_name(dest.name + ".tmp")
        shutil.rmtree(tmp, ignore_errors=True)
        shutil.copytree(export, tmp)
        size = sum(p.stat().st_size for p in (tmp / "params").rglob("*") if p.is_file())
        card = {
            "name": args.name,
            "config_name": "S",
            "config": model.config.to_dict(),
            "parameters": model.num_params,
            "size_bytes": size,
            "source_export": str(export),
            "training": _training(pathlib.Path(args.train_run) if args.train_run else None),
            "scores": _scores(pathlib.Path(args.eval)),
        }
        outputs.write_json(tmp / "card.json", card)
        notes = pathlib.Path(args.notes).read_text() if args.notes else ""
        outputs.write_text(tmp / "README.md", markdown(card) + ("\n" + notes if notes else ""))
        if dest.exists():
            shutil.rmtree(dest)
        tmp.rename(dest)
    except cli.known_errors() as e:
        return cli.fail("card", e, args)
    print(f"shipped {dest} ({size / 2**20:.1f} MiB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
