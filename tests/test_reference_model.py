"""The shipped reference model (models/sumo-ref-s): it loads by name with its stored settings,
reproduces its model card's score on the real A2 scenario at the card's seed, and goal guidance
on it brings the focal agent to a goal (issue 17's trained-model test)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import shared_path

from epd_jax import checkpoint, guidance
from epd_jax import evaluate as ev
from epd_jax.config import replace

NAME = "sumo-ref-s"
A2_ID = "0a1e6f0a-1817-4a98-b02e-db8c9327d151"


@pytest.fixture(scope="module")
def model():
    return checkpoint.load_model(NAME)


@pytest.fixture(scope="module")
def card():
    return json.loads((checkpoint.MODELS_DIR / NAME / "card.json").read_text())


@pytest.fixture(scope="module")
def a2_record():
    from data_prep.priors import load_priors
    from data_prep.scene import prepare_scenario
    from epd_jax.schema import SceneSizes

    folder = shared_path("data", "real", "argoverse2", "motion_forecasting", A2_ID)
    rec, _ = prepare_scenario(
        folder, load_priors(shared_path("data", "priors"), "argoverse2"), SceneSizes()
    )
    return rec


def test_loads_by_name_with_its_settings(model, card):
    assert NAME in checkpoint.shipped_models()
    assert str(checkpoint.MODELS_DIR / NAME) in model.source
    got = model.config.to_dict()
    assert got == card["config"]  # the whole config, as the card states it
    assert model.config.model.prediction == "v" and model.config.model.x0_scale == 3.0
    assert model.num_params == card["parameters"]


def test_reproduces_the_card_score_on_the_a2_scenario(model, card, a2_record):
    """Same scene, seed, S and K as the card's evaluation: the same realism meta metric (the
    sampler's noise is drawn per agent, so padding and batch size do not change the samples)."""
    want = card["scores"]["a2"]["model"]
    ecfg = replace(model.config.eval, num_samples=32, ddim_steps=10, seed=0, wosac_config="2024")
    ms = ev.ModelSampler.for_eval(model, ecfg, 1, [a2_record])
    _, futs = ms([a2_record], 0)
    got = ev.score_futures(a2_record, futs[0], "2024")
    for field in ("realism_meta_metric", "min_ade"):
        assert got[field] == pytest.approx(want[field], abs=1e-5), field


def test_goal_guidance_reaches_the_goal(model, a2_record):
    """Goal 4 m to the left of the focal agent's logged 6 s position: the guided samples end
    within 1 m of it in >= 90 % of samples; unguided, the samples are not there already."""
    rec = a2_record
    f = int(rec["focal_index"])
    end_scene = np.asarray(rec["agent_y"], np.float64)[f, -1, :2]
    heading = float(np.asarray(rec["agent_y"])[f, -1, 2])
    goal_scene = end_scene + 4.0 * np.array([-np.sin(heading), np.cos(heading)])
    from epd_jax import geometry

    goal_global = geometry.from_frame(
        goal_scene, np.asarray(rec["global_origin"], np.float64), float(rec["global_theta"])
    )
    ecfg = replace(model.config.eval, num_samples=16, ddim_steps=10, seed=1)
    gcfg = guidance.GuidanceConfig(costs=("goal",), last_steps=3, inner_steps=5, max_step=2.0)
    spec = guidance.GuidanceSpec(
        gcfg, {"goal": 0.1}, goals=(guidance.Goal("focal", tuple(goal_global)),)
    )
    plain = ev.ModelSampler.for_eval(model, ecfg, 1, [rec])
    guided = ev.ModelSampler.for_eval(model, ecfg, 1, [rec], guidance=spec)

    def end_dist(sampler):
        raw, _ = sampler([rec], 0)
        return np.linalg.norm(raw["traj_scene"][0, :, f, -1] - goal_scene, axis=-1)

    d_plain, d_goal = end_dist(plain), end_dist(guided)
    assert np.mean(d_plain < 1.0) < 0.5, d_plain  # the goal is not where the model goes anyway
    assert np.mean(d_goal < 1.0) >= 0.9, d_goal
