"""Evaluation figures (matplotlib, Agg backend): a scene with its sampled futures, and the
kinematics of one agent's samples.

* ``plot_scene``: lane centrelines (``map_cps`` centreline control points, evaluated as cubic
  Bernstein curves), crosswalks (``crosswalk`` map features, else the PEDESTRIAN map elements),
  histories, ground-truth futures and every sampled future of the chosen agents, in the scene
  frame (focal agent at the origin, heading along +x).
* ``plot_kinematics``: for one agent, heading, longitudinal speed, longitudinal acceleration and
  longitudinal jerk over the horizon, every sample as a thin line plus the ground truth, with the
  bands outside the limits of comfortable human driving shaded as "aggressive".

Band values (``AGGRESSIVE_BANDS``) and their source: the comfort bounds of the nuPlan planning
benchmark's ``ego_is_comfortable`` metric (nuPlan devkit, Motional 2021; reused unchanged by
NAVSIM's PDM comfort metrics), which were set from human expert driving:
longitudinal acceleration within [-4.05, 2.40] m/s^2, |longitudinal jerk| <= 4.13 m/s^3
(and |yaw rate| <= 0.95 rad/s, shown on the heading panel as a note only). Values outside are
shaded as aggressive. These are ego-vehicle bounds; for pedestrians and cyclists they are only a
visual reference.

Kinematics come from finite differences of the positions at 10 Hz, starting from the measured
current state (so step 1 differences against the current position): v_k = (p_k - p_{k-1}) / dt,
longitudinal speed = v_k . (cos h_k, sin h_k), a = diff(v_lon) / dt, jerk = diff(a) / dt.
"""

from __future__ import annotations

import pathlib
from typing import Any, Mapping, Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from epd_jax import geometry, outputs, polynomials  # noqa: E402

AGGRESSIVE_BANDS = {
    "lon_accel": (-4.05, 2.40),  # m/s^2, nuPlan ego_is_comfortable
    "lon_jerk": (-4.13, 4.13),  # m/s^3, nuPlan ego_is_comfortable
    "yaw_rate": (-0.95, 0.95),  # rad/s, nuPlan ego_is_comfortable
}
PEDESTRIAN_MAP_TYPE = 3


def _to_scene(record, global_xy):
    return geometry.to_frame(
        np.asarray(global_xy, np.float64),
        np.asarray(record["global_origin"], np.float64),
        float(record["global_theta"]),
    )


