"""SUMO FCD -> A2 scenarios: 110-step windows with an AV, a perception range, a focal track,
tracker-like noise, and the scenario parquet in the exact A2 schema.

Per window (after the warm-up):
  * AV: a passenger car present at all 110 steps that travels >= 20 m.
  * Perception: an object is observed at a step when its box centre is within ``perception_range``
    of the AV and it is not in a random occlusion gap (rate ``occlusion_rate`` per step, 5-30
    steps long). Every maximal observed run of >= ``min_track_steps`` steps becomes its own track
    id, so objects that leave and re-enter give A2-like fragments.
  * Focal: a vehicle/bus (not the AV) observed at all 110 steps that travels >= 10 m.
  * Categories (A2 object_category): focal 3; other tracks observed at all 110 steps of a dynamic
    type within ``scored_range`` of the AV at step 49 -> SCORED 2, otherwise UNSCORED 1; partial
    tracks TRACK_FRAGMENT 0; the AV is UNSCORED 1 (as in A2).
  * Conversions (SUMO -> A2): heading = pi/2 - radians(angle) (navigational -> mathematical);
    vehicle centre = front bumper - length/2 (cos h, sin h); velocity = speed (cos h, sin h).
    Pedestrians (whose SUMO positions jump by up to ~2 m when they change walking areas): steps
    faster than 3 m/s are replaced by the neighbouring steps' mean, the jump offsets are blended
    over 1.5 s, the path is smoothed (5-step mean), and heading / velocity come from the smoothed
    path.
  * Observation noise (tracker-like, AR(1) with 1 s correlation time, documented magnitudes):
    position sigma 0.03 + 0.002 r m (r = range to the AV; AV itself 0.02 m), heading 0.02 rad
    (pedestrians 0.1 rad), velocity 0.1 m/s.

Dimension letters: O objects, T = 110 steps.
"""

from __future__ import annotations

import dataclasses
import math
import pathlib

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from data_prep.readers.argoverse2 import A2_PARQUET_SCHEMA
from data_prep.sumo.simulate import STEP, TYPE_BY_ID, Fcd

NUM_STEPS = 110
CURRENT = 49
DYNAMIC_TYPES = ("vehicle", "bus", "motorcyclist", "cyclist", "pedestrian")

A2_SCHEMA = A2_PARQUET_SCHEMA


@dataclasses.dataclass(frozen=True)
class SceneSettings:
    perception_range: float = 100.0
    scored_range: float = 50.0
    occlusion_rate: float = 0.002
    min_track_steps: int = 5
    pos_noise_base: float = 0.03
    pos_noise_per_m: float = 0.002
    av_pos_noise: float = 0.02
    heading_noise: float = 0.02
    ped_heading_noise: float = 0.1
    vel_noise: float = 0.1
    noise_corr_time: float = 1.0  # seconds
    map_margin: float = 100.0  # metres around the AV path


def sumo_to_a2_pose(x, y, angle_deg, length):
    """SUMO FCD pose -> box centre and mathematical heading.

    Args:
      x, y: (...) front-bumper centre (SUMO vehicles).
      angle_deg: (...) navigational angle (0 = north, clockwise, degrees).
      length: (...) vehicle length in metres.
    Returns:
      (cx, cy, heading): centre = front - length/2 * (cos h, sin h), h = pi/2 - radians(angle)
      wrapped to [-pi, pi).
    """
    h = np.pi / 2 - np.radians(angle_deg)
    h = (h + np.pi) % (2 * np.pi) - np.pi
    half = 0.5 * np.asarray(length, dtype=np.float64)
    return x - half * np.cos(h), y - half * np.sin(h), h


def _ar1(rng: np.random.Generator, shape, sigma, steps_corr: float) -> np.ndarray:
    """Stationary AR(1) noise along the last axis with std ``sigma`` (broadcast to shape)."""
    rho = math.exp(-1.0 / steps_corr)
    e = rng.standard_normal(shape)
    out = np.empty(shape)
    out[..., 0] = e[..., 0]
    c = math.sqrt(1 - rho * rho)
    for t in range(1, shape[-1]):
        out[..., t] = rho * out[..., t - 1] + c * e[..., t]
    return out * sigma


def _moving_mean(v: np.ndarray, k: int) -> np.ndarray:
    """Centred moving mean along axis 0 with edge padding (odd k)."""
    pad = k // 2
    vp = np.concatenate([np.repeat(v[:1], pad, 0), v, np.repeat(v[-1:], pad, 0)], 0)
    c = np.cumsum(np.concatenate([np.zeros((1,) + v.shape[1:]), vp], 0), 0)
    return (c[k:] - c[:-k]) / k


