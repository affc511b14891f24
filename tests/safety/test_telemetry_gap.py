"""A gap in the telemetry while the uplink works, through the real cflib, against the virtual Crazyflie.

The vehicle's telemetry goes silent (``LinkFaults.telemetry_gap_at_s``: it
still receives and acts on every setpoint and answers every request, but
streams no log block) while it hovers at 1 m, for 100, 300 and 1,000 ms and
for good. What it did meanwhile is asserted from its own record (its true z,
vz and motor command at every physics step), not from the host's log: a short
gap is held and the flight completes its profile; a longer one descends blind
and lands under 0.5 m/s. A link mute both ways is still an emergency stop
(tests/vehicles/test_flight.py).
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import pytest
from run_files import phases, profile_csv, read_log
from virtual_vehicles import floor_contacts, read_vehicle_record, record_events, virtual_crazyflie

from cfdeploy.safety import SafetyLimits
from cfdeploy.session.flight import FlightConfig, fly, prepare_flight

pytestmark = pytest.mark.realtime
LIMITS = SafetyLimits()
HOVER_M = 1.0


def fly_with_a_gap(tmp_path: Path, gap_s: float, hover_s: float = 5.0):
    """Hover at 1 m for ``hover_s`` (after the 4 s take-off ramp); 1.5 s into the hover the telemetry goes silent for
    ``gap_s``. The outcome, the host's log, the vehicle's own record, and when the gap began on the vehicle's clock."""
    record_path, out = tmp_path / "vehicle.csv", tmp_path / "run"
    outcome: list = []
    with virtual_crazyflie(duration_s=60.0, log_path=record_path) as vcf:
        config = FlightConfig(policy="td3", profile=profile_csv(tmp_path, (0, HOVER_M)), duration_s=hover_s, uri=vcf.uri, out=out)
        flight = prepare_flight(config)
        pilot = threading.Thread(target=lambda: outcome.append(fly(flight)), daemon=True)
        pilot.start()
        assert vcf.wait_for(lambda s: s.z_m > HOVER_M - 0.03, 20.0), "never reached the hover"
        time.sleep(1.5)
        gap_at = vcf.elapsed_s()
        vcf.set_faults(telemetry_gap_at_s=gap_at, telemetry_gap_s=gap_s)
        pilot.join(40.0)
        assert not pilot.is_alive(), "the flight did not end"
        assert vcf.wait_for(lambda s: not s.motors_on, 2.0)
        time.sleep(0.1)
    [result] = outcome
    return result, read_log(out), read_vehicle_record(record_path), gap_at


def gap_events(result) -> list[str]:
    """The safety machine's events (not the reboot after the flight)."""
    return [e["kind"] for e in result.metrics["events"] if e["kind"] != "reboot"]


def held(record, gap_at: float, gap_s: float):
    """The vehicle's true z over the gap and its true speed, from its record."""
    during = record[(record["t_s"] >= gap_at) & (record["t_s"] <= gap_at + gap_s + 0.1)]
    return during["z_m"].to_numpy(), during["vz_mps"].to_numpy(), during["motor_cmd"].to_numpy()


def test_a_100_ms_gap_is_held_and_the_flight_completes_its_profile(tmp_path):
    result, log, record, gap_at = fly_with_a_gap(tmp_path, 0.1)
    z, vz, cmd = held(record, gap_at, 0.1)
    assert (cmd > 0).all() and z.min() > HOVER_M - 0.1 and np.abs(vz).max() < 0.3  # held: motors on, near 1 m
    assert result.exit_code == 0, result.metrics["events"]
    assert phases(log)[-4:] == ["flying", "landing", "landed", "disarmed"]
    kinds = gap_events(result)
    assert "profile_done" in kinds and "touchdown" in kinds and "disarm" in kinds
    assert not {"stale_telemetry", "link_lost", "link_silent", "gap_too_long"} & set(kinds), kinds
    if "telemetry_gap" in kinds:  # a gap just over the stale limit (100 ms of it, and a log period) is held and resumed
        assert kinds.index("telemetry_back") == kinds.index("telemetry_gap") + 1
    assert record["z_m"].iloc[-1] == 0.0


def test_a_300_ms_gap_is_held_and_resumed(tmp_path):
    result, log, record, gap_at = fly_with_a_gap(tmp_path, 0.3)
    z, vz, cmd = held(record, gap_at, 0.3)
    assert (cmd > 0).all() and z.min() > HOVER_M - 0.1 and np.abs(vz).max() < 0.3, (z.min(), np.abs(vz).max())
    kinds = gap_events(result)
    assert kinds.count("telemetry_gap") == 1 and kinds[kinds.index("telemetry_gap") + 1] == "telemetry_back", kinds
    [back] = [e for e in result.metrics["events"] if e["kind"] == "telemetry_back" and e["action"] == "resume"]
    assert "dead reckoning was" in back["reason"]
    assert result.exit_code == 0 and phases(log)[-1] == "disarmed"
    assert phases(log)[phases(log).index("hold") + 1] == "flying"  # the policy flew the rest of the profile
    contacts = floor_contacts(record, gap_at)
    assert contacts and max(contacts) < LIMITS.max_touchdown_m_s, contacts


def test_a_1000_ms_gap_descends_blind_and_lands_under_half_a_metre_a_second(tmp_path):
    result, log, record, gap_at = fly_with_a_gap(tmp_path, 1.0)
    kinds = gap_events(result)
    assert ["telemetry_gap", "gap_too_long", "telemetry_back", "touchdown"] == [
        k for k in kinds if k in ("telemetry_gap", "gap_too_long", "telemetry_back", "touchdown")], kinds
    assert phases(log)[-5:] == ["hold", "blind_descent", "failsafe_landing", "landed", "disarmed"]
    z, vz, cmd = held(record, gap_at, 1.0)
    assert (cmd > 0).all() and z.min() > 0.5  # blind, but sinking under control: never a fall
    contacts = floor_contacts(record, gap_at)
    assert contacts and max(contacts) < LIMITS.max_touchdown_m_s, contacts
    assert result.exit_code == 1  # a failsafe: the flight did not complete its profile


def test_telemetry_that_never_returns_lands_blind_and_cuts_on_the_floor(tmp_path):
    result, log, record, gap_at = fly_with_a_gap(tmp_path, 30.0)
    kinds = gap_events(result)
    assert kinds[-3:] == ["gap_too_long", "blind_touchdown", "disarm"], kinds
    contacts = floor_contacts(record, gap_at)
    assert contacts and max(contacts) < LIMITS.max_touchdown_m_s, contacts
    # The motors went off only once the vehicle was on the floor: never a cut in the air.
    cut = record[(record["t_s"] > gap_at) & (record["motor_cmd"] == 0)]
    assert cut["z_m"].iloc[0] < 0.01, cut.iloc[0]
    assert any("telemetry silent" in text for _, text in record_events(record))
    assert result.exit_code == 1
