"""The realistic dry run flies the flight's take-off before its profile, and is measured as a flight is.

A flight does not start its profile with a step from the floor: the safety
machine's LIFTOFF ramps the thrust until the vehicle lifts off, its TAKEOFF
ramps the reference from there to the first level at
``SafetyLimits.takeoff_rate_m_s`` until the vehicle is there, and its metrics
are over the profile's rows, step 1 from the floor. ``cfdeploy sim --vehicle
realistic`` (the dry run of a flight) flies the same take-off, by the same
machine, logs it (a ``phase`` column, as a flight's log), and measures only
its profile, so that ``cfdeploy report SIM FLIGHT`` compares like with like.
The reduced model (the study's benchmark) still steps from rest at t = 0.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from cli_helpers import cfdeploy
from run_files import copy_without_metrics, profile_csv, read_log
from virtual_vehicles import virtual_crazyflie

from cfdeploy.record.run_data import load_run, load_runs
from cfdeploy.reporting.report import build_report
from cfdeploy.runtime.profiles import Profile
from cfdeploy.safety import SafetyLimits
from cfdeploy.session.closed_loop import closed_loop
from cfdeploy.session.flight import PHASE_CODES, FlightConfig, fly, prepare_flight
from cfdeploy.session.sim_run import SimConfig
from cfdeploy.session.simulate import prepare

LIMITS = SafetyLimits()  # the flight's defaults: the dry run reads the same
ARMED, LIFTOFF, TAKEOFF, FLYING = (PHASE_CODES[p] for p in ("armed", "liftoff", "takeoff", "flying"))
DT = 0.01
SHORT = ((0, 0.5), (3, 0.8))  # a short profile for the dry runs alone
SHORT_S = 5.0


@pytest.fixture(scope="module")
def dry_run(tmp_path_factory) -> Path:
    """The shipped LQI's dry run of SHORT on the realistic vehicle (default calibration)."""
    root = tmp_path_factory.mktemp("dry")
    proc = cfdeploy("sim", "--policy", "lqi", "--vehicle", "realistic", "--profile", profile_csv(root, *SHORT),
                    "--duration", SHORT_S, "--no-margins", "--out", root / "run")
    assert proc.returncode == 0, proc.stderr
    return root / "run"


# -- (a) the take-off is in the log, the metrics are the profile's --------------------------------------------------
def test_the_dry_run_logs_the_flight_s_take_off_before_its_profile(dry_run):
    log = read_log(dry_run)
    phase = log["phase"].to_numpy()
    order = list(dict.fromkeys(phase))
    assert order == [ARMED, LIFTOFF, TAKEOFF, FLYING]  # the flight's phases, in the flight's order, each once
    liftoff, takeoff, flying = log[phase == LIFTOFF], log[phase == TAKEOFF], log[phase == FLYING]
    floor = log["y"].iloc[0]
    assert abs(floor) < 1e-9  # the vehicle rests on the floor at the start
    assert liftoff["u"].isna().all() and liftoff["r"].isna().all()  # the machine's thrust ramp: no policy, no reference
    # The reference ramp: from where it lifted off, at the flight's take-off rate, to the first level.
    assert takeoff["r"].iloc[0] == pytest.approx(takeoff["y_meas"].iloc[0], abs=0.01) and takeoff["r"].iloc[0] > LIMITS.liftoff_z_m
    ramp = np.diff(takeoff["r"].to_numpy()[1:]) / DT
    assert ramp.max() == pytest.approx(LIMITS.takeoff_rate_m_s) and ramp.min() >= 0.0
    assert abs(flying["y_meas"].iloc[0] - SHORT[0][1]) <= LIMITS.takeoff_reach_m  # over only at the first level
    # Then the profile, from its first level, on the same clock: the run lasts the take-off and the profile.
    assert flying["r"].iloc[0] == SHORT[0][1] and len(flying) == round(SHORT_S / DT)
    manifest = json.loads((dry_run / "manifest.json").read_text())
    takeoff_record = manifest["takeoff"]
    assert takeoff_record["rate_m_s"] == LIMITS.takeoff_rate_m_s and takeoff_record["to_m"] == SHORT[0][1]
    assert [e["kind"] for e in takeoff_record["events"]] == ["armed", "spool_up", "liftoff", "takeoff_done"]
    assert abs(takeoff_record["hover"]["difference_pct"]) < 1.0  # the dry run's vehicle is its calibration
    assert manifest["phase_codes"] == PHASE_CODES


