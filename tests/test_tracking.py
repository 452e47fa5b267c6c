"""Tests of the polynomial Kalman history tracker (data_prep.tracking, reference-notes §2.5)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import shared_path

from data_prep import tracking
from data_prep.priors import families_of, load_priors
from epd_jax import polynomials

HIST = 50


@pytest.fixture(scope="module")
def priors():
    return load_priors(shared_path("data", "priors"), "argoverse2")


@pytest.fixture(scope="module")
def parity():
    """The original preprocessing of the real A2 scenario, inputs transformed back to global."""
    d = dict(np.load(shared_path("data", "parity", "prep_a2_0a1e6f0a.npz")))
    rot, origin, theta = d["global_R"], d["global_origin"], float(d["global_theta"])
    x = d["x_f64"]
    d["g_pos"] = x[..., :2] @ rot.T + origin
    d["g_vel"] = x[..., 3:5] @ rot.T
    d["g_head"] = x[..., 2] + theta
    d["families"] = families_of(d["object_type"], int(d["av_index"]))
    return d


@pytest.fixture(scope="module")
def tracked(parity, priors):
    d = parity
    cps = tracking.track_histories(
        d["g_pos"],
        d["g_vel"],
        d["g_head"],
        d["timestep_x_mask"],
        d["timestamps_seconds_f64"][:HIST],
        d["families"],
        int(d["av_index"]),
        priors,
    )
    return (cps - d["global_origin"]) @ d["global_R"]  # scene frame


def test_parity_float64_bases(parity, tracked):
    """All 38 agents agree with the original tracker run with float64 bases."""
    assert tracked.shape == (38, 6, 2)
    err = np.abs(tracked - parity["cps_mean_phib64_f64"]).max(axis=(1, 2))
    assert err.max() < 1e-6, err


def test_parity_original(parity, tracked):
    """And with the original's published float32-basis output to ~1 cm (reference-notes §2.5 note)."""
    err = np.linalg.norm(tracked - parity["cps_mean_f64"], axis=-1)
    assert err.max() < 0.02, err.max()


def test_focal_history_ends_at_current_position(parity, tracked):
    focal = int(parity["agent_index"])
    current = parity["x_f64"][focal, HIST - 1, :2]
    assert np.linalg.norm(tracked[focal, -1] - current) < 0.3


def _line_scene(speed=10.0):
    """A vehicle at constant speed along x, observed at all 50 steps; AV parked 20 m to the side."""
    ts = np.arange(HIST) * 0.1
    pos = np.zeros((2, HIST, 2))
    vel = np.zeros((2, HIST, 2))
    pos[0, :, 0] = speed * ts
    vel[0, :, 0] = speed
    pos[1, :, 1] = 20.0
    return pos, vel, np.zeros((2, HIST)), np.ones((2, HIST), bool), ts, np.array(["vehicle", "ego"])


def test_straight_line_sanity(priors):
    """reference-notes §2.5: a 10 m/s line gives cps ~ [-0.04, 9.74, 19.54, 29.48, 39.17, 49.00]
    relative to its start."""
    pos, vel, head, valid, ts, fams = _line_scene()
    cps = tracking.track_histories(pos, vel, head, valid, ts, fams, 1, priors)
    rel = cps[0] - pos[0, 0]
    np.testing.assert_allclose(rel[:, 0], [-0.04, 9.74, 19.54, 29.48, 39.17, 49.00], atol=0.006)
    np.testing.assert_allclose(rel[:, 1], 0.0, atol=2e-3)
    # The parked AV stays put.
    np.testing.assert_allclose(cps[1], np.broadcast_to(pos[1, 0], (6, 2)), atol=1e-3)


def test_se2_translation_equivariance(priors):
    """Shifting the whole scene shifts the cps (the priors are anisotropic, so no rotation test)."""
    pos, vel, head, valid, ts, fams = _line_scene()
    shift = np.array([1234.5, -678.9])
    a = tracking.track_histories(pos, vel, head, valid, ts, fams, 1, priors)
    b = tracking.track_histories(pos + shift, vel, head, valid, ts, fams, 1, priors)
    np.testing.assert_allclose(b - shift, a, atol=1e-8)


