"""The take-off finds the vehicle's own hover, a vehicle that cannot lift is no flight, and flights follow one another.

Flights through the real cflib against the virtual Crazyflie on 127.0.0.1, the
vehicle's physics from another calibration than the one the tool flies on
(the default's): the study's own Crazyflie, which hovers about 35 % above it
(``cf21plus_real_flight_1m.json``), one 30 % lighter, and one whose full
thrust is under its weight.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest
from run_files import phases, profile_csv, read_log
from virtual_vehicles import read_vehicle_record, record_events, virtual_crazyflie

from cfdeploy.reporting.document import Paragraph
from cfdeploy.reporting.report import build_report, load_runs
from cfdeploy.runtime.errors import BadInput
from cfdeploy.session.flight import PHASE_CODES, FlightConfig, fly, prepare_flight
from sim.plants.crazyflie_calibration import CALIBRATIONS_DIR, default_calibration, load_calibration

pytestmark = pytest.mark.realtime

STUDY_VEHICLE = load_calibration(CALIBRATIONS_DIR / "cf21plus_real_flight_1m.json")
DEFAULT = default_calibration()
STEPS = ((0, 0.5), (3, 1.0), (6, 0.5))  # the multistep profile's levels, held 3 s each


def fly_against(tmp_path: Path, calibration, policy: str = "td3", name: str = "run", vcf=None, **config):
    """One flight of the default calibration against a virtual vehicle with ``calibration``; outcome, log, record."""
    profile = profile_csv(tmp_path, *STEPS)
    record = tmp_path / f"{name}-truth.csv"
    out = tmp_path / name

    def go(vehicle):
        cfg = FlightConfig(policy=policy, profile=profile, duration_s=9.0, uri=vehicle.uri, out=out, **config)
        return fly(prepare_flight(cfg))

    if vcf is not None:
        return go(vcf), read_log(out), None
    with virtual_crazyflie(duration_s=60.0, calibration=calibration, log_path=record) as vehicle:
        outcome = go(vehicle)
    return outcome, read_log(out), read_vehicle_record(record)


def manifest_of(outcome) -> dict:
    return json.loads((outcome.path / "manifest.json").read_text())


@pytest.mark.parametrize("policy", ["td3", "lqi"])
def test_the_studys_vehicle_35_percent_over_the_calibration_lifts_off_finds_its_hover_and_flies_the_profile(tmp_path, policy):
    outcome, log, truth = fly_against(tmp_path, STUDY_VEHICLE, policy)
    assert outcome.exit_code == 0, outcome.metrics["events"]
    assert phases(log) == ["armed", "liftoff", "takeoff", "flying", "landing", "landed", "disarmed"]
    assert truth["z_m"].max() > 0.9  # the vehicle's own record: it flew to the second level
    assert [round(s["r_to"], 3) for s in outcome.metrics["segments"]] == [0.5, 1.0, 0.5]
    assert all(s["M_p"] <= 25.0 for s in outcome.metrics["segments"]), outcome.metrics["segments"]
    takeoff = manifest_of(outcome)["hover"]
    # The study's vehicle hovers near 52k to 54k units (its calibration's hover command, drifting with its battery).
    assert 50_000 < takeoff["found_hover_units"] < 56_000 and 30.0 < takeoff["difference_pct"] < 45.0
    assert takeoff["calibration_hover_units"] == pytest.approx(DEFAULT.hover_cmd(), rel=1e-6)
    # In FLYING the hover followed the vehicle: its battery sags, so it needs more thrust as the flight goes on.
    low, high = takeoff["flying_hover_range_n"]
    assert takeoff["flying_hover_n"] > takeoff["found_hover_n"] and high > low
    logged = log["hover"][log["phase"] == PHASE_CODES["flying"]]
    assert logged.iloc[0] == pytest.approx(takeoff["found_hover_n"]) and logged.iloc[-1] == pytest.approx(takeoff["flying_hover_n"], rel=1e-3)
    assert outcome.metrics["safety"]["hover"] == takeoff
    # The report says how far the vehicle is from its calibration, and what to do about it.
    doc = build_report(load_runs([outcome.path]))
    [line] = [b for section in doc.sections for b in section.blocks if isinstance(b, Paragraph) and "hover:" in b.text]
    assert line.flag and "calibrate this vehicle (cfdeploy calibrate" in line.text and "% from the calibration's" in line.text


def test_a_vehicle_30_percent_lighter_than_its_calibration_flies_on_its_own_hover(tmp_path):
    outcome, log, truth = fly_against(tmp_path, replace(DEFAULT, mass_kg=DEFAULT.mass_kg * 0.7), "ddpg")
    assert outcome.exit_code == 0, outcome.metrics["events"]
    assert truth["z_m"].max() > 0.9 and all(s["M_p"] <= 25.0 for s in outcome.metrics["segments"])
    takeoff = manifest_of(outcome)["hover"]
    assert -35.0 < takeoff["difference_pct"] < -25.0


def test_a_vehicle_whose_full_thrust_is_under_its_weight_is_no_flight(tmp_path):
    # (no ground cushion: the default's doubles the thrust on the floor, and the vehicle would float in it, next test)
    outcome, log, truth = fly_against(tmp_path, replace(DEFAULT, mass_kg=DEFAULT.mass_kg * 1.6, ground_effect_floor=0.0))
    assert outcome.exit_code == 1
    kinds = [e["kind"] for e in outcome.metrics["events"]]
    assert "no_liftoff" in kinds and "takeoff_done" not in kinds and "profile_done" not in kinds
    [event] = [e for e in outcome.metrics["events"] if e["kind"] == "no_liftoff"]
    assert "did not lift off at thrust 0.439 N (60000 units)" in event["reason"] and "38842 units" in event["reason"]
    assert "calibrate" in event["reason"]
    assert truth["z_m"].max() < 0.01 and truth["motor_cmd"].iloc[-1] == 0  # it never left the floor, motors off
    assert phases(log)[-3:] == ["liftoff", "landed", "disarmed"]
    assert manifest_of(outcome)["hover"]["liftoff"] is False and "overall" not in outcome.metrics


def test_a_vehicle_that_only_floats_on_its_ground_cushion_is_no_flight_either(tmp_path):
    outcome, log, truth = fly_against(tmp_path, replace(DEFAULT, mass_kg=DEFAULT.mass_kg * 1.6))
    assert outcome.exit_code == 1 and truth["z_m"].max() < 0.1
    kinds = [e["kind"] for e in outcome.metrics["events"]]
    assert "takeoff_done" not in kinds and "profile_done" not in kinds
    [event] = [e for e in outcome.metrics["events"] if e["kind"] == "takeoff_not_reached"]
    assert "did not lift off past its ground cushion" in event["reason"] and "calibrate" in event["reason"]


def test_two_flights_in_a_row_against_one_vehicle_both_fly_the_reboot_between_them_recorded(tmp_path):
    record = tmp_path / "truth.csv"
    with virtual_crazyflie(duration_s=90.0, log_path=record) as vcf:
        first, _, _ = fly_against(tmp_path, None, name="first", vcf=vcf)
        second, log, _ = fly_against(tmp_path, None, name="second", vcf=vcf)
        assert vcf.reboots >= 1
    for outcome in (first, second):
        assert outcome.exit_code == 0, outcome.metrics["events"]
        [reboot] = manifest_of(outcome)["reboots"]
        assert reboot["done"] and "after the flight" in reboot["why"]
        assert any(e["kind"] == "reboot" and e["action"] == "reboot" for e in outcome.metrics["events"])
    assert "flying" in phases(log)
    assert any("power: the STM32 booted" in text for _, text in record_events(read_vehicle_record(record)))


def test_a_vehicle_found_locked_is_rebooted_at_connect_or_refused_with_no_reboot(tmp_path):
    with virtual_crazyflie(duration_s=60.0) as vcf:
        vcf.wait_for(lambda s: s.t_s > 0.1, 2.0)
        vcf.firmware.emergency_stop(vcf.elapsed_s(), "a previous flight's emergency stop")
        assert vcf.state().locked
        with pytest.raises(BadInput, match="the vehicle is locked .*power-cycle it, or fly without --no-reboot"):
            fly_against(tmp_path, None, name="refused", vcf=vcf, reboot=False)
        outcome, log, _ = fly_against(tmp_path, None, name="rebooted", vcf=vcf, keepalive=False)
    assert outcome.exit_code == 0, outcome.metrics["events"]
    [reboot] = manifest_of(outcome)["reboots"]
    assert reboot["done"] and reboot["why"].startswith("locked at connect")


def test_the_manifest_says_what_the_firmware_offers_and_cflibs_warnings_go_to_the_record(tmp_path):
    with virtual_crazyflie(duration_s=60.0, protocol_version=7) as vcf:  # the 2024 firmware's version
        outcome, _, _ = fly_against(tmp_path, None, vcf=vcf)
    backend = manifest_of(outcome)["backend"]
    assert backend["protocol_version"] == 7
    features = backend["features"]
    assert features["supervisor_port"] is False and features["emergency_stop_keepalive"].startswith("localization port")
    assert features["supervisor_state_logged"] is True
    warned = [e for e in outcome.metrics["events"] if e["kind"] == "cflib_warning"]
    assert len(warned) == 1 and "protocol version 12" in warned[0]["reason"]
    assert outcome.exit_code == 0
