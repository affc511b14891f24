"""The training cost measured on a run: the same figure the environment summed while the controller trained."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest
from repo_paths import MODELS

from cfdeploy.criteria.model_runs import ModelRuns
from cfdeploy.criteria.training_cost import training_cost
from cfdeploy.training.envs import EnvOptions, PlantEnv

NMP = MODELS / "nmp"


def env_cost(policy: Path) -> float:
    """The nominal step's cost as the training environment sums it, the ONNX policy acting on it."""
    env = PlantEnv("nmp", EnvOptions(random_references=False, noise=False, delay=False, randomise_parameters=False, initial_spread=0.0))
    obs, _ = env.reset(seed=0)
    session = ort.InferenceSession(str(policy))
    name = session.get_inputs()[0].name
    total = 0.0
    while True:
        physical = (obs.astype(np.float64) * env.obs_scale).astype(np.float32)
        obs, _, _, truncated, info = env.step(session.run(None, {name: physical[None]})[0].reshape(-1))
        total += info["cost"] * env.period_s
        if truncated:
            return total


def test_the_training_cost_of_a_run_is_what_the_environment_summed():
    cost = training_cost("nmp", ModelRuns(NMP / "td3.onnx", "nmp").result())
    assert cost is not None
    assert cost.J == pytest.approx(env_cost(NMP / "td3.onnx"), rel=5e-3)


def test_under_the_training_cost_a_response_that_never_overshoots_pays_for_its_lag():
    lqi_runs, ppo_runs = ModelRuns(NMP / "lqi.onnx", "nmp"), ModelRuns(NMP / "ppo.onnx", "nmp")
    lqi, ppo = training_cost("nmp", lqi_runs.result()), training_cost("nmp", ppo_runs.result())
    # The LQI does not overshoot: the integral of its error never comes back, and it pays for it every second.
    assert lqi_runs.metrics().overall["M_p"] < 0.5 and lqi.integral_e_end > 1.0
    # The shipped PPO overshoots (28 %) and returns the integral to zero: a fraction of the LQI's cost.
    assert ppo_runs.metrics().overall["M_p"] > 5 and abs(ppo.integral_e_end) < 0.1
    assert ppo.J < lqi.J / 10
