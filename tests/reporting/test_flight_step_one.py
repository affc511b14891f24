"""A flight's step 1 is measured from the floor where its take-off began, as a simulation measures it from rest.

The take-off ramps the reference from the floor to the first level and hands
the profile a vehicle still part of the way up. Measured from that hand-over
height, step 1 would be a few centimetres: a small overshoot a large M_p, a
2 % band under the estimate's noise. ``run_metrics``' ``first_from`` and
``profile_metrics`` measure it from the floor instead, time still from the
profile's start. The flight here is a short one against the virtual
Crazyflie on 127.0.0.1, with the shipped LQI.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from cli_helpers import cfdeploy
from run_files import copy_without_metrics, profile_csv, read_log
from virtual_vehicles import virtual_crazyflie

from cfdeploy.analysis.metrics import run_metrics, takeoff_floor
from cfdeploy.record.run_data import load_run, load_runs
from cfdeploy.reporting.report import build_report
from cfdeploy.runtime.loop import loop_columns
from cfdeploy.session.flight import PHASE_CODES, FlightConfig, fly, prepare_flight
from cfdeploy.session.flight_loop import FLIGHT_COLUMNS, FlightResult, profile_metrics

DT = 0.01


def handed_over_response() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A profile that finds the output at 0.3 m, takes it to 0.52 m and lets it settle at its level 0.5 m."""
    t = np.arange(0.0, 6.0, DT)
    rise = 0.3 + 0.22 * np.clip(t / 1.0, 0.0, 1.0)  # 0.3 -> 0.52 in 1 s
    y = np.where(t < 1.0, rise, 0.5 + 0.02 * np.exp(-(t - 1.0) / 0.3))
    return t, np.full_like(t, 0.5), y


# -- run_metrics' first_from -------------------------------------------------------------------------------------
def test_first_from_measures_step_one_from_the_floor_and_leaves_the_rest_alone():
    t, r, y = handed_over_response()
    u = np.zeros_like(t)
    handed = run_metrics(t, r, y, u, period_s=DT)["segments"][0]
    floor = run_metrics(t, r, y, u, period_s=DT, first_from=0.0)["segments"][0]
    assert handed["r_from"] == pytest.approx(0.3) and floor["r_from"] == 0.0
    # 2 cm past 0.5 m: 10 % of the 0.2 m step from the hand-over, 4 % of the 0.5 m step from the floor.
    assert handed["M_p"] == pytest.approx(10.0, abs=0.1)
    assert floor["M_p"] == pytest.approx(4.0, abs=0.05)
    # The band is 2 % of the step: 1 cm from the floor, 4 mm from the hand-over. Times from the profile's start.
    settle = lambda band: 1.0 + 0.3 * math.log(0.02 / band)  # noqa: E731  (0.5 + 0.02 e^(-(t-1)/0.3) enters the band)
    assert floor["t_s"] == pytest.approx(settle(0.01), abs=2 * DT)
    assert handed["t_s"] == pytest.approx(settle(0.004), abs=2 * DT)
    # 90 % of the way from the floor is 0.45 m; the output started past 10 % (0.05 m), so t_r counts from the start.
    assert floor["t_r"] == pytest.approx((0.45 - 0.3) / 0.22, abs=2 * DT)
    assert floor["M_u"] == 0.0
    # Nothing but step 1's figures from r_from moves: its integrals, the effort, e_ss are the same.
    for key in ("ISE", "ITAE", "IACE", "IACER", "u_max", "e_ss", "t_start", "t_end", "r_to"):
        assert floor[key] == handed[key], key


def test_first_from_changes_only_the_first_segment():
    t = np.arange(0.0, 12.0, DT)
    r = np.where(t < 6.0, 0.5, 1.0)
    y = np.where(t < 6.0, 0.5 - 0.2 * np.exp(-t / 0.4), 1.0 - 0.5 * np.exp(-(t - 6.0) / 0.4))
    u = np.sin(t)
    default, given = (run_metrics(t, r, y, u, period_s=DT, first_from=f)["segments"] for f in (None, 0.02))
    assert default[0]["r_from"] == pytest.approx(0.3) and given[0]["r_from"] == 0.02
    assert given[1] == default[1] and given[1]["r_from"] == 0.5


def test_the_take_off_floor_is_the_first_take_off_row_with_a_finite_output():
    phase = np.array([1, 1, 2, 2, 2, 3, 3], dtype=float)
    y = np.array([0.0, 0.001, math.nan, 0.004, 0.05, 0.3, 0.4])
    assert takeoff_floor(phase, y, PHASE_CODES["takeoff"]) == 0.004
    assert takeoff_floor(np.full(3, 3.0), np.array([0.3, 0.4, 0.5]), PHASE_CODES["takeoff"]) is None


# -- profile_metrics on a flight's rows --------------------------------------------------------------------------
def flight_rows(phases_and_y: list[tuple[str, float, float]]) -> FlightResult:
    """A FlightResult of rows (phase, r, y), 100 Hz, u 0; FLYING's first row is the profile's start."""
    columns = [*loop_columns([]), *FLIGHT_COLUMNS]
    rows, fly_t = [], None
    for k, (phase, r, y) in enumerate(phases_and_y):
        t = k * DT
        if phase == "flying" and fly_t is None:
            fly_t = t
        row = {"tick": k, "t": t, "r": r, "y": y, "y_meas": y, "u": 0.0, "phase": PHASE_CODES[phase]}
        rows.append(tuple(row.get(c, math.nan) for c in columns))
    return FlightResult(columns, rows, fly_t_s=fly_t)


