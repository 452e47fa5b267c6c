"""Tests of the Bayesian future regression (data_prep.future_fit, reference-notes §2.6)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import shared_path

from data_prep import future_fit
from data_prep.priors import families_of, load_priors
from epd_jax import polynomials

CUR = 49


@pytest.fixture(scope="module")
def priors():
    return load_priors(shared_path("data", "priors"), "argoverse2")


@pytest.fixture(scope="module")
def parity():
    """The original preprocessing of the real A2 scenario, all 110 steps transformed back to global."""
    d = dict(np.load(shared_path("data", "parity", "prep_a2_0a1e6f0a.npz")))
    rot, origin, theta = d["global_R"], d["global_origin"], float(d["global_theta"])
    x = np.concatenate([d["x_f64"], d["y_f64"]], axis=1)
    d["valid"] = np.concatenate([d["timestep_x_mask"], d["timestep_y_mask"]], axis=1)
    d["g_pos"] = x[..., :2] @ rot.T + origin
    d["g_vel"] = x[..., 3:5] @ rot.T
    d["g_head"] = x[..., 2] + theta
    d["families"] = families_of(d["object_type"], int(d["av_index"]))
    return d


@pytest.fixture(scope="module")
def fitted(parity, priors):
    d = parity
    cps, has_fit = future_fit.fit_futures(
        d["g_pos"],
        d["g_vel"],
        d["g_head"],
        d["valid"],
        d["timestamps_seconds_f64"],
        CUR,
        d["families"],
        int(d["av_index"]),
        priors,
    )
    return (cps - d["global_origin"]) @ d["global_R"], has_fit, cps


def test_parity(parity, fitted):
    cps, has_fit, _ = fitted
    np.testing.assert_array_equal(has_fit, parity["valid"][:, CUR:].any(axis=1))
    assert has_fit.sum() == 25
    err = np.abs(cps - parity["cps_mean_fut_f64"]).max(axis=(1, 2))
    assert err[has_fit].max() < 1e-4, err


def test_no_future_rows_are_zero(fitted):
    _, has_fit, cps_global = fitted
    assert not cps_global[~has_fit].any()


def test_focal_future_reproduces_log(parity, fitted):
    cps, _, _ = fitted
    focal = int(parity["agent_index"])
    traj = polynomials.evaluate(cps[focal], polynomials.future_basis())  # 0.1 .. 6.0 s
    mask = parity["timestep_y_mask"][focal]
    assert mask.all()
    rms = np.sqrt((np.linalg.norm(traj - parity["y_f64"][focal, :, :2], axis=-1) ** 2).mean())
    assert rms < 0.2, rms


def _poly_scene(rng, priors, noise_pos=0.0, noise_vel=0.0):
    """AV and 3 agents on exact degree-6 trajectories over steps 49..109 drawn from their priors.

    Returns positions/velocities (optionally noisy), headings, valid, timestamps, families and the
    true monomial coefficients (A, 7, 2) in seconds since the current step.
    """
    a, t = 4, 110
    ts = np.arange(t) * 0.1
    s = ts - ts[CUR]
    fams = np.array(["ego", "vehicle", "vehicle", "pedestrian"])
    coef = np.zeros((a, 7, 2))
    for i, f in enumerate(fams):
        cov = np.asarray(priors[f].fut_cov)[2:, 2:]  # interleaved, without the intercept
        coef[i, 1:] = rng.multivariate_normal(np.zeros(12), cov).reshape(6, 2)
    # Far from the origin, but near the AV: the polar noise grows with the range (1.3 m at 700 m).
    coef[:, 0] = rng.uniform(-500, 500, size=2) + rng.uniform(-30, 30, size=(a, 2))
    pos = np.einsum("tk,akc->atc", polynomials.monomial_row(s, 6), coef)
    vel = np.einsum("tk,akc->atc", polynomials.monomial_row(s, 6, deriv=1), coef)
    head = np.arctan2(vel[..., 1], vel[..., 0])
    pos_obs = pos + noise_pos * rng.normal(size=pos.shape)
    vel_obs = vel + noise_vel * rng.normal(size=vel.shape)
    return pos_obs, vel_obs, head, np.ones((a, t), bool), ts, fams, coef


def test_polynomial_futures_recovered(priors):
    rng = np.random.default_rng(0)
    pos, vel, head, valid, ts, fams, coef = _poly_scene(rng, priors, noise_pos=0.02, noise_vel=0.1)
    cps, has_fit = future_fit.fit_futures(pos, vel, head, valid, ts, CUR, fams, 0, priors)
    assert has_fit.all()
    # True control points of the (degree 4 <= 6) curves on the 6 s horizon.
    true = polynomials.monomial_to_bernstein(coef, horizon=6.0)
    taus = np.linspace(0, 1, 61)
    err = np.linalg.norm(polynomials.evaluate(cps - true, polynomials.basis(6, taus)), axis=-1)
    # Prior shrinkage leaves a few cm at the ends of the horizon; noise alone is 2 cm per sample.
    assert err.max() < 0.1, err.max()
    assert np.sqrt((err**2).mean()) < 0.025, np.sqrt((err**2).mean())


def test_single_sample_closed_form(priors):
    """A vehicle seen only at the current step: only a0 and a1 are observed, so the posterior is
    a0 = 0 and a1 = S11 (S11 + 16 I)^-1 v, the rest by Gaussian conditioning on a1."""
    rng = np.random.default_rng(1)
    pos, vel, head, valid, ts, fams, _ = _poly_scene(rng, priors)
    valid[1] = False
    valid[1, CUR] = True
    cps, has_fit = future_fit.fit_futures(pos, vel, head, valid, ts, CUR, fams, 0, priors)
    assert has_fit.all()
    a = np.asarray(priors["vehicle"].fut_cov)[2:, 2:]  # interleaved [a1x, a1y, ..., a6x, a6y]
    s11, sr1 = a[:2, :2], a[2:, :2]
    v = vel[1, CUR]
    a1 = s11 @ np.linalg.solve(s11 + 16.0 * np.eye(2), v)
    rest = sr1 @ np.linalg.solve(s11, a1)
    coeffs = np.concatenate([np.zeros(2), a1, rest]).reshape(7, 2)
    expect = polynomials.monomial_to_bernstein(coeffs, horizon=6.0) + pos[1, CUR]
    np.testing.assert_allclose(cps[1], expect, atol=1e-6)


def test_sample_selection_rules(priors, monkeypatch):
    """The AV's last-sample /16 and the velocity rows from sample 15 on both change the fit."""
    rng = np.random.default_rng(2)
    pos, vel, head, valid, ts, fams, _ = _poly_scene(rng, priors, noise_pos=0.05, noise_vel=0.3)
    base, _ = future_fit.fit_futures(pos, vel, head, valid, ts, CUR, fams, 0, priors)
    monkeypatch.setattr(future_fit, "AV_LAST_POS_DIVISOR", 1.0)
    no_div, _ = future_fit.fit_futures(pos, vel, head, valid, ts, CUR, fams, 0, priors)
    assert np.abs(no_div[0] - base[0]).max() > 1e-4  # AV changes ...
    np.testing.assert_array_equal(no_div[1:], base[1:])  # ... nobody else
    monkeypatch.setattr(future_fit, "AV_LAST_POS_DIVISOR", 16.0)
    monkeypatch.setattr(future_fit, "VEL_START", 0)
    all_vel, _ = future_fit.fit_futures(pos, vel, head, valid, ts, CUR, fams, 0, priors)
    # Non-ego velocity rows are weak (4 m/s noise), yet still visible.
    assert (np.abs(all_vel - base).max(axis=(1, 2)) > 1e-5).all()


