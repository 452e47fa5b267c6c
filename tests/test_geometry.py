"""Geometry: hand cases, inverse round trips, any leading shape, numpy and jnp."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from epd_jax import geometry as G

PREFIXES = [(), (1,), (3, 5, 7)]


def test_wrap_angle_range_and_values():
    a = np.array([0.0, np.pi, -np.pi, 3 * np.pi / 2, -3 * np.pi / 2, 7.0, -7.0])
    w = G.wrap_angle(a)
    assert np.all(w >= -np.pi) and np.all(w < np.pi)
    np.testing.assert_allclose(
        w, [0, -np.pi, -np.pi, -np.pi / 2, np.pi / 2, 7 - 2 * np.pi, -7 + 2 * np.pi], atol=1e-12
    )
    np.testing.assert_allclose(np.cos(w), np.cos(a), atol=1e-12)


def test_rotation_matrix_hand_case():
    r = G.rotation_matrix(np.pi / 2)
    np.testing.assert_allclose(r, [[0, -1], [1, 0]], atol=1e-15)
    np.testing.assert_allclose(G.rotate(np.array([1.0, 0.0]), np.pi / 2), [0, 1], atol=1e-15)


def test_to_frame_hand_case():
    # frame at (10, 5) facing +y: a point 2 m ahead of it is (10, 7) globally
    p = G.to_frame(np.array([10.0, 7.0]), np.array([10.0, 5.0]), np.pi / 2)
    np.testing.assert_allclose(p, [2.0, 0.0], atol=1e-12)
    # matches the row-vector form of reference-notes §0: (p - o) @ R(theta)
    rng = np.random.default_rng(0)
    pts, o, th = rng.normal(size=(9, 2)) * 50, rng.normal(size=2), 0.7
    np.testing.assert_allclose(
        G.to_frame(pts, o, th), (pts - o) @ G.rotation_matrix(th), atol=1e-12
    )


@pytest.mark.parametrize("prefix", PREFIXES)
def test_frame_round_trip_any_prefix(prefix):
    rng = np.random.default_rng(1)
    pts = rng.normal(size=prefix + (2,)) * 100
    o = rng.normal(size=prefix + (2,)) * 100
    th = rng.uniform(-4, 4, size=prefix)
    np.testing.assert_allclose(G.from_frame(G.to_frame(pts, o, th), o, th), pts, atol=1e-9)
    out = jax.jit(G.to_frame)(
        jnp.asarray(pts, jnp.float32), jnp.asarray(o, jnp.float32), jnp.asarray(th, jnp.float32)
    )
    assert out.shape == prefix + (2,)
    np.testing.assert_allclose(out, G.to_frame(pts, o, th), atol=1e-3)


def test_relative_pose_features_hand_cases():
    # destination at origin facing +x; source 3 m to its left, heading +y
    f = G.relative_pose_features(np.zeros(2), 0.0, np.array([0.0, 3.0]), np.pi / 2)
    np.testing.assert_allclose(f, [3.0, 0.0, 1.0, 0.0, 1.0], atol=1e-12)
    # destination facing +y; source straight ahead of it, heading opposite
    f = G.relative_pose_features(np.array([1.0, 1.0]), np.pi / 2, np.array([1.0, 6.0]), -np.pi / 2)
    np.testing.assert_allclose(f, [5.0, 1.0, 0.0, -1.0, 0.0], atol=1e-12)


def test_relative_pose_features_are_se2_invariant_and_dense():
    rng = np.random.default_rng(2)
    pos, head = rng.normal(size=(6, 2)) * 40, rng.uniform(-3, 3, 6)
    dense = G.relative_pose_features(pos[:, None], head[:, None], pos[None], head[None])
    assert dense.shape == (6, 6, 5)
    th, o = 1.3, np.array([100.0, -20.0])
    pos2, head2 = G.from_frame(pos, o, th), head + th
    dense2 = G.relative_pose_features(pos2[:, None], head2[:, None], pos2[None], head2[None])
    off = ~np.eye(6, dtype=bool)  # the angle to a coincident point (self) is undefined
    np.testing.assert_allclose(dense[off], dense2[off], atol=1e-9)
    # independent check of one entry with complex numbers
    i, j = 1, 4
    d = complex(*(pos[j] - pos[i])) * np.exp(-1j * head[i])
    np.testing.assert_allclose(
        dense[i, j, :3], [abs(d), d.real / abs(d), d.imag / abs(d)], atol=1e-9
    )


def test_element_reference_pose_cubic_closed_form():
    rng = np.random.default_rng(3)
    c = rng.normal(size=(4, 4, 2)) * 20
    pos, head = G.element_reference_pose(c)
    np.testing.assert_allclose(pos, (c[:, 0] + 3 * c[:, 1] + 3 * c[:, 2] + c[:, 3]) / 8, atol=1e-9)
    d = c[:, 2] + c[:, 3] - c[:, 0] - c[:, 1]
    np.testing.assert_allclose(head, np.arctan2(d[:, 1], d[:, 0]), atol=1e-9)
