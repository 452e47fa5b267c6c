"""``MetricScene`` from a parsed WOMD ``Scenario`` message (WOSAC.md §2-§4), numpy, outside jit.

Works with any protobuf object with the WOMD field names (``data_prep.waymo.read_scenarios``
yields them). Positions are cast to float32 exactly as the reference does.
"""

from __future__ import annotations

import numpy as np

from epd_jax.metrics.config import StepConfig
from epd_jax.metrics.types import MetricScene, MetricSceneError, make_metric_scene

SURFACE_STREET = 2


def metric_scene_from_scenario(msg, steps: StepConfig = StepConfig.womd(), *,
                               n_agents: int | None = None, where: str = "scenario") -> MetricScene:
    """Builds the MetricScene of a WOMD scenario.

    Args:
      msg: a ``Scenario`` message (91 steps).
      steps: ``StepConfig.womd()`` (native) or ``StepConfig.womd_homogenized()`` (c = 49); in the
        latter evaluated agents not valid at step 49 are dropped (they cannot be sim agents).
      n_agents: pad the agent axis.
      where: name used in error messages.

    Returns:
      MetricScene (numpy).
    """
    n = len(msg.tracks)
    t = len(msg.tracks[0].states) if n else 0
    if t != steps.n_total:
        raise MetricSceneError(f"{where}: {t} steps per track, expected {steps.n_total}")
    st = np.zeros((n, t, 8), np.float32)
    valid = np.zeros((n, t), bool)
    for i, tr in enumerate(msg.tracks):
        for k, s in enumerate(tr.states):
            st[i, k] = (s.center_x, s.center_y, s.center_z, s.heading, s.length, s.width, s.height, 0)
            valid[i, k] = s.valid
    c = steps.current_index
    eval_mask = np.zeros(n, bool)
    eval_mask[msg.sdc_track_index] = True
    for ttp in msg.tracks_to_predict:
        eval_mask[ttp.track_index] = True
    eval_mask &= valid[:, c]
    edges, lanes, lane_ids = [], [], []
    for f in msg.map_features:
        kind = f.WhichOneof("feature_data")
        if kind == "road_edge":
            edges.append(np.asarray([(p.x, p.y, p.z) for p in f.road_edge.polyline],
                                    np.float32).reshape(-1, 3))
        elif kind == "lane" and f.lane.type == SURFACE_STREET:
            lanes.append(np.asarray([(p.x, p.y) for p in f.lane.polyline], np.float32).reshape(-1, 2))
            lane_ids.append(f.id)
    signals = [{ls.lane: (ls.state, ls.stop_point.x, ls.stop_point.y) for ls in dms.lane_states}
               for dms in msg.dynamic_map_states]
    if signals and len(signals) != t:
        raise MetricSceneError(f"{where}: {len(signals)} dynamic map states, expected {t}")
    return make_metric_scene(
        xyzh=st[..., :4], valid=valid, box=st[:, c, 4:7],
        object_type=np.array([tr.object_type for tr in msg.tracks], np.int32),
        object_id=np.array([tr.id for tr in msg.tracks], np.int32), eval_mask=eval_mask,
        current_index=c, road_edges=edges, lanes=lanes, lane_ids=lane_ids,
        signals=signals or None, n_agents=n_agents)
