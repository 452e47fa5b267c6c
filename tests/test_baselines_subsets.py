"""Baselines and evaluation subsets on hand-built records."""

from __future__ import annotations

import numpy as np
import pytest

from epd_jax import baselines, schema, subsets
from epd_jax.schema import SceneSizes

SIZES = SceneSizes(max_agents=3, max_map_elements=2, fut_steps=5)


def _record():
    rec = schema.empty_record(SIZES)
    rec["agent_valid"][:2] = True
    # agent 0 at (1, 2) moving 10 m/s along +x (scene frame), heading 0
    rec["agent_x"][0, -1] = [1.0, 2.0, 0.0, 10.0, 0.0]
    # agent 1 at (0, 0), logged future with a gap at step 2
    rec["agent_x"][1, -1] = [0.0, 0.0, np.pi / 2, 0.0, 1.0]
    rec["agent_y"][1, :, 1] = [0.1, 0.2, 0.0, 0.4, 0.5]
    rec["agent_y"][1, :, 2] = np.pi / 2
    rec["agent_y_mask"][1] = [True, True, False, True, True]
    rec["agent_category"][:2] = [3, 2]  # focal, scored: both evaluated
    rec["av_index"] = np.asarray(0, np.int32)
    rec["global_origin"] = np.array([100.0, 50.0])
    rec["global_theta"] = np.asarray(np.pi / 2)
    return rec


def test_constant_velocity_in_global_frame():
    out = baselines.constant_velocity(_record(), num_samples=4)
    assert out["global_xy"].shape == (4, 3, 5, 2)
    # scene (1 + 10 t, 2) rotated by 90 deg: (-2, 1 + 10 t) + (100, 50)
    t = np.arange(1, 6) * 0.1
    np.testing.assert_allclose(
        out["global_xy"][2, 0], np.stack([98 + 0 * t, 51 + 10 * t], -1), atol=1e-9
    )
    np.testing.assert_allclose(out["global_heading"][:, 0], np.pi / 2, atol=1e-12)


def test_logged_replay_holds_gaps():
    out = baselines.logged_replay(_record(), num_samples=2)
    y_scene = out["global_xy"][0, 1] - [100.0, 50.0]  # rotate back by -90 deg: (x, y) -> (y, -x)
    back = np.stack([y_scene[:, 1], -y_scene[:, 0]], -1)
    np.testing.assert_allclose(back[:, 1], [0.1, 0.2, 0.2, 0.4, 0.5], atol=1e-9)
    np.testing.assert_array_equal(out["global_xy"][0], out["global_xy"][1])


def test_logged_replay_moves_context_agents_out_of_gaps():
    """A context agent (not evaluated) leaves the scene where its log has a gap, each to its own
    spot, so it cannot stand in the way; its valid steps are the log's."""
    rec = _record()
    rec["agent_category"][1] = 1  # context
    out = baselines.logged_replay(rec, num_samples=1)
    y_scene = out["global_xy"][0, 1] - [100.0, 50.0]
    back = np.stack([y_scene[:, 1], -y_scene[:, 0]], -1)  # scene frame
    np.testing.assert_allclose(back[[0, 1, 3, 4], 1], [0.1, 0.2, 0.4, 0.5], atol=1e-9)
    assert np.all(np.abs(back[2]) >= baselines.AWAY_M - 1.0)  # far from everything at the gap
    other = baselines.logged_replay(rec, 1)["global_xy"][0, 0]
    assert np.linalg.norm(out["global_xy"][0, 1, 2] - other[2]) > baselines.AWAY_M


def test_logged_with_noise_statistics():
    out = baselines.logged_with_noise(_record(), num_samples=400, sigma=0.3, seed=1)
    ref = baselines.logged_replay(_record(), num_samples=1)["global_xy"][0]
    err = out["global_xy"] - ref[None]
    assert abs(err.std() - 0.3) < 0.01
    assert abs(err.mean()) < 0.01


def test_subsets(tmp_path):
    p = tmp_path / "ids.txt"
    p.write_text("b\n# comment\na\n\nzz\n")
    assert subsets.read_id_list(p) == ["b", "a", "zz"]
    ids, missing = subsets.resolve(str(p), ["a", "b", "c"])
    assert ids == ["b", "a"] and missing == 1
    with pytest.raises(FileNotFoundError, match="nope.txt"):
        subsets.read_id_list(tmp_path / "nope.txt")
    all_ids = [f"s{i:03d}" for i in range(100)]
    pick = subsets.r20p(all_ids, seed=3)
    assert len(pick) == 20 and pick == subsets.r20p(list(reversed(all_ids)), seed=3)
    assert pick != subsets.r20p(all_ids, seed=4)
    assert subsets.c500({"x": 0.5, "y": 0.2, "z": 0.9, "w": 0.2}, n=2) == ["w", "y"]


def test_real_subset_lists_are_readable(shared):
    ids = subsets.read_id_list(shared("data", "subsets", "500C_A2.txt"))
    assert len(ids) == 500