def plot_scene(
    record: Mapping[str, Any],
    global_xy,
    agents: Sequence[int] | None = None,
    path: str | pathlib.Path | None = None,
    title: str = "",
    radius: float = 60.0,
):
    """Map, histories, ground truth and sampled futures of one scene.

    Args:
      record: scene record.
      global_xy: (S, A, T, 2) sampled futures in the global frame (record agent rows).
      agents: rows whose samples are drawn (default: AV, focal and scored agents).
      path: PNG to write (None: return the figure open).
      title: figure title.
      radius: half-width (m) of the view around the focal agent.

    Returns:
      the matplotlib Figure (closed if ``path`` was given).
    """
    valid = np.asarray(record["agent_valid"], bool)
    cat = np.asarray(record["agent_category"])
    if agents is None:
        agents = [int(k) for k in np.flatnonzero(valid & (cat >= 2))]
        av = int(record["av_index"])
        if av not in agents:
            agents.append(av)
    fig, ax = plt.subplots(figsize=(8, 8), dpi=110)
    grid = polynomials.basis(3, np.linspace(0.0, 1.0, 20))
    mvalid = np.asarray(record["map_valid"], bool)
    mtype = np.asarray(record["map_type"])
    cps = np.asarray(record["map_cps"], np.float64)
    for m in np.flatnonzero(mvalid & (mtype != PEDESTRIAN_MAP_TYPE)):
        c = grid @ cps[m, 2]
        ax.plot(c[:, 0], c[:, 1], color="0.75", lw=0.8, zorder=1)
    cws = [f for f in record.get("map_features", []) if f["kind"] == "crosswalk"]
    if cws:
        for f in cws:
            xy = np.asarray(f["xy"], np.float64).reshape(-1, 2)
            ax.fill(xy[:, 0], xy[:, 1], color="#f0d9a0", alpha=0.6, zorder=0)
    else:
        for m in np.flatnonzero(mvalid & (mtype == PEDESTRIAN_MAP_TYPE)):
            c = grid @ cps[m, 2]
            ax.plot(c[:, 0], c[:, 1], color="#e0b050", lw=3, alpha=0.5, zorder=0)
    x, xm = np.asarray(record["agent_x"]), np.asarray(record["agent_x_mask"], bool)
    y, ym = np.asarray(record["agent_y"]), np.asarray(record["agent_y_mask"], bool)
    for a in np.flatnonzero(valid):
        h = x[a][xm[a]]
        ax.plot(h[:, 0], h[:, 1], color="tab:blue", lw=1.0, alpha=0.8, zorder=3)
        if xm[a, -1]:
            ax.plot(x[a, -1, 0], x[a, -1, 1], "o", color="tab:blue", ms=2.5, zorder=4)
    samples = _to_scene(record, global_xy)  # (S, A, T, 2)
    for i, a in enumerate(agents):
        for s in range(samples.shape[0]):
            ax.plot(
                samples[s, a, :, 0],
                samples[s, a, :, 1],
                color="tab:orange",
                lw=0.6,
                alpha=0.45,
                zorder=5,
                label="samples" if (i == 0 and s == 0) else None,
            )
        g = y[a][ym[a]]
        ax.plot(
            g[:, 0],
            g[:, 1],
            color="tab:green",
            lw=1.6,
            zorder=6,
            label="ground truth" if i == 0 else None,
        )
    ax.plot([], [], color="tab:blue", label="histories")
    ax.plot([], [], color="0.75", label="lane centrelines")
    ax.set_xlim(-radius, radius)
    ax.set_ylim(-radius, radius)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, scene frame)")
    ax.set_ylabel("y (m)")
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title(title or f"scenario {record.get('scenario_id', '')}")
    return _finish(fig, path)


def kinematics(global_xy, global_heading, start_xy, start_heading, dt: float = 0.1) -> dict:
    """Finite-difference kinematics of sampled futures (module docstring).

    Args:
      global_xy: (S, T, 2), global_heading: (S, T) one agent's samples.
      start_xy: (2,), start_heading: () the measured current pose (global).
      dt: step (s).

    Returns:
      dict of (S, T) arrays: heading (unwrapped), lon_speed, lon_accel, lon_jerk, yaw_rate.
    """
    xy = np.asarray(global_xy, np.float64)
    s = xy.shape[0]
    p = np.concatenate([np.broadcast_to(np.asarray(start_xy, np.float64), (s, 1, 2)), xy], 1)
    h = np.concatenate(
        [np.full((s, 1), float(start_heading)), np.asarray(global_heading, np.float64)], 1
    )
    h = np.unwrap(h, axis=1)
    v = np.diff(p, axis=1) / dt  # (S, T, 2)
    lon = v[..., 0] * np.cos(h[:, 1:]) + v[..., 1] * np.sin(h[:, 1:])
    acc = np.diff(np.concatenate([lon[:, :1], lon], 1), axis=1) / dt
    jerk = np.diff(np.concatenate([acc[:, :1], acc], 1), axis=1) / dt
    yaw = np.diff(h, axis=1) / dt
    return {
        "heading": h[:, 1:],
        "lon_speed": lon,
        "lon_accel": acc,
        "lon_jerk": jerk,
        "yaw_rate": yaw,
    }


