"""experiments.tools.diffusion_unit: the rms of the diffused variable against a direct computation
in the scene frame (squared lengths of differences do not depend on the agent frame)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_edge_density import a2_record  # noqa: F401  (module fixture: the real A2 scenario)

from epd_jax import representation
from epd_jax.config import ModelConfig
from experiments.tools import diffusion_unit


def _direct(rec, rep_name: str, keep: np.ndarray) -> tuple[float, int]:
    """rms over the kept agents, from scene-frame points: the polynomial's control-point
    differences, or the sequence's per-step displacements from the current position."""
    if rep_name == "polynomial":
        pts = np.asarray(rec["agent_cps_fut"], np.float64)[keep]  # (n, PF, 2)
        ok = np.ones(pts.shape[:2], bool)
    else:
        cur = np.asarray(rec["agent_x"], np.float64)[keep][:, -1:, :2]
        pts = np.concatenate([cur, np.asarray(rec["agent_y"], np.float64)[keep][..., :2]], 1)
        ok = np.concatenate(
            [np.asarray(rec["agent_x_mask"])[keep][:, -1:], np.asarray(rec["agent_y_mask"])[keep]],
            1,
        ).astype(bool)
    d = np.diff(pts, axis=1) * (ok[:, 1:] & ok[:, :-1])[..., None]
    n_elements = d.shape[1] * 2
    return float(np.sqrt(np.sum(d * d) / (keep.sum() * n_elements))), n_elements


@pytest.mark.parametrize("rep_name", ["polynomial", "sequence"])
def test_rms_equals_a_direct_computation(a2_record, rep_name):  # noqa: F811
    mc = ModelConfig(representation=rep_name)
    keep = np.asarray(representation.of(mc).inputs(a2_record)["loss_mask"], bool)
    got = diffusion_unit.unit_stats([a2_record, a2_record], mc)
    want, x_dim = _direct(a2_record, rep_name, keep)
    assert keep.sum() > 5 and got["agents"] == 2 * keep.sum() and got["scenes"] == 2
    assert got["x_dim"] == x_dim == {"polynomial": 12, "sequence": 120}[rep_name]
    assert got["rms"] == pytest.approx(want, rel=1e-5)
    p = got["agent_rms_percentiles"]
    assert p["5"] <= p["50"] <= p["95"] <= got["max_abs"]


def test_cli_writes_json_and_refuses_other_degrees(a2_record, tmp_path, monkeypatch, capsys):  # noqa: F811
    from epd_jax import data

    class OneScene:
        def __init__(self, path):
            sizes = {"fut_degree": 6, "hist_degree": 5, "map_degree": 3}
            self.manifest = {"sizes": {**sizes, "hist_steps": 50, "fut_steps": 60}}
            self.manifest_path = f"{path}/manifest.json"

        def records(self):
            return iter([a2_record] * 3)

    monkeypatch.setattr(data, "ShardDataset", OneScene)
    out = tmp_path / "u.json"
    assert diffusion_unit.main(["--shards", "S", "--limit", "2", "--out", str(out)]) == 0
    got = json.loads(out.read_text())
    assert got["scenes"] == 2 and got["representation"] == "polynomial"
    assert "rms" in capsys.readouterr().out
    rc = diffusion_unit.main(["--shards", "S", "--set", "model.fut_degree=5"])
    assert rc == 2 and "S/manifest.json: sizes.fut_degree is 6" in capsys.readouterr().err
