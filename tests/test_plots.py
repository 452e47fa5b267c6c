"""Evaluation figures (epd_jax.plots) and the sweep figure (experiments.sweep.plot), checked on
their matplotlib artists with small hand-built records: the focal agent and the direction of
travel are marked, samples are drawn below histories, kinematics y-limits ignore wild samples
(and say so), the sweep's realism axis is linear with ticks at the K swept."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from matplotlib.collections import PathCollection  # noqa: E402
from matplotlib.container import ErrorbarContainer  # noqa: E402
from matplotlib.quiver import Quiver  # noqa: E402

from epd_jax import geometry, plots, schema  # noqa: E402
from epd_jax.schema import SceneSizes  # noqa: E402
from experiments import sweep  # noqa: E402

SIZES = SceneSizes(max_agents=4, max_map_elements=2, hist_steps=10, fut_steps=30)
DT = 0.1
# (row, category, current position, heading, speed): focal, scored, AV (unscored); row 3 padded.
AGENTS = ((0, 3, (0.0, 0.0), 0.0, 10.0), (1, 2, (12.0, 6.0), np.pi / 2, 5.0))
AGENTS += ((2, 1, (-15.0, -4.0), np.pi, 8.0),)
ORIGIN, THETA = np.array([100.0, 50.0]), 0.3


@pytest.fixture(autouse=True)
def _close_figures():
    yield
    plt.close("all")


def _record() -> dict:
    rec = schema.empty_record(SIZES)
    th, tf = SIZES.hist_steps, SIZES.fut_steps
    for a, cat, pos, head, speed in AGENTS:
        d = np.array([np.cos(head), np.sin(head)])
        th_t = np.arange(-th + 1, 1) * DT  # history times, current step last
        tf_t = np.arange(1, tf + 1) * DT
        rec["agent_valid"][a] = True
        rec["agent_category"][a] = cat
        rec["agent_type"][a] = 0
        for key, mask, times in (
            ("agent_x", "agent_x_mask", th_t),
            ("agent_y", "agent_y_mask", tf_t),
        ):
            xy = np.asarray(pos) + speed * times[:, None] * d
            rec[key][a, :, :2] = xy
            rec[key][a, :, 2] = head
            rec[key][a, :, 3:] = speed * d
            rec[mask][a] = True
    rec["agent_size"][0] = [4.5, 2.0, 1.5]
    rec["focal_index"] = np.asarray(0, np.int32)
    rec["av_index"] = np.asarray(2, np.int32)
    rec["map_valid"][0] = True
    rec["map_type"][0] = 0
    rec["map_cps"][0, 2] = np.stack([np.linspace(-40, 40, 4), np.full(4, -2.0)], 1)
    rec["global_origin"] = ORIGIN.copy()
    rec["global_theta"] = np.asarray(THETA)
    rec["scenario_id"] = "synthetic"
    rec["agent_ids"] = ["focal", "scored", "AV", ""]
    return rec


def _samples(rec, num_samples: int = 8):
    """(S, A, T, 2) global positions and (S, A, T) headings: the logged futures with a per-sample
    lateral offset that grows linearly (smooth: zero jerk after the first steps)."""
    y = np.asarray(rec["agent_y"], np.float64)
    tf = y.shape[1]
    lat = np.linspace(-1.0, 1.0, num_samples)[:, None, None] * np.linspace(0, 1, tf)[None, None]
    n = np.stack([-np.sin(y[..., 2]), np.cos(y[..., 2])], -1)  # (A, T, 2) left normals
    scene = y[None, ..., :2] + lat[..., None] * n[None]
    glob = geometry.from_frame(scene, ORIGIN, THETA)
    head = np.broadcast_to(y[None, ..., 2] + THETA, scene.shape[:-1]).copy()
    return glob, head


def _current_positions(rec):
    x = np.asarray(rec["agent_x"])
    return {a: x[a, -1, :2] for a, *_ in AGENTS}


# --------------------------------------------------------------------------------------------
# plot_scene
# --------------------------------------------------------------------------------------------


def test_scene_marks_focal_agent_and_has_readable_legend():
    rec = _record()
    fig = plots.plot_scene(rec, _samples(rec)[0])
    ax = fig.axes[0]
    legends = [lg for lg in [ax.get_legend(), *fig.legends] if lg is not None]
    texts = [t.get_text() for lg in legends for t in lg.get_texts()]
    assert "focal agent" in texts
    for entry in ("history", "ground truth", "samples", "heading"):
        assert any(t.startswith(entry) for t in texts), (entry, texts)
    # a star drawn exactly at the focal agent's current position, above everything else
    stars = [
        ln
        for ln in ax.get_lines()
        if ln.get_marker() == "*" and np.allclose(ln.get_xydata(), [[0.0, 0.0]])
    ]
    assert len(stars) == 1
    assert stars[0].get_zorder() >= max(a.get_zorder() for a in ax.get_lines())
    assert ax.get_aspect() == 1.0
    assert "(m" in ax.get_xlabel() and "(m)" in ax.get_ylabel()


def test_scene_shows_direction_of_travel_for_every_current_agent():
    rec = _record()
    fig = plots.plot_scene(rec, _samples(rec)[0])
    ax = fig.axes[0]
    quivers = [c for c in ax.collections if isinstance(c, Quiver)]
    assert quivers, "no heading arrows"
    offsets = np.concatenate([q.get_offsets() for q in quivers])
    u = np.concatenate([np.ravel(q.U) for q in quivers])
    v = np.concatenate([np.ravel(q.V) for q in quivers])
    cur = _current_positions(rec)
    assert len(offsets) == len(cur)  # one arrow per agent seen at the current step
    for _, _, pos, head, _ in AGENTS:
        i = int(np.argmin(np.linalg.norm(offsets - np.asarray(pos), axis=1)))
        np.testing.assert_allclose(offsets[i], pos, atol=1e-6)
        direction = np.array([u[i], v[i]]) / np.hypot(u[i], v[i])  # along the heading
        np.testing.assert_allclose(direction, [np.cos(head), np.sin(head)], atol=1e-6)


def test_scene_draws_histories_and_current_positions_above_samples():
    rec = _record()
    glob, _ = _samples(rec)
    fig = plots.plot_scene(rec, glob)
    ax = fig.axes[0]
    scene = geometry.to_frame(glob, ORIGIN, THETA)
    x, xm = np.asarray(rec["agent_x"]), np.asarray(rec["agent_x_mask"], bool)
    lines = ax.get_lines()

    def drawn(xy):
        return [
            ln
            for ln in lines
            if ln.get_xydata().shape == xy.shape and np.allclose(ln.get_xydata(), xy)
        ]

    sample_lines = [ln for s in range(len(scene)) for a, *_ in AGENTS for ln in drawn(scene[s, a])]
    history_lines = [ln for a, *_ in AGENTS for ln in drawn(x[a][xm[a]][:, :2])]
    assert len(sample_lines) == len(scene) * len(AGENTS)
    assert len(history_lines) == len(AGENTS)
    top_sample = max(ln.get_zorder() for ln in sample_lines)
    assert min(ln.get_zorder() for ln in history_lines) > top_sample
    # current-position markers: single-point lines or scatter offsets at the current positions
    current = []
    for pos in _current_positions(rec).values():
        current += [ln for ln in lines if np.allclose(ln.get_xydata(), [pos])]
        current += [
            c
            for c in ax.collections
            if isinstance(c, PathCollection)
            and np.any(np.all(np.isclose(c.get_offsets(), pos), axis=1))
        ]
    assert current
    assert min(a.get_zorder() for a in current) > top_sample


def test_scene_writes_png_atomically(tmp_path):
    rec = _record()
    out = tmp_path / "scene.png"
    plots.plot_scene(rec, _samples(rec)[0], path=out)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scene.png"]


# --------------------------------------------------------------------------------------------
# plot_kinematics
# --------------------------------------------------------------------------------------------


def _wild(rec, num_samples: int = 8):
    """Samples where sample 0 of the focal agent jumps 0.25 m forward at one step: lon. jerk
    about +-750 m/s^3 there (the others are smooth)."""
    glob, head = _samples(rec, num_samples)
    d = np.array([np.cos(THETA), np.sin(THETA)])  # focal heading 0 in the scene frame
    glob[0, 0, 15] += 0.25 * d
    return glob, head


def _panel(fig, word):
    (ax,) = [a for a in fig.axes if word in a.get_ylabel()]
    return ax


def _notes(ax):
    """The panel's notes: its texts and titles."""
    titles = [ax.get_title(loc=loc) for loc in ("left", "center", "right")]
    return " ".join([t.get_text() for t in ax.texts] + titles)


