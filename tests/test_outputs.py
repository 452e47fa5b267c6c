"""Outputs are never half-written (temporary name, then rename), JSON holds no NaN/Infinity, and an
unwritable output location is refused by name before any work."""

from __future__ import annotations

import json

import numpy as np
import pytest

from epd_jax import outputs


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    target = tmp_path / "summary.json"
    outputs.write_json(target, {"a": 1})

    def broken(path):
        path.write_text('{"a": 2, "half')  # a writer that dies half-way
        raise OSError(28, "No space left on device")

    with pytest.raises(outputs.OutputError, match=r"summary.json: cannot write \(No space left"):
        outputs.write_with(target, broken)  # one line naming the target, not the temporary
    assert json.loads(target.read_text()) == {"a": 1}  # the previous complete file
    assert sorted(p.name for p in tmp_path.iterdir()) == ["summary.json"]  # no temporary left
    with pytest.raises(OSError):
        outputs.write_with(tmp_path / "new.npz", broken)
    assert not (tmp_path / "new.npz").exists()


def test_writers_keep_the_suffix_and_json_has_no_nan(tmp_path):
    outputs.write_with(tmp_path / "a.npz", lambda p: np.savez(p, x=np.arange(3)))
    np.testing.assert_array_equal(np.load(tmp_path / "a.npz")["x"], np.arange(3))
    outputs.write_json(tmp_path / "s.json", {"m": float("nan"), "k": [1.0, float("inf")]})
    assert json.loads((tmp_path / "s.json").read_text()) == {"k": [1.0, None], "m": None}
    outputs.write_jsonl(tmp_path / "r.jsonl", [{"v": float("nan")}, {"v": 2.0}])
    assert [json.loads(x) for x in (tmp_path / "r.jsonl").read_text().splitlines()] == [
        {"v": None},
        {"v": 2.0},
    ]


def test_unwritable_location_is_refused_by_name(tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    with pytest.raises(outputs.OutputError, match=f"{blocker}/out: cannot write here"):
        outputs.check_writable(blocker / "out")


def test_eval_refuses_an_unwritable_out_before_work(tmp_path, capsys):
    from experiments import eval as ev

    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    rc = ev.main(
        [
            "--checkpoint",
            "none",
            "--shards",
            str(tmp_path / "no_shards"),
            "--out",
            str(blocker / "out"),
            "--no-progress",
        ]
    )
    err = capsys.readouterr().err
    assert rc == 2 and "cannot write here" in err and len(err.strip().splitlines()) == 1