def test_the_dry_run_measures_its_profile_step_one_from_the_floor(dry_run):
    metrics = json.loads((dry_run / "metrics.json").read_text())
    log = read_log(dry_run)
    flying = log[log["phase"] == FLYING]
    first, second = metrics["segments"]
    assert first["r_from"] == pytest.approx(log["y"].iloc[0]) and first["r_to"] == SHORT[0][1]  # from the floor
    assert abs(flying["y_meas"].iloc[0] - SHORT[0][1]) <= LIMITS.takeoff_reach_m  # handed over at the level (its estimate)
    assert first["t_start"] == 0.0 and second["t_start"] == pytest.approx(SHORT[1][0])  # times from the profile's start
    assert second["r_from"] == SHORT[0][1]
    peak = flying["y"][flying["r"] == SHORT[0][1]].max()
    assert first["M_p"] == pytest.approx(max(0.0, 100 * (peak - 0.5) / (0.5 - first["r_from"])), abs=1e-6)
    assert "step 1 from the floor where the take-off began" in metrics["scope"]


def test_the_dry_run_read_back_and_measured_again_is_measured_the_same_way(dry_run, tmp_path):
    again = copy_without_metrics(dry_run, tmp_path / "again")
    stored, remeasured = load_run(dry_run), load_run(again)
    assert stored.t[0] == 0.0 and len(stored.t) == round(SHORT_S / DT)  # the profile's rows, t from its start
    for a, b in zip(stored.metrics.segments, remeasured.metrics.segments):
        for key in ("r_from", "r_to", "t_start", "M_p", "t_s", "t_r", "IACER"):
            assert b[key] == pytest.approx(a[key], abs=1e-6), key  # the log holds 10 digits


# -- (b) the policy flies from the lift-off ----------------------------------------------------------------------------
def test_the_policy_is_not_asked_on_the_floor_and_its_integral_starts_at_the_lift_off(dry_run):
    log = read_log(dry_run)
    phase, integral = log["phase"].to_numpy(), log["obs.integral_e"].to_numpy()
    first_asked = int(np.argmax(np.isfinite(log["u"].to_numpy())))
    assert phase[first_asked] == TAKEOFF and set(phase[:first_asked]) <= {ARMED, LIFTOFF, TAKEOFF}
    assert np.isnan(integral[:first_asked]).all() and abs(integral[first_asked]) < 1e-3  # nothing wound up on the floor
    assert np.any(np.abs(integral[first_asked:]) > 1e-3)  # and it integrates from there


# -- (d) the reduced model and the margin tests step from rest at t = 0 ---------------------------------------------
def test_the_reduced_model_still_steps_from_rest_at_t_zero(tmp_path):
    out = tmp_path / "reduced"
    proc = cfdeploy("sim", "--policy", "lqi", "--profile", profile_csv(tmp_path, *SHORT), "--duration", SHORT_S, "--no-margins",
                    "--out", out)
    assert proc.returncode == 0, proc.stderr
    log = read_log(out)
    assert "phase" not in log.columns and len(log) == round(SHORT_S / DT)
    assert log["t"].iloc[0] == 0.0 and log["r"].iloc[0] == SHORT[0][1]  # the step at t = 0, from rest
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["segments"][0]["r_from"] == log["y"].iloc[0] == 0.0 and metrics["segments"][0]["t_start"] == 0.0
    manifest = json.loads((out / "manifest.json").read_text())
    assert "takeoff" not in manifest and "scope" not in metrics
    for plant in ("nmp", "tms", "auv"):
        assert prepare(SimConfig(plant=plant, margins=False)).takeoff() is None