def test_polynomial_tracks_recovered(priors):
    """Exact cubic trajectories plus 1 cm / 5 cm/s noise: the fitted window follows them."""
    rng = np.random.default_rng(0)
    ts = np.arange(HIST) * 0.1
    n = 6
    coef = np.stack(
        [
            rng.normal(0, [50, 8, 0.5, 0.05], size=(n, 4)),
            rng.normal(0, [50, 8, 0.5, 0.05], size=(n, 4)),
        ],
        axis=-1,
    )  # (A, 4, 2)
    powers = ts[:, None] ** np.arange(4)
    dpowers = np.concatenate([np.zeros((HIST, 1)), powers[:, :3] * np.arange(1, 4)], axis=1)
    true_pos = np.einsum("tk,akc->atc", powers, coef)
    true_vel = np.einsum("tk,akc->atc", dpowers, coef)
    pos = true_pos + rng.normal(0, 0.01, true_pos.shape)
    vel = true_vel + rng.normal(0, 0.05, true_vel.shape)
    head = np.arctan2(true_vel[..., 1], true_vel[..., 0])
    fams = np.array(["vehicle"] * (n - 1) + ["ego"])
    cps = tracking.track_histories(
        pos, vel, head, np.ones((n, HIST), bool), ts, fams, n - 1, priors
    )
    curve = polynomials.evaluate(cps, polynomials.basis(5, ts / ts[-1]))
    speed = polynomials.evaluate(cps, polynomials.basis(5, [1.0], deriv=1, horizon=4.9))[:, 0]
    err = np.linalg.norm(curve - true_pos, axis=-1)
    assert err[:, -1].max() < 0.05, err[:, -1]  # current position
    assert np.sqrt((err[:, -10:] ** 2).mean()) < 0.1  # last second
    assert np.sqrt((err**2).mean()) < 0.5  # whole window (a filter, not a smoother)
    assert np.abs(speed - true_vel[:, -1]).max() < 0.5


def test_unobserved_at_current_step_is_extrapolated(priors):
    """An agent last seen at step 45 is still predicted to the current step (constant velocity).

    (Over gaps beyond ~1 s the 5e-6 ridge of F distorts the extrapolated end of the window, as in
    the original; the parity test covers such agents.)
    """
    pos, vel, head, valid, ts, fams = _line_scene(speed=5.0)
    valid[0, 46:] = False
    cps = tracking.track_histories(pos, vel, head, valid, ts, fams, 1, priors)
    np.testing.assert_allclose(cps[0, -1], pos[0, -1], atol=0.05)  # 5 m/s * 4.9 s = 24.5 m
    # Without the final prediction c5 would sit at the step-45 position, 2 m behind.


def test_birth_at_current_step(priors):
    """An agent first seen at the last step only gets its birth state: c5 at its position."""
    pos, vel, head, valid, ts, fams = _line_scene(speed=5.0)
    valid[0, :-1] = False
    cps = tracking.track_histories(pos, vel, head, valid, ts, fams, 1, priors)
    np.testing.assert_allclose(cps[0, -1], pos[0, -1], atol=0.1)
    # A backward line: the oldest cp lies behind, along the velocity.
    assert cps[0, 0, 0] < pos[0, -1, 0] - 15.0


