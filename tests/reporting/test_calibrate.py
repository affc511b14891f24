"""cfdeploy calibrate: identification of the realistic Crazyflie from flight logs, and --check (docs/calibration.md)."""

from __future__ import annotations

import csv
import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from cli_helpers import assert_one_line_error, cfdeploy
from repo_paths import REAL_FLIGHT

from cfdeploy.identification import FlightLog, calibration_with, fit_calibration
from cfdeploy.identification.model import AltitudeModel
from cfdeploy.record.foreign_columns import guess_columns, parse_columns_option
from cfdeploy.runtime.errors import BadInput
from cfdeploy.vehicles.crazyflie.kind import VEHICLE
from sim.plants.crazyflie_calibration import default_calibration, load_calibration
from sim.plants.crazyflie_realistic import CrazyflieRealistic

COLUMNS = "time=Time,y=Altitude,vz=Velocity,cmd=PWM"
CAL = default_calibration()


@pytest.fixture(scope="module")
def real_fit(tmp_path_factory) -> Path:
    """The shared real log fitted once (no bootstrap: the targets need the values, not their spread)."""
    folder = tmp_path_factory.mktemp("real")
    proc = cfdeploy("calibrate", REAL_FLIGHT, "--columns", COLUMNS, "--out", folder / "cal.json", "--bootstrap", 0,
                    "--plot", folder / "fit.png")
    assert proc.returncode == 0, proc.stderr
    return folder / "cal.json"


def _check(log: Path, calibration: Path, *extra) -> dict:
    proc = cfdeploy("calibrate", "--check", log, "--columns", COLUMNS, "--calibration", calibration, "--json", *extra)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)


# -- the plant's new terms ------------------------------------------------------------------------
def test_a_calibration_without_the_new_terms_is_the_vehicle_it_was():
    assert (CAL.thrust_exponent, CAL.command_delay_s, CAL.thrust_drift_per_s) == (1.0, 0.0, 0.0)
    assert (CAL.thrust_drift_knot_s, CAL.vbat_compensation_lag_s) == (0.0, 0.0) and CAL.thrust_gain(10.0) == 1.0
    assert CAL.newtons_per_cmd == CAL.thrust_full_n / 65535 and CAL.fitted == "" and CAL.uncertainty() == {}
    assert "hover_cmd_sd" not in CAL.numbers() and "thrust_exponent" in CAL.numbers()


def test_a_power_law_map_still_hovers_at_its_hover_command():
    cal = calibration_with(CAL, {"hover_cmd": 53000.0, "thrust_exponent": 0.66, "thrust_drift_per_s": 0.0,
                                 "thrust_tau_s": 0.08, "command_delay_s": 0.0, "ground_effect_floor": 1.0})
    assert cal.hover_cmd() == pytest.approx(53000.0)
    assert cal.newtons_per_cmd * cal.hover_cmd() == pytest.approx(cal.weight_n)  # the flight's linear law commands hover
    plant = CrazyflieRealistic(cal)
    plant.reset([1.0, 0.0, cal.weight_n])
    for _ in range(200):
        plant.advance(cal.hover_cmd(), 0.01)
    assert plant.output == pytest.approx(1.0, abs=0.01)
    assert plant.thrust_target_n(1.1 * cal.hover_cmd()) == pytest.approx(cal.weight_n * 1.1**0.66, rel=1e-3)


def test_the_command_delay_holds_the_old_command_and_the_drift_lowers_the_gain():
    delayed = CrazyflieRealistic(dataclasses.replace(CAL, command_delay_s=0.05))
    delayed.reset([1.0, 0.0, CAL.weight_n])
    for _ in range(4):
        delayed.advance(60000, 0.01)
    assert delayed.signals_true()["thrust_n"] < 0.2  # 40 ms in, the motors still act on the command before it
    delayed.advance(60000, 0.2)
    assert delayed.signals_true()["thrust_n"] > 1.4 * CAL.weight_n
    drifting = CrazyflieRealistic(dataclasses.replace(CAL, thrust_drift_per_s=0.002))
    drifting.reset([1.0, 0.0, CAL.weight_n])
    for _ in range(1000):
        drifting.advance(CAL.hover_cmd(), 0.01)
    assert drifting.load_drawn_s == pytest.approx(10.0, rel=0.05)  # ten seconds at about hover load
    assert drifting.thrust_target_n(CAL.hover_cmd()) == pytest.approx(CAL.weight_n * (1 - 0.002 * drifting.load_drawn_s), rel=1e-3)


