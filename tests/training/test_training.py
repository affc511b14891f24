"""Training: the environments, the export to ONNX and its parity with predict(), and `cfdeploy train`.

Trainings here are as short as the code allows (they test the pipeline, not
the policy), and each is shared by the tests of its algorithm.
"""

from __future__ import annotations

import json
import warnings

import gymnasium
import numpy as np
import pytest
from cli_helpers import assert_one_line_error, cfdeploy
from gymnasium.utils.env_checker import check_env

from cfdeploy import __version__
from cfdeploy.controllers.onnx_policy import OnnxController
from cfdeploy.runtime.observation import ObservationBuilder
from cfdeploy.training.config import TRAINING, observation_scale, observation_spec
from cfdeploy.training.envs import ENV_IDS, EnvOptions, PlantEnv
from cfdeploy.training.export import PARITY_SAMPLES, PARITY_TOLERANCE
from cfdeploy.training.settings import TrainSettings
from cfdeploy.training.train import train
from sim.plants import PLANTS, make_plant

# Only advice that does not apply here may pass check_env: the observations are physical errors and
# states (unbounded) and the actions physical commands (the algorithms rescale them themselves).
ADVISORY = ("observation space minimum value is -infinity", "observation space maximum value is infinity",
            "we recommend using a symmetric and normalized space")
# torch's ONNX exporter warns about its own internals (treespec); nothing of ours.
pytestmark = pytest.mark.filterwarnings("ignore:.*LeafSpec.*:FutureWarning")
QUIET = EnvOptions(random_references=False, noise=False, delay=False, randomise_parameters=False)


# -- the environments -------------------------------------------------------------------------------


@pytest.mark.parametrize("plant", list(ENV_IDS))
def test_gymnasium_env_checker_passes(plant):
    env = gymnasium.make(ENV_IDS[plant])
    assert env.unwrapped.plant_name == plant
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped, skip_render_check=True)
    complaints = [str(w.message) for w in caught if not any(a in str(w.message) for a in ADVISORY)]
    assert not complaints


@pytest.mark.parametrize("plant", list(PLANTS))
def test_episode_ends_by_truncation_at_the_time_limit(plant):
    env = PlantEnv(plant)  # training options: random references, noise, delay, parameters
    env.reset(seed=3)
    n = int(round(TRAINING[plant].episode_s / PLANTS[plant].spec.period_s))
    for k in range(n):
        _, _, terminated, truncated, _ = env.step(np.zeros(1, dtype=np.float32))
        assert terminated is False
        assert truncated is (k == n - 1), k


def test_divergence_cuts_the_episode_short_as_a_truncation():
    env = PlantEnv("crazyflie", QUIET)
    env.reset(seed=0)
    for k in range(1000):  # full thrust: 7 m/s^2 up, out of the divergence bound within 2 s
        _, _, terminated, truncated, _ = env.step(np.array([0.2], dtype=np.float32))
        assert terminated is False
        if truncated:
            break
    assert truncated and k < 300


def linear_equilibrium(plant: str, reference: float) -> tuple[np.ndarray, float]:
    """x_ss, u_ss with A x + B u = 0 and C x = reference, from the plant's LinearModel."""
    model = make_plant(plant).linearize()
    n = model.A.shape[0]
    M = np.block([[model.A, model.B.reshape(n, 1)], [model.C.reshape(1, n), np.zeros((1, 1))]])
    solution = np.linalg.solve(M, np.r_[np.zeros(n), reference])
    return solution[:n], float(solution[n])