def test_prediction_matrix():
    """F = ridge-regularised re-parametrisation onto the window shifted by Delta."""
    valid = np.zeros((1, 10), bool)
    valid[0, [0, 3]] = True  # predicted at step 3 (Delta 0.3 s) and at the last step (Delta 0.6 s)
    ts = np.arange(10) * 0.1
    pred, f6, row0, f12 = tracking._prediction_tables(valid, ts)
    assert pred[0].tolist() == [False, False, False, True] + [False] * 5 + [True]
    assert np.array_equal(f6[0, 1], np.eye(6)) and not row0[0, 1].any()
    u = np.linspace(0.0, 1.0, 6)
    for step, delta in ((3, 0.3), (9, 0.6)):
        # Independent formulation: min |B1 F - B2|^2 + 5e-6 |F|^2 as an augmented least squares.
        b1 = polynomials.basis(5, u * (4.9 - delta) / 4.9)
        b2 = polynomials.basis(5, (delta + u * (4.9 - delta)) / 4.9)
        f_ref = np.linalg.lstsq(
            np.vstack([b1, np.sqrt(5e-6) * np.eye(6)]),
            np.vstack([b2, np.zeros((6, 6))]),
            rcond=None,
        )[0]
        np.testing.assert_allclose(f6[0, step], f_ref, atol=1e-9)
        np.testing.assert_allclose(f12[0, step], np.kron(f_ref, np.eye(2)), atol=1e-9)
        np.testing.assert_allclose(
            row0[0, step], polynomials.basis(5, [delta / 4.9])[0], atol=1e-12
        )
        # A constant-velocity line moves forward by v * Delta (to the ridge's few mm).
        v = np.array([2.0, -1.0])
        line = np.linspace(0, 4.9, 6)[:, None] * v + np.array([100.0, 50.0])
        x0 = row0[0, step] @ line
        got = f6[0, step] @ (line - x0) + x0
        np.testing.assert_allclose(got, line + v * delta, atol=0.01)


def test_kalman_update_matches_information_form():
    rng = np.random.default_rng(2)
    a, n, m = 4, 6, 3
    l = rng.normal(size=(a, n, n))
    p = l @ np.swapaxes(l, 1, 2) + np.eye(n)
    x = rng.normal(size=(a, n))
    h = rng.normal(size=(m, n))
    lr = rng.normal(size=(a, m, m))
    r = lr @ np.swapaxes(lr, 1, 2) + 0.5 * np.eye(m)
    z = rng.normal(size=(a, m))
    mask = np.array([True, False, True, True])
    xn, pn = tracking.kalman_update(x, p, h, z, r, mask=mask)
    for i in range(a):
        if not mask[i]:
            assert np.array_equal(xn[i], x[i]) and np.array_equal(pn[i], p[i])
            continue
        info = np.linalg.inv(p[i]) + h.T @ np.linalg.inv(r[i]) @ h
        p_ref = np.linalg.inv(info)
        x_ref = p_ref @ (np.linalg.solve(p[i], x[i]) + h.T @ np.linalg.solve(r[i], z[i]))
        np.testing.assert_allclose(pn[i], p_ref, rtol=1e-8, atol=1e-10)
        np.testing.assert_allclose(xn[i], x_ref, rtol=1e-8, atol=1e-10)


def test_bad_inputs(priors):
    pos, vel, head, valid, ts, fams = _line_scene()
    bad = valid.copy()
    bad[0] = False
    with pytest.raises(ValueError, match="no valid step"):
        tracking.track_histories(pos, vel, head, bad, ts, fams, 1, priors)
    with pytest.raises(ValueError, match="'ego' prior family"):
        tracking.track_histories(pos, vel, head, valid, ts, fams, 0, priors)
    bad = valid.copy()
    bad[1, 7] = False
    with pytest.raises(ValueError, match=r"AV \(row 1\) is not observed at history steps \[7\]"):
        tracking.track_histories(pos, vel, head, bad, ts, fams, 1, priors)
    with pytest.raises(ValueError, match="position has shape"):
        tracking.track_histories(pos[:, :-1], vel, head, valid, ts, fams, 1, priors)


def test_nan_at_unobserved_steps_is_ignored(parity, priors, tracked):
    d = parity
    valid = d["timestep_x_mask"]
    pos = np.where(valid[..., None], d["g_pos"], np.nan)
    vel = np.where(valid[..., None], d["g_vel"], np.inf)
    head = np.where(valid, d["g_head"], np.nan)
    cps = tracking.track_histories(
        pos,
        vel,
        head,
        valid,
        d["timestamps_seconds_f64"][:HIST],
        d["families"],
        int(d["av_index"]),
        priors,
    )
    np.testing.assert_allclose((cps - d["global_origin"]) @ d["global_R"], tracked, atol=1e-9)