def test_the_discharge_curve_loses_the_gain_segment_by_segment():
    curve = dataclasses.replace(CAL, thrust_drift_knot_s=3.0, thrust_drift_per_s=0.01, thrust_drift_2_per_s=0.0,
                                thrust_drift_3_per_s=0.001, thrust_drift_4_per_s=0.002, thrust_drift_5_per_s=0.004)
    assert curve.thrust_gain(2.0) == pytest.approx(0.98)  # the fast first drop
    assert curve.thrust_gain(5.0) == pytest.approx(0.97)  # flat
    assert curve.thrust_gain(14.0) == pytest.approx(1 - 0.03 - 0.003 - 0.006 - 0.004 * 2)  # the last rate holds on
    linear = dataclasses.replace(CAL, thrust_drift_per_s=0.002, thrust_drift_2_per_s=0.05)  # no knots: the rest unused
    assert linear.thrust_gain(14.0) == pytest.approx(1 - 0.028) and linear.drift_rates() == (0.002,) * 5
    plant = CrazyflieRealistic(curve)
    plant.reset([1.0, 0.0, CAL.weight_n])
    for _ in range(500):
        plant.advance(CAL.hover_cmd() / 0.98, 0.01)
    assert plant.thrust_target_n(CAL.hover_cmd()) == pytest.approx(CAL.weight_n * curve.thrust_gain(plant.load_drawn_s), rel=1e-3)


def test_a_lagging_battery_reading_dips_the_thrust_after_a_load_step():
    lagged = CrazyflieRealistic(dataclasses.replace(CAL, vbat_compensation_lag_s=0.3))
    instant = CrazyflieRealistic(CAL)
    thrust = {}
    for name, plant in (("lagged", lagged), ("instant", instant)):
        plant.reset([1.0, 0.0, 0.0])
        plant.advance(0.8 * 65535, 0.1)  # the load rises; the reading still says the battery at rest
        early = plant.signals_true()["thrust_n"]
        plant.advance(0.8 * 65535, 2.0)
        thrust[name] = (early, plant.signals_true()["thrust_n"])
    assert thrust["lagged"][0] < 0.97 * thrust["instant"][0]  # under-compensated while the reading lags
    assert thrust["lagged"][1] == pytest.approx(thrust["instant"][1], rel=2e-3)  # and the same once it has caught up
    assert lagged.vbat_read_v == pytest.approx(lagged.vbat, rel=1e-3)


# -- the column mapping, shared with report --import ------------------------------------------------
def test_the_command_column_is_a_role_of_its_own():
    assert guess_columns(["Time", "Altitude", "Velocity", "Thrust", "PWM"], ("time", "ref", "vz", "cmd", "y")) == {
        "time": "Time", "vz": "Velocity", "cmd": "PWM", "y": "Altitude"}
    assert parse_columns_option("t=Time,cmd=PWM,vz=Velocity", roles=("time", "y", "vz", "cmd")) == {
        "time": "Time", "cmd": "PWM", "vz": "Velocity"}
    with pytest.raises(BadInput, match="unknown role 'cmd'; the roles are time, y, ref and u"):
        parse_columns_option("cmd=PWM")  # report --import takes what it took


# -- fitting ---------------------------------------------------------------------------------------
def _fly(cal, seconds: float, seed: int = 3) -> np.ndarray:
    """A flight of the realistic plant under a PD on its noisy estimate, steps every 3 s, on a jittery ~90 Hz loop.

    Rows (t, z, vz, cmd), the first tick late, as the real log's.
    """
    plant, rng, rows, t, k = CrazyflieRealistic(cal, step_s=0.0025, seed=seed), np.random.default_rng(seed), [], 0.0, 0
    hover = cal.hover_cmd()
    while t < seconds:
        dt = 0.098 if k == 0 else 0.011 + 0.001 * rng.standard_normal()
        s = plant.signals()
        reference = (0.8, 1.2, 0.6, 1.0, 0.7)[int(t / 3.0) % 5]
        cmd = hover * (1 + 0.12 * (reference - s["z"]) - 0.1 * s["vz"]) + 1500 * rng.standard_normal()
        rows.append((t, s["z"], s["vz"], float(np.clip(round(cmd), 0, 60000))))
        plant.advance(rows[-1][3], dt)
        t, k = t + dt, k + 1
    return np.array(rows)


