"""experiments.tools.edge_density: pair counts of the real A2 scenario against a direct count."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import shared_path

from epd_jax import features
from epd_jax.config import ModelConfig
from experiments.tools import edge_density


@pytest.fixture(scope="module")
def a2_record():
    from data_prep.priors import load_priors
    from data_prep.scene import prepare_scenario
    from epd_jax.schema import SceneSizes

    folders = sorted(shared_path("data", "real", "argoverse2", "motion_forecasting").iterdir())
    folder = next(f for f in folders if f.name.startswith("0a1e6f0a"))
    rec, _ = prepare_scenario(
        folder, load_priors(shared_path("data", "priors"), "argoverse2"), SceneSizes()
    )
    return rec


def _direct(rec, radius):
    """Pair counts by loops over the nodes (no masks of the library)."""
    x = features.model_inputs(rec)
    ap, am, cur = (
        np.asarray(x["agent_pos"], float),
        np.asarray(x["agent_valid"]),
        np.asarray(x["agent_current"]),
    )
    mp, mv = np.asarray(x["map_pos"], float), np.asarray(x["map_valid"])
    va, vm = np.flatnonzero(am), np.flatnonzero(mv)
    near = lambda p, q: np.hypot(*(p - q)) < radius  # noqa: E731
    pl2a = sum(near(ap[i], mp[j]) for i in np.flatnonzero(cur) for j in vm)
    a2a = sum(
        near(ap[i], ap[j]) for i in np.flatnonzero(cur) for j in np.flatnonzero(cur) if i != j
    )
    pl2pl = sum(near(mp[i], mp[j]) for i in vm for j in vm if i != j)  # < 151 elements: no cap
    return {
        "pl2a": (len(am) * len(mv), len(va) * len(vm), pl2a),
        "a2a": (len(am) ** 2, len(va) * (len(va) - 1), a2a),
        "pl2pl": (len(mv) ** 2, len(vm) * (len(vm) - 1), pl2pl),
    }


@pytest.mark.parametrize("radius", [150.0, 30.0])
def test_counts_equal_a_direct_count(a2_record, radius):
    got = edge_density.scene_counts(a2_record, ModelConfig(radius=radius))
    want = _direct(a2_record, radius)
    for b in edge_density.BLOCKS:
        assert (got[b]["padded"], got[b]["real"], got[b]["edges"]) == want[b], b
    # 38 agents, 83 map elements at the default 64 / 160 caps
    assert got["pl2pl"]["real"] == 83 * 82 and got["a2a"]["padded"] == 64 * 64
    if radius == 30.0:  # a small radius must cut edges, else the test could not see the mask
        assert got["pl2pl"]["edges"] < got["pl2pl"]["real"] / 2


def test_cli_totals_over_a_shard_folder(a2_record, tmp_path, monkeypatch):
    from epd_jax import data

    class FakeDataset:  # one folder of two copies of the scene
        def __init__(self, path):
            self.sizes = data.SceneSizes()

        def records(self):
            yield dict(a2_record, scenario_id="s0")
            yield dict(a2_record, scenario_id="s1")

    monkeypatch.setattr(data, "ShardDataset", FakeDataset)
    out = tmp_path / "d.json"
    assert edge_density.main(["--shards", "folder", "--out", str(out)]) == 0
    res = json.loads(out.read_text())["folders"][0]
    one = _direct(a2_record, 150.0)
    assert res["num_scenes"] == 2 and [s["scenario_id"] for s in res["scenes"]] == ["s0", "s1"]
    for b in edge_density.BLOCKS:
        assert (
            res["totals"][b]["padded"],
            res["totals"][b]["real"],
            res["totals"][b]["edges"],
        ) == tuple(2 * v for v in one[b])
    assert res["totals"]["all"]["edges"] == sum(2 * one[b][2] for b in edge_density.BLOCKS)


def test_bad_folder_is_one_line(tmp_path, capsys):
    assert edge_density.main(["--shards", str(tmp_path / "nothing")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "edge_density:" in err[0] and "nothing" in err[0]
