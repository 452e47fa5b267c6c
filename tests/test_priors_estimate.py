"""Empirical-Bayes prior estimation (data_prep.priors_estimate): likelihood, recovery, file round trip.

Independent references: the dense Gaussian marginal built with numpy/scipy and ``data_prep.noise``'s
polar model (another implementation of reference-notes §2.4); synthetic windows drawn from a known prior and
known noise; the published A2 prior files.
"""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest
from conftest import shared_path
from scipy.stats import multivariate_normal

from data_prep import priors_estimate as pe
from data_prep.noise import polar_cov
from data_prep.priors import load_priors
from data_prep.raw import RawMap, RawScene, RawTracks

A_TRUE = np.array(
    [[20.0, 1.0, -2.0, 0.0], [1.0, 0.5, 0.0, 0.05], [-2.0, 0.0, 4.0, 0.3], [0.0, 0.05, 0.3, 0.2]]
)  # degree 2, [x1, x2, y1, y2], seconds
B_POLAR = {"B_d": [[0.01], [0.001], [1e-4]], "B_theta": [2e-5], "B_const": [0.005]}
B_EGO = {"B_diag": [0.002], "B_by_diag": [0.0005]}


def _noise_cov(family, B, delta, head):
    """(W, n+1, 2, 2) noise covariances by data_prep.noise / closed form (numpy reference)."""
    if family == "ego":
        c = np.array([[B["B_diag"][0], B["B_by_diag"][0]], [B["B_by_diag"][0], B["B_diag"][0]]])
        return np.broadcast_to(c, delta.shape[:2] + (2, 2))
    return polar_cov(delta, np.zeros(2), head, np.ravel(B["B_d"]), B["B_theta"][0], B["B_const"][0])


def _synthetic(family, A, B, num, horizon, seed):
    """Windows drawn from N(0, A) coefficients + the §2.4 noise, AV at 3-70 m in random bearings."""
    rng = np.random.default_rng(seed)
    n = int(round(horizon / 0.1))
    d = A.shape[0] // 2
    t = np.arange(n + 1) * 0.1
    coef = rng.multivariate_normal(np.zeros(2 * d), A, size=num)
    vt = t[:, None] ** np.arange(1, d + 1)[None]
    traj = np.stack([coef[:, :d] @ vt.T, coef[:, d:] @ vt.T], -1)  # (W, n+1, 2)
    if family == "ego":
        delta = np.zeros_like(traj)
        head = np.zeros((num, n + 1))
    else:
        r, ang = rng.uniform(3, 70, num), rng.uniform(-np.pi, np.pi, num)
        head = np.repeat(rng.uniform(-np.pi, np.pi, num)[:, None], n + 1, 1)
        delta = traj + np.stack([r * np.cos(ang), r * np.sin(ang)], -1)[:, None]
    cov = _noise_cov(family, B, delta, head)
    e = np.einsum("wtij,wtj->wti", np.linalg.cholesky(cov), rng.standard_normal(traj.shape))
    obs = traj + e
    return pe.Windows(
        times=np.repeat(t[None, 1:], num, 0),
        rel=obs[:, 1:] - obs[:, :1],
        ego_delta=delta + e,
        ego_heading=head,
        num_tracks=num,
    )


def _dense_nll(A, B, family, w):
    """Reference: dense (2n x 2n) marginal, numpy design and scipy logpdf."""
    d = A.shape[0] // 2
    out = []
    for k in range(w.num_windows):
        v = w.times[k][:, None] ** np.arange(1, d + 1)[None]
        phi = np.kron(np.eye(2), v)
        sig = _noise_cov(family, B, w.ego_delta[k : k + 1], w.ego_heading[k : k + 1])[0]
        n = w.num_samples
        noise = np.zeros((2 * n, 2 * n))
        for c in range(2):
            for c2 in range(2):
                noise[c * n : (c + 1) * n, c2 * n : (c2 + 1) * n] = (
                    np.diag(sig[1:, c, c2]) + sig[0, c, c2]
                )
        z = np.concatenate([w.rel[k, :, 0], w.rel[k, :, 1]])
        out.append(-multivariate_normal(np.zeros(2 * n), phi @ A @ phi.T + noise).logpdf(z))
    return float(np.mean(out))