def test_kinematics_limits_ignore_a_wild_sample_and_say_so():
    rec = _record()
    glob, head = _wild(rec)
    k = plots.kinematics(glob[:, 0], head[:, 0], ORIGIN, THETA)
    assert np.abs(k["lon_jerk"][0]).max() > 500  # the wild sample really is wild
    fig = plots.plot_kinematics(rec, glob, head, 0)
    for word, band in (("jerk", plots.AGGRESSIVE_BANDS["lon_jerk"]), ("accel", None)):
        ax = _panel(fig, word)
        lo, hi = ax.get_ylim()
        assert -25 < lo and hi < 25, (word, lo, hi)
        if band is not None:  # the comfort band and some of the shading outside it are in view
            assert lo < band[0] and hi > band[1]
        assert "1 of 8 samples leave the shown range" in _notes(ax), _notes(ax)
    # every other sample stays fully visible, everywhere
    for word in ("heading", "speed", "accel", "jerk"):
        ax = _panel(fig, word)
        lo, hi = ax.get_ylim()
        key = {"heading": "heading", "speed": "lon_speed", "accel": "lon_accel"}.get(
            word, "lon_jerk"
        )
        assert plots.count_outside(k[key][1:], lo, hi) == 0, word


def test_kinematics_without_outliers_has_no_range_note():
    rec = _record()
    glob, head = _samples(rec)
    fig = plots.plot_kinematics(rec, glob, head, 0)
    for word in ("speed", "accel", "jerk"):
        assert "leave the shown range" not in _notes(_panel(fig, word))


