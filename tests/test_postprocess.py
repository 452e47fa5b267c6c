"""Post-processing (reference-notes §9.2): derivative headings, heading hold, stationary correction, frames."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from epd_jax import geometry
from epd_jax import polynomials as P
from epd_jax.postprocess import PostprocessConfig, _hold_heading, postprocess


def hold_reference(heading0, heading, slow):
    """The specification's loop: step k keeps step k-1's heading when slow."""
    out = np.array(heading, dtype=np.float64)
    prev = np.array(heading0, dtype=np.float64)
    for k in range(heading.shape[-1]):
        out[..., k] = np.where(slow[..., k], prev, heading[..., k])
        prev = out[..., k]
    return out


def test_heading_hold_matches_loop():
    rng = np.random.default_rng(0)
    h0 = rng.uniform(-3, 3, (4, 5))
    h = rng.uniform(-3, 3, (4, 5, 60))
    slow = rng.uniform(size=(4, 5, 60)) < 0.4
    got = jax.jit(_hold_heading)(jnp.asarray(h0), jnp.asarray(h), jnp.asarray(slow))
    np.testing.assert_allclose(got, hold_reference(h0, h, slow), atol=1e-6)


def _line_ctrl(speed, angle=0.0):
    """Degree-6 control points of a constant-velocity line from the origin (n / horizon = 1)."""
    k = np.arange(7.0)
    return np.stack([k * speed * np.cos(angle), k * speed * np.sin(angle)], -1)


def _run(ctrl, origin, theta, g_origin, g_theta, cfg=PostprocessConfig()):
    ctrl = jnp.asarray(ctrl, jnp.float32)
    traj = P.evaluate(ctrl, P.future_basis())
    return postprocess(
        traj,
        ctrl,
        jnp.asarray(origin, jnp.float32),
        jnp.asarray(theta, jnp.float32),
        jnp.asarray(g_origin, jnp.float32),
        jnp.asarray(g_theta, jnp.float32),
        cfg,
    )


def test_moving_agent_heading_and_frames():
    # agent 0 drives 8 m/s along its own heading; agent 1 drives 5 m/s at 90 deg in its frame
    ctrl = np.stack([_line_ctrl(8.0), _line_ctrl(5.0, np.pi / 2)])[None]  # (1, 2, 7, 2)
    origin, theta = np.array([[0.0, 0.0], [10.0, -4.0]]), np.array([0.0, 0.3])
    g_origin, g_theta = np.array([500.0, 200.0]), 1.0
    out = _run(ctrl, origin, theta, g_origin, g_theta)
    np.testing.assert_allclose(out.global_heading[0, 0], 1.0, atol=1e-5)
    np.testing.assert_allclose(
        out.global_heading[0, 1], geometry.wrap_angle(np.pi / 2 + 1.3), atol=1e-5
    )
    np.testing.assert_allclose(out.speed[0, 1], 5.0, atol=1e-4)
    # global position of agent 1 at 6 s: its frame -> scene -> global, computed independently
    p_agent = np.array([0.0, 30.0])
    p_scene = geometry.rotation_matrix(0.3) @ p_agent + origin[1]
    p_global = geometry.rotation_matrix(1.0) @ p_scene + g_origin
    np.testing.assert_allclose(out.global_xy[0, 1, -1], p_global, atol=1e-3)
    assert not bool(out.stationary.any())


def test_stationary_agent_is_frozen():
    ctrl = np.zeros((1, 1, 7, 2))
    ctrl[0, 0, 1:, 0] = [0.1, 0.3, 0.9, 0.2, -0.3, 0.8]  # wiggles, ends 0.8 m away
    out = _run(ctrl, [[3.0, 4.0]], [0.5], [0.0, 0.0], 0.25)
    assert bool(out.stationary[0, 0])
    np.testing.assert_allclose(out.agent_xy, 0.0)
    np.testing.assert_allclose(out.scene_xy[0, 0], np.tile([3.0, 4.0], (60, 1)), atol=1e-5)
    np.testing.assert_allclose(out.global_heading, 0.75, atol=1e-6)
    off = _run(
        ctrl,
        [[3.0, 4.0]],
        [0.5],
        [0.0, 0.0],
        0.25,
        PostprocessConfig(stationary=False, heading_hold=False),
    )
    assert not bool(off.stationary.any())
    assert float(jnp.abs(off.agent_xy).max()) > 0.1


def test_slow_start_keeps_measured_heading():
    # accelerates from rest: first steps are slower than 1 m/s and keep the measured heading
    ctrl = np.zeros((1, 1, 7, 2))
    ctrl[0, 0, :, 1] = np.array([0, 0, 0, 2, 6, 12, 20.0])  # moves along +y of the agent frame
    out = _run(ctrl, [[0.0, 0.0]], [0.2], [0.0, 0.0], 0.0)
    speed = np.asarray(out.speed[0, 0])
    first_fast = int(np.argmax(speed >= 1.0))
    assert first_fast > 0
    np.testing.assert_allclose(out.global_heading[0, 0, :first_fast], 0.2, atol=1e-6)
    np.testing.assert_allclose(out.global_heading[0, 0, -1], np.pi / 2 + 0.2, atol=1e-4)


def test_finite_difference_headings():
    traj = np.zeros((1, 1, 60, 2))
    traj[0, 0, :, 0] = -np.arange(1, 61) * 0.5  # 5 m/s backwards
    out = postprocess(
        jnp.asarray(traj, jnp.float32),
        None,
        jnp.zeros((1, 2)),
        jnp.zeros(1),
        jnp.zeros(2),
        jnp.asarray(0.0),
        PostprocessConfig(heading_source="finite_difference"),
    )
    np.testing.assert_allclose(np.cos(out.global_heading), -1.0, atol=1e-5)
    np.testing.assert_allclose(out.speed, 5.0, atol=1e-4)