def test_partial_future_and_shifted_start(priors):
    """An agent first seen at step 60: p0 is that sample; tau = 0 stays at the current step."""
    rng = np.random.default_rng(3)
    pos, vel, head, valid, ts, fams, coef = _poly_scene(rng, priors)
    valid[2, :60] = False
    cps, has_fit = future_fit.fit_futures(pos, vel, head, valid, ts, CUR, fams, 0, priors)
    assert has_fit[2]
    true = polynomials.monomial_to_bernstein(coef[2], horizon=6.0)
    taus = (ts[60:] - ts[CUR]) / 6.0
    err = np.linalg.norm(polynomials.evaluate(cps[2] - true, polynomials.basis(6, taus)), axis=-1)
    assert err.max() < 0.1, err.max()  # a time origin at the first sample would be metres off


def test_bad_inputs(priors):
    rng = np.random.default_rng(4)
    pos, vel, head, valid, ts, fams, _ = _poly_scene(rng, priors)
    bad = valid.copy()
    bad[0, 70] = False
    with pytest.raises(ValueError, match=r"AV \(row 0\) is not observed at future steps \[70\]"):
        future_fit.fit_futures(pos, vel, head, bad, ts, CUR, fams, 0, priors)
    with pytest.raises(ValueError, match="'ego' family"):
        future_fit.fit_futures(pos, vel, head, valid, ts, CUR, fams, 1, priors)
    with pytest.raises(ValueError, match="heading has shape"):
        future_fit.fit_futures(pos, vel, head[:, :-1], valid, ts, CUR, fams, 0, priors)


def test_nan_at_unobserved_steps_is_ignored(parity, priors, fitted):
    d = parity
    valid = d["valid"]
    pos = np.where(valid[..., None], d["g_pos"], np.nan)
    vel = np.where(valid[..., None], d["g_vel"], np.nan)
    cps, has_fit = future_fit.fit_futures(
        pos,
        vel,
        np.where(valid, d["g_head"], np.nan),
        valid,
        d["timestamps_seconds_f64"],
        CUR,
        d["families"],
        int(d["av_index"]),
        priors,
    )
    np.testing.assert_array_equal(has_fit, fitted[1])
    np.testing.assert_allclose(cps, fitted[2], atol=1e-9)