def test_kinematics_ground_truth_is_blank_around_log_gaps():
    """Differences that reach an unobserved (zero-filled) log step are not drawn and do not set
    the limits."""
    rec = _record()
    glob, head = _samples(rec)  # smooth samples, from the gap-free log
    rec["agent_y_mask"][0, 10] = False
    rec["agent_y"][0, 10] = 0.0
    fig = plots.plot_kinematics(rec, glob, head, 0)
    for word in ("speed", "accel", "jerk"):
        ax = _panel(fig, word)
        (gt,) = [ln for ln in ax.get_lines() if ln.get_label() == "ground truth"]
        g = np.asarray(gt.get_ydata(), np.float64)
        assert np.isnan(g[10])
        finite = g[np.isfinite(g)]
        assert finite.size > 20
        expected = 10.0 if word == "speed" else 0.0
        np.testing.assert_allclose(finite, expected, atol=1e-6)
        lo, hi = ax.get_ylim()
        assert -25 < lo and hi < 25, (word, lo, hi)


def test_robust_limits_cover_truth_band_and_bulk():
    rng = np.random.default_rng(0)
    s = rng.normal(0.0, 1.0, (32, 40))
    s[3] = 400.0  # one sample wild at every step
    lo, hi = plots.robust_limits(s, ground_truth=np.full(40, 7.0), band=(-4.0, 2.0))
    assert lo < -4.0 and 7.0 < hi < 20.0
    assert plots.count_outside(s, lo, hi) == 1


# --------------------------------------------------------------------------------------------
# experiments.sweep.plot
# --------------------------------------------------------------------------------------------

KS = (1, 2, 5, 10, 20, 50)


def _summary(spread: bool = False) -> dict:
    results = []
    for i, k in enumerate(KS):
        r = {
            "ddim_steps": k,
            "compile_s": 1.0,
            "sample_s_per_scene": 1e-3 * (2.0 + k),
            "num_scenes": 6,
            "predictors": {"model": {"realism_meta_metric": {"mean": 0.70 + 0.01 * i}}},
        }
        if spread:
            r["sample_s_per_batch"] = [1e-3 * (2.0 + k) * 3 * f for f in (0.9, 1.0, 1.2)]
            r["batch_num_scenes"] = [3, 2, 1]
        results.append(r)
    return {"run": {"representation": "polynomial", "num_scenes": 6}, "results": results}


def test_sweep_plot_realism_axis_linear_with_k_ticks():
    fig = sweep.plot(_summary(), None)
    realism, timing = fig.axes[:2]
    assert realism.get_yscale() == "linear"
    for ax in (realism, timing):
        np.testing.assert_array_equal(ax.get_xticks(), KS)
        assert [t.get_text() for t in ax.get_xticklabels()] == [str(k) for k in KS]
        assert len(ax.xaxis.get_minorticklocs()) == 0
    # every point labelled with its value
    assert len(realism.texts) == len(KS)
    # only a total per K: no invented spread, and the panel says so
    assert not any(isinstance(c, ErrorbarContainer) for c in timing.containers)
    assert any("no spread" in t.get_text() for t in timing.texts)


