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

Reading, checks and scoring: ``epd_jax.metrics.submission.score_file``. An invalid submission
gives exit code 2 and ``{"scenario_id": ..., "error": "<metrics-and-formats-notes WOSAC §7
message>"}`` (missing / extra / duplicate object ids, wrong rollout count or step count, object ids
that are not integers, a rollouts file that is not an .npz archive). A missing, corrupt or truncated
WOMD file (bad TFRecord framing or CRC, a record that is not a Scenario protobuf) gives the same exit
code 2 and JSON error; the message names the file (and the record).

``object_id`` must have an integer dtype. Float ids are refused even when every value is integral
(``3.0``): a float64 holds integers exactly only up to 2**53, so a float id array may already have
lost the id it was meant to carry; cast with ``.astype(np.int64)`` before saving. Bool and string
ids are refused too.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Sequence

import numpy as np

from epd_jax import cli

LAYOUT_NAMES = ("homogenized", "native")  # epd_jax.metrics.submission.LAYOUTS


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m experiments.score_rollouts", description=__doc__.split("\n\n")[0]
    )
    ap.add_argument("--womd", required=True, help="WOMD Scenario TFRecord")
    ap.add_argument("--rollouts", required=True, help="npz: object_id, x, y, z, heading")
    ap.add_argument("--config", default="2024", choices=("2024", "2025"))
    ap.add_argument("--layout", default="native", choices=LAYOUT_NAMES)
    ap.add_argument("--out", default=None, help="JSON output (default: stdout only)")
    return cli.add_common_args(ap)


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    cli.setup(args)
    from data_prep.raw import RawDataError
    from data_prep.readers.tfrecord import TFRecordError
    from epd_jax import outputs
    from epd_jax.metrics import MetricSceneError, SubmissionError
    from epd_jax.metrics.submission import score_file

    code = 0
    try:
        result = score_file(args.womd, args.rollouts, args.config, args.layout)
    except (
        SubmissionError,
        MetricSceneError,
        FileNotFoundError,
        TFRecordError,
        RawDataError,
    ) as e:
        sid = None
        try:
            with np.load(args.rollouts, allow_pickle=False) as z:
                sid = str(z["scenario_id"]) if "scenario_id" in z.files else None
        except Exception:  # noqa: BLE001 - the error above already says what is wrong
            pass
        result = {"scenario_id": sid, "error": str(e)}
        code = cli.fail("score_rollouts", e, args)
    text = json.dumps(result, indent=2, sort_keys=True)
    if args.out:
        outputs.write_text(args.out, text + "\n")
    print(text)
    return code


if __name__ == "__main__":
    sys.exit(main())