@pytest.mark.parametrize("plant", list(PLANTS))
def test_reward_is_the_normalised_quadratic_cost_and_observation_is_the_loops(plant):
    spec = PLANTS[plant].spec
    training = TRAINING[plant]
    dt, r = spec.period_s, spec.step_reference
    env = PlantEnv(plant, EnvOptions(random_references=False, noise=False, delay=False, randomise_parameters=False,
                                     initial_spread=0.3))
    obs, _ = env.reset(seed=11)
    Q = np.asarray(spec.Q, dtype=float)
    x_ss, u_ss = linear_equilibrium(plant, r)
    scale = np.asarray(observation_scale(spec))
    builder = ObservationBuilder(observation_spec(spec), "y", dt)  # the loop's builder, the card's spec
    plant_now = env.plant.unwrapped
    x = plant_now.x
    assert np.any(x != 0)  # a known, non-trivial initial state
    y = plant_now.signals_true()["y"]
    integral = float(np.clip((r - y) * dt, -training.integral_clip, training.integral_clip))
    want_obs = np.r_[r - y, x, integral] / scale
    assert np.allclose(obs, want_obs, rtol=1e-6, atol=1e-7)
    assert np.array_equal(obs, (np.asarray(builder.build(plant_now.signals(), r, 0.0)) / scale).astype(np.float32))

    rng = np.random.default_rng(5)
    low, high = spec.u_bounds
    for k in range(1, 30):
        u = float(np.float32(rng.uniform(0.3 * low, 0.3 * high)))
        obs, reward, _, _, _ = env.step(np.array([u], dtype=np.float32))
        x = plant_now.x
        y = plant_now.signals_true()["y"]
        integral = float(np.clip(integral + (r - y) * dt, -training.integral_clip, training.integral_clip))
        x_tilde = np.r_[x - x_ss, integral]
        cost = x_tilde @ np.diag(Q) @ x_tilde + spec.R * (u - u_ss) ** 2
        assert cost * dt / r**2 < 10.0  # below the env's cap on one step's cost
        assert reward == pytest.approx(-cost * dt / r**2, rel=1e-9, abs=1e-15), k
        assert np.allclose(obs, np.r_[r - y, x, integral] / scale, rtol=1e-6, atol=1e-7), k
        built = builder.build(plant_now.signals(), r, k * dt)
        assert np.array_equal(obs, (np.asarray(built) / scale).astype(np.float32)), k


def test_random_references_vary_and_include_multistep_episodes():
    env = PlantEnv("nmp")
    low, high = TRAINING["nmp"].reference_range
    first, levels = set(), []
    for i in range(20):
        env.reset(seed=100 + i)
        first.add(float(env.refs[0]))
        values = np.unique(env.refs)
        levels.append(len(values))
        assert np.all((env.refs >= low) & (env.refs <= high))
        assert len(values) <= env.options.max_reference_changes + 1
    assert len(first) >= 15
    assert max(levels) > 1 and min(levels) >= 1
    fixed = PlantEnv("nmp", EnvOptions(random_references=False))
    for i in range(3):
        fixed.reset(seed=i)
        assert np.all(fixed.refs == PLANTS["nmp"].spec.step_reference)


def test_crazyflie_mass_is_randomised_within_20_percent():
    env = PlantEnv("crazyflie")
    nominal = make_plant("crazyflie").parameters()["m"]
    masses = []
    for i in range(40):
        env.reset(seed=i)
        masses.append(env.plant.unwrapped.parameters()["m"])
    masses = np.asarray(masses) / nominal
    assert np.all((masses >= 0.8) & (masses <= 1.2))
    assert masses.max() - masses.min() > 0.2  # it does vary
    env = PlantEnv("crazyflie", EnvOptions(randomise_parameters=False))
    env.reset(seed=1)
    assert env.plant.unwrapped.parameters()["m"] == nominal


def first_observations(seed: int, n: int = 50) -> np.ndarray:
    env = gymnasium.make(ENV_IDS["crazyflie"])  # every randomisation on
    obs, _ = env.reset(seed=seed)
    out = [obs]
    for k in range(n - 1):
        obs, *_ = env.step(np.array([0.05 * np.sin(0.1 * k)], dtype=np.float32))
        out.append(obs)
    return np.asarray(out)


def test_env_is_reproducible_from_its_seed():
    a, b = first_observations(42), first_observations(42)
    assert a.shape == (50, 4) and np.array_equal(a, b)
    assert not np.array_equal(a, first_observations(43))


# -- training and export ----------------------------------------------------------------------------


def sb3_model(result, algo: str, plant: str):
    """The trained stable-baselines3 model from <algo>.zip, loaded as a user would, for predict()."""
    from cfdeploy.training.sb3_models import algorithm_class

    return algorithm_class(algo).load(result.onnx_path.with_suffix(".zip"), device="cpu")


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """One short training per algorithm on the NMP plant, on first use."""
    cache = {}
    settings = {
        "td3": TrainSettings(plant="nmp", algo="td3", steps=1500, learning_starts=500),
        "ppo": TrainSettings(plant="nmp", algo="ppo", steps=2048, ppo_n_steps=512),
        "ddpg": TrainSettings(plant="nmp", algo="ddpg", steps=1000, learning_starts=500),
    }

    def get(algo: str):
        if algo not in cache:
            result = train(settings[algo], tmp_path_factory.mktemp(algo))
            cache[algo] = (settings[algo], result, sb3_model(result, algo, "nmp"))
        return cache[algo]

    return get