def _flight_log(cal, seconds: float = 12.0, seed: int = 3) -> FlightLog:
    r = _fly(cal, seconds, seed)
    return FlightLog("sim", "-", r[:, 0], r[:, 1], r[:, 2], r[:, 3], {}, liftoff=int(np.argmax(r[:, 1] > 0.05)))


CURVE = {"thrust_drift_per_s": 0.006, "thrust_drift_2_per_s": 0.0, "thrust_drift_3_per_s": 0.001,
         "thrust_drift_4_per_s": 0.004, "thrust_drift_5_per_s": 0.004, "vbat_compensation_lag_s": 0.3}


@pytest.mark.parametrize("terms", ["linear drift", "discharge curve and lagging reading"])
def test_the_fitting_model_predicts_the_plant_it_copies(terms):
    extra = CURVE if terms != "linear drift" else {}
    cal = dataclasses.replace(calibration_with(CAL, {"hover_cmd": 52000.0, "thrust_exponent": 0.66, "thrust_drift_per_s": 0.002,
                                                      "thrust_tau_s": 0.06, "command_delay_s": 0.03, "ground_effect_floor": 1.0,
                                                      **extra}),
                              estimate_noise_z_m=0.0, estimate_noise_vz_mps=0.0)
    assert (cal.thrust_drift_knot_s > 0.0) == bool(extra)
    log = _flight_log(cal, 10.0)
    starts = np.arange(log.liftoff, len(log.t_s) - 100, 7)
    ends = np.searchsorted(log.t_s, log.t_s[starts] + 1.0)
    predicted = AltitudeModel(log, cal).predict(starts, ends[:, None])[:, 0]
    assert np.abs(predicted - log.z_m[ends]).max() < 0.003  # 1 s ahead: the same equations, on the log's time stamps


def test_a_fit_recovers_a_known_vehicle_from_its_simulated_flight(tmp_path):
    truth = {"hover_cmd": 50000.0, "thrust_exponent": 0.7, "thrust_drift_per_s": 0.002, "thrust_tau_s": 0.05,
             "command_delay_s": 0.02, "ground_effect_floor": 1.0}
    known = dataclasses.replace(calibration_with(CAL, truth), name="known")
    rows = _fly(known, 12.0)
    log = tmp_path / "known_flight.csv"
    _write(log, ["t [s]", "stateEstimate.z [m]", "stateEstimate.vz [m/s]", "thrust cmd [units]"], [[f"{v:.9g}" for v in r] for r in rows])
    proc = cfdeploy("calibrate", log, "--out", tmp_path / "fit.json", "--bootstrap", 8)  # the columns guessed from their names
    assert proc.returncode == 0, proc.stderr
    fit = load_calibration(tmp_path / "fit.json")
    assert fit.name == "fit" and "known_flight.csv" in fit.fitted_from and fit.fitted.split(",")[0] == "hover_cmd"
    sd = fit.uncertainty()
    found = {"hover_cmd": fit.hover_cmd(), "thrust_exponent": fit.thrust_exponent, "thrust_drift_per_s": fit.thrust_drift_per_s,
             "effective_lag_s": fit.effective_lag_s()}
    expected = {**truth, "effective_lag_s": known.effective_lag_s()}
    for name, value in found.items():  # the identifiable ones, each within its stated uncertainty
        assert sd[name] > 0.0
        assert abs(value - expected[name]) <= 3.0 * sd[name], (name, value, expected[name], sd[name])
    assert fit.hover_cmd() == pytest.approx(50000.0, rel=0.01)
    assert fit.effective_lag_s() == pytest.approx(known.effective_lag_s(), rel=0.2)
    assert "hover_cmd" in proc.stdout and "+-" in proc.stdout


