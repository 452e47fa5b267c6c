"""Configurable polynomial degrees of data prep (ablations): priors entries, tracker / future fit /
map fit at other degrees on the real A2 scenario, the CLI flags and the manifest they write."""

from __future__ import annotations

import json
import shutil
from math import comb

import numpy as np
import pytest
from conftest import shared_path

from data_prep import priors as priors_mod
from data_prep import scene
from data_prep.__main__ import main
from epd_jax import data
from epd_jax.config import Config, ModelConfig
from epd_jax.schema import SceneSizes, validate_record

SCENARIO = "0a1e6f0a-1817-4a98-b02e-db8c9327d151"
CUR = 49


def _folder():
    return shared_path("data", "real", "argoverse2", "motion_forecasting", SCENARIO)


def _bernstein(n: int, tau) -> np.ndarray:
    """(T, n + 1) closed-form Bernstein basis, independent of the package's."""
    tau = np.asarray(tau, np.float64)[:, None]
    k = np.arange(n + 1)
    return np.array([comb(n, i) for i in k], np.float64) * tau**k * (1.0 - tau) ** (n - k)


@pytest.fixture(scope="module")
def built_47():
    """The real scenario at history degree 4, future degree 7, map degree 2."""
    pr = priors_mod.load_priors(
        shared_path("data", "priors"), "argoverse2", hist_degree=4, fut_degree=7
    )
    sizes = SceneSizes(hist_degree=4, fut_degree=7, map_degree=2)
    rec, stats = scene.prepare_scenario(_folder(), pr, sizes)
    return rec, stats, sizes


def _positions(rec):
    """Scene-frame positions and masks of steps current..end (current first), float64."""
    x, y = rec["agent_x"][..., :2].astype(np.float64), rec["agent_y"][..., :2].astype(np.float64)
    pos = np.concatenate([x[:, CUR : CUR + 1], y], axis=1)
    mask = np.concatenate([rec["agent_x_mask"][:, CUR : CUR + 1], rec["agent_y_mask"]], axis=1)
    return pos, mask


def test_priors_read_the_asked_entries():
    root = shared_path("data", "priors")
    pr = priors_mod.load_priors(root, "argoverse2", hist_degree=4, fut_degree=7)
    assert (pr.hist_degree, pr.fut_degree) == (4, 7)
    doc = json.loads((root / "argoverse2" / "vehicle" / "vehicle_6s.json").read_text())
    a7 = np.asarray(doc["A_list"][6])  # [x1..x7, y1..y7]
    fut = pr["vehicle"].fut_cov
    assert fut.shape == (16, 16) and pr["vehicle"].hist_cov.shape == (10, 10)
    for i in range(7):
        for j in range(7):  # interleaved: x_k at 2k, y_k at 2k + 1
            assert fut[2 * (i + 1), 2 * (j + 1)] == a7[i, j]
            assert fut[2 * (i + 1) + 1, 2 * (j + 1)] == a7[7 + i, j]
    assert fut[0, 0] == fut[1, 1] == priors_mod.FUT_PRIOR_INTERCEPT_VAR
    b7 = doc["B_list"][6]
    noise = pr["vehicle"].fut_noise
    np.testing.assert_array_equal(noise.range_coeffs, np.asarray(b7["B_d"], np.float64).reshape(3))
    # Non-default degrees are part of the identity; the default identity has no such entry.
    assert pr.identity()["degrees"] == {"hist": 4, "fut": 7}
    default = priors_mod.load_priors(root, "argoverse2")
    assert "degrees" not in default.identity() and default.sha256 == pr.sha256


def test_degree_7_future_and_degree_4_history_on_real_scene(built_47):
    rec, stats, sizes = built_47
    validate_record(rec, sizes)
    assert rec["agent_cps_fut"].shape[1:] == (8, 2)
    assert rec["agent_cps_hist"].shape[1:] == (5, 2)
    assert rec["map_cps"].shape[1:] == (3, 3, 2)
    focal = int(rec["focal_index"])
    pos, mask = _positions(rec)
    ts = rec["timestamps"].astype(np.float64)
    b = _bernstein(7, (ts[CUR:] - ts[CUR]) / 6.0)
    cps = rec["agent_cps_fut"].astype(np.float64)
    full = [
        i
        for i in range(int(rec["agent_valid"].sum()))
        if mask[i].all() and rec["agent_has_future_fit"][i]
    ]
    assert focal in full and len(full) >= 5
    for i in full:
        rms = np.sqrt(np.mean(np.sum((b @ cps[i] - pos[i]) ** 2, -1)))
        assert rms < 0.25, (i, rms)  # measured max 0.177 m over the 9 fully observed agents
    # Focal: the degree-7 fit reproduces the log and agrees with a plain least-squares fit.
    ls = np.linalg.lstsq(b, pos[focal], rcond=None)[0]
    rms_fit = np.sqrt(np.mean(np.sum((b @ cps[focal] - pos[focal]) ** 2, -1)))
    rms_ls = np.sqrt(np.mean(np.sum((b @ ls - pos[focal]) ** 2, -1)))
    assert rms_fit < 0.05, rms_fit  # measured 0.019 m (least squares: 0.016 m)
    assert rms_fit < rms_ls + 0.01
    assert np.max(np.linalg.norm(b @ cps[focal] - b @ ls, axis=-1)) < 0.05
    # History at degree 4: the curve ends at the current position and follows the log.
    x = rec["agent_x"][..., :2].astype(np.float64)
    cur_obs = rec["agent_x_mask"][:, CUR] & rec["agent_valid"]
    end = np.linalg.norm(rec["agent_cps_hist"][cur_obs, -1] - x[cur_obs, CUR], axis=-1)
    assert end.max() < 0.05, end.max()  # measured 0.011 m
    bh = _bernstein(4, (ts[: CUR + 1] - ts[CUR]) / 4.9 + 1.0)
    hist = bh @ rec["agent_cps_hist"][focal].astype(np.float64)
    rms_h = np.sqrt(np.mean(np.sum((hist - x[focal, : CUR + 1]) ** 2, -1)))
    assert rms_h < 0.6, rms_h  # measured 0.35 m (0.29 m at degree 5)
    assert stats["map_fit_rms"] < 0.2 and stats["future_rms"] < 0.2


