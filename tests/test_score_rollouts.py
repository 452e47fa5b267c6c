"""experiments.score_rollouts on the real WOMD scenario: logged-replay submission scores, invalid
submissions give the metrics-and-formats-notes WOSAC §7 errors."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import shared_path

from experiments import score_rollouts as sr

WOMD = ("data", "real", "womd", "scenario_proto", "motion_data_one_scenario.tfrecord")


@pytest.fixture(scope="module")
def replay():
    """Logged-replay arrays of the sim agents (valid at step 10), states 11..90 as stored."""
    from data_prep.waymo import decode_scenario, read_scenarios

    path = shared_path(*WOMD)
    msg = next(iter(read_scenarios(path)))[1]
    _, ex = decode_scenario(msg)
    sim = ex.valid[:, 10]
    st = ex.states[sim][:, 11:].astype(np.float32)

    def rep(a):
        return np.broadcast_to(a, (32,) + a.shape).copy()

    arrays = {
        "object_id": ex.track_ids[sim].astype(np.int64),
        "x": rep(st[..., 0]),
        "y": rep(st[..., 1]),
        "z": rep(st[..., 2]),
        "heading": rep(st[..., 6]),
    }
    return path, arrays, ex


def test_logged_replay_submission(replay, tmp_path):
    path, arrays, ex = replay
    npz, out = tmp_path / "replay.npz", tmp_path / "out.json"
    # Shuffle the agent order: the scorer must match by object id.
    perm = np.random.default_rng(0).permutation(len(arrays["object_id"]))
    np.savez(npz, **{k: (v[perm] if v.ndim == 1 else v[:, perm]) for k, v in arrays.items()})
    assert (
        sr.main(
            ["--womd", str(path), "--rollouts", str(npz), "--config", "2024", "--out", str(out)]
        )
        == 0
    )
    res = json.loads(out.read_text())
    assert res["scenario_id"] == "637f20cafde22ff8" and res["config"] == "2024"
    m = res["metrics"]
    for field in (
        "realism_meta_metric",
        "kinematic_metrics",
        "interactive_metrics",
        "map_based_metrics",
        "linear_speed_likelihood",
        "collision_indication_likelihood",
        "offroad_indication_likelihood",
        "time_to_collision_likelihood",
        "distance_to_road_edge_likelihood",
        "min_average_displacement_error",
        "average_displacement_error",
        "simulated_collision_rate",
        "simulated_offroad_rate",
    ):
        assert field in m and np.isfinite(m[field]), field
    assert m["average_displacement_error"] == pytest.approx(0.0, abs=1e-6)
    assert m["min_average_displacement_error"] == pytest.approx(0.0, abs=1e-6)
    # The log reproduces its own collision / offroad indicators exactly: Bernoulli likelihood of
    # 32 agreeing samples = 1 - alpha-smoothing (> 0.999).
    assert m["collision_indication_likelihood"] > 0.999
    assert m["offroad_indication_likelihood"] > 0.999
    # Bucket definition (metrics-and-formats-notes WOSAC §5.5), from the returned likelihoods.
    w = {"distance_to_road_edge_likelihood": 0.10, "offroad_indication_likelihood": 0.25}
    assert m["map_based_metrics"] == pytest.approx(
        sum(wk * m[k] for k, wk in w.items()) / 0.35, abs=1e-5
    )
    assert 0.5 < m["realism_meta_metric"] < 1.0


def _expect_error(path, arrays, tmp_path, capsys, pattern):
    npz, out = tmp_path / "bad.npz", tmp_path / "bad.json"
    np.savez(npz, **arrays)
    assert sr.main(["--womd", str(path), "--rollouts", str(npz), "--out", str(out)]) == 2
    res = json.loads(out.read_text())
    assert "metrics" not in res
    assert pattern in res["error"], res["error"]
    assert pattern in capsys.readouterr().err


def test_wrong_id_is_a_submission_error(replay, tmp_path, capsys):
    path, arrays, _ = replay
    bad = dict(arrays, object_id=arrays["object_id"].copy())
    gone = int(bad["object_id"][3])
    bad["object_id"][3] = 99999999
    _expect_error(path, bad, tmp_path, capsys, f"sim agents missing: [{gone}]")


def test_extra_missing_and_count_errors(replay, tmp_path, capsys):
    path, arrays, ex = replay
    drop = {k: (v[1:] if v.ndim == 1 else v[:, 1:]) for k, v in arrays.items()}
    _expect_error(path, drop, tmp_path, capsys, "missing")
    short = {k: (v if v.ndim == 1 else v[:31]) for k, v in arrays.items()}
    _expect_error(path, short, tmp_path, capsys, "31 joint scenes, expected exactly 32")
    steps = {k: (v if v.ndim == 1 else v[:, :, :79]) for k, v in arrays.items()}
    _expect_error(path, steps, tmp_path, capsys, "expected (50, 80)")
    dup = dict(arrays, object_id=arrays["object_id"].copy())
    dup["object_id"][1] = dup["object_id"][0]
    _expect_error(path, dup, tmp_path, capsys, "duplicate object ids")
    # Extra ids: a track that is not valid at step 10 is not a sim agent.
    not_sim = int(ex.track_ids[~ex.valid[:, 10]][0])
    extra = {
        k: (np.concatenate([v, v[:1]]) if v.ndim == 1 else np.concatenate([v, v[:, :1]], 1))
        for k, v in arrays.items()
    }
    extra["object_id"][-1] = not_sim
    _expect_error(path, extra, tmp_path, capsys, "not sim agents")


def _run(womd, arrays_or_bytes, tmp_path, capsys, name="sub.npz"):
    """(exit code, JSON output, stderr) of the CLI on a WOMD file and a rollouts file."""
    npz, out = tmp_path / name, tmp_path / f"{name}.json"
    if isinstance(arrays_or_bytes, bytes):
        npz.write_bytes(arrays_or_bytes)
    else:
        np.savez(npz, **arrays_or_bytes)
    rc = sr.main(["--womd", str(womd), "--rollouts", str(npz), "--out", str(out)])
    err = capsys.readouterr().err
    return rc, json.loads(out.read_text()), err


def test_corrupt_womd_file_is_a_json_error(replay, tmp_path, capsys):
    """Truncated framing, a flipped payload byte (CRC), a record that is no Scenario and a missing
    file: exit 2 with the documented JSON error naming the file, one stderr line, no traceback."""
    from data_prep.readers.tfrecord import read_records, write_records

    path, arrays, _ = replay
    good = path.read_bytes()
    ((_, payload),) = list(read_records(path))
    flipped = bytearray(good)
    flipped[5000] ^= 0x10
    cases = {
        "truncated.tfrecord": (good[: len(good) // 2], "truncated payload"),
        "header.tfrecord": (good[:7], "truncated header"),
        "flipped.tfrecord": (bytes(flipped), "payload CRC mismatch"),
    }
    for name, (blob, words) in cases.items():
        (tmp_path / name).write_bytes(blob)
    write_records(tmp_path / "garbage.tfrecord", [b"\xff" * 64])
    cases["garbage.tfrecord"] = (None, "not a valid Scenario protobuf")
    cases["absent.tfrecord"] = (None, "not found")
    assert len(payload) > 5000
    for name, (_, words) in cases.items():
        womd = tmp_path / name
        rc, res, err = _run(womd, arrays, tmp_path, capsys)
        assert rc == 2, name
        assert set(res) == {"scenario_id", "error"}, res
        assert str(womd) in res["error"] and words in res["error"], res["error"]
        assert err.strip().count("\n") == 0 and str(womd) in err and "Traceback" not in err


def test_non_integer_object_ids_are_refused(replay, tmp_path, capsys):
    path, arrays, _ = replay
    ids = arrays["object_id"]
    fractional = ids.astype(np.float64)
    fractional[2] = 3.5
    for bad, words in (
        (fractional, "non-integral values [3.5]"),
        (ids.astype(np.float64), "integral values"),  # exact integers as floats: refused too
        (ids.astype(str), "<U"),
        (ids > 0, "bool"),
    ):
        rc, res, err = _run(path, dict(arrays, object_id=bad), tmp_path, capsys)
        assert rc == 2 and "metrics" not in res
        assert "object_id has dtype" in res["error"] and words in res["error"], res["error"]
        assert "object_id" in err
    # Integer ids of another width are fine.
    rc, res, _ = _run(path, dict(arrays, object_id=ids.astype(np.int32)), tmp_path, capsys)
    assert rc == 0 and "metrics" in res


def test_rollouts_file_that_is_no_npz(replay, tmp_path, capsys):
    path, arrays, _ = replay
    for blob in (b"object_id,x,y\n1,2,3\n", np.random.default_rng(0).bytes(300)):
        rc, res, err = _run(path, blob, tmp_path, capsys, name="text.npz")
        assert rc == 2 and "not an .npz archive" in res["error"]
        assert str(tmp_path / "text.npz") in err and "pickled" not in err
    # An object array would need unpickling: refused, never loaded.
    np.savez(tmp_path / "obj.npz", **dict(arrays, object_id=np.array([{}], dtype=object)))
    rc, res, _ = _run(path, (tmp_path / "obj.npz").read_bytes(), tmp_path, capsys)
    assert rc == 2 and "unreadable .npz archive" in res["error"], res["error"]
