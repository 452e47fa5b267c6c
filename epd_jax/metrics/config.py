"""WOSAC metric configurations (metrics-and-formats-notes WOSAC §8, §9) and step layouts (metrics-and-formats-notes WOSAC §12, reference-notes §9.4)."""

from __future__ import annotations

import dataclasses

import numpy as np

HISTOGRAM_FEATURES = (
    "linear_speed",
    "linear_acceleration",
    "angular_speed",
    "angular_acceleration",
    "distance_to_nearest_object",
    "time_to_collision",
    "distance_to_road_edge",
)
BERNOULLI_FEATURES = ("collision_indication", "offroad_indication", "traffic_light_violation")
FEATURES = (
    "linear_speed",
    "linear_acceleration",
    "angular_speed",
    "angular_acceleration",
    "distance_to_nearest_object",
    "collision_indication",
    "time_to_collision",
    "distance_to_road_edge",
    "offroad_indication",
    "traffic_light_violation",
)
BUCKETS = {
    "kinematic_metrics": (
        "linear_speed",
        "linear_acceleration",
        "angular_speed",
        "angular_acceleration",
    ),
    "interactive_metrics": (
        "distance_to_nearest_object",
        "collision_indication",
        "time_to_collision",
    ),
    "map_based_metrics": ("distance_to_road_edge", "offroad_indication", "traffic_light_violation"),
}


@dataclasses.dataclass(frozen=True)
class StepConfig:
    """Scenario time layout: ``current_index`` c, ``n_sim`` F simulated steps, ``n_total`` T steps.

    History is t = 0..c, simulated steps t = c+1..T-1 (so T = c + 1 + F).
    """

    current_index: int = 10
    n_sim: int = 80
    n_total: int = 91
    dt: float = 0.1

    def __post_init__(self):
        if self.current_index + 1 + self.n_sim != self.n_total:
            raise ValueError(
                f"StepConfig: current_index + 1 + n_sim = "
                f"{self.current_index + 1 + self.n_sim} != n_total {self.n_total}"
            )

    @classmethod
    def womd(cls) -> "StepConfig":
        return cls(10, 80, 91)

    @classmethod
    def a2(cls) -> "StepConfig":
        return cls(49, 60, 110)

    @classmethod
    def womd_homogenized(cls) -> "StepConfig":
        return cls(49, 41, 91)


@dataclasses.dataclass(frozen=True)
class HistogramSpec:
    min: float
    max: float
    bins: int

    def edges(self) -> np.ndarray:
        """(bins + 1,) float32 edges as the reference builds them (metrics-and-formats-notes WOSAC §5.1, §8): the step is
        (f32(max) - f32(min)) / K in float32, which reproduces the listed edge values bit for bit."""
        step = (np.float32(self.max) - np.float32(self.min)) / np.float32(self.bins)
        e = np.float32(self.min) + np.arange(self.bins, dtype=np.float32) * step
        return np.concatenate([e, np.array([self.max], np.float32)]).astype(np.float32)


@dataclasses.dataclass(frozen=True)
class WosacConfig:
    """One challenge configuration.

    Attributes:
      name: "2024" or "2025".
      histograms: feature -> HistogramSpec (all with independent timesteps).
      weights: feature -> meta-metric weight (float32 values, not renormalised).
      hist_alpha: histogram pseudocount (0.1).
      bernoulli_alpha: Bernoulli pseudocount (0.001, the proto default).
      traffic_light: compute the traffic-light feature and its bucket membership.
      ttc_vehicles_only: 2025 scores TTC only on vehicle evaluated objects.
    """

    name: str
    histograms: tuple
    weights: tuple
    hist_alpha: float = 0.1
    bernoulli_alpha: float = 0.001
    traffic_light: bool = False
    ttc_vehicles_only: bool = False

    def hist(self, feature: str) -> HistogramSpec:
        return dict(self.histograms)[feature]

    def weight(self, feature: str) -> float:
        return float(np.float32(dict(self.weights)[feature]))

    @property
    def features(self) -> tuple:
        return FEATURES if self.traffic_light else FEATURES[:-1]


_HIST_2024 = (
    ("linear_speed", HistogramSpec(0.0, 25.0, 10)),
    ("linear_acceleration", HistogramSpec(-12.0, 12.0, 11)),
    ("angular_speed", HistogramSpec(-0.628, 0.628, 11)),
    ("angular_acceleration", HistogramSpec(-3.14, 3.14, 11)),
    ("distance_to_nearest_object", HistogramSpec(-5.0, 40.0, 10)),
    ("time_to_collision", HistogramSpec(0.0, 5.0, 10)),
    ("distance_to_road_edge", HistogramSpec(-20.0, 40.0, 10)),
)

CONFIG_2024 = WosacConfig(
    name="2024",
    histograms=_HIST_2024,
    weights=(
        ("linear_speed", 0.05),
        ("linear_acceleration", 0.05),
        ("angular_speed", 0.05),
        ("angular_acceleration", 0.05),
        ("distance_to_nearest_object", 0.10),
        ("collision_indication", 0.25),
        ("time_to_collision", 0.10),
        ("distance_to_road_edge", 0.10),
        ("offroad_indication", 0.25),
    ),
)

CONFIG_2025 = WosacConfig(
    name="2025",
    histograms=_HIST_2024,
    weights=(
        ("linear_speed", 0.05),
        ("linear_acceleration", 0.05),
        ("angular_speed", 0.05),
        ("angular_acceleration", 0.05),
        ("distance_to_nearest_object", 0.10),
        ("collision_indication", 0.25),
        ("time_to_collision", 0.10),
        ("distance_to_road_edge", 0.05),
        ("offroad_indication", 0.25),
        ("traffic_light_violation", 0.05),
    ),
    traffic_light=True,
    ttc_vehicles_only=True,
)

CONFIGS = {"2024": CONFIG_2024, "2025": CONFIG_2025}


def get_config(name: str) -> WosacConfig:
    """Returns the named configuration. The 2023 (legacy) config is not implemented: its kinematics,
    box and road-edge rules differ (metrics-and-formats-notes WOSAC §9) and the paper uses 2024."""
    if name not in CONFIGS:
        raise KeyError(f"unknown WOSAC config {name!r}; available: {sorted(CONFIGS)}")
    return CONFIGS[name]