def test_a_fit_recovers_a_discharge_curve_and_a_lagging_reading(tmp_path):
    truth = {"hover_cmd": 52000.0, "thrust_exponent": 0.7, "thrust_tau_s": 0.04, "command_delay_s": 0.02,
             "ground_effect_floor": 1.0, **CURVE}
    known = dataclasses.replace(calibration_with(CAL, truth), name="known")
    log = _flight_log(known, 15.0)
    fit = fit_calibration([log], CAL, bootstrap=0).calibration
    assert fit.thrust_drift_knot_s == known.thrust_drift_knot_s == 3.0
    for drawn in (1.5, 3.0, 6.0, 9.0, 12.0):  # the curve, point by point: the gain lost to within a few tenths of a percent
        assert fit.thrust_gain(drawn) * fit.thrust_full_n == pytest.approx(known.thrust_gain(drawn) * known.thrust_full_n,
                                                                           rel=0.004), drawn
    assert fit.vbat_compensation_lag_s == pytest.approx(0.3, abs=0.1)
    assert fit.effective_lag_s() == pytest.approx(known.effective_lag_s(), rel=0.2)


def test_a_log_that_stops_early_ties_the_segments_it_does_not_reach():
    log = _flight_log(dataclasses.replace(calibration_with(CAL, {"hover_cmd": 52000.0, "thrust_exponent": 0.7, **CURVE}),
                                          name="known"), 7.0)
    result = fit_calibration([log], CAL, bootstrap=0)
    assert result.tied == {"thrust_drift_3_per_s": "thrust_drift_2_per_s", "thrust_drift_4_per_s": "thrust_drift_2_per_s",
                           "thrust_drift_5_per_s": "thrust_drift_2_per_s"}
    rates = result.calibration.drift_rates()
    assert rates[2:] == (rates[1],) * 3


def test_the_real_log_is_predicted_better_than_by_constant_vz(real_fit):
    one_s = _check(REAL_FLIGHT, real_fit)["windows"]["1.0"]
    assert one_s["n"] == 14
    assert one_s["constant_vz_rmse_m"] / one_s["rmse_m"] >= 1.3  # the target: at least 1.3 times better
    assert one_s["rmse_m"] <= 0.026  # measured: 2.48 cm (docs/calibration.md)
    assert one_s["default_rmse_m"] > 1.0  # the default vehicle hovers at 38.8k, this one at 52k


def test_the_real_log_meets_the_2_5_cm_target(real_fit):
    assert _check(REAL_FLIGHT, real_fit)["windows"]["1.0"]["rmse_m"] <= 0.025


def test_check_json_has_the_exact_shape(real_fit):
    figures = _check(REAL_FLIGHT, real_fit)
    assert list(figures) == ["windows"] and list(figures["windows"]) == ["1.0", "0.5", "2.0"]
    for horizon, row in figures["windows"].items():
        assert list(row) == ["rmse_m", "default_rmse_m", "z_held_rmse_m", "constant_vz_rmse_m", "n"]
        assert isinstance(row["n"], int) and row["n"] == int(14.35 / float(horizon))
        assert all(isinstance(row[k], float) and row[k] > 0 for k in list(row)[:4])
    assert figures["windows"]["0.5"]["rmse_m"] < figures["windows"]["1.0"]["rmse_m"] < figures["windows"]["2.0"]["rmse_m"]
    printed = cfdeploy("calibrate", "--check", REAL_FLIGHT, "--calibration", real_fit)
    assert printed.returncode == 0 and "constant vz" in printed.stdout and "better" in printed.stdout


