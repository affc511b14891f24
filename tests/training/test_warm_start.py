"""Warm start from the LQI (``cfdeploy train --warm-start lqi``).

The actor first imitates the LQI on demonstrations flown in the training
environment, the critic learns while the actor is held, then the training
goes on (TD-MPC2: the demonstrations are its seed data, its prior cloned to
the LQI through the pretraining and the hold). What a user sees: a policy that flies as the LQI does before the
algorithm has moved it, a card that says how it began, a held actor that
really is held, and the warm start measured but never exported by
``--select-by``.
"""

from __future__ import annotations

import json

import numpy as np
import onnxruntime as ort
import pytest
import torch
from cli_helpers import assert_one_line_error, cfdeploy

from cfdeploy.training.envs import EnvOptions, PlantEnv
from cfdeploy.training.settings import FAST, TrainSettings
from cfdeploy.training.tdmpc2 import Agent, TdMpc2Sizes, TdMpc2Training
from cfdeploy.training.tdmpc2.train import LqiLabels
from cfdeploy.training.train import train
from cfdeploy.training.warm_start import WarmStart, demonstrations, lqi_gains


def _actions(path, observations):
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    name = session.get_inputs()[0].name
    return np.array([session.run(None, {name: o.reshape(1, -1)})[0].reshape(-1)[0] for o in observations])


def _lqi_observations(plant: str, episodes: int = 4):
    """Physical observations the LQI meets in the plant's training environment, and its commands there."""
    env = PlantEnv(plant, EnvOptions(action_repeat=4 if plant == "crazyflie" else 1))
    demos = demonstrations(env, WarmStart(episodes=episodes, noise=0.0), 0.99, seed=7)
    physical = (demos.obs * env.obs_scale).astype(np.float32)
    return physical[::5], demos.label[::5], env.plant_spec.u_bounds


def test_the_demonstrations_are_the_lqi_flying_the_training_environment():
    env = PlantEnv("crazyflie", EnvOptions(action_repeat=4))
    demos = demonstrations(env, WarmStart(episodes=2, noise=0.3), 0.99, seed=1)
    gains = lqi_gains("crazyflie", [o.name for o in env.obs_spec])
    assert gains[0] == 0.0 and gains[-1] > 0  # the LQI does not look at e; a positive integral asks for thrust
    expected = np.clip((demos.obs * env.obs_scale) @ gains, -0.2, 0.2)
    assert np.allclose(demos.label, expected, atol=1e-6)
    n = len(demos.obs) // 2
    assert np.allclose(demos.sent[:n], demos.label[:n])  # the first episode clean, the second explores
    assert np.abs(demos.sent[n:] - demos.label[n:]).max() > 1e-3
    # The LQI holds the training's references: late in each episode the error is small.
    assert np.abs(demos.obs[n - 20:n, 0]).max() * env.obs_scale[0] < 0.05


@pytest.mark.train
@pytest.mark.parametrize("algo", ["td3", "ppo"])
def test_a_warm_started_policy_flies_as_the_lqi_until_the_actor_is_let_go(tmp_path, algo):
    out = tmp_path / algo
    proc = cfdeploy("train", "--plant", "crazyflie", "--algo", algo, "--fast", "--steps", 600, "--warm-start", "lqi",
                    "--warm-start-hold", 600, "--out", out)
    assert proc.returncode == 0, proc.stderr
    observations, lqi, (low, high) = _lqi_observations("crazyflie")
    policy = _actions(out / f"{algo}.onnx", observations)
    # Behaviour cloning fits the LQI's command to a few per cent of the thrust range on the states it flies.
    assert np.sqrt(np.mean((policy - lqi) ** 2)) < 0.03 * (high - low)
    record = json.loads((out / f"{algo}.train.json").read_text())
    warm = record["warm_start"]
    assert warm["controller"] == "lqi" and warm["hold_steps"] == 600 and warm["transitions"] > 1000
    run = cfdeploy("inspect", out / f"{algo}.onnx")
    assert run.returncode == 0 and "warm_start" in run.stdout
    if algo == "ppo":
        return
    # The held actor did not move while the critic learnt: a training with the actor let go at once moves it.
    free = tmp_path / "free"
    proc = cfdeploy("train", "--plant", "crazyflie", "--algo", algo, "--fast", "--steps", 600, "--warm-start", "lqi",
                    "--warm-start-hold", 0, "--out", free)
    assert proc.returncode == 0, proc.stderr
    moved = _actions(free / f"{algo}.onnx", observations)
    assert np.abs(moved - policy).max() > 1e-4


def test_tdmpc2s_clone_targets_are_the_lqis_commands_normalised():
    env = PlantEnv("crazyflie", EnvOptions(action_repeat=4))
    demos = demonstrations(env, WarmStart(episodes=2, noise=0.3), 0.99, seed=2)
    labels = LqiLabels(env)
    expected = np.clip((demos.label - labels.mid) / labels.half, -0.995, 0.995)
    assert np.allclose(labels(torch.as_tensor(demos.obs)).numpy().reshape(-1), expected, atol=1e-5)