def plot_kinematics(
    record: Mapping[str, Any],
    global_xy,
    global_heading,
    agent: int,
    path: str | pathlib.Path | None = None,
    dt: float = 0.1,
    title: str = "",
):
    """Heading, longitudinal speed, acceleration and jerk of one agent's samples vs the log.

    Args:
      record: scene record.
      global_xy: (S, A, T, 2), global_heading: (S, A, T) sampled futures (global frame).
      agent: record row.
      path: PNG to write (None: return the figure open).

    Returns:
      the matplotlib Figure.
    """
    origin = np.asarray(record["global_origin"], np.float64)
    theta = float(record["global_theta"])
    cur = np.asarray(record["agent_x"], np.float64)[agent, -1]
    start_xy = geometry.from_frame(cur[:2], origin, theta)
    start_h = cur[2] + theta
    k = kinematics(
        np.asarray(global_xy)[:, agent], np.asarray(global_heading)[:, agent], start_xy, start_h, dt
    )
    y = np.asarray(record["agent_y"], np.float64)[agent]
    ym = np.asarray(record["agent_y_mask"], bool)[agent]
    t_gt = y.shape[0]
    gt = kinematics(
        geometry.from_frame(y[None, :, :2], origin, theta),
        y[None, :, 2] + theta,
        start_xy,
        start_h,
        dt,
    )
    t = np.arange(1, k["heading"].shape[1] + 1) * dt
    tg = np.arange(1, t_gt + 1) * dt
    fig, axes = plt.subplots(4, 1, figsize=(7, 9), dpi=110, sharex=True)
    panels = (
        ("heading", "heading (rad)", None),
        ("lon_speed", "lon. speed (m/s)", None),
        ("lon_accel", "lon. accel. (m/s$^2$)", AGGRESSIVE_BANDS["lon_accel"]),
        ("lon_jerk", "lon. jerk (m/s$^3$)", AGGRESSIVE_BANDS["lon_jerk"]),
    )
    for ax, (key, label, band) in zip(axes, panels):
        for s in range(k[key].shape[0]):
            ax.plot(t, k[key][s], color="tab:orange", lw=0.6, alpha=0.4)
        g = np.where(ym, gt[key][0], np.nan)
        ax.plot(tg, g, color="tab:green", lw=1.6, label="ground truth")
        if band is not None:
            lo, hi = band
            lim = max(abs(lo), abs(hi)) * 2.5
            data = np.concatenate([k[key].ravel(), g[np.isfinite(g)]])
            lim = max(lim, float(np.nanmax(np.abs(data))) * 1.05 if data.size else lim)
            ax.axhspan(hi, lim, color="tab:red", alpha=0.12, lw=0)
            ax.axhspan(
                -lim,
                lo,
                color="tab:red",
                alpha=0.12,
                lw=0,
                label=f"aggressive (outside [{lo}, {hi}], nuPlan)",
            )
            ax.set_ylim(-lim, lim)
            ax.legend(loc="upper right", fontsize=7)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].plot([], [], color="tab:orange", label="samples")
    axes[0].legend(loc="upper right", fontsize=7)
    axes[-1].set_xlabel("time after the current step (s)")
    fig.suptitle(
        title or f"scenario {record.get('scenario_id', '')}, agent {record['agent_ids'][agent]}"
    )
    fig.tight_layout()
    return _finish(fig, path)


def _finish(fig, path):
    if path is not None:
        outputs.write_with(path, fig.savefig)  # temporary name, then rename
        plt.close(fig)
    return fig


def plot_predictions(
    record: Mapping[str, Any], predictions: Mapping[str, Mapping[str, Any]], folder
) -> None:
    """Scene and focal-agent kinematics figures of one scene's predictions (the model's if it is
    among them, else the first predictor's), as ``<id>_<predictor>_{scene,kinematics}.png``."""
    import pathlib

    name = "model" if "model" in predictions else next(iter(predictions))
    fut = predictions[name]
    sid = record["scenario_id"]
    folder = pathlib.Path(folder)
    plot_scene(
        record, fut["global_xy"], path=folder / f"{sid}_{name}_scene.png", title=f"{sid}: {name}"
    )
    focal = int(record["focal_index"])
    plot_kinematics(
        record,
        fut["global_xy"],
        fut["global_heading"],
        focal,
        path=folder / f"{sid}_{name}_kinematics.png",
        title=f"{sid}: {name}, focal agent {record['agent_ids'][focal]}",
    )