def smooth_pedestrian(xy: np.ndarray, max_speed: float = 3.0) -> np.ndarray:
    """Removes SUMO walking-area jumps from a contiguous pedestrian path.

    Args:
      xy: (T, 2) positions at 0.1 s.
    Returns:
      (T, 2) positions without steps faster than ``max_speed`` (each jump spread over 1.5 s) and
      smoothed with a 5-step mean.
    """
    if len(xy) < 3:
        return xy.copy()
    d = np.diff(xy, axis=0)
    fast = np.hypot(d[:, 0], d[:, 1]) > max_speed * STEP
    if fast.any():
        good = d[~fast]
        fill = good.mean(0) if len(good) else np.zeros(2)
        d2 = d.copy()
        for i in np.flatnonzero(fast):
            nb = [d[j] for j in (i - 1, i + 1) if 0 <= j < len(d) and not fast[j]]
            d2[i] = np.mean(nb, 0) if nb else fill
        cont = np.concatenate([xy[:1], xy[:1] + np.cumsum(d2, 0)], 0)
        xy = cont + _moving_mean(xy - cont, 15)
    return _moving_mean(xy, 5)


@dataclasses.dataclass
class Truth:
    """Converted (noise-free) states of every object over one window."""

    present: np.ndarray  # (O, T) bool
    pos: np.ndarray  # (O, T, 2) centre
    heading: np.ndarray  # (O, T)
    vel: np.ndarray  # (O, T, 2)


