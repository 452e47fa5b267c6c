"""Tests of the observation-noise models (data_prep.noise, reference-notes §2.4)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import shared_path

from data_prep import noise
from data_prep.priors import load_priors


def _rot(a):
    return np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])


def test_heading_aligned_cov():
    h = 0.7
    expect = _rot(h) @ np.diag([0.25, 0.01]) @ _rot(h).T
    np.testing.assert_allclose(noise.heading_aligned_cov(h, 0.25, 0.01), expect, atol=1e-15)
    np.testing.assert_allclose(
        noise.heading_aligned_cov(np.zeros(3), 4.0, 1.0)[1], np.diag([4.0, 1.0])
    )


def test_polar_cov_hand_case():
    """Object 10 m straight ahead of an AV heading north: range noise along y, bearing along x."""
    beta, theta, const = np.array([0.01, 0.002, 0.0003]), 1e-4, 0.05
    got = noise.polar_cov(
        np.array([3.0, 14.0]), np.array([3.0, 4.0]), np.pi / 2, beta, theta, const
    )
    var_r = 0.01 + 0.02 + 0.03
    expect = np.diag([theta * 100 + const, var_r + const])
    np.testing.assert_allclose(got, expect, atol=1e-14)


def test_polar_cov_matches_world_bearing_form():
    """R(psi) Sigma_ego R(psi)^T = R(bearing) diag(s_r, s_a r^2) R(bearing)^T + const I."""
    rng = np.random.default_rng(0)
    obj, ego = rng.normal(0, 40, (5, 2)), rng.normal(0, 40, (5, 2))
    psi = rng.uniform(-np.pi, np.pi, 5)
    beta, theta, const = np.array([0.003, 1e-6, 3e-6]), 3.6e-7, 0.0019
    got = noise.polar_cov(obj, ego, psi, beta, theta, const)
    for i in range(5):
        d = obj[i] - ego[i]
        r = np.linalg.norm(d)
        b = np.arctan2(d[1], d[0])
        diag = np.diag([beta @ [1, r, r * r], theta * r * r])
        expect = _rot(b) @ diag @ _rot(b).T + const * np.eye(2)
        np.testing.assert_allclose(got[i], expect, rtol=1e-12, atol=1e-15)


def test_position_noise_per_family():
    priors = load_priors(shared_path("data", "priors"), "argoverse2")
    fams = np.array(["vehicle", "ego", "pedestrian"])
    params = noise.family_noise_arrays(priors, fams, "fut")
    assert params["is_ego"].tolist() == [False, True, False]
    pos = np.array([[[10.0, 0.0]], [[0.0, 0.0]], [[0.0, -5.0]]])
    cov = noise.position_noise(pos, pos[1], np.zeros(1), params)
    np.testing.assert_array_equal(cov[1, 0], priors["ego"].fut_noise.ego_cov)
    ped = priors["pedestrian"].fut_noise
    expect = noise.polar_cov(
        pos[2, 0], pos[1, 0], 0.0, ped.range_coeffs, ped.bearing_var, ped.const_var
    )
    np.testing.assert_array_equal(cov[2, 0], expect)
    with pytest.raises(ValueError, match="unknown prior family 'truck'"):
        noise.family_noise_arrays(priors, np.array(["truck"]), "hist")
