"""A WOSAC submission file (32 rollouts of one WOMD scenario) read, checked and scored.

``score_file(womd, rollouts, config, layout)`` is what ``experiments.score_rollouts`` runs. The npz
holds ``object_id`` (N,) int64 and ``x``, ``y``, ``z``, ``heading`` float32 (32, N, F), F = 80
(native WOMD: current step 10) or 41 (``homogenized``: EP-Diffuser's 49 / 41 / 91 protocol), and
optionally ``scenario_id`` (a string; required when the file holds several scenarios). The metric
scene is built from the Scenario proto itself (``epd_jax.metrics.scene.metric_scene_from_womd``),
the rollouts are validated and matched by object id (metrics-and-formats-notes WOSAC §7).

Errors: ``SubmissionError`` for the submission (missing / extra / duplicate object ids, wrong
rollout or step count, object ids that are not integers, a file that is not an .npz archive);
``TFRecordError`` / ``RawDataError`` / ``FileNotFoundError`` for a missing, corrupt or truncated
WOMD file (naming the file and the record).

``object_id`` must have an integer dtype. Float ids are refused even when every value is integral
(``3.0``): a float64 holds integers exactly only up to 2**53, so a float id array may already have
lost the id it was meant to carry; cast with ``.astype(np.int64)`` before saving. Bool and string
ids are refused too.
"""

from __future__ import annotations

import pathlib
import zipfile

import numpy as np

from epd_jax.metrics import (
    StepConfig,
    SubmissionError,
    rollouts_from_joint_scenes,
    score_scenario,
)
from epd_jax.metrics import scene as ms

LAYOUTS = {"native": StepConfig.womd(), "homogenized": StepConfig.womd_homogenized()}
NUM_ROLLOUTS = 32


def _load_npz(path: pathlib.Path) -> dict:
    """The arrays of an .npz (never unpickling); anything else raises ``SubmissionError``."""
    if not zipfile.is_zipfile(path):
        raise SubmissionError(f"{path}: not an .npz archive (no zip structure)")
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as e:
        # ValueError: a member that is not a .npy array, or an object (pickled) array.
        raise SubmissionError(f"{path}: unreadable .npz archive ({e})") from None


def read_submission(path: str | pathlib.Path) -> dict:
    """The npz as a dict; missing keys, bad ranks or dtypes raise ``SubmissionError`` naming the
    file (and the array)."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: rollouts file not found")
    data = _load_npz(path)
    missing = [k for k in ("object_id", "x", "y", "z", "heading") if k not in data]
    if missing:
        raise SubmissionError(f"{path}: missing arrays {missing}")
    for k in ("x", "y", "z", "heading"):
        if data[k].ndim != 3:
            raise SubmissionError(f"{path}: {k} has shape {data[k].shape}, expected (R, N, F)")
        if data[k].dtype.kind not in "iuf":
            raise SubmissionError(f"{path}: {k} has dtype {data[k].dtype}, expected numbers")
    ids = data["object_id"]
    if ids.ndim != 1:
        raise SubmissionError(f"{path}: object_id has shape {ids.shape}, expected (N,)")
    if ids.dtype.kind not in "iu":
        hint = ""
        if ids.dtype.kind == "f":
            fractional = ids[~np.isfinite(ids) | (ids != np.round(ids))]
            hint = (
                f" (non-integral values {fractional[:5].tolist()})"
                if fractional.size
                else " (integral values: save them with .astype(np.int64))"
            )
        raise SubmissionError(
            f"{path}: object_id has dtype {ids.dtype}, expected integer ids{hint}"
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
    """(message, where) of the scenario in the TFRecord (the only one, or the named one).

    Raises ``TFRecordError`` / ``RawDataError`` (naming the file and the record) for a corrupt or
    truncated file: every record is read, so damage anywhere in the file is reported.
    """
    from data_prep.waymo import read_scenarios

    found = []
    if not pathlib.Path(womd).is_file():
        raise FileNotFoundError(f"{womd}: WOMD file not found")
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