def test_sweep_plot_timing_error_bars_from_batches():
    summary = _summary(spread=True)
    fig = sweep.plot(summary, None)
    timing = fig.axes[1]
    (bars,) = [c for c in timing.containers if isinstance(c, ErrorbarContainer)]
    (segments,) = bars.lines[2]
    for seg, r in zip(segments.get_segments(), summary["results"]):
        per_scene = np.array(r["sample_s_per_batch"]) / np.array(r["batch_num_scenes"])
        np.testing.assert_allclose(
            sorted(seg[:, 1]), 1e3 * np.array([per_scene.min(), per_scene.max()])
        )
    assert not any("no spread" in t.get_text() for t in timing.texts)


def test_sweep_plot_writes_png(tmp_path):
    out = tmp_path / "sweep.png"
    sweep.plot(_summary(), out)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sweep.png"]


# --------------------------------------------------------------------------------------------
# plot_predictions: unguided vs guided side by side
# --------------------------------------------------------------------------------------------


def _scene_axes(fig):
    """The scene panels of a figure: equal-aspect axes with the scene frame's x label."""
    return [a for a in fig.axes if a.get_aspect() == 1.0 and "scene frame" in a.get_xlabel()]


def test_predictions_with_guided_write_side_by_side_scene(tmp_path, monkeypatch):
    rec = _record()
    glob, head = _samples(rec)
    guided = glob + 0.5  # a visibly different second set of samples
    preds = {
        "model": {"global_xy": glob, "global_heading": head},
        "model_guided": {"global_xy": guided, "global_heading": head},
    }
    written = {}
    finish = plots._finish

    def keep(fig, path):  # the figures as written, for their artists
        if path is not None:
            written[path.name] = fig
        return finish(fig, path)

    monkeypatch.setattr(plots, "_finish", keep)
    plots.plot_predictions(rec, preds, tmp_path)
    out = tmp_path / "synthetic_guided.png"
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "synthetic_guided.png",
        "synthetic_model_kinematics.png",
        "synthetic_model_scene.png",
    ]
    fig = written["synthetic_guided.png"]
    left, right = _scene_axes(fig)
    assert left.get_position().x0 < right.get_position().x0
    assert left.get_xlim() == right.get_xlim() and left.get_ylim() == right.get_ylim()
    assert "model" in left.get_title() and "unguided" in left.get_title()
    assert "model_guided" in right.get_title()
    # each panel draws its own predictor's samples, with the single-scene figure's styling
    for ax, xy in ((left, glob), (right, guided)):
        scene = geometry.to_frame(xy, ORIGIN, THETA)
        samples = [ln.get_xydata() for ln in ax.get_lines() if ln.get_gid() == "sample"]
        assert len(samples) == len(scene) * len(AGENTS)
        assert any(np.allclose(s, scene[0, 0]) for s in samples)
        assert [ln for ln in ax.get_lines() if ln.get_gid() == "focal"]
        assert [ln for ln in ax.get_lines() if ln.get_gid() == "av"]
        assert [ln for ln in ax.get_lines() if ln.get_gid() == "ground_truth"]
    # one legend for the pair, right of the guided panel, with the single figure's entries
    assert left.get_legend() is None
    texts = [t.get_text() for t in right.get_legend().get_texts()]
    assert "focal agent" in texts and "AV (ego vehicle)" in texts


def test_predictions_without_guided_write_no_side_by_side(tmp_path):
    rec = _record()
    glob, head = _samples(rec)
    plots.plot_predictions(rec, {"model": {"global_xy": glob, "global_heading": head}}, tmp_path)
    assert not (tmp_path / "synthetic_guided.png").exists()


def test_scene_into_given_axes_keeps_the_single_figure_view():
    rec = _record()
    glob = _samples(rec)[0]
    alone = plots.plot_scene(rec, glob).axes[0]
    fig, ax = plt.subplots()
    assert plots.plot_scene(rec, glob, ax=ax) is fig
    assert fig.axes == [ax]  # no new axes
    assert ax.get_xlim() == alone.get_xlim() and ax.get_ylim() == alone.get_ylim()
    assert len(ax.get_lines()) == len(alone.get_lines())