def convert_window(fcd: Fcd, start: int) -> Truth:
    """SUMO FCD steps ``start .. start + 109`` -> box centres, headings, velocities."""
    sl = slice(start, start + NUM_STEPS)
    x, y, ang, spd = fcd.x[:, sl], fcd.y[:, sl], fcd.angle[:, sl], fcd.speed[:, sl]
    present = np.isfinite(x) & np.isfinite(y) & np.isfinite(ang)
    lengths = np.array([TYPE_BY_ID[t].length for t in fcd.type_ids])[:, None]
    cx, cy, h = sumo_to_a2_pose(np.nan_to_num(x), np.nan_to_num(y), np.nan_to_num(ang), lengths)
    pos = np.stack([cx, cy], -1)
    vel = np.nan_to_num(spd)[..., None] * np.stack([np.cos(h), np.sin(h)], -1)
    for o, t in enumerate(fcd.type_ids):
        if t != "ped":
            continue
        for a, b in _runs(present[o]):
            p = smooth_pedestrian(np.stack([x[o, a:b], y[o, a:b]], -1))
            pos[o, a:b] = p
            if b - a >= 2:
                v = np.gradient(p, STEP, axis=0)
                vel[o, a:b] = v
                moving = np.hypot(v[:, 0], v[:, 1]) > 0.2
                hh = np.where(moving, np.arctan2(v[:, 1], v[:, 0]), h[o, a:b])
                h[o, a:b] = hh
    return Truth(present=present, pos=pos, heading=h, vel=vel)


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, end) of the maximal True runs of a 1-D mask."""
    m = np.concatenate([[False], mask, [False]]).astype(np.int8)
    d = np.diff(m)
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1)))


def _travel(pos: np.ndarray) -> float:
    return float(np.sum(np.hypot(*np.diff(pos, axis=0).T)))


def build_scene(
    fcd: Fcd, start: int, rng: np.random.Generator, settings: SceneSettings = SceneSettings()
) -> dict | None:
    """Chooses AV and focal track, applies perception and noise for the window at ``start``.

    Returns:
      None if the window has no usable AV or focal track, else {"tracks": list of dicts with
      id/type/category/steps (K,)/pos (K,2)/heading (K,)/vel (K,2)}, "av_path": (T, 2)}.
    """
    tr = convert_window(fcd, start)
    a2_types = [TYPE_BY_ID[t].a2_type for t in fcd.type_ids]
    vclass = [TYPE_BY_ID[t].vclass for t in fcd.type_ids]
    full = tr.present.all(axis=1)
    av_cand = [
        o for o in np.flatnonzero(full) if vclass[o] == "passenger" and _travel(tr.pos[o]) >= 20.0
    ]
    if not av_cand:
        return None
    av = int(av_cand[int(rng.integers(len(av_cand)))])
    rng_ = np.linalg.norm(tr.pos - tr.pos[av][None], axis=-1)  # (O, T)
    visible = tr.present & (rng_ <= settings.perception_range)
    # Random occlusion gaps (not for the AV).
    occl = np.zeros_like(visible)
    starts = rng.random(visible.shape) < settings.occlusion_rate
    for o, t in zip(*np.nonzero(starts)):
        occl[o, t : t + int(rng.integers(5, 31))] = True
    observed = visible & ~occl
    observed[av] = True
    focal_cand = [
        o
        for o in np.flatnonzero(visible.all(axis=1))
        if o != av and a2_types[o] in ("vehicle", "bus") and _travel(tr.pos[o]) >= 10.0
    ]
    if not focal_cand:
        return None
    focal = int(focal_cand[int(rng.integers(len(focal_cand)))])
    observed[focal] = True  # the focal track is present at all 110 steps

    corr = settings.noise_corr_time / STEP
    O = observed.shape[0]
    sig_pos = np.where(
        np.arange(O)[:, None] == av,
        settings.av_pos_noise,
        settings.pos_noise_base + settings.pos_noise_per_m * rng_,
    )
    noise_pos = _ar1(rng, (O, 2, NUM_STEPS), 1.0, corr).transpose(0, 2, 1) * sig_pos[..., None]
    hsig = np.array(
        [
            settings.ped_heading_noise if t == "pedestrian" else settings.heading_noise
            for t in a2_types
        ]
    )[:, None]
    noise_h = _ar1(rng, (O, NUM_STEPS), 1.0, corr) * hsig
    noise_v = _ar1(rng, (O, 2, NUM_STEPS), settings.vel_noise, corr).transpose(0, 2, 1)
    pos = tr.pos + noise_pos
    head = (tr.heading + noise_h + np.pi) % (2 * np.pi) - np.pi
    vel = tr.vel + noise_v

    tracks = []
    next_id = 10000 + int(rng.integers(0, 80000))
    order = sorted(range(O), key=lambda o: (o != av, o))
    for o in order:
        for a, b in _runs(observed[o]):
            if b - a < settings.min_track_steps and o not in (av, focal):
                continue
            whole = a == 0 and b == NUM_STEPS
            if o == av:
                tid, cat = "AV", 1
            else:
                tid = str(next_id)
                next_id += 1
                if o == focal:
                    cat = 3
                elif whole:
                    near = rng_[o, CURRENT] <= settings.scored_range
                    cat = 2 if (near and a2_types[o] in DYNAMIC_TYPES) else 1
                else:
                    cat = 0
            tracks.append(
                {
                    "id": tid,
                    "type": a2_types[o],
                    "category": cat,
                    "steps": np.arange(a, b),
                    "pos": pos[o, a:b],
                    "heading": head[o, a:b],
                    "vel": vel[o, a:b],
                    "sumo_id": fcd.ids[o],
                }
            )
    return {
        "tracks": tracks,
        "av_path": tr.pos[av],
        "av_sumo_id": fcd.ids[av],
        "focal_sumo_id": fcd.ids[focal],
    }


def write_scenario_parquet(
    path: pathlib.Path,
    scene: dict,
    scenario_id: str,
    city: str,
    start_time_s: float,
    map_id: int,
    slice_id: str,
) -> None:
    """Writes the A2 scenario parquet (columns and dtypes of ``A2_SCHEMA``, rows by track)."""
    tracks = scene["tracks"]
    focal = next(t["id"] for t in tracks if t["category"] == 3)
    steps = np.concatenate([t["steps"] for t in tracks])
    n = len(steps)
    rep = lambda key: np.concatenate([[t[key]] * len(t["steps"]) for t in tracks])
    start_ns = 1.6e18 + start_time_s * 1e9
    cols = {
        "observed": steps <= CURRENT,
        "track_id": rep("id"),
        "object_type": rep("type"),
        "object_category": rep("category").astype(np.int64),
        "timestep": steps.astype(np.int64),
        "position_x": np.concatenate([t["pos"][:, 0] for t in tracks]),
        "position_y": np.concatenate([t["pos"][:, 1] for t in tracks]),
        "heading": np.concatenate([t["heading"] for t in tracks]),
        "velocity_x": np.concatenate([t["vel"][:, 0] for t in tracks]),
        "velocity_y": np.concatenate([t["vel"][:, 1] for t in tracks]),
        "scenario_id": [scenario_id] * n,
        "start_timestamp": np.full(n, start_ns),
        "end_timestamp": np.full(n, start_ns + (NUM_STEPS - 1) * STEP * 1e9),
        "num_timestamps": np.full(n, NUM_STEPS, np.int64),
        "focal_track_id": [focal] * n,
        "city": [city] * n,
        "map_id": np.full(n, map_id, np.uint64),
        "slice_id": [slice_id] * n,
    }
    table = pa.table(
        {k: pa.array(v, type=A2_SCHEMA.field(k).type) for k, v in cols.items()}, schema=A2_SCHEMA
    )
    pq.write_table(table, path)