@pytest.mark.parametrize("algo", ["td3", "ppo", "ddpg"])
@pytest.mark.train
def test_export_matches_predict_and_clips_inside_the_graph(trained, algo):
    settings, result, model = trained(algo)
    spec = PLANTS["nmp"].spec
    controller = OnnxController(result.onnx_path, spec)
    card = controller.card

    # The card says how it was trained and how well the export matched predict().
    assert card.plant == "nmp" and card.algorithm == algo
    assert card.observations == observation_spec(spec)
    assert card.export["obs_scale"] == list(observation_scale(spec))
    assert (card.action.low, card.action.high) == spec.u_bounds and card.period_s == spec.period_s
    assert card.cost == {"Q": list(spec.Q), "R": spec.R}
    assert card.export["parity_samples"] == PARITY_SAMPLES == 10_000
    assert 0.0 <= card.export["parity_max_abs_error"] < PARITY_TOLERANCE <= 1e-5
    assert card.export["parity_max_abs_error"] == result.parity_error
    training = card.training
    assert training["steps"] == settings.steps and training["seed"] == settings.seed == 0
    assert training["wall_time_s"] > 0
    assert training["wall_time_s"] == pytest.approx(result.wall_time_s, abs=0.051)  # the card rounds to 0.1 s
    assert training["code_version"].startswith(__version__)
    recorded = json.loads(result.config_path.read_text())
    assert recorded["parity_max_abs_error"] == result.parity_error and recorded["steps"] == settings.steps

    # Fresh observations, wider than training's: predict() on scaled ones, the graph on physical ones.
    scale = np.asarray(observation_scale(spec))
    scaled = np.random.default_rng(7).normal(0.0, 2.0, size=(500, len(scale))).astype(np.float32)
    expected = model.predict(scaled, deterministic=True)[0].reshape(-1).astype(np.float64)
    got = np.array([controller.act(row) for row in scaled.astype(np.float64) * scale])
    assert np.max(np.abs(got - expected)) < 1e-5
    assert np.all((got >= spec.u_bounds[0]) & (got <= spec.u_bounds[1]))

    # Far outside: the action is exactly at a bound, as predict() makes it.
    low, high = (float(np.float32(b)) for b in spec.u_bounds)
    for i in range(len(scale)):
        for sign in (1.0, -1.0):
            obs = np.zeros(len(scale))
            obs[i] = sign * 1e6 * scale[i]
            u = controller.act(obs)
            assert u in (low, high), (i, sign, u)
            predicted = model.predict((obs / scale).astype(np.float32), deterministic=True)[0]
            assert u == pytest.approx(float(predicted[0]), abs=1e-6)


@pytest.mark.train
def test_same_seed_gives_a_bitwise_identical_policy(trained, tmp_path):
    settings, first, _ = trained("ppo")
    second = train(settings, tmp_path / "again")
    spec = PLANTS["nmp"].spec
    a, b = OnnxController(first.onnx_path, spec), OnnxController(second.onnx_path, spec)
    scale = np.asarray(observation_scale(spec))
    observations = np.random.default_rng(3).normal(0.0, 1.0, size=(300, len(scale))) * scale
    out_a = np.array([a.act(o) for o in observations])
    out_b = np.array([b.act(o) for o in observations])
    assert np.array_equal(out_a, out_b)
    assert len(np.unique(out_a)) > 100  # a policy that depends on its input, not a constant
    assert second.parity_error == first.parity_error


