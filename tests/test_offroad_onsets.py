"""experiments.tools.offroad_onsets on a hand-built scene: onset step, largest distance and the
first-step turn of each (sample, evaluated vehicle), against values worked out by hand."""

from __future__ import annotations

import numpy as np
import pytest
from test_metrics_scoring import ST, N, _straight
from test_metrics_scoring import _hand_scene as _scene  # road between y = -7 and y = +7

from experiments.tools import offroad_onsets as oo

R = 4


def test_onsets_distances_and_turns_of_a_hand_scene():
    car, ped = _straight(0.0, 5.0, y=3.5), _straight(0.0, 1.0, y=-3.5)
    scene = _scene([car, ped], [1, 2], [True, True])
    f0 = ST.current_index + 1
    roll = np.zeros((R, N, ST.n_sim, 4), np.float32)
    roll[:, :2] = np.stack([car, ped])[None, :, f0:]
    # sample 1: the car moves to y = 6.5 from future step 12 on: its box (2 m wide) reaches
    # y = 7.5, 0.5 m beyond the edge
    roll[1, 0, 12:, 1] = 6.5
    # sample 2: the box turns 90 deg at the first step, on the road (4.8 m long: y up to 5.9)
    roll[2, 0, :, 3] = np.pi / 2
    # sample 3: turned 90 deg at y = 5: y up to 7.4 from the first step on
    roll[3, 0, :, 3] = -np.pi / 2
    roll[3, 0, :, 1] = 5.0
    # the pedestrian (evaluated, not a vehicle) walks off the road: not counted
    roll[:, 1, :, 1] = -9.0
    got = oo.scene_onsets(scene, roll, ST.current_index)
    assert got["off"].shape == (R, 1)  # one evaluated vehicle
    np.testing.assert_array_equal(got["off"][:, 0], [False, True, False, True])
    np.testing.assert_array_equal(got["onset"][:, 0], [-1, 12, -1, 0])
    np.testing.assert_allclose(got["max_d"][[1, 3], 0], [0.5, 0.4], atol=1e-4)
    assert got["max_d"][0, 0] == pytest.approx(-2.5, abs=1e-4)  # 7 - (3.5 + 1)
    np.testing.assert_allclose(got["turn"][:, 0], [0.0, 0.0, 90.0, 90.0], atol=1e-4)

    row = oo.summarize([got, got])  # the same scene twice
    assert row["vehicle_samples"] == 2 * R and row["offroad"] == 4
    assert row["offroad_fraction"] == pytest.approx(0.5)
    assert row["onsets"] == {"0-0.5 s": 2, "0.5-2 s": 2, "2-4 s": 0, "> 4 s": 0}
    assert sorted(row["onset_s"]) == pytest.approx([0.1, 0.1, 1.3, 1.3])
    assert row["median_max_distance_m"] == pytest.approx(0.45, abs=1e-4)
    assert row["turned_offroad_fraction"] == pytest.approx(0.5)  # sample 3 of samples 1 and 3
    assert row["turned_onroad_fraction"] == pytest.approx(0.5)  # sample 2 of samples 0 and 2