def test_the_fitted_calibration_is_what_sim_and_fly_load(real_fit, tmp_path):
    fitted = load_calibration(real_fit)
    assert VEHICLE.load_calibration(real_fit) == fitted  # cfdeploy fly --calibration
    assert fitted.hover_cmd() == pytest.approx(51400, rel=0.02) and 0.5 < fitted.thrust_exponent < 0.8
    assert "td3_real_flight_1m.csv" in fitted.fitted_from and "docs/calibration.md" in fitted.notes
    assert (real_fit.parent / "fit.png").stat().st_size > 10_000
    proc = cfdeploy("sim", "--vehicle", "realistic", "--calibration", real_fit, "--no-margins", "--duration", 4, "--out", tmp_path / "run")
    assert proc.returncode == 0, proc.stderr
    manifest = json.loads((tmp_path / "run" / "manifest.json").read_text())
    assert manifest["plant"]["calibration"] == "cal"
    assert manifest["plant"]["parameters"]["thrust_exponent"] == pytest.approx(fitted.thrust_exponent)
    # The dry run is a log too (its command rebuilt through its thrust law), and its own vehicle predicts it.
    proc = cfdeploy("calibrate", "--check", tmp_path / "run", "--calibration", real_fit, "--json")
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["windows"]["1.0"]["rmse_m"] < 0.02


# -- bad input ---------------------------------------------------------------------------------------
def _real_rows() -> tuple[list[str], list[list[str]]]:
    with REAL_FLIGHT.open() as handle:
        rows = list(csv.reader(handle))
    return rows[0], rows[1:]


def _write(path: Path, header: list[str], rows: list[list[str]]) -> Path:
    with path.open("w", newline="") as handle:
        csv.writer(handle).writerows([header, *rows])
    return path


@pytest.mark.parametrize("case", ["no log", "no command", "newtons", "grounded", "bad calibration", "no calibration file",
                                  "check without calibration", "two logs to check", "no out", "bad role"])
def test_bad_input_is_one_line_and_exit_2(case, tmp_path):
    header, rows = _real_rows()
    bad_cal = tmp_path / "bad.json"
    bad_cal.write_text(json.dumps({**dataclasses.asdict(CAL), "mass_kg": -1.0}))
    out = ["--out", tmp_path / "cal.json"]
    args, words = {
        "no log": (["calibrate", tmp_path / "nowhere.csv", *out], ["no flight log"]),
        "no command": (["calibrate", _write(tmp_path / "a.csv", header[:3], [r[:3] for r in rows]), *out],
                       ["no column for the thrust command", "cmd="]),
        "newtons": (["calibrate", REAL_FLIGHT, "--columns", "cmd=Thrust", *out], ["not a thrust command in firmware units"]),
        "grounded": (["calibrate", _write(tmp_path / "g.csv", header, [[r[0], "0.03", "0.0", *r[3:]] for r in rows]), *out],
                     ["never lifts off"]),
        "bad calibration": (["calibrate", REAL_FLIGHT, "--calibration", bad_cal, *out], ["--calibration", "mass_kg", "> 0"]),
        "no calibration file": (["calibrate", "--check", REAL_FLIGHT, "--calibration", tmp_path / "none.json"],
                                ["no calibration file"]),
        "check without calibration": (["calibrate", "--check", REAL_FLIGHT], ["--check needs --calibration"]),
        "two logs to check": (["calibrate", "--check", REAL_FLIGHT, REAL_FLIGHT, "--calibration", bad_cal], ["one log"]),
        "no out": (["calibrate", REAL_FLIGHT], ["--out"]),
        "bad role": (["calibrate", REAL_FLIGHT, "--columns", "height=Altitude", *out],
                     ["unknown role 'height'", "time, y, vz and cmd"]),
    }[case]
    assert_one_line_error(cfdeploy(*args), *words)
    assert not (tmp_path / "cal.json").exists()


def test_the_fitted_vehicle_holds_its_thrust_gain_past_the_load_the_log_reaches(real_fit):
    fitted = load_calibration(real_fit)
    assert 13.0 < fitted.thrust_drift_until_s < 15.5  # the shared log: about 14.6 hover-seconds of flight
    end = fitted.thrust_drift_until_s
    assert fitted.thrust_gain(end) < fitted.thrust_gain(end - 3.0) < 1.0  # it drifts within the log
    assert fitted.thrust_gain(end + 20.0) == fitted.thrust_gain(end)  # and is held after it
    going_on = dataclasses.replace(fitted, thrust_drift_until_s=0.0)  # 0: the last rate goes on, as before
    assert going_on.thrust_gain(end + 20.0) < fitted.thrust_gain(end) - 0.05
