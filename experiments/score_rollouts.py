"""Scores one WOSAC submission (32 rollouts of one scenario) against a WOMD Scenario file.

    python -m experiments.score_rollouts --womd FILE.tfrecord --rollouts FILE.npz
        --config 2024|2025 [--layout native|homogenized] [--out OUT.json]

The npz holds ``object_id`` (N,) int64 and ``x``, ``y``, ``z``, ``heading`` float32 (32, N, F),
F = 80 (native WOMD: current step 10) or 41 (``--layout homogenized``: EP-Diffuser's 49 / 41 / 91
protocol), and optionally ``scenario_id`` (a string; required when the file holds several
scenarios). The metric scene is built from the Scenario proto itself
(``epd_jax.metrics.scene.metric_scene_from_womd``), the rollouts are validated and matched by
object id (metrics-and-formats-notes WOSAC §7), and the result is printed / written as JSON with the WOSAC field names:

    {"scenario_id": ..., "config": "2024", "layout": "native", "metrics": {<field>: value, ...}}

An invalid submission gives exit code 2 and ``{"scenario_id": ..., "error": "<metrics-and-formats-notes WOSAC §7
message>"}`` (missing / extra / duplicate object ids, wrong rollout count or step count).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
from typing import Sequence

import numpy as np

from epd_jax.metrics import (
    MetricSceneError,
    StepConfig,
    SubmissionError,
    rollouts_from_joint_scenes,
    score_scenario,
)
from epd_jax.metrics import scene as ms

LAYOUTS = {"native": StepConfig.womd(), "homogenized": StepConfig.womd_homogenized()}
NUM_ROLLOUTS = 32


def read_submission(path: str | pathlib.Path) -> dict:
    """The npz as a dict; missing keys or bad ranks raise ``SubmissionError`` naming the file."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: rollouts file not found")
    with np.load(path, allow_pickle=False) as z:
        data = {k: z[k] for k in z.files}
    missing = [k for k in ("object_id", "x", "y", "z", "heading") if k not in data]
    if missing:
        raise SubmissionError(f"{path}: missing arrays {missing}")
    for k in ("x", "y", "z", "heading"):
        if data[k].ndim != 3:
            raise SubmissionError(f"{path}: {k} has shape {data[k].shape}, expected (R, N, F)")
    if data["object_id"].ndim != 1:
        raise SubmissionError(
            f"{path}: object_id has shape {data['object_id'].shape}, expected (N,)"
        )
    return data


def joint_scenes(sub: dict) -> list[dict]:
    """The npz arrays as R joint scenes (``rollouts_from_joint_scenes`` input)."""
    r = sub["x"].shape[0]
    return [
        {
            "object_id": sub["object_id"],
            "center_x": sub["x"][i],
            "center_y": sub["y"][i],
            "center_z": sub["z"][i],
            "heading": sub["heading"][i],
        }
        for i in range(r)
    ]


def find_scenario(womd: str | pathlib.Path, scenario_id: str | None):
    """(message, where) of the scenario in the TFRecord (the only one, or the named one)."""
    from data_prep.waymo import read_scenarios

    found = []
    for index, msg in read_scenarios(womd):
        if scenario_id is None or str(msg.scenario_id) == scenario_id:
            found.append((msg, f"{womd}: record {index}"))
    if not found:
        raise SubmissionError(f"{womd}: no scenario {scenario_id!r}")
    if len(found) > 1:
        raise SubmissionError(
            f"{womd}: {len(found)} scenarios; name one with a scenario_id array in the rollouts npz"
        )
    return found[0]


def score_file(womd, rollouts, config: str = "2024", layout: str = "native") -> dict:
    """Scores a submission; returns the output JSON dict (raises ``SubmissionError``)."""
    sub = read_submission(rollouts)
    sid = str(sub["scenario_id"]) if "scenario_id" in sub else None
    msg, where = find_scenario(womd, sid)
    sid = str(msg.scenario_id)
    steps = LAYOUTS[layout]
    scene = ms.metric_scene_from_womd(msg, steps, where=where)
    aligned = rollouts_from_joint_scenes(scene, sid, joint_scenes(sub), steps.n_sim, NUM_ROLLOUTS)
    padded = ms.pad_scene(scene)
    aligned = np.pad(
        aligned, [(0, 0), (0, padded.valid.shape[0] - aligned.shape[1]), (0, 0), (0, 0)]
    )
    n_eval = int(np.sum(scene.eval_mask))
    metrics = score_scenario(padded, aligned, config, steps, max(16, ms.bucket(n_eval)))
    return {"scenario_id": sid, "config": config, "layout": layout, "metrics": metrics}


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m experiments.score_rollouts", description=__doc__.split("\n\n")[0]
    )
    ap.add_argument("--womd", required=True, help="WOMD Scenario TFRecord")
    ap.add_argument("--rollouts", required=True, help="npz: object_id, x, y, z, heading")
    ap.add_argument("--config", default="2024", choices=("2024", "2025"))
    ap.add_argument("--layout", default="native", choices=sorted(LAYOUTS))
    ap.add_argument("--out", default=None, help="JSON output (default: stdout only)")
    args = ap.parse_args(argv)
    code = 0
    try:
        result = score_file(args.womd, args.rollouts, args.config, args.layout)
    except (SubmissionError, MetricSceneError, FileNotFoundError) as e:
        sid = None
        try:
            with np.load(args.rollouts) as z:
                sid = str(z["scenario_id"]) if "scenario_id" in z.files else None
        except Exception:  # the error above already says what is wrong with the file
            pass
        result = {"scenario_id": sid, "error": str(e)}
        print(f"score_rollouts: {e}", file=sys.stderr)
        code = 2
    text = json.dumps(result, indent=2, sort_keys=True)
    if args.out:
        pathlib.Path(args.out).write_text(text + "\n")
    print(text)
    return code


if __name__ == "__main__":
    sys.exit(main())