@pytest.mark.parametrize("family,B", [("vehicle", B_POLAR), ("ego", B_EGO)])
def test_woodbury_likelihood_matches_dense(family, B):
    w = _synthetic(family, A_TRUE, B, 4, 1.5, seed=3)
    got = pe.mean_nll(A_TRUE, B, family, w, horizon=1.5)
    assert got == pytest.approx(_dense_nll(A_TRUE, B, family, w), rel=1e-9, abs=1e-8)
    # Padding to a higher degree with zeroed orders (one compile for every degree) changes nothing.
    with jax.enable_x64(True):
        p = pe.prior_to_params(A_TRUE, B, family, 2, 1.5)
        chol = np.asarray(pe._unpack_chol(p["L"], 4))
        idx = pe._padded_index(2, 5)
        padded = np.zeros((10, 10))
        padded[np.ix_(idx, idx)] = chol
        nll = pe.window_nll(
            padded,
            pe.params_to_noise(p, family),
            family,
            1.5,
            *(np.asarray(x) for x in pe._arrays(w)),
        )
        padded_mean = float(nll.mean())
    assert padded_mean == pytest.approx(got, rel=1e-10)


def _noise_at(family, B, r):
    """Radial / lateral / cross noise variances at ranges r (ego: the constant covariance)."""
    delta = np.stack([np.asarray(r, float), np.zeros(len(r))], -1)[None]
    return _noise_cov(family, B, delta, np.zeros((1, len(r))))[0]


@pytest.mark.parametrize("family,B", [("vehicle", B_POLAR), ("ego", B_EGO)])
def test_recovers_known_prior_and_noise(family, B):
    # 300 windows x 30 samples: A's entries have ~8 % sampling error; tolerances are ~3 sigma.
    w = _synthetic(family, A_TRUE, B, 300, 3.0, seed=0)
    fit = pe.fit_prior(w, family, 2, 3.0, pe.FitSettings(steps=200, learning_rate=0.05))
    A = np.asarray(fit["A"])
    scale = np.sqrt(np.outer(np.diag(A_TRUE), np.diag(A_TRUE)))
    assert np.max(np.abs(A - A_TRUE) / scale) < 0.25, (A, A_TRUE)
    assert np.allclose(np.diag(A), np.diag(A_TRUE), rtol=0.25)
    r = np.array([5.0, 30.0, 65.0])
    want, got = _noise_at(family, B, r), _noise_at(family, fit["B"], r)
    assert np.allclose(got[:, 0, 0], want[:, 0, 0], rtol=0.3)  # radial
    assert np.allclose(got[:, 1, 1], want[:, 1, 1], rtol=0.3)  # lateral / bearing
    # The optimum is at least as likely as the truth (it is the maximum-likelihood estimate).
    assert fit["loss"] <= pe.mean_nll(A_TRUE, B, family, w, 3.0) + 1e-6


def _synthetic_scene(seed: int) -> RawScene:
    """A 110-step scene: AV, 3 vehicles, 2 pedestrians, 2 cyclists on polynomial paths + noise."""
    rng = np.random.default_rng(seed)
    types = [0, 0, 0, 0, 1, 1, 3, 2]  # AV (vehicle), vehicles, pedestrians, cyclist, motorcyclist
    speed = {0: 8.0, 1: 1.3, 3: 4.0, 2: 6.0}
    t = np.arange(110) * 0.1
    pos, head = [], []
    for k, ty in enumerate(types):
        h0 = rng.uniform(-np.pi, np.pi)
        v = speed[ty] * rng.uniform(0.5, 1.5)
        acc = rng.normal(0, 0.3, 2)
        p = (
            rng.uniform(-30, 30, 2)[None]
            + v * t[:, None] * [np.cos(h0), np.sin(h0)]
            + 0.5 * acc[None] * t[:, None] ** 2
            + rng.normal(0, 0.05, (110, 2))
        )
        pos.append(p)
        head.append(np.full(110, h0))
    valid = np.ones((len(types), 110), bool)
    valid[3, :20] = False  # a fragment: shorter windows only
    pos = np.where(valid[..., None], np.stack(pos), 0.0)
    tracks = RawTracks(
        ids=["AV"] + [str(i) for i in range(1, len(types))],
        object_type=np.array(types, np.int32),
        category=np.ones(len(types), np.int32),
        position=pos,
        heading=np.stack(head) * valid,
        velocity=np.zeros_like(pos),
        valid=valid,
        size=np.full((len(types), 3), np.nan),
        z=np.zeros((len(types), 110)),
    )
    return RawScene(
        scenario_id=f"synthetic{seed}",
        dataset="synthetic",
        timestamps=t,
        current_index=49,
        tracks=tracks,
        av_index=0,
        focal_index=1,
        map=RawMap(lanes=[], crosswalks=[]),
    )