@pytest.mark.slow
def test_a_tdmpc2_clone_update_fits_the_prior_and_leaves_the_q_step_to_the_model():
    sizes = TdMpc2Sizes(latent_dim=16, hidden_dim=32, num_q=2, num_samples=16, num_elites=4, num_pi_trajs=4)
    agent = Agent(3, 1, sizes, TdMpc2Training(batch_size=16))
    agent.seed(0)
    obs, action, reward = torch.randn(sizes.horizon + 1, 16, 3), torch.rand(sizes.horizon, 16, 1) * 2 - 1, torch.randn(sizes.horizon, 16, 1)
    target = torch.full((sizes.horizon + 1, 16, 1), 0.5)
    first = agent.update(obs, action, reward, clone=target)
    assert "clone" in first and "pi" not in first
    for _ in range(100):
        last = agent.update(obs, action, reward, clone=target)
    assert last["clone"] < 0.1 * first["clone"]
    scale = float(agent.scale.value)  # the Q-maximising step (which tracks Q's scale) did not run
    assert "pi" in agent.update(obs, action, reward) and float(agent.scale.value) != scale


@pytest.mark.train
def test_a_warm_started_tdmpc2_prior_flies_as_the_lqi(tmp_path):
    out = tmp_path / "tdmpc2"
    # Fewer demonstrations and pretraining updates than the defaults (40, 4000): the smallest warm start that fits.
    warm = {"controller": "lqi", "hold_steps": 300, "episodes": 6, "fit_steps": 600}
    settings = FAST.apply(TrainSettings(plant="crazyflie", algo="tdmpc2", env={"random_references": True}, warm_start=warm), 300)
    result = train(settings, out)
    observations, lqi, (low, high) = _lqi_observations("crazyflie")
    prior = _actions(result.onnx_path, observations)
    # The prior, cloned before and through the hold, commands what the LQI does on the states it flies.
    assert np.sqrt(np.mean((prior - lqi) ** 2)) < 0.03 * (high - low)
    record = json.loads(result.config_path.read_text())
    assert record["settings"]["optimisation"]["seed_steps"] == 0  # the demonstrations were the seed data
    ws = record["warm_start"]
    assert ws["controller"] == "lqi" and ws["hold_steps"] == 300 and ws["transitions"] == 6 * 500
    assert ws["fit_mse"] < 0.01 and ws["demonstration_mean_return"] < 0 and ws["prior_vs_lqi"][0][0] == 0
    assert "clone" in record["final_losses"]  # the training's 300 steps were all held
    run = cfdeploy("inspect", result.onnx_path)
    assert run.returncode == 0 and "warm_start" in run.stdout


@pytest.mark.train
def test_select_by_measures_the_warm_start_and_never_exports_it(tmp_path):
    out = tmp_path / "sel"
    proc = cfdeploy("train", "--plant", "nmp", "--algo", "td3", "--fast", "--steps", 1500, "--warm-start", "lqi",
                    "--warm-start-hold", 500, "--select-by", "acceptance", "--select-every", 500, "--out", out)
    assert proc.returncode == 0, proc.stderr
    selection = json.loads((out / "td3.train.json").read_text())["selection"]
    steps = [(c["step"], c["candidate"]) for c in selection["checkpoints"]]
    assert steps == [(0, False), (500, False), (1000, True), (1500, True)]  # within the hold: the clone, not a candidate
    assert selection["best_step"] in (1000, 1500) and "the warm start, not a candidate" in proc.stderr
    accepted = cfdeploy("models", "accept", out / "td3.onnx")
    assert accepted.returncode == 0, accepted.stdout


@pytest.mark.parametrize("algo, args, words", [
    ("td3", ["--warm-start", "pid"], ["--warm-start", "pid", "lqi"]),
    ("tdmpc2", ["--warm-start", "lqi", "--warm-start-hold", "-1"], ["--warm-start", "negative"]),
    ("td3", ["--warm-start", "lqi", "--warm-start-hold", "-1"], ["--warm-start", "negative"]),
    ("td3", ["--warm-start", "lqi", "--warm-start-hold", "100", "--select-by", "acceptance"], ["--warm-start-hold", "--select-by"]),
    ("td3", ["--warm-start-hold", "100"], ["--warm-start-hold", "--warm-start lqi"]),
])
def test_bad_warm_start_options_are_one_line(tmp_path, algo, args, words):
    proc = cfdeploy("train", "--plant", "crazyflie", "--algo", algo, "--steps", 100, *args, "--out", tmp_path / "x")
    assert_one_line_error(proc, *words)


@pytest.mark.parametrize("algo, saved", [("td3", "td3.zip"), ("tdmpc2", "tdmpc2.pt")])
def test_warm_start_and_init_together_are_refused(tmp_path, algo, saved):
    saved = tmp_path / saved
    saved.write_bytes(b"not a model")
    proc = cfdeploy("train", "--plant", "crazyflie", "--algo", algo, "--steps", 100, "--warm-start", "lqi", "--init", saved,
                    "--out", tmp_path / "x")
    assert_one_line_error(proc, "--warm-start", "--init")
