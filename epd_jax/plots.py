"""Evaluation figures (matplotlib, Agg backend): a scene with its sampled futures, and the
kinematics of one agent's samples.

* ``plot_scene``: lane centrelines (``map_cps`` centreline control points, evaluated as cubic
  Bernstein curves), crosswalks (``crosswalk`` map features, else the PEDESTRIAN map elements),
  histories, ground-truth futures and every sampled future of the chosen agents, in the scene
  frame (focal agent at the origin, heading along +x), equal aspect, metres. The focal agent is
  marked (star and box outline, legend "focal agent"), the AV by a square, and every agent seen
  at the current step by a dot with an arrow along its heading (direction of travel). Histories,
  current positions and markers are drawn above the samples (``ZORDER``): samples never hide them.
* ``plot_guided``: the unguided and the guided samples of one scene side by side, two
  ``plot_scene`` panels (``ax``) with the same view and one legend (``plot_predictions`` draws it
  as ``<id>_guided.png`` when the predictions hold both ``model`` and ``model_guided``).
* ``plot_kinematics``: for one agent, heading, longitudinal speed, longitudinal acceleration and
  longitudinal jerk over the horizon, every sample as a thin line plus the ground truth, with the
  bands outside the limits of comfortable human driving shaded as "aggressive". The y-limits
  (``robust_limits``) follow the ground truth, the bands and the bulk of the samples, not the
  wildest sample; the panel's note (its left title) counts the samples that leave it.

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
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.patches import Patch, Polygon  # noqa: E402

from epd_jax import geometry, outputs, polynomials  # noqa: E402
from epd_jax.comfort import AGGRESSIVE_BANDS  # noqa: E402,F401  (the one table; re-exported)

PEDESTRIAN_MAP_TYPE = 3

# Drawing order of ``plot_scene`` (matplotlib zorder): samples and the ground truth below the
# histories, current positions, heading arrows and markers, so samples never hide them.
ZORDER = {
    "crosswalks": 0,
    "lanes": 1,
    "samples": 3,
    "ground_truth": 4,
    "history": 5,
    "current": 6,
    "focal": 7,
    "heading": 8,  # arrows above the markers: the focal agent's arrow stays visible
}
COLORS = {
    "history": "tab:blue",
    "heading": "navy",
    "ground_truth": "tab:green",
    "samples": "tab:orange",
    "focal": "gold",
}
ARROW_FRACTION = 0.06  # heading arrow length as a fraction of the view's half-width
# ``robust_limits`` of the kinematics panels.
ROBUST_SIGMAS = 5.0  # per-step view: median +- this many robust standard deviations of the samples
BAND_VIEW = 1.3  # the view reaches this multiple of the comfort band's edges
LIMIT_MARGIN = 0.08  # fraction of the span added above and below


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
    ax=None,
    legend: bool = True,
):
    """Map, histories, ground truth and sampled futures of one scene.

    Every agent observed at the current step gets a dot there and an arrow along its heading (the
    direction of travel); the focal agent is marked with a star and its box outline, the AV with a
    square. Layers (``ZORDER``): map, samples, ground truth, then histories, current positions,
    arrows and markers on top, so no sample hides an agent's past or where it is now. The legend
    sits outside the axes; the axes are equal-aspect, in metres.

    Args:
      record: scene record.
      global_xy: (S, A, T, 2) sampled futures in the global frame (record agent rows).
      agents: rows whose samples are drawn (default: AV, focal and scored agents).
      path: PNG to write (None: return the figure open).
      title: figure title.
      radius: half-width (m) of the view around the focal agent.
      ax: draw into this matplotlib Axes (a panel of the caller's figure, e.g. ``plot_guided``)
        instead of a new figure; the figure layout is then the caller's, and the legend (with
        ``legend``) goes just right of this axes. None: a new figure, the legend right of the axes.
      legend: draw the legend (only with ``ax``: a new figure always has it).

    Returns:
      the matplotlib Figure (``ax``'s when given; closed if ``path`` was given).
    """
    valid = np.asarray(record["agent_valid"], bool)
    cat = np.asarray(record["agent_category"])
    focal = int(record["focal_index"])
    av = int(record["av_index"])
    if agents is None:
        agents = [int(k) for k in np.flatnonzero(valid & (cat >= 2))]
        for k in (focal, av):
            if k not in agents:
                agents.append(k)
    agents = [int(a) for a in agents]
    own_figure = ax is None
    if own_figure:
        fig, ax = plt.subplots(figsize=(11, 8), dpi=110)
    else:
        fig = ax.figure
    handles = []
    grid = polynomials.basis(3, np.linspace(0.0, 1.0, 20))
    mvalid = np.asarray(record["map_valid"], bool)
    mtype = np.asarray(record["map_type"])
    cps = np.asarray(record["map_cps"], np.float64)
    for m in np.flatnonzero(mvalid & (mtype != PEDESTRIAN_MAP_TYPE)):
        c = grid @ cps[m, 2]
        ax.plot(c[:, 0], c[:, 1], color="0.75", lw=0.8, zorder=ZORDER["lanes"], gid="lane")
    cws = [f for f in record.get("map_features", []) if f["kind"] == "crosswalk"]
    if cws:
        for f in cws:
            xy = np.asarray(f["xy"], np.float64).reshape(-1, 2)
            ax.fill(
                xy[:, 0], xy[:, 1], color="#f0d9a0", alpha=0.6, zorder=ZORDER["crosswalks"], lw=0
            )
    else:
        for m in np.flatnonzero(mvalid & (mtype == PEDESTRIAN_MAP_TYPE)):
            c = grid @ cps[m, 2]
            ax.plot(c[:, 0], c[:, 1], color="#e0b050", lw=3, alpha=0.5, zorder=ZORDER["crosswalks"])
    x, xm = np.asarray(record["agent_x"]), np.asarray(record["agent_x_mask"], bool)
    y, ym = np.asarray(record["agent_y"]), np.asarray(record["agent_y_mask"], bool)
    samples = _to_scene(record, global_xy)  # (S, A, T, 2)
    num_samples = samples.shape[0]
    for a in agents:
        for s in range(num_samples):
            ax.plot(
                samples[s, a, :, 0],
                samples[s, a, :, 1],
                color=COLORS["samples"],
                lw=0.6,
                alpha=0.45,
                zorder=ZORDER["samples"],
                gid="sample",
            )
        g = y[a][ym[a]]
        if len(g):
            ax.plot(
                g[:, 0],
                g[:, 1],
                color=COLORS["ground_truth"],
                lw=1.6,
                zorder=ZORDER["ground_truth"],
                gid="ground_truth",
            )
    for a in np.flatnonzero(valid):
        h = x[a][xm[a]]
        if len(h):
            ax.plot(
                h[:, 0],
                h[:, 1],
                color=COLORS["history"],
                lw=1.2,
                alpha=0.9,
                zorder=ZORDER["history"],
                gid="history",
            )
    current = np.flatnonzero(valid & xm[:, -1])
    if len(current):
        pos, head = x[current, -1, :2], x[current, -1, 2]
        ax.scatter(
            pos[:, 0],
            pos[:, 1],
            s=12,
            color=COLORS["history"],
            edgecolors="white",
            linewidths=0.4,
            zorder=ZORDER["current"],
            gid="current",
        )
        length = ARROW_FRACTION * radius
        ax.quiver(
            pos[:, 0],
            pos[:, 1],
            length * np.cos(head),
            length * np.sin(head),
            angles="xy",
            scale_units="xy",
            scale=1.0,
            color=COLORS["heading"],
            width=0.003,
            headwidth=4,
            headlength=5,
            zorder=ZORDER["heading"],
            gid="heading",
        )
    fx, fy, fh = (float(v) for v in x[focal, -1, :3])
    size = np.asarray(record.get("agent_size", np.zeros((len(valid), 3))), np.float64)[focal]
    if size[0] > 0 and size[1] > 0:
        ax.add_patch(
            Polygon(
                _box(fx, fy, fh, size[0], size[1]),
                closed=True,
                fill=False,
                edgecolor=COLORS["focal"],
                lw=1.4,
                zorder=ZORDER["focal"],
                gid="focal_box",
            )
        )
    star = dict(marker="*", ls="none", color=COLORS["focal"], markeredgecolor="black")
    star["markeredgewidth"] = 0.6
    ax.plot(fx, fy, ms=13, zorder=ZORDER["focal"], gid="focal", **star)
    handles.append(Line2D([], [], ms=12, label="focal agent", **star))
    if av != focal and 0 <= av < len(valid) and valid[av]:
        square = dict(marker="s", ls="none", markerfacecolor="none", markeredgecolor="black")
        ax.plot(
            x[av, -1, 0],
            x[av, -1, 1],
            ms=9,
            markeredgewidth=1.2,
            zorder=ZORDER["focal"],
            gid="av",
            **square,
        )
        handles.append(Line2D([], [], ms=8, label="AV (ego vehicle)", **square))
    handles += [
        Line2D([], [], color=COLORS["history"], lw=1.2, label="history (observed past)"),
        Line2D(
            [],
            [],
            marker="o",
            ms=4,
            ls="none",
            color=COLORS["history"],
            label="current position",
        ),
        Line2D(
            [],
            [],
            marker=r"$\rightarrow$",
            ms=12,
            ls="none",
            color=COLORS["heading"],
            label="heading (direction of travel)",
        ),
        Line2D([], [], color=COLORS["ground_truth"], lw=1.6, label="ground truth (logged future)"),
        Line2D(
            [],
            [],
            color=COLORS["samples"],
            lw=1.0,
            label=f"samples ({num_samples} per agent, {len(agents)} agents)",
        ),
        Line2D([], [], color="0.75", lw=0.8, label="lane centrelines"),
    ]
    if cws or np.any(mvalid & (mtype == PEDESTRIAN_MAP_TYPE)):
        handles.append(Patch(color="#f0d9a0", label="crosswalks"))
    ax.set_xlim(fx - radius, fx + radius)
    ax.set_ylim(fy - radius, fy + radius)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("x (m), scene frame: focal agent at the origin, heading along +x")
    ax.set_ylabel("y (m)")
    ax.grid(alpha=0.15)
    if own_figure:
        # Fixed layout (constrained layout misplaces an equal-aspect axes): the legend right of
        # the axes, never over the data.
        fig.subplots_adjust(left=0.08, right=0.70, bottom=0.07, top=0.94)
        fig.legend(handles=handles, loc="upper left", bbox_to_anchor=(0.715, 0.94), fontsize=8)
    elif legend:  # a panel: the legend just right of it (the caller leaves room there)
        ax.legend(
            handles=handles,
            loc="upper left",
            bbox_to_anchor=(1.02, 1.0),
            borderaxespad=0.0,
            fontsize=8,
        )
    ax.set_title(title or f"scenario {record.get('scenario_id', '')}")
    return _finish(fig, path)


def _box(cx, cy, heading, length, width):
    """(4, 2) corners of a box of ``length`` x ``width`` centred at (cx, cy) along ``heading``."""
    c, s = np.cos(heading), np.sin(heading)
    half = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], np.float64) * [length / 2, width / 2]
    return np.stack([cx + c * half[:, 0] - s * half[:, 1], cy + s * half[:, 0] + c * half[:, 1]], 1)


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


def robust_limits(samples, ground_truth=None, band=None) -> tuple[float, float]:
    """y-limits of a kinematics panel that wild samples cannot blow up.

    The view covers the ground truth, the comfort band (``band`` times ``BAND_VIEW``, so the
    "aggressive" shading outside it stays visible) and, at every step, the samples within
    ``ROBUST_SIGMAS`` robust standard deviations (1.4826 x the median absolute deviation across
    samples) of their median, clipped to the samples' own range there; ``LIMIT_MARGIN`` of the span
    is added on each side. Samples outside are counted by ``count_outside``.

    Args:
      samples: (S, T) one quantity of every sample.
      ground_truth: (T,) or None; NaN where the log has no value.
      band: (low, high) comfort band or None.

    Returns:
      (low, high).
    """
    v = np.asarray(samples, np.float64)
    v = np.where(np.isfinite(v), v, np.nan)
    parts = []
    cols = np.isfinite(v).any(0) if v.ndim == 2 and v.size else np.zeros(0, bool)
    if cols.any():
        v = v[:, cols]
        med = np.nanmedian(v, 0)
        sigma = 1.4826 * np.nanmedian(np.abs(v - med), 0)
        lo = np.maximum(med - ROBUST_SIGMAS * sigma, np.nanmin(v, 0))
        hi = np.minimum(med + ROBUST_SIGMAS * sigma, np.nanmax(v, 0))
        parts += [lo, hi]
    if ground_truth is not None:
        g = np.asarray(ground_truth, np.float64).ravel()
        parts.append(g[np.isfinite(g)])
    if band is not None:
        parts.append(BAND_VIEW * np.asarray(band, np.float64))
    vals = np.concatenate([np.ravel(q) for q in parts]) if parts else np.zeros(0)
    if not vals.size:
        return -1.0, 1.0
    lo, hi = float(vals.min()), float(vals.max())
    span = hi - lo
    if span < 1e-9:
        span = max(0.1, 0.1 * abs(lo))
        lo, hi = lo - span / 2, hi + span / 2
    return lo - LIMIT_MARGIN * span, hi + LIMIT_MARGIN * span


def count_outside(samples, low: float, high: float) -> int:
    """Number of samples (rows of ``samples``) with a finite value outside [low, high]."""
    v = np.asarray(samples, np.float64)
    out = np.isfinite(v) & ((v < low) | (v > high))
    return int(out.reshape(v.shape[0], -1).any(1).sum()) if v.size else 0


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

    The y-limits of every panel come from ``robust_limits`` (ground truth, comfort band and the
    bulk of the samples), so a few wild samples do not squash the rest; the panel's note (its
    left title, never over the data) gives the comfort band and says how many samples leave the
    shown range and how far. The ground-truth kinematics are NaN wherever a finite difference
    would reach an unobserved step of the log.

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
    # Unobserved log steps: positions NaN (so every difference touching them is NaN); headings
    # interpolated over the gaps (np.unwrap does not pass NaN) and masked afterwards.
    gt_xy = np.where(ym[:, None], y[:, :2], np.nan)
    gt_h = y[:, 2].copy()
    if ym.any() and not ym.all():
        steps = np.arange(t_gt)
        gt_h = np.interp(steps, steps[ym], gt_h[ym])
    gt = kinematics(
        geometry.from_frame(gt_xy[None], origin, theta),
        gt_h[None] + theta,
        start_xy,
        start_h,
        dt,
    )
    t = np.arange(1, k["heading"].shape[1] + 1) * dt
    tg = np.arange(1, t_gt + 1) * dt
    num_samples = k["heading"].shape[0]
    fig, axes = plt.subplots(4, 1, figsize=(7, 9.5), dpi=110, sharex=True, layout="constrained")
    panels = (
        ("heading", "heading (rad)", None, "rad"),
        ("lon_speed", "lon. speed (m/s)", None, "m/s"),
        ("lon_accel", "lon. accel. (m/s$^2$)", AGGRESSIVE_BANDS["lon_accel"], "m/s$^2$"),
        ("lon_jerk", "lon. jerk (m/s$^3$)", AGGRESSIVE_BANDS["lon_jerk"], "m/s$^3$"),
    )
    for ax, (key, label, band, unit) in zip(axes, panels):
        for s in range(num_samples):
            ax.plot(t, k[key][s], color="tab:orange", lw=0.6, alpha=0.4, gid="sample")
        g = np.where(ym, gt[key][0], np.nan)
        ax.plot(tg, g, color="tab:green", lw=1.6, label="ground truth", gid="ground_truth")
        lo, hi = robust_limits(k[key], g, band)
        notes = []
        if band is not None:
            blo, bhi = band
            ax.axhspan(bhi, max(hi, bhi), color="tab:red", alpha=0.12, lw=0)
            ax.axhspan(min(lo, blo), blo, color="tab:red", alpha=0.12, lw=0)
            notes.append(f"aggressive (shaded): outside [{blo}, {bhi}] {unit} (nuPlan comfort)")
        ax.set_ylim(lo, hi)
        n_out = count_outside(k[key], lo, hi)
        if n_out:
            vals = k[key][np.isfinite(k[key])]
            notes.append(
                f"{n_out} of {num_samples} samples leave the shown range "
                f"(values {vals.min():.3g} to {vals.max():.3g} {unit})"
            )
        if key == "heading":
            ylo, yhi = AGGRESSIVE_BANDS["yaw_rate"]
            n_yaw = count_outside(k["yaw_rate"], ylo, yhi)
            notes.append(
                f"comfort |yaw rate| <= {yhi} rad/s (nuPlan): exceeded by {n_yaw} of "
                f"{num_samples} samples"
            )
        # Notes as a left-aligned panel title: in the panel, never over the data.
        ax.set_title("\n".join(notes), loc="left", fontsize=7, color="0.2")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("time after the current step (s)")
    fig.legend(
        handles=[
            Line2D([], [], color="tab:orange", lw=1.0, label=f"samples ({num_samples})"),
            Line2D([], [], color="tab:green", lw=1.6, label="ground truth"),
            Patch(color="tab:red", alpha=0.12, label="aggressive (outside nuPlan comfort bounds)"),
        ],
        loc="outside lower center",
        ncols=3,
        fontsize=8,
    )
    fig.suptitle(
        title or f"scenario {record.get('scenario_id', '')}, agent {record['agent_ids'][agent]}"
    )
    return _finish(fig, path)


def _finish(fig, path):
    if path is not None:
        outputs.write_with(path, fig.savefig)  # temporary name, then rename
        plt.close(fig)
    return fig


UNGUIDED, GUIDED = "model", "model_guided"  # = epd_jax.evaluate.MODEL / MODEL_GUIDED


def plot_guided(
    record: Mapping[str, Any],
    unguided_xy,
    guided_xy,
    path: str | pathlib.Path | None = None,
    agents: Sequence[int] | None = None,
    title: str = "",
    radius: float = 60.0,
    names: tuple[str, str] = (UNGUIDED, GUIDED),
):
    """Unguided (left) and guided (right) samples of one scene side by side: two ``plot_scene``
    panels with the same view (limits, focal agent, AV, histories, ground truth, map) and one
    legend right of the pair.

    Args:
      record: scene record.
      unguided_xy, guided_xy: (S, A, T, 2) sampled futures in the global frame.
      path: PNG to write (None: return the figure open).
      agents: rows whose samples are drawn (``plot_scene``'s default: AV, focal, scored).
      title: figure title (default: the scenario id).
      radius: half-width (m) of both views around the focal agent.
      names: the panels' predictor names (their titles).

    Returns:
      the matplotlib Figure (closed if ``path`` was given).
    """
    fig, axes = plt.subplots(1, 2, figsize=(18, 8), dpi=110)
    sid = record.get("scenario_id", "")
    for k, (ax, xy, name) in enumerate(zip(axes, (unguided_xy, guided_xy), names)):
        label = "unguided" if k == 0 else "guided"
        plot_scene(
            record,
            xy,
            agents=None if agents is None else list(agents),
            title=f"{name} ({label})",
            radius=radius,
            ax=ax,
            legend=k == 1,
        )
    fig.subplots_adjust(left=0.05, right=0.82, bottom=0.08, top=0.90, wspace=0.18)
    fig.suptitle(title or f"scenario {sid}: unguided vs guided samples")
    return _finish(fig, path)


def plot_predictions(
    record: Mapping[str, Any], predictions: Mapping[str, Mapping[str, Any]], folder
) -> None:
    """Scene and focal-agent kinematics figures of one scene's predictions (the model's if it is
    among them, else the first predictor's), as ``<id>_<predictor>_{scene,kinematics}.png``; with
    both ``"model"`` and ``"model_guided"`` also their side-by-side scene ``<id>_guided.png``
    (``plot_guided``)."""
    import pathlib

    name = UNGUIDED if UNGUIDED in predictions else next(iter(predictions))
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
    if UNGUIDED in predictions and GUIDED in predictions:
        plot_guided(
            record,
            predictions[UNGUIDED]["global_xy"],
            predictions[GUIDED]["global_xy"],
            path=folder / f"{sid}_guided.png",
            title=f"{sid}: {UNGUIDED} vs {GUIDED}",
        )


def plot_quality_curves(curves: Mapping[str, Sequence[Mapping[str, Any]]], bar_run: str, path=None):
    """Realism meta (with the scenes' standard error) and the one-step minADE_1 against training
    updates, one line per run; a dashed line at ``bar_run``'s last value (the bar the others race
    to; ``epd_jax.quality.time_to_quality``)."""
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    panels = (
        ("realism_meta_metric", "realism meta metric (higher is better)"),
        ("val_minADE_1", "one-step minADE$_1$ (m, lower is better)"),
    )
    for ax, (field, label) in zip(axes, panels):
        for name, rs in curves.items():
            rs = sorted((r for r in rs if "error" not in r), key=lambda r: r["step"])
            if not rs:
                continue
            x = np.array([r["step"] for r in rs])
            y = np.array([r.get(field, np.nan) for r in rs], float)
            (line,) = ax.plot(x, y, "o-", label=name)
            if field + "_std" in rs[0] and rs[0].get("num_scenes"):
                se = np.array([r[field + "_std"] for r in rs]) / np.sqrt(rs[0]["num_scenes"])
                ax.fill_between(x, y - se, y + se, color=line.get_color(), alpha=0.2)
            if name == bar_run and np.isfinite(y[-1]):
                ax.axhline(
                    y[-1], color=line.get_color(), ls="--", lw=1, label=f"{name} at step {x[-1]}"
                )
        ax.set_xlabel("training updates")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    axes[0].set_title("held-out realism (band: ± 1 standard error over scenes)", fontsize=9)
    axes[1].set_title("validation monitor of the original (t = T, focal agents)", fontsize=9)
    fig.tight_layout()
    return _finish(fig, path)
