"""Observation-noise models of positions and velocities (reference-notes §2.4-2.6), vectorised, float64.

* AV / ego: a constant 2x2 position covariance (``B_diag``, ``B_by_diag``).
* Other agents: a lidar-like polar model relative to the AV's pose at the same time step: range
  variance ``b0 + b1 r + b2 r^2`` along the line of sight, bearing variance ``B_theta`` times ``r^2``
  across it, plus an isotropic ``B_const``.
* Velocities: isotropic for non-ego agents; for the AV a (longitudinal, lateral) diagonal rotated by
  its observed heading.

Dimension letters: A agents, T time steps.

References: reference-notes §2.4 (position), §2.5 step 3 and §2.6 (velocity).
"""

from __future__ import annotations

import numpy as np

from data_prep.priors import FAMILIES, Priors


def heading_aligned_cov(heading, var_lon, var_lat) -> np.ndarray:
    """``R(h) diag(var_lon, var_lat) R(h)^T``.

    Args:
      heading: (...) radians.
      var_lon, var_lat: variances along / across the heading (broadcasting against ``heading``).

    Returns:
      (..., 2, 2).
    """
    h = np.asarray(heading, dtype=np.float64)
    c, s = np.cos(h), np.sin(h)
    vl, vt, _ = np.broadcast_arrays(
        np.asarray(var_lon, np.float64), np.asarray(var_lat, np.float64), h
    )
    xx = vl * c * c + vt * s * s
    yy = vl * s * s + vt * c * c
    xy = (vl - vt) * s * c
    return np.stack([np.stack([xx, xy], -1), np.stack([xy, yy], -1)], -2)


def polar_cov(obj_pos, ego_pos, ego_heading, range_coeffs, bearing_var, const_var) -> np.ndarray:
    """Polar position covariance of an object seen from the AV, in the global frame (reference-notes §2.4).

    With ``d = obj - ego``, ``r = |d|``, bearing ``alpha = atan2(d_y, d_x) - psi_ego``: the ego-frame
    covariance has ``lon,lon = s_r cos^2 a + s_a r^2 sin^2 a``,
    ``lat,lat = s_r sin^2 a + s_a r^2 cos^2 a``, ``lon,lat = (s_r - s_a r^2) sin a cos a``, plus ``const_var`` on the diagonal; it is then rotated
    by ``R(psi_ego)``.

    Args:
      obj_pos: (..., 2) object positions.
      ego_pos: (..., 2) AV positions at the same steps (broadcasting).
      ego_heading: (...) AV headings.
      range_coeffs: (..., 3) beta0, beta1, beta2.
      bearing_var: (...) B_theta.
      const_var: (...) B_const.

    Returns:
      (..., 2, 2) covariance in m^2.
    """
    d = np.asarray(obj_pos, np.float64) - np.asarray(ego_pos, np.float64)
    r2 = d[..., 0] ** 2 + d[..., 1] ** 2
    r = np.sqrt(r2)
    beta = np.asarray(range_coeffs, np.float64)
    var_r = beta[..., 0] + beta[..., 1] * r + beta[..., 2] * r2
    var_b = np.asarray(bearing_var, np.float64) * r2
    psi = np.asarray(ego_heading, np.float64)
    alpha = np.arctan2(d[..., 1], d[..., 0]) - psi
    ego_frame = heading_aligned_cov(alpha, var_r, var_b)
    const = np.asarray(const_var, np.float64)[..., None, None] * np.eye(2)
    c, s = np.cos(psi), np.sin(psi)
    rot = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)
    return rot @ (ego_frame + const) @ np.swapaxes(rot, -1, -2)


def family_noise_arrays(priors: Priors, families, horizon: str) -> dict[str, np.ndarray]:
    """Stacks the per-agent position-noise parameters of one horizon.

    Args:
      priors: loaded priors.
      families: (A,) family names.
      horizon: ``"hist"`` (5 s files, tracker) or ``"fut"`` (6 s files, future fit).

    Returns:
      dict with ``is_ego`` (A,) bool, ``ego_cov`` (A, 2, 2) (zeros for non-ego), ``range_coeffs``
      (A, 3), ``bearing_var`` (A,), ``const_var`` (A,) (zeros for ego).
    """
    if horizon not in ("hist", "fut"):
        raise ValueError(f"horizon must be 'hist' or 'fut', got {horizon!r}")
    fams = [str(f) for f in np.asarray(families).reshape(-1)]
    models = {}
    for f in set(fams):
        if f not in FAMILIES:
            raise ValueError(f"unknown prior family {f!r}; expected one of {FAMILIES}")
        fp = priors[f]
        models[f] = fp.hist_noise if horizon == "hist" else fp.fut_noise
    a = len(fams)
    out = {
        "is_ego": np.zeros(a, bool),
        "ego_cov": np.zeros((a, 2, 2)),
        "range_coeffs": np.zeros((a, 3)),
        "bearing_var": np.zeros(a),
        "const_var": np.zeros(a),
    }
    for i, f in enumerate(fams):
        m = models[f]
        if m.kind == "ego":
            out["is_ego"][i] = True
            out["ego_cov"][i] = m.ego_cov
        else:
            out["range_coeffs"][i] = m.range_coeffs
            out["bearing_var"][i] = m.bearing_var
            out["const_var"][i] = m.const_var
    return out


def position_noise(
    position, ego_position, ego_heading, params: dict[str, np.ndarray]
) -> np.ndarray:
    """Per-agent, per-step position covariances (ego constant, others polar w.r.t. the AV).

    Args:
      position: (A, T, 2) agent positions (global).
      ego_position: (T, 2) AV positions at the same steps.
      ego_heading: (T,) AV headings.
      params: ``family_noise_arrays`` output for the A agents.

    Returns:
      (A, T, 2, 2). Values at steps where an agent is not observed are finite but meaningless.
    """
    polar = polar_cov(
        position,
        ego_position[None],
        ego_heading[None],
        params["range_coeffs"][:, None],
        params["bearing_var"][:, None],
        params["const_var"][:, None],
    )
    ego = np.broadcast_to(params["ego_cov"][:, None], polar.shape)
    return np.where(params["is_ego"][:, None, None, None], ego, polar)
