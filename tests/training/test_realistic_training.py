"""Training on the realistic vehicle: ``cfdeploy train --plant crazyflie --vehicle realistic [--calibration]``.

The environment draws a vehicle near the calibration each episode (the
default spreads, or the calibration's own uncertainty), flies it through the
calibration's thrust law, and keeps the Crazyflie's observation and cost; the
card records the vehicle, the calibration and the randomisation.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from cli_helpers import assert_one_line_error, cfdeploy

from cfdeploy.training.config import observation_spec
from cfdeploy.training.envs import EnvOptions, PlantEnv
from cfdeploy.training.vehicle_randomisation import DEFAULT_SPREADS, SIGMA_SPAN, read_calibration
from sim.plants import PLANTS
from sim.plants.crazyflie_calibration import DEFAULT_CALIBRATION, default_calibration


def _calibration_with_uncertainty(tmp_path, **sigma):
    values = json.loads(DEFAULT_CALIBRATION.read_text())
    values["name"] = "measured"
    values["uncertainty"] = sigma
    path = tmp_path / "cal.json"
    path.write_text(json.dumps(values))
    return path


def _episodes(env, n):
    for k in range(n):
        env.reset(seed=100 + k)
        yield env


def test_each_episode_draws_a_vehicle_within_the_default_spreads_flown_through_the_calibrations_thrust_law():
    env = PlantEnv("crazyflie", EnvOptions(vehicle="realistic"))
    nominal = default_calibration()
    assert env.obs_spec == observation_spec(PLANTS["crazyflie"].spec)  # the Crazyflie's observation layout
    seen = {name: [] for name in DEFAULT_SPREADS}
    on_floor = 0
    for episode in _episodes(env, 40):
        vehicle = episode.plant
        assert vehicle.hover_thrust_n == pytest.approx(nominal.weight_n)
        assert vehicle.newtons_per_cmd == pytest.approx(nominal.newtons_per_cmd)
        for name in seen:
            seen[name].append(getattr(vehicle.params, name))
        on_floor += vehicle.output == 0.0
    thrust = np.array(seen["motor_thrust_full_n"]) / nominal.motor_thrust_full_n
    assert 0.95 <= thrust.min() < 0.97 and 1.03 < thrust.max() <= 1.05
    assert 0.06 <= min(seen["thrust_tau_s"]) and max(seen["thrust_tau_s"]) <= 0.12
    assert 0.015 <= min(seen["estimate_delay_s"]) and max(seen["estimate_delay_s"]) <= 0.040
    assert 0.0 <= min(seen["vbat_sag_v"]) and max(seen["vbat_sag_v"]) <= 0.3
    noise = np.array(seen["estimate_noise_z_m"]) / nominal.estimate_noise_z_m
    assert 0.5 <= noise.min() and noise.max() <= 2.0
    assert 10 < on_floor < 30  # about half the episodes are a take-off


def test_a_vehicle_that_is_weaker_than_calibrated_hovers_above_the_calibrated_command():
    env = PlantEnv("crazyflie", EnvOptions(vehicle="realistic", randomise_parameters=False))
    env.reset(seed=0)
    nominal = default_calibration()
    assert env.plant.params == nominal  # not randomised: the calibration itself
    assert env.plant.command(0.0) == round(nominal.hover_cmd())


def test_the_calibrations_own_uncertainty_replaces_the_default_spread(tmp_path):
    path = _calibration_with_uncertainty(tmp_path, thrust_tau_s=0.005, motor_thrust_full_n=0.0006)
    calibration, uncertainty, source = read_calibration(path)
    assert calibration.name == "measured" and uncertainty == {"thrust_tau_s": 0.005, "motor_thrust_full_n": 0.0006}
    env = PlantEnv("crazyflie", EnvOptions(vehicle="realistic", calibration=str(path)))
    taus = [episode.plant.params.thrust_tau_s for episode in _episodes(env, 30)]
    assert min(taus) >= 0.08 - SIGMA_SPAN * 0.005 - 1e-12 and max(taus) <= 0.08 + SIGMA_SPAN * 0.005 + 1e-12
    assert env.randomisation.describe()["randomisation"]["thrust_tau_s"]["kind"] == "sigma"
    assert env.randomisation.describe()["randomisation"]["estimate_delay_s"]["kind"] == "absolute"  # no sigma: default


def test_cli_trains_on_the_realistic_vehicle_and_the_card_records_it(tmp_path):
    cal = _calibration_with_uncertainty(tmp_path, thrust_tau_s=0.01)
    out = tmp_path / "model"
    proc = cfdeploy("train", "--plant", "crazyflie", "--algo", "td3", "--steps", 300, "--vehicle", "realistic",
                    "--calibration", cal, "--out", out)
    assert proc.returncode == 0, proc.stderr
    proc = cfdeploy("inspect", out / "td3.onnx")
    assert proc.returncode == 0, proc.stderr
    from cfdeploy.controllers.load import read_card

    card = read_card(out / "td3.onnx")
    assert card.plant == "crazyflie" and [o.name for o in card.observations] == ["e", "z", "vz", "integral_e"]
    vehicle = card.training["vehicle"]
    assert vehicle["model"] == "realistic" and vehicle["calibration"] == "measured"
    assert vehicle["calibration_file"] == str(cal) and vehicle["uncertainty"] == {"thrust_tau_s": 0.01}
    assert set(DEFAULT_SPREADS) <= set(vehicle["randomisation"])
    assert card.training["settings"]["env"]["vehicle"] == "realistic"

    run = tmp_path / "run"
    proc = cfdeploy("sim", "--policy", out / "td3.onnx", "--vehicle", "realistic", "--profile", "step", "--no-margins",
                    "--duration", 3, "--out", run)
    # Nothing at run time changes: the same loop and card checks load and run it. (A smoke training's policy may not
    # fly the take-off's climb: then the dry run says so, as the flight's machine would, and ends there.)
    metrics = json.loads((run / "metrics.json").read_text())
    assert proc.returncode == 0 or [e["kind"] for e in metrics["events"]] == ["takeoff_not_reached"], proc.stderr


def test_a_reduced_training_records_no_vehicle(tmp_path):
    env = PlantEnv("crazyflie", EnvOptions())
    assert env.randomisation is None and env.vehicle_record() == {}


@pytest.mark.parametrize("args, words", [
    (("--plant", "nmp", "--vehicle", "realistic"), ("realistic", "nmp")),
    (("--plant", "crazyflie", "--vehicle", "realistic", "--calibration", "missing.json"), ("--calibration", "missing.json")),
    (("--plant", "crazyflie", "--calibration", "cal.json"), ("--calibration", "--vehicle realistic")),
    (("--plant", "crazyflie", "--vehicle", "ideal"), ("--vehicle", "ideal")),
])
def test_bad_vehicle_options_are_one_line_and_exit_2(args, words, tmp_path):
    proc = cfdeploy("train", "--algo", "td3", "--steps", 10, "--out", tmp_path / "never", *args)
    assert_one_line_error(proc, *words)
    assert not (tmp_path / "never").exists()


def test_an_unreadable_calibration_or_uncertainty_is_one_line(tmp_path):
    garbled = tmp_path / "garbled.json"
    garbled.write_text("{not json")
    proc = cfdeploy("train", "--plant", "crazyflie", "--algo", "td3", "--vehicle", "realistic", "--calibration", garbled)
    assert_one_line_error(proc, "garbled.json", "json")
    bad = _calibration_with_uncertainty(tmp_path, thrust_tau_s=-1.0)
    proc = cfdeploy("train", "--plant", "crazyflie", "--algo", "td3", "--vehicle", "realistic", "--calibration", bad)
    assert_one_line_error(proc, "thrust_tau_s", "uncertainty")


def test_the_shaping_potential_is_the_lq_value_of_the_cost_whose_gain_is_the_lqis():
    from cfdeploy.controllers.lqi import design_lqi
    from cfdeploy.training.envs import shaping_matrix
    from sim.plants import make_plant

    P = shaping_matrix("crazyflie", 1.0, 0.01)  # undiscounted: the LQI's own Riccati solution
    model = make_plant("crazyflie").linearize()
    B = np.append(model.B, 0.0)
    K = B @ P / PLANTS["crazyflie"].spec.R
    assert K == pytest.approx(design_lqi(make_plant("crazyflie")).K, rel=1e-6)


def test_shaping_adds_the_discounted_potential_difference_and_nothing_else():
    plain = PlantEnv("crazyflie", EnvOptions(vehicle="realistic"))
    shaped = PlantEnv("crazyflie", EnvOptions(vehicle="realistic", shaping_discount=0.99))
    plain.reset(seed=4)
    shaped.reset(seed=4)
    phi = shaped._phi
    for u in (0.05, 0.05, -0.02, 0.0):
        _, r_plain, _, _, _ = plain.step(np.array([u]))
        _, r_shaped, _, _, _ = shaped.step(np.array([u]))
        assert r_shaped == pytest.approx(r_plain + 0.99 * shaped._phi - phi, abs=1e-12)
        phi = shaped._phi


def test_a_training_goes_on_from_a_saved_one_and_says_so(tmp_path):
    first, second = tmp_path / "first", tmp_path / "second"
    args = ("train", "--plant", "crazyflie", "--algo", "ppo", "--steps", 2048, "--vehicle", "realistic", "--ppo-initial-std", 0.25)
    assert cfdeploy(*args, "--out", first).returncode == 0
    proc = cfdeploy(*args, "--init", first / "ppo.zip", "--out", second)
    assert proc.returncode == 0, proc.stderr
    record = json.loads((second / "ppo.train.json").read_text())
    assert record["continued_from"]["checkpoint"] == "ppo.zip" and record["continued_from"]["steps"] == 2048
    assert_one_line_error(cfdeploy(*args, "--init", tmp_path / "none.zip", "--out", tmp_path / "x"), "--init", "none.zip")


def test_exploration_std_is_the_fraction_of_half_the_range_it_says():
    from cfdeploy.training.sb3_models import new_model
    from cfdeploy.training.settings import TrainSettings

    env = PlantEnv("crazyflie", EnvOptions(vehicle="realistic"))
    default = new_model(TrainSettings(plant="crazyflie", algo="td3"), env)
    given = new_model(TrainSettings(plant="crazyflie", algo="td3", exploration_std=0.1), env)
    # stable-baselines3 adds the noise in its scaled space [-1, 1]: the default is 1 % of half the +-0.2 N range.
    assert default.action_noise._sigma == pytest.approx([0.02]) and given.action_noise._sigma == pytest.approx([0.1])


def test_a_fitted_calibration_randomises_over_its_own_uncertainty(tmp_path):
    # cfdeploy calibrate writes each fitted value's sd beside it (<field>_sd): training draws over those.
    values = json.loads(DEFAULT_CALIBRATION.read_text())
    values.update({"thrust_tau_s_sd": 0.02, "hover_cmd_sd": 450.0, "fitted": "thrust_tau_s,hover_cmd"})
    path = tmp_path / "fitted.json"
    path.write_text(json.dumps(values))
    calibration, uncertainty, _ = read_calibration(path)
    assert uncertainty["thrust_tau_s"] == pytest.approx(0.02)
    # The hover command's sd, carried to the thrust gain it sets (a linear map: the same fraction).
    assert uncertainty["motor_thrust_full_n"] == pytest.approx(calibration.motor_thrust_full_n * 450.0 / calibration.hover_cmd())
