"""Bernstein core: reference-notes §1.1 identities, round trips, and an independent implementation (scipy)."""

from __future__ import annotations

from math import comb

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.interpolate import BPoly

from epd_jax import polynomials as P

PREFIXES = [(), (1,), (3, 5, 7)]


def test_identities_of_reference_1_1():
    np.testing.assert_allclose(P.basis(6, [0.5])[0] * 64, [1, 6, 15, 20, 15, 6, 1], atol=1e-12)
    np.testing.assert_allclose(
        P.basis(6, [1 / 60])[0], [0.90408, 0.09194, 0.00390, 0.00009, 0, 0, 0], atol=5e-6
    )
    d = P.basis(6, [0.0, 1.0], deriv=1, horizon=6.0)
    np.testing.assert_allclose(d[0], [-1, 1, 0, 0, 0, 0, 0], atol=1e-12)
    np.testing.assert_allclose(d[1], [0, 0, 0, 0, 0, -1, 1], atol=1e-12)
    v = P.basis(5, [1.0], deriv=1, horizon=4.9)[0]
    np.testing.assert_allclose(v[-1], 1.0204, atol=1e-4)
    np.testing.assert_allclose(v[-2], -1.0204, atol=1e-4)


def test_partition_of_unity_and_endpoints():
    tau = np.linspace(0, 1, 37)
    for n in range(1, 9):
        b = P.basis(n, tau)
        np.testing.assert_allclose(b.sum(1), 1.0, atol=1e-12)
        assert np.all(b >= -1e-15)
        np.testing.assert_allclose(b[0], np.eye(n + 1)[0], atol=1e-15)
        np.testing.assert_allclose(b[-1], np.eye(n + 1)[-1], atol=1e-15)
        # derivatives sum to zero (constant curves have zero velocity)
        np.testing.assert_allclose(P.basis(n, tau, deriv=1).sum(1), 0.0, atol=1e-10)


def test_closed_form_basis():
    tau = np.random.default_rng(0).uniform(0, 1, 50)
    for n in (3, 5, 6):
        ref = np.stack([comb(n, k) * tau**k * (1 - tau) ** (n - k) for k in range(n + 1)], 1)
        np.testing.assert_allclose(P.basis(n, tau), ref, atol=1e-12)


@pytest.mark.parametrize("deriv", [0, 1, 2, 3])
@pytest.mark.parametrize("horizon", [1.0, 4.9, 6.0])
def test_agrees_with_scipy_bpoly(deriv, horizon):
    rng = np.random.default_rng(deriv)
    n = 6
    c = rng.normal(size=(n + 1, 2)) * 10
    t_phys = np.linspace(0, horizon, 23)
    ref = BPoly(c[:, None, :], [0.0, horizon])(t_phys, nu=deriv)  # scipy: physical breakpoints
    ours = P.evaluate(c, P.basis(n, t_phys / horizon, deriv=deriv, horizon=horizon))
    np.testing.assert_allclose(ours, ref, rtol=1e-9, atol=1e-9)


def test_tau_out_of_range_is_an_error():
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        P.basis(5, [1.2])


@pytest.mark.parametrize("prefix", PREFIXES)
def test_monomial_bernstein_round_trip(prefix):
    rng = np.random.default_rng(1)
    c = rng.normal(size=prefix + (7, 2))
    a = P.bernstein_to_monomial(c, horizon=6.0)
    np.testing.assert_allclose(P.monomial_to_bernstein(a, horizon=6.0), c, atol=1e-10)
    # a are coefficients in seconds: check against numpy.polynomial at t = 2.5 s
    t = 2.5
    flat_a = a.reshape(-1, 7, 2)
    flat_c = c.reshape(-1, 7, 2)
    for ai, ci in zip(flat_a, flat_c):
        val_mono = np.stack([np.polynomial.polynomial.polyval(t, ai[:, d]) for d in range(2)])
        val_b = P.evaluate(ci, P.basis(6, [t / 6.0]))[0]
        np.testing.assert_allclose(val_mono, val_b, atol=1e-9)


def test_cov_transform_matches_sampling_identity():
    rng = np.random.default_rng(2)
    n, h = 5, 4.9
    l = rng.normal(size=(12, 12))
    cov_mono = l @ l.T
    cov_b = P.monomial_to_bernstein_cov(cov_mono, n, horizon=h)
    # linear map applied to the interleaved coefficient vector
    t = np.linalg.inv(P.bernstein_matrix(n)) @ np.diag(h ** np.arange(n + 1))
    t2 = np.kron(t, np.eye(2))
    np.testing.assert_allclose(cov_b, t2 @ cov_mono @ t2.T, atol=1e-9)
    # consistency with monomial_to_bernstein on a vector
    a = rng.normal(size=(n + 1, 2))
    np.testing.assert_allclose(
        P.flatten_interleaved(P.monomial_to_bernstein(a, h)),
        t2 @ P.flatten_interleaved(a),
        atol=1e-9,
    )


def test_kron_i2_acts_on_interleaved():
    b = P.future_basis()
    c = np.random.default_rng(3).normal(size=(7, 2))
    flat = P.kron_i2(b) @ P.flatten_interleaved(c)
    np.testing.assert_allclose(P.unflatten_interleaved(flat), P.evaluate(c, b), atol=1e-12)
    assert P.kron_i2(b).shape == (120, 14)


@pytest.mark.parametrize("prefix", PREFIXES)
def test_deltas_round_trip_numpy_and_jax(prefix):
    rng = np.random.default_rng(4)
    c = rng.normal(size=prefix + (7, 2))
    c0 = c[..., 0, :]
    d = P.ctrl_to_deltas(c)
    assert d.shape == prefix + (6, 2)
    np.testing.assert_allclose(P.deltas_to_ctrl(d, c0), c, atol=1e-12)
    dj = jnp.asarray(d, jnp.float32)
    out = jax.jit(P.deltas_to_ctrl)(dj)
    assert isinstance(out, jax.Array) and out.dtype == jnp.float32
    np.testing.assert_allclose(out, c - c0[..., None, :], atol=1e-5)


def test_future_grid_and_kinematics():
    taus = P.future_taus()
    assert taus.shape == (60,) and taus[0] == pytest.approx(1 / 60) and taus[-1] == 1.0
    # a 10 m/s straight line as degree-6 control points: c_k = k * 10 m (n / horizon = 1)
    c = np.stack([np.arange(7) * 10.0, np.zeros(7)], -1)
    np.testing.assert_allclose(P.trajectory(c, taus, 6.0)[:, 0], taus * 60.0, atol=1e-9)
    np.testing.assert_allclose(P.velocity(c, taus, 6.0), np.tile([10.0, 0.0], (60, 1)), atol=1e-9)
    np.testing.assert_allclose(P.heading(c, taus, 6.0), 0.0, atol=1e-12)
    cj = jnp.asarray(c[None], jnp.float32)
    np.testing.assert_allclose(
        jax.jit(lambda x: P.velocity(x, taus, 6.0))(cj)[0], P.velocity(c, taus, 6.0), atol=1e-4
    )