def test_scene_windows_cut_and_families():
    w = pe.scene_windows(_synthetic_scene(0), 6.0, stride_steps=10)
    assert set(w) == set(pe.FAMILIES)
    # 110 steps, 61-step windows every 10 steps: starts 0..40 -> 5; the fragment (steps 20..109): 3.
    assert w["ego"].num_windows == 5 and w["pedestrian"].num_windows == 10
    assert w["vehicle"].num_windows == 5 + 5 + 3 and w["cyclist"].num_windows == 10
    assert w["vehicle"].rel.shape == (13, 60, 2)
    sc = _synthetic_scene(0)
    first = w["vehicle"]
    np.testing.assert_allclose(first.rel[0], sc.tracks.position[1, 1:61] - sc.tracks.position[1, 0])
    np.testing.assert_allclose(
        first.ego_delta[0], sc.tracks.position[1, :61] - sc.tracks.position[0, :61]
    )
    np.testing.assert_allclose(first.times[0], np.arange(1, 61) * 0.1)


def test_output_round_trips_through_loader(tmp_path):
    """Files written by the estimator load unchanged with data_prep.priors.load_priors.

    To keep the test fast (each family kind / window length compiles one step) the polar and the
    ego documents are fitted once on 5 s windows (degrees 1..6, 2 steps) and written for every
    non-ego family and for both the 5 s and 6 s names; the numbers that arrive through the loader
    are checked against the documents."""
    per = {}
    for sc in (_synthetic_scene(0), _synthetic_scene(1)):
        for fam, w in pe.scene_windows(sc, 5.0).items():
            per.setdefault(fam, []).append(w)
    settings = pe.FitSettings(steps=2)
    docs = {}
    for fam in ("vehicle", "ego"):
        w = pe.Windows.concatenate(per[fam])
        docs[fam] = pe.estimate_family(w, fam, 5.0, range(1, 7), settings, "synthetic")
        assert docs[fam]["num_windows"] == w.num_windows
    for fam in pe.FAMILIES:
        for h in (5, 6):
            pe.write_prior_file(
                docs["ego" if fam == "ego" else "vehicle"], tmp_path / "synthetic", fam, h
            )
    priors = load_priors(tmp_path, "synthetic")
    for fam in pe.FAMILIES:
        doc = docs["ego" if fam == "ego" else "vehicle"]
        assert doc["degree"] == [1, 2, 3, 4, 5, 6]
        fp = priors[fam]
        # The loader's monomial prior holds our degree-6 A (interleaved), its noise our B.
        a6 = np.asarray(doc["A_list"][5])
        np.testing.assert_allclose(fp.fut_cov[2::2, 2::2], a6[:6, :6])
        np.testing.assert_allclose(fp.fut_cov[3::2, 3::2], a6[6:, 6:])
        if fam == "ego":
            assert fp.fut_noise.ego_cov[0, 1] == doc["B_list"][5]["B_by_diag"][0]
            assert fp.hist_noise.ego_cov[0, 0] == doc["B_list"][4]["B_diag"][0]
        else:
            assert fp.hist_noise.const_var == doc["B_list"][4]["B_const"][0]
            np.testing.assert_allclose(
                fp.hist_noise.range_coeffs, np.ravel(doc["B_list"][4]["B_d"])
            )
        assert doc["aic_scores"][0] == pytest.approx(doc["losses"][0] + pe.num_params(1, fam))
        assert doc["bic_scores"][4] == pytest.approx(
            doc["losses"][4] + pe.num_params(5, fam) * np.log(50) / 2
        )


