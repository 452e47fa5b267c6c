"""Waymo Sim Agents (WOSAC) realism metrics in JAX, plus conventional displacement metrics.

Public API:
  * ``MetricScene``, ``MetricResult``, ``make_metric_scene``, ``rollouts_from_joint_scenes``,
    ``a2_road_edges``, ``stack_scenes``, ``A2_BOXES`` (types.py; see its docstring for building a
    scene from WOMD or A2).
  * ``StepConfig``, ``WosacConfig``, ``get_config``, ``CONFIG_2024``, ``CONFIG_2025`` (config.py).
  * ``score_scenario``, ``make_scorer``, ``make_batch_scorer`` (wosac.py).
  * ``min_ade_fde``, ``coverage`` (displacement.py); registry ``get_metric``, ``metric_names``.
  * ``features``, ``estimators``: the building blocks.
"""

from epd_jax.metrics import displacement, estimators, features
from epd_jax.metrics import registry as _registry  # noqa: F401  (registers the displacement metrics)
from epd_jax.metrics.config import (
    CONFIG_2024,
    CONFIG_2025,
    HistogramSpec,
    StepConfig,
    WosacConfig,
    get_config,
)
from epd_jax.metrics.displacement import coverage, min_ade_fde
from epd_jax.metrics.types import (
    A2_BOXES,
    MetricResult,
    MetricScene,
    MetricSceneError,
    SubmissionError,
    a2_road_edges,
    get_metric,
    make_metric_scene,
    metric_names,
    register_metric,
    rollouts_from_joint_scenes,
    stack_scenes,
)
from epd_jax.metrics.wosac import check_inputs, make_batch_scorer, make_scorer, score_scenario

__all__ = [
    "A2_BOXES",
    "CONFIG_2024",
    "CONFIG_2025",
    "HistogramSpec",
    "MetricResult",
    "MetricScene",
    "MetricSceneError",
    "StepConfig",
    "SubmissionError",
    "WosacConfig",
    "a2_road_edges",
    "check_inputs",
    "coverage",
    "displacement",
    "estimators",
    "features",
    "get_config",
    "get_metric",
    "make_batch_scorer",
    "make_metric_scene",
    "make_scorer",
    "metric_names",
    "min_ade_fde",
    "register_metric",
    "rollouts_from_joint_scenes",
    "score_scenario",
    "stack_scenes",
]