@pytest.mark.train
def test_an_export_missing_the_gate_by_float32_rounding_computes_in_float64(trained, tmp_path, monkeypatch):
    """A rudder of 20 degrees has a float32 resolution of 2e-6: wide actors miss 1e-5 by rounding alone."""
    import shutil

    from cfdeploy.training import export
    from cfdeploy.training.train import export_saved

    _, result, model = trained("td3")
    float32_error = result.parity_error
    assert float32_error > 0.0  # float32 graphs and torch round differently: the gate measures something
    for suffix in (".zip", ".train.json"):
        shutil.copy(result.onnx_path.with_suffix(suffix), tmp_path / f"td3{suffix}")
    # A gate this float32 graph misses, by far less than 1e-4 of the action range.
    monkeypatch.setattr(export, "PARITY_TOLERANCE", float32_error)
    again = export_saved(tmp_path / "td3.zip")
    spec = PLANTS["nmp"].spec
    controller = OnnxController(again.onnx_path, spec)
    card = controller.card
    assert card.export["precision"] == "float64"
    assert card.export["float32_graph_parity_max_abs_error"] == float32_error
    assert again.parity_error == card.export["parity_max_abs_error"] < float32_error
    assert card.export["predict_float32_max_abs_deviation"] < 1e-5
    # It is still the trained policy, run by the same runtime (float32 in): predict() agrees to float32.
    scale = np.asarray(observation_scale(spec))
    scaled = np.random.default_rng(11).normal(0.0, 1.0, size=(200, len(scale))).astype(np.float32)
    expected = model.predict(scaled, deterministic=True)[0].reshape(-1)
    got = np.array([controller.act(row) for row in scaled.astype(np.float64) * scale])
    assert np.max(np.abs(got - expected)) < 1e-5

    # A graph that is wrong, not imprecise, still fails: the rounding check is not a back door.
    monkeypatch.setattr(export, "ROUNDING_SHARE", float32_error / 2 / (spec.u_bounds[1] - spec.u_bounds[0]))
    proc = cfdeploy("models", "export", tmp_path / "td3.zip")
    assert_one_line_error(proc, "parity error", exit_code=1, match_case=True)


@pytest.mark.train
def test_models_export_exports_a_saved_training_again(trained, tmp_path):
    import shutil

    _, result, _ = trained("ppo")
    for suffix in (".zip", ".train.json"):
        shutil.copy(result.onnx_path.with_suffix(suffix), tmp_path / f"ppo{suffix}")
    proc = cfdeploy("models", "export", tmp_path / "ppo.zip")
    assert proc.returncode == 0, proc.stderr
    again = OnnxController(tmp_path / "ppo.onnx", PLANTS["nmp"].spec)
    first = OnnxController(result.onnx_path, PLANTS["nmp"].spec)
    assert again.card.export["precision"] == "float32"
    observations = np.random.default_rng(5).normal(0.0, 1.0, size=(100, len(again.card.observations)))
    assert [again.act(o) for o in observations] == [first.act(o) for o in observations]

    (tmp_path / "broken.zip").write_bytes(b"not a zip")
    shutil.copy(tmp_path / "ppo.train.json", tmp_path / "broken.train.json")
    for bad, named in ((tmp_path / "missing.zip", "no such saved training"), (tmp_path / "broken.zip", "cannot load it")):
        assert_one_line_error(cfdeploy("models", "export", bad), named, match_case=True)


# -- end to end through the CLI ---------------------------------------------------------------------