def test_profile_metrics_measures_step_one_from_where_the_take_off_began():
    ramp = [("takeoff", 0.01 + 0.0025 * k, 0.01 + 0.002 * k) for k in range(196)]  # floor 0.01 m, hands over at 0.4 m
    flying = [("flying", 0.5, 0.5 - 0.1 * math.exp(-k * DT / 0.3)) for k in range(400)]
    measured = profile_metrics(flight_rows([("armed", math.nan, 0.01), *ramp, *flying]), 1.0 / DT)
    step = measured["segments"][0]
    assert step["r_from"] == pytest.approx(0.01) and step["r_to"] == 0.5
    assert step["t_start"] == 0.0  # time from the profile's start
    assert "step 1 from the floor where the take-off began" in measured["scope"]


def test_profile_metrics_without_a_take_off_measures_step_one_from_the_profile_s_start():
    flying = [("flying", 0.5, 0.5 - 0.1 * math.exp(-k * DT / 0.3)) for k in range(400)]
    no_floor = [("takeoff", 0.01, math.nan)] * 3  # take-off rows, none with an estimate
    for rows in (flying, [*no_floor, *flying]):
        measured = profile_metrics(flight_rows([("armed", math.nan, 0.01), *rows]), 1.0 / DT)
        assert measured["segments"][0]["r_from"] == pytest.approx(0.4)
        assert "no take-off with an altitude was logged" in measured["scope"]


# -- a flight, end to end ----------------------------------------------------------------------------------------
PROFILE = ((0, 0.5), (4, 0.8))
DURATION_S = 6.0


@pytest.fixture(scope="module")
def lqi_flight(tmp_path_factory) -> Path:
    """The shipped LQI flown on PROFILE against the virtual Crazyflie (about 14 s)."""
    root = tmp_path_factory.mktemp("step_one")
    profile = profile_csv(root, *PROFILE)
    with virtual_crazyflie(duration_s=40) as vcf:
        config = FlightConfig(policy="lqi", profile=profile, duration_s=DURATION_S, uri=vcf.uri, out=root / "flight")
        outcome = fly(prepare_flight(config))
    assert outcome.exit_code == 0, outcome.metrics["events"]
    return outcome.path


@pytest.mark.realtime
def test_a_flight_measures_step_one_from_the_floor_and_the_lqi_settles_it(lqi_flight):
    metrics = json.loads((lqi_flight / "metrics.json").read_text())
    log = read_log(lqi_flight)
    floor = log["y"][log["phase"] == PHASE_CODES["liftoff"]].dropna().iloc[0]  # where the take-off's thrust ramp began
    flying = log[log["phase"] == PHASE_CODES["flying"]]
    handed_over = flying["y"].iloc[0]
    step = metrics["segments"][0]
    assert step["r_from"] == pytest.approx(floor, abs=1e-9) and abs(step["r_from"]) < 0.1  # the floor reading
    assert handed_over > step["r_from"] + 0.4  # where the take-off handed over: at the first level (within 5 cm)
    assert step["r_to"] == 0.5 and metrics["segments"][1]["r_from"] == 0.5
    assert step["t_s"] is not None and step["t_s"] < PROFILE[1][0]  # the shipped LQI settles step 1
    # M_p in percent of the step from the floor, over the profile's rows.
    peak = flying["y"][flying["r"] == 0.5].max()
    assert step["M_p"] == pytest.approx(max(0.0, 100 * (peak - 0.5) / (0.5 - floor)), abs=1e-6)
    assert "from the floor where the take-off began" in metrics["scope"]


@pytest.mark.realtime
def test_a_flight_measured_again_from_its_log_is_measured_the_same_way(lqi_flight, tmp_path):
    again = copy_without_metrics(lqi_flight, tmp_path / "again")
    remeasured = load_run(again).metrics
    stored = json.loads((lqi_flight / "metrics.json").read_text())
    assert remeasured.segments[0]["r_from"] == pytest.approx(stored["segments"][0]["r_from"])
    assert remeasured.segments[0]["M_p"] == pytest.approx(stored["segments"][0]["M_p"], abs=1e-6)


@pytest.mark.realtime
def test_the_flight_beside_its_dry_run_pairs_step_one_from_the_floor(lqi_flight, tmp_path):
    dry = tmp_path / "dry"
    profile = profile_csv(tmp_path, *PROFILE)
    proc = cfdeploy("sim", "--policy", "lqi", "--vehicle", "realistic", "--profile", profile, "--duration", DURATION_S,
                    "--no-margins", "--out", dry)
    assert proc.returncode == 0, proc.stderr
    sim, flight = load_runs([dry, lqi_flight])
    for run in (sim, flight):
        assert abs(run.metrics.segments[0]["r_from"]) < 0.05 and run.metrics.segments[0]["r_to"] == 0.5
    doc = build_report([sim, flight])
    titles = [block.title for section in doc.sections for block in section.blocks if hasattr(block, "title")]
    assert any(title.startswith("step 1: ") for title in titles) and any(title.startswith("step 2: ") for title in titles)
    # The flight's profile starts past 10 % of step 1 (the take-off took it there): the dead time is step 2's.
    assert "step 2 (the first that both begin short of 10 % of)" in doc.data["alignment"]["text"]
