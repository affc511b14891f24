"""The realistic Crazyflie altitude plant alone (no link): what a flight would notice."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from sim.perturbations import InputDelay, MeasurementNoise, compose
from sim.plants import PLANTS
from sim.plants.crazyflie_calibration import DEFAULT_CALIBRATION, calibration_from_dict, default_calibration, load_calibration, save_calibration
from sim.plants.crazyflie_realistic import DESIGN_GROUND_EFFECT, SPEC, CrazyflieRealistic, ground_effect_gain
from sim.plants.ground_effect_fit import fit_ground_effect

CAL = default_calibration()


def hovering(z_m: float = 1.0, **params: float) -> CrazyflieRealistic:
    """A plant at ``z_m`` whose rotors already carry its weight."""
    plant = CrazyflieRealistic().with_parameters(**params) if params else CrazyflieRealistic()
    plant.reset([z_m, 0.0, plant.params.weight_n])
    return plant


def test_default_calibration_holds_the_design_values():
    assert CAL.name == "cf21plus_default"
    assert CAL.mass_kg == 0.029
    assert CAL.thrust_full_n == pytest.approx(0.48)
    assert CAL.motor_thrust_full_n == 0.12 and CAL.motor_count == 4
    assert CAL.thrust_tau_s == 0.08
    assert CAL.drag_n_per_mps == 0.01
    assert CAL.estimate_noise_z_m == 0.002 and CAL.estimate_delay_s == 0.025
    assert CAL.vbat_full_v == 4.1
    assert json.loads(DEFAULT_CALIBRATION.read_text())["mass_kg"] == CAL.mass_kg


@pytest.mark.parametrize(
    "change, message",
    [
        ({"mass_kgg": 0.03}, "unknown field 'mass_kgg'"),
        ({"mass_kg": None}, "field 'mass_kg' must be a finite number"),
        ({"mass_kg": -0.01}, "field 'mass_kg' must be > 0"),
        ({"drag_n_per_mps": -1.0}, "field 'drag_n_per_mps' must be >= 0"),
        ({"motor_count": 3.5}, "field 'motor_count' must be a whole number"),
        ({"name": 3}, "field 'name' must be a string"),
    ],
)
def test_a_bad_calibration_is_refused_naming_the_field(change, message):
    values = {**dataclasses.asdict(CAL), **change}
    with pytest.raises(ValueError, match=message):
        calibration_from_dict(values)


def test_a_calibration_file_missing_a_field_is_refused(tmp_path):
    values = dataclasses.asdict(CAL)
    del values["thrust_tau_s"]
    path = tmp_path / "cf.json"
    path.write_text(json.dumps(values))
    with pytest.raises(ValueError, match="missing field 'thrust_tau_s'"):
        load_calibration(path)
    path.write_text("{ not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        load_calibration(path)
    with pytest.raises(ValueError, match="no calibration file"):
        load_calibration(tmp_path / "absent.json")


def test_a_calibration_round_trips_through_its_file(tmp_path):
    heavier = dataclasses.replace(CAL, name="cf7", mass_kg=0.031)
    assert load_calibration(save_calibration(heavier, tmp_path / "cf7.json")) == heavier


def test_hover_command_for_29_g_is_near_39k_and_holds_altitude():
    assert CAL.hover_cmd() == pytest.approx(39000, rel=0.05)
    light = dataclasses.replace(CAL, mass_kg=0.027)
    assert light.hover_cmd() == pytest.approx(36000, rel=0.05)
    plant = hovering(1.0)
    for _ in range(300):
        plant.advance(CAL.hover_cmd(), 0.01)
    assert plant.output == pytest.approx(1.0, abs=0.02)
    assert abs(plant.signals_true()["vz"]) < 0.02


def test_ground_effect_fit_goes_through_the_design_points():
    for z, gain in DESIGN_GROUND_EFFECT:
        assert CrazyflieRealistic().ground_effect(z) == pytest.approx(gain, rel=0.10)
    height, exponent = fit_ground_effect(DESIGN_GROUND_EFFECT, floor=CAL.ground_effect_floor)
    assert height == pytest.approx(CAL.ground_effect_height_m, rel=1e-2)
    assert exponent == pytest.approx(CAL.ground_effect_exponent, rel=1e-2)
    gains = [ground_effect_gain(z, CAL.ground_effect_floor, height, exponent) for z in np.linspace(0, 1, 201)]
    assert gains[0] == CAL.ground_effect_floor
    assert all(a > b for a, b in zip(gains, gains[1:]))


def test_ground_effect_carries_the_vehicle_near_the_floor():
    # Out of ground effect 90 % of hover thrust sinks; from the floor the same
    # command lifts off and rides the ground cushion about the height where
    # 1 + g(z) = 1 / 0.9 (lightly damped: only drag damps it), never climbing away.
    plant = hovering(1.0)
    for _ in range(100):
        plant.advance(0.9 * CAL.hover_cmd(), 0.01)
    assert plant.signals_true()["vz"] < -0.2
    plant = CrazyflieRealistic()
    heights = []
    for _ in range(600):
        plant.advance(0.9 * CAL.hover_cmd(), 0.01)
        heights.append(plant.output)
    late = np.array(heights[300:])
    expected = CAL.ground_effect_height_m * ((CAL.ground_effect_floor / (1 / 0.9 - 1)) - 1) ** (1 / CAL.ground_effect_exponent)
    assert 0.05 < expected < 0.10
    assert late.min() > 0.0 and late.max() < 0.2
    assert late.mean() == pytest.approx(expected, abs=0.03)  # the cushion is stiffer below: the mean sits higher


def test_the_floor_holds():
    plant = hovering(0.5)
    lowest = np.inf
    for _ in range(200):
        plant.advance(0.0, 0.01)
        lowest = min(lowest, plant.output)
    assert lowest == 0.0
    assert plant.signals_true()["vz"] == 0.0
    # Resting: thrust below the weight (ground effect included) leaves it on the floor.
    for _ in range(100):
        plant.advance(15000, 0.01)
    assert plant.output == 0.0 and plant.signals_true()["vz"] == 0.0


def _lag_samples(true: np.ndarray, estimate: np.ndarray, max_lag: int = 80) -> int:
    """The shift that best lines the estimate up with the truth (least squares)."""
    errors = [np.mean((estimate[k:] - true[: len(true) - k]) ** 2) for k in range(max_lag)]
    return int(np.argmin(errors))


@pytest.mark.parametrize("delay_s", [0.025, 0.040])
def test_the_estimate_arrives_with_the_configured_delay_and_noise(delay_s):
    plant = hovering(1.0, estimate_delay_s=delay_s)
    dt, true, est = 0.001, [], []
    for k in range(3000):
        plant.advance(CAL.hover_cmd() + 6000 * np.sin(2 * np.pi * 1.0 * k * dt), dt)
        true.append(plant.output)
        est.append(plant.signals()["z"])
    true, est = np.array(true), np.array(est)
    assert _lag_samples(true, est) * dt == pytest.approx(delay_s, abs=0.002)
    shift = int(round(delay_s / dt))
    residual = est[shift:] - true[:-shift]
    assert np.std(residual) == pytest.approx(CAL.estimate_noise_z_m, rel=0.15)


def test_the_noise_is_seeded():
    def run(seed):
        plant = CrazyflieRealistic(seed=seed)
        values = []
        for _ in range(50):
            plant.advance(0.0, 0.01)
            values.append(plant.signals()["z"])
        return values

    assert run(1) == run(1)
    assert run(1) != run(2)


def test_the_battery_sags_under_load_and_discharges():
    plant = CrazyflieRealistic()
    assert plant.vbat == pytest.approx(CAL.vbat_full_v)
    plant = hovering(1.0)
    loaded = plant.vbat
    hover_fraction = CAL.weight_n / CAL.thrust_full_n
    assert loaded == pytest.approx(CAL.vbat_full_v - CAL.vbat_drop_full_v * hover_fraction, abs=1e-6)
    for _ in range(1000):
        plant.advance(CAL.hover_cmd(), 0.01)
    assert plant.vbat_rest_v == pytest.approx(CAL.vbat_full_v - CAL.vbat_discharge_v_per_s * hover_fraction * 10, rel=0.02)
    plant.set_battery_sag(0.5)
    assert plant.vbat == pytest.approx(plant.vbat_rest_v - (CAL.vbat_drop_full_v + 0.5) * hover_fraction, abs=1e-6)


def test_a_sagging_battery_saturates_the_motors():
    fresh, aged = hovering(1.0), hovering(1.0, vbat_sag_v=1.5)
    for plant in (fresh, aged):
        for _ in range(100):
            plant.advance(60000, 0.01)
    assert fresh.signals_true()["thrust_n"] == pytest.approx(60000 * CAL.newtons_per_cmd, rel=0.01)
    assert aged.signals_true()["thrust_n"] < 0.9 * 60000 * CAL.newtons_per_cmd
    assert aged.output < fresh.output


def test_thrust_follows_the_command_with_the_configured_lag():
    plant = hovering(1.0)
    start = plant.signals_true()["thrust_n"]
    target = 45000 * CAL.newtons_per_cmd
    plant.advance(45000, CAL.thrust_tau_s)
    reached = (plant.signals_true()["thrust_n"] - start) / (target - start)
    assert reached == pytest.approx(1 - np.exp(-1), abs=0.01)


def test_linearisation_matches_the_model_about_hover():
    plant = hovering(1.0)
    model = plant.linearize()
    x0 = np.array([1.0, 0.0, CAL.weight_n])
    eps = 1e-6
    jac = np.zeros((3, 3))
    for j in range(3):
        dx = np.zeros(3)
        dx[j] = eps
        jac[:, j] = (np.array(plant._derivative(*(x0 + dx), CAL.hover_cmd(), 0.0)) - np.array(plant._derivative(*(x0 - dx), CAL.hover_cmd(), 0.0))) / (2 * eps)
    # Ground effect at 1 m adds a small dg/dz term that the linearisation leaves out.
    assert np.allclose(jac, model.A, atol=1e-2)
    du = 10.0
    b = (np.array(plant._derivative(*x0, CAL.hover_cmd() + du, 0.0)) - np.array(plant._derivative(*x0, CAL.hover_cmd() - du, 0.0))) / (2 * du)
    assert np.allclose(b, model.B, rtol=1e-3)


def test_it_is_a_plant_like_the_others_but_not_in_the_registry():
    assert SPEC.name == "crazyflie_realistic" and SPEC.input_unit == "cmd"
    assert "crazyflie_realistic" not in PLANTS
    plant = compose(CrazyflieRealistic(), [(InputDelay, {"delay_s": 0.02}), (MeasurementNoise, {"sigma": 0.001})])
    for _ in range(50):
        plant.advance(45000, 0.01)
    assert plant.unwrapped.output > 0.0
    assert set(plant.signals()) >= {"z", "vz", "y", "vbat"}
    heavier = CrazyflieRealistic(seed=3).with_parameters(mass_kg=0.031)
    assert heavier.seed == 3 and heavier.params.hover_cmd() > CAL.hover_cmd()
    with pytest.raises(KeyError, match="no parameter 'mass'"):
        CrazyflieRealistic().with_parameters(mass=0.03)
    assert all(isinstance(v, (int, float)) for v in CrazyflieRealistic().parameters().values())


@pytest.mark.parametrize(("changes", "expected"), [
    ({}, (10.73422981126129, 0.8385336978396984, 0.29017979999980253, 4.092491042494211, 4.1)),
    ({"thrust_exponent": 0.66, "thrust_drift_per_s": 0.001, "vbat_compensation_lag_s": 0.1, "command_delay_s": 0.02},
     (6.92266290918441, 0.4524765444197598, 0.28648340849215415, 4.092727247829441, 3.7943950626000253)),
])
def test_the_integration_lands_where_it_always_did_to_the_last_bit(changes, expected) -> None:
    """advance() written out for speed: the state after 6 s of climbs, a sink and pushes is the one the method-per-stage
    RK4 reached before (its figures pinned), with the thrust map's power law, the drift, the lagged reading and the delay."""
    calibration = dataclasses.replace(CAL, **changes)
    plant = CrazyflieRealistic(calibration, step_s=0.0025, seed=0)
    for k in range(600):
        plant.advance(calibration.hover_cmd() * (1.3 if k < 150 else 0.97 if k < 400 else 1.02), 0.01, 0.002 if k % 40 == 0 else 0.0)
    assert (plant._z, plant._vz, plant._thrust, plant.vbat_rest_v, plant.vbat_read_v) == expected
