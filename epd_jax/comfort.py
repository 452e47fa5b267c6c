"""Comfort bounds of human driving, shared by the kinematics figures (``epd_jax.plots``) and the
comfort guidance cost (``epd_jax.guidance_costs``); no dependencies, so neither pulls the other's.

Source: the comfort bounds of the nuPlan planning benchmark's ``ego_is_comfortable`` metric
(nuPlan devkit, Motional 2021; reused unchanged by NAVSIM's PDM comfort metrics), set from human
expert driving. Ego-vehicle bounds: for pedestrians and cyclists only a reference.
"""

AGGRESSIVE_BANDS = {
    "lon_accel": (-4.05, 2.40),  # m/s^2, nuPlan ego_is_comfortable
    "lon_jerk": (-4.13, 4.13),  # m/s^3, nuPlan ego_is_comfortable
    "yaw_rate": (-0.95, 0.95),  # rad/s, nuPlan ego_is_comfortable
}