def test_priors_of_other_degrees_are_refused():
    pr = priors_mod.load_priors(shared_path("data", "priors"), "argoverse2")  # 5 / 6
    with pytest.raises(ValueError, match="fut_degree=7"):
        scene.prepare_scenario(_folder(), pr, SceneSizes(fut_degree=7))
    with pytest.raises(ValueError, match="hist_degree=4"):
        scene.prepare_scenario(_folder(), pr, SceneSizes(hist_degree=4))


def test_too_short_prior_list_is_a_clear_error(tmp_path):
    root = tmp_path / "priors"
    shutil.copytree(shared_path("data", "priors", "argoverse2"), root / "argoverse2")
    path = root / "argoverse2" / "cyclist" / "cyclist_6s.json"
    doc = json.loads(path.read_text())
    doc["A_list"] = doc["A_list"][:6]
    path.write_text(json.dumps(doc))
    priors_mod.load_priors(root, "argoverse2", fut_degree=6)  # still enough
    with pytest.raises(priors_mod.PriorsError) as e:
        priors_mod.load_priors(root, "argoverse2", fut_degree=7)
    msg = str(e.value)
    assert str(path) in msg and "degree 7" in msg and "A_list" in msg and "has 6" in msg
    # The published files hold degrees 1..8.
    with pytest.raises(priors_mod.PriorsError, match="degree 9") as e:
        priors_mod.load_priors(shared_path("data", "priors"), "argoverse2", hist_degree=9)
    assert "_5s.json" in str(e.value)


def test_cli_fut_degree_7_manifest(tmp_path, capsys):
    raw = tmp_path / "raw"
    shutil.copytree(_folder(), raw / SCENARIO)
    out = tmp_path / "out"
    rc = main(
        [
            "av2",
            "--raw",
            str(raw),
            "--out",
            str(out),
            "--priors",
            str(shared_path("data", "priors")),
            "--workers",
            "1",
            "--no-progress",
            "--fut-degree",
            "7",
        ]
    )
    assert rc == 0, capsys.readouterr()
    m = data.read_manifest(out)
    assert m["degrees"] == {"hist": 5, "fut": 7, "map": 3}
    assert m["sizes"]["fut_degree"] == 7 and m["priors"]["degrees"] == {"hist": 5, "fut": 7}
    (rec,) = list(data.ShardDataset(out).records())
    assert rec["agent_cps_fut"].shape[1:] == (8, 2) and rec["agent_cps_hist"].shape[1:] == (6, 2)
    sizes = SceneSizes.from_dict(m["sizes"])
    with pytest.raises(data.ManifestMismatchError) as e:
        data.check_manifest(m, Config(model=ModelConfig(fut_degree=6), data=sizes), "m.json")
    assert "sizes.fut_degree" in str(e.value) and "hist_degree" not in str(e.value)
    with pytest.raises(data.ManifestMismatchError, match="sizes.fut_degree"):
        data.check_manifest(m, Config(model=ModelConfig(fut_degree=7), data=SceneSizes()))
    data.check_manifest(m, Config(model=ModelConfig(fut_degree=7), data=sizes))
    # ... and on to the model: a degree-7 record is a 14-d diffused variable, which the sample
    # embedding of a model configured for degree 7 takes; the degree-6 model's refuses it.
    import jax
    import jax.numpy as jnp
    from flax import nnx

    from epd_jax import features
    from epd_jax.model import EPDiffuser
    from experiments.configs.base import get_config

    inputs = jax.tree.map(jnp.asarray, features.model_inputs(rec))
    assert inputs["x0"].shape[-1] == 14
    for degree, ok in ((7, True), (6, False)):
        cfg = get_config("smoke", **{"model.fut_degree": degree}).model
        # Abstract model (shapes only): eager initialisation would compile every init op.
        den = nnx.eval_shape(lambda: EPDiffuser(cfg, nnx.Rngs(0))).denoiser
        assert den.sample_embed.w1.shape[0] == 2 * degree
        assert den.output_layer.lin2.kernel.shape[-1] == 2 * degree
        if not ok:  # the input-size check fires before any computation
            with pytest.raises(ValueError, match="expected 12 inputs"):
                den.sample_embed.embed_dims(inputs["x0"][None])
    # A degree the prior files do not hold is refused before any work.
    rc = main(
        [
            "av2",
            "--raw",
            str(raw),
            "--out",
            str(tmp_path / "o9"),
            "--priors",
            str(shared_path("data", "priors")),
            "--no-progress",
            "--fut-degree",
            "9",
        ]
    )
    assert rc == 2 and "degree 9" in capsys.readouterr().err