def test_published_bookkeeping_conventions():
    """Our aic/bic conventions are the published files' (aic = loss + p, bic = loss + p ln(n)/2)."""
    for fam, k in (("vehicle", 6), ("ego", 6), ("pedestrian", 5)):
        doc = json.loads(
            shared_path("data", "priors", "argoverse2", fam, f"{fam}_{k}s.json").read_text()
        )
        for i, d in enumerate(doc["degree"]):
            p = pe.num_params(d, fam)
            assert doc["aic_scores"][i] == pytest.approx(doc["losses"][i] + p, abs=1e-6)
            assert doc["bic_scores"][i] == pytest.approx(
                doc["losses"][i] + p * np.log(10 * k) / 2, abs=1e-6
            )


def test_published_priors_plausible_on_real_scenario():
    """The real A2 scenario (48 vehicle and 5 AV windows of 6 s from 12 + 1 tracks) is far too small
    to re-estimate a 14 x 14 A plus noise, but the published deg-6 priors must be plausible under the
    same likelihood: noise 10x larger or smaller is clearly worse, and the most likely scale c of
    c * A on this scene lies between 1 and 10 (this scene's traffic is faster than the average A2
    window: c = 10 is slightly more likely here, c = 0.1 and c = 100 are much worse)."""
    from data_prep.readers.argoverse2 import read_scenario_folder

    folder = shared_path(
        "data", "real", "argoverse2", "motion_forecasting", "0a1e6f0a-1817-4a98-b02e-db8c9327d151"
    )
    scene = read_scenario_folder(folder)
    for fam in ("vehicle", "ego"):
        w = pe.scene_windows(scene, 6.0)[fam]
        doc = json.loads(
            shared_path("data", "priors", "argoverse2", fam, f"{fam}_6s.json").read_text()
        )
        A, B = np.asarray(doc["A_list"][5]), doc["B_list"][5]
        base = pe.mean_nll(A, B, fam, w, 6.0)
        for f in (10.0, 0.1):
            alt_B = {k: (np.asarray(v) * f).tolist() for k, v in B.items()}
            assert pe.mean_nll(A, alt_B, fam, w, 6.0) > base + 5.0, (fam, f)
        nll_c = {c: pe.mean_nll(A * c, B, fam, w, 6.0) for c in (0.1, 10.0, 100.0)}
        assert nll_c[0.1] > base + 20.0 and nll_c[100.0] > nll_c[10.0], (fam, base, nll_c)


def test_cli_skips_and_records_bad_scenes(tmp_path, capsys):
    """``python -m data_prep priors`` skips unreadable scenario folders as ``av2`` does (a stderr
    line each naming the folder and the problem, a count and the list in every JSON written) and
    refuses (exit 2, one line) only when no scene is left."""
    from data_prep.__main__ import main
    from experiments.tools.bench_prep import copy_scenario_as

    src = shared_path(
        "data", "real", "argoverse2", "motion_forecasting", "0a1e6f0a-1817-4a98-b02e-db8c9327d151"
    )
    raw = tmp_path / "raw"
    copy_scenario_as(src, raw, "bad-cut", raw_bytes_fn=lambda b: b[: len(b) // 2])
    copy_scenario_as(src, raw, "bad-column", table_fn=lambda t: t.drop_columns(["heading"]))
    base = ["priors", "--raw", str(raw), "--horizons", "5", "--degrees", "1", "2"]
    base += ["--steps", "1", "--no-progress"]
    # Only bad scenes: refused, one line, nothing written.
    assert main(base + ["--out", str(tmp_path / "none")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("priors: skipped") and err.strip().splitlines()[-1].startswith("error:")
    assert "none of the 2 scenario folder(s) could be read" in err
    assert not (tmp_path / "none").exists()

    copy_scenario_as(src, raw, "good")
    out = tmp_path / "out"
    assert main(base + ["--out", str(out)]) == 0
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 2 and all(line.startswith("priors: skipped") for line in err), err
    assert str(raw / "bad-column") in err[0] and "heading" in err[0]
    assert str(raw / "bad-cut") in err[1] and "parquet" in err[1]
    doc = json.loads((out / "vehicle" / "vehicle_5s.json").read_text())
    assert doc["num_scenes"] == 1 and doc["num_skipped_scenes"] == 2
    assert [s["folder"] for s in doc["skipped_scenes"]] == ["bad-column", "bad-cut"]
    assert "RawDataError" in doc["skipped_scenes"][0]["reason"]
    # --strict stops at the first bad scene, naming it.
    assert main(base + ["--out", str(tmp_path / "strict"), "--strict"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "bad-column" in err and "--strict" in err