@pytest.mark.train
def test_cli_trains_a_policy_that_cfdeploy_sim_runs(tmp_path):
    out = tmp_path / "model"
    proc = cfdeploy("train", "--plant", "crazyflie", "--algo", "ppo", "--steps", 2048, "--out", out)
    assert proc.returncode == 0, proc.stderr
    assert (out / "ppo.onnx").is_file()
    assert (out / "ppo.curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    config = json.loads((out / "ppo.train.json").read_text())
    assert config["algorithm"] == "ppo" and config["steps"] == 2048
    assert config["settings"]["plant"] == "crazyflie" and config["parity_max_abs_error"] < 1e-5
    assert "parity error" in proc.stderr

    run = tmp_path / "run"
    proc = cfdeploy("sim", "--policy", out / "ppo.onnx", "--profile", "step", "--no-margins", "--out", run)
    metrics = json.loads((run / "metrics.json").read_text())
    # After 2048 steps the policy may be bad: a run the loop stopped as unstable exits 1, its directory complete.
    assert (proc.returncode, metrics["status"]) in ((0, "complete"), (1, "unstable")), proc.stderr
    manifest = json.loads((run / "manifest.json").read_text())
    assert manifest["plant"]["name"] == "crazyflie" and manifest["controller"]["algorithm"] == "ppo"


# -- the speed settings -----------------------------------------------------------------------------


def test_action_repeat_holds_the_action_and_sums_the_cost_of_the_periods_it_held():
    held = PlantEnv("crazyflie", EnvOptions(random_references=False, noise=False, delay=False, randomise_parameters=False, action_repeat=4))
    ticks = PlantEnv("crazyflie", QUIET)
    held.reset(seed=3)
    ticks.reset(seed=3)
    for action in (0.05, -0.02, 0.1):
        obs, reward, _, _, _ = held.step(np.array([action], dtype=np.float32))
        steps = [ticks.step(np.array([action], dtype=np.float32)) for _ in range(4)]
        assert held.k == ticks.k and held.k % 4 == 0
        assert reward == pytest.approx(sum(step[1] for step in steps), rel=1e-12)
        assert np.array_equal(obs, steps[-1][0])  # what the agent sees next: the last period's observation
        assert np.array_equal(held.plant.unwrapped.x, ticks.plant.unwrapped.x)
    # An episode is the same time: its number of decisions is a quarter.
    held.reset(seed=3)
    decisions = 0
    while True:
        decisions += 1
        if held.step(np.zeros(1, dtype=np.float32))[3]:
            break
    assert decisions == held.n_steps // 4


def test_a_bad_speed_setting_is_one_line_and_exit_2(tmp_path):
    for option, value in (("--envs", 0), ("--action-repeat", 0), ("--gradient-steps", 0), ("--steps", 0), ("--actor-lr", 2)):
        proc = cfdeploy("train", "--plant", "nmp", "--algo", "td3", option, value, "--out", tmp_path / "m")
        assert_one_line_error(proc, option.lstrip("-").split("-")[0], match_case=True)
    assert_one_line_error(cfdeploy("train", "--plant", "nmpx", "--algo", "td3", "--fast", "--out", tmp_path / "m"), "nmpx", match_case=True)
    assert_one_line_error(cfdeploy("train", "--plant", "nmp", "--algo", "tdmpc2", "--envs", 2, "--out", tmp_path / "m"), "TD-MPC2", match_case=True)
    assert not (tmp_path / "m").exists()


def test_fast_decides_every_40_ms_on_every_plant_and_keeps_what_the_user_gave():
    from cfdeploy.training.settings import FAST

    assert {plant: FAST.action_repeat(plant) for plant in TRAINING} == {"crazyflie": 4, "nmp": 1, "tms": 1, "auv": 1}
    fast = FAST.apply(TrainSettings(plant="crazyflie", algo="td3", exploration_std=0.05))
    assert fast.steps == 30_000 and fast.exploration_std == 0.05 and fast.env["action_repeat"] == 4 and fast.train_freq == 2
    assert FAST.apply(TrainSettings(plant="crazyflie", algo="ppo"), steps=5000).steps == 5000
    assert FAST.apply(TrainSettings(plant="crazyflie", algo="td3", env={"action_repeat": 2})).env["action_repeat"] == 2
    assert FAST.apply(TrainSettings(plant="crazyflie", algo="ppo")).ppo_initial_std == pytest.approx(0.3)


@pytest.mark.train
def test_fast_trains_on_side_by_side_envs_with_held_actions_and_records_it(tmp_path):
    out = tmp_path / "fast"
    proc = cfdeploy("train", "--plant", "nmp", "--algo", "td3", "--fast", "--steps", 600, "--envs", 2, "--out", out)
    assert proc.returncode == 0, proc.stderr
    record = json.loads((out / "td3.train.json").read_text())
    settings = record["settings"]
    assert record["steps"] == 600 and settings["n_envs"] == 2
    assert settings["env"]["action_repeat"] == 1 and settings["env"]["shaping_discount"] == pytest.approx(0.99)
    assert settings["exploration_std"] == pytest.approx(0.3) and settings["train_freq"] == 2
    # Two environments side by side: both ran whole episodes (25 s at 0.1 s a decision is 250 decisions each).
    assert record["episodes"] == 2
    # The exported policy runs every control period, as any other.
    run = tmp_path / "run"
    proc = cfdeploy("sim", "--plant", "nmp", "--policy", out / "td3.onnx", "--profile", "step", "--no-margins", "--out", run)
    assert proc.returncode in (0, 1), proc.stderr
    log_lines = (run / "log.csv").read_text().splitlines()
    assert len(log_lines) - 1 >= 250  # 25 s at 0.1 s: a row per period, not per decision