def test_the_realistic_margin_test_still_steps_from_the_floor():
    run = prepare(SimConfig(plant="crazyflie", policy="lqi", profile="multistep", vehicle="realistic", margins=False))
    assert run.takeoff() is not None and run.takeoff().level_m == 0.5
    step = closed_loop(run, run.plant, Profile("step", (0.0,), (1.0,), 0.05), takeoff=False)
    assert "phase" not in step.columns and step.array("r")[0] == 1.0


# -- (c) the dry run beside a flight of the same profile -----------------------------------------------------------
# A first level of 1 m: its band of 2 % is 2 cm. At 0.5 m (a 1 cm band) the LQI's slow last approach sits a few mm
# inside the band's edge for over a second, and the flight, measured on its estimate (2 mm of noise), settles when one
# sample says so (2.4 to 3.6 s over four flights), while the dry run is measured on its true altitude (2.3 to 2.4 s).
PROFILE = ((0, 1.0), (4, 0.6), (8, 1.0))
DURATION_S = 12.0


@pytest.fixture(scope="module")
def lqi_flight_and_dry_run(tmp_path_factory) -> tuple[Path, Path]:
    """The shipped LQI flown on PROFILE against the virtual Crazyflie (about 23 s: the lift-off and a 4 s take-off,
    the profile, the landing), and its dry run."""
    root = tmp_path_factory.mktemp("beside")
    profile = profile_csv(root, *PROFILE)
    with virtual_crazyflie(duration_s=60) as vcf:
        config = FlightConfig(policy="lqi", profile=profile, duration_s=DURATION_S, uri=vcf.uri, out=root / "flight")
        outcome = fly(prepare_flight(config))
    assert outcome.exit_code == 0, outcome.metrics["events"]
    proc = cfdeploy("sim", "--policy", "lqi", "--vehicle", "realistic", "--profile", profile, "--duration", DURATION_S,
                    "--no-margins", "--out", root / "dry")
    assert proc.returncode == 0, proc.stderr
    return root / "dry", outcome.path


@pytest.mark.realtime
def test_the_report_pairs_every_step_of_the_dry_run_and_the_flight(lqi_flight_and_dry_run):
    sim, flight = load_runs(list(lqi_flight_and_dry_run))
    doc = build_report([sim, flight])
    titles = [block.title for section in doc.sections for block in section.blocks if hasattr(block, "title")]
    for i in range(len(PROFILE)):
        assert any(title.startswith(f"step {i + 1}: ") for title in titles), titles
    sa, sb = sim.metrics.segments, flight.metrics.segments
    assert len(sa) == len(sb) == len(PROFILE)
    for i, (a, b) in enumerate(zip(sa, sb)):
        assert a["t_start"] == pytest.approx(b["t_start"], abs=2 * DT) == PROFILE[i][0]
        assert a["r_to"] == b["r_to"] and abs(a["r_from"] - b["r_from"]) < 0.05
        assert a["M_p"] is not None and b["M_p"] is not None and abs(a["M_p"] - b["M_p"]) <= 10.0, (i, a["M_p"], b["M_p"])
    assert sa[0]["t_s"] is not None and sb[0]["t_s"] is not None
    assert abs(sa[0]["t_s"] - sb[0]["t_s"]) <= 0.3, (sa[0]["t_s"], sb[0]["t_s"])
    # Both profiles start from the take-off's hand-over, so both traces start at t = 0 part of the way up: aligned
    # within a few ticks, not by the take-off's length.
    assert abs(doc.data["alignment"]["offset_s"]) < 0.2, doc.data["alignment"]
    assert abs(sim.y[0] - flight.y[0]) < 0.1
