"""What a flight does when the host fails it: killed mid-climb, frozen, on a slow link, or joined by a second host.

Every flight here is ``python -m cfdeploy fly`` in a subprocess, through the
real cflib, against a virtual Crazyflie in this process that writes its own
record (``log_path``: its true state at every physics step), because what
the vehicle did while the host could not see it is only there.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from cli_helpers import assert_one_line_error, ended
from crazyflie_safety import LIMITS, dead_man_envelope, envelope_top_m
from repo_paths import ROOT
from run_files import PHASE_CODES, phases, profile_csv, read_log
from virtual_vehicles import floor_contacts, read_vehicle_record, record_events, virtual_crazyflie

from cfdeploy.vehicles.vehicle_lock import VehicleLock
from sim.devices.crazyflie import LinkFaults, VirtualCrazyflie

pytestmark = pytest.mark.realtime
ENVELOPE_TOP_M = envelope_top_m(dead_man_envelope())


def fly_process(vcf: VirtualCrazyflie, out: Path, *options: str) -> subprocess.Popen:
    """``cfdeploy fly --policy td3`` at the vehicle, writing ``out``; ``options`` add to (or override) the defaults."""
    return subprocess.Popen(
        [sys.executable, "-m", "cfdeploy", "fly", "--policy", "td3", "--uri", vcf.uri, "--out", str(out), *options],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )


def wait_for_rows(out: Path, predicate, timeout_s: float) -> None:
    """Wait until the log.csv of a flight still running (another process writes it) holds a row where ``predicate`` holds."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            if (out / "log.csv").is_file() and predicate(read_log(out)).any():
                return
        except (ValueError, KeyError):  # the header only, or a row half written
            pass
        time.sleep(0.01)
    raise AssertionError(f"no such row in {out / 'log.csv'} within {timeout_s} s")


# -- the host dies during a climb -------------------------------------------------------------------
def test_a_host_killed_just_after_the_climb_step_leaves_the_vehicle_under_the_envelope(tmp_path):
    record_path, out = tmp_path / "vehicle.csv", tmp_path / "run"
    with virtual_crazyflie(duration_s=60.0, log_path=record_path) as vcf:
        proc = fly_process(vcf, out, "--profile", "multistep", "--duration", "14")  # 0.5 m for 10 s, then 1 m
        try:
            wait_for_rows(out, lambda log: log["r"] > 0.99, 30.0)  # the 0.5 -> 1 m step: the policy asks for all it can
            time.sleep(0.1)
            os.kill(proc.pid, signal.SIGKILL)
            killed_s = vcf.elapsed_s()
            proc.communicate(timeout=5)
        finally:
            proc.kill()
        # Nothing of the host's runs now: the firmware holds the last thrust until its keepalive watchdog cuts, and it falls.
        assert vcf.wait_for(lambda s: s.locked and s.z_m == 0.0, 5.0)
        time.sleep(0.1)
    record = read_vehicle_record(record_path)
    after = record[record["t_s"] >= killed_s]
    cut_s = next(t for t, text in record_events(record) if text.startswith("locked: emergency-stop watchdog"))
    assert 0.0 < cut_s - killed_s <= 1.1  # the keepalive's watchdog: within a second of the last keepalive
    assert after["motor_cmd"].iloc[0] > 0  # it was climbing on its last setpoint when the host died
    apex, impact = after["z_m"].max(), -after["vz_mps"].min()
    assert apex < ENVELOPE_TOP_M < LIMITS.ceiling_z_m, apex  # without the envelope: 4.3 m (from a hover at 0.58 m: 2.77 m)
    assert impact < LIMITS.max_impact_m_s, impact  # without it: 8.2 m/s
    # The host's own log ends at the kill, flushed (the flight's run directory is all a user has of the host's side).
    log = read_log(out)
    assert json.loads((out / "manifest.json").read_text())["dead_man_envelope"]["hold_s"] == 1.0
    assert (log["r"] > 0.99).any()


# -- a slow link ------------------------------------------------------------------------------------
def test_a_link_too_slow_for_the_loop_is_refused_before_anything_flies(tmp_path):
    record_path, out = tmp_path / "vehicle.csv", tmp_path / "run"
    with virtual_crazyflie(duration_s=60.0, log_path=record_path, faults=LinkFaults(latency_ms=50.0)) as vcf:
        proc = fly_process(vcf, out, "--profile", "step", "--connect-timeout", "25")
        refused = ended(proc, 40)
    # 50 ms each way: the round trip is about 100 ms, where 3 periods of 10 ms are the most a flight accepts.
    line = assert_one_line_error(refused, "preflight refused", "round trip", "30 ms")
    measured_ms = float(line.split("round trip is ")[1].split(" ms")[0])
    assert 95.0 <= measured_ms <= 200.0, line
    assert (read_vehicle_record(record_path)["motor_cmd"] == 0).all()  # not one setpoint with thrust
    assert not out.exists()


def test_connecting_over_a_150_ms_link_says_what_it_measured(tmp_path):
    with virtual_crazyflie(duration_s=30.0, faults=LinkFaults(latency_ms=150.0)) as vcf:
        proc = fly_process(vcf, tmp_path / "run", "--connect-timeout", "3")
        refused = ended(proc, 20)
    line = assert_one_line_error(refused, "answered", "packets", "round trip", "too slow")
    answered = int(line.split("answered ")[1].split(" packets")[0])
    round_trip_ms = float(line.split("round trip ")[1].split(" ms")[0])
    assert 3 <= answered <= 15 and 290.0 <= round_trip_ms <= 400.0, line  # 3 s of 300 ms request-reply pairs


def test_a_failsafe_landing_after_the_link_slowed_to_50_ms_touches_down_gently(tmp_path):
    record_path, out = tmp_path / "vehicle.csv", tmp_path / "run"
    with virtual_crazyflie(duration_s=60.0, log_path=record_path) as vcf:
        proc = fly_process(vcf, out, "--profile", profile_csv(tmp_path, (0, 0.6)), "--duration", "20")
        try:
            wait_for_rows(out, lambda log: log["phase"] == PHASE_CODES["flying"], 20.0)
            vcf.set_faults(latency_ms=50.0)  # the link slows in flight: 100 ms round trip, three times preflight's bound
            slowed_s = vcf.elapsed_s()
            time.sleep(0.5)
            proc.send_signal(signal.SIGINT)  # the failsafe landing, over the slow link
            _, stderr = proc.communicate(timeout=30)
        finally:
            proc.kill()
        assert vcf.wait_for(lambda s: not s.motors_on and s.z_m == 0.0, 3.0)
    assert proc.returncode == 1, stderr
    log = read_log(out)
    assert phases(log)[-3:] == ["failsafe_landing", "landed", "disarmed"]
    contacts = floor_contacts(read_vehicle_record(record_path), slowed_s)
    assert contacts and max(contacts) <= LIMITS.max_touchdown_m_s, contacts


# -- a frozen host --------------------------------------------------------------------------------------
def test_a_host_frozen_for_3_s_records_the_vehicles_own_cut_and_its_fall(tmp_path):
    record_path, out = tmp_path / "vehicle.csv", tmp_path / "run"
    with virtual_crazyflie(duration_s=60.0, log_path=record_path) as vcf:
        proc = fly_process(vcf, out, "--profile", profile_csv(tmp_path, (0, 0.5)), "--duration", "20")
        try:
            wait_for_rows(out, lambda log: (log["phase"] == PHASE_CODES["flying"]).cumsum() > 100, 20.0)  # a second of hover
            os.kill(proc.pid, signal.SIGSTOP)
            stopped_s = vcf.elapsed_s()
            time.sleep(3.0)
            os.kill(proc.pid, signal.SIGCONT)
            _, stderr = proc.communicate(timeout=20)
        finally:
            if proc.poll() is None:
                os.kill(proc.pid, signal.SIGCONT)
            proc.kill()
    # What the vehicle did meanwhile, from its own record: the keepalive's watchdog cut it, and it fell.
    record = read_vehicle_record(record_path)
    cut_s = next(t for t, text in record_events(record) if text.startswith("locked: emergency-stop watchdog"))
    assert 0.0 < cut_s - stopped_s < 1.2
    fell = record[record["t_s"] > cut_s]
    assert fell["z_m"].iloc[-1] == 0.0 and record.loc[record["t_s"] <= stopped_s, "z_m"].iloc[-1] > 0.3
    # What the host's record says: the gap in its own clock, then the vehicle's own cut and its fall; not a landing.
    assert proc.returncode == 1, stderr
    metrics = json.loads((out / "metrics.json").read_text())
    events = {e["kind"]: e for e in metrics["events"]}
    gap_s = float(events["host_stalled"]["reason"].split("did not run for ")[1].split(" s")[0])
    assert 2.9 <= gap_s <= 4.0, events["host_stalled"]
    said = events["vehicle_failsafe"]["reason"]
    assert "own failsafe cut its motors and locked it" in said and "fell from 0." in said and "to 0.00 m" in said, said
    assert not {"touchdown", "disarm", "overruns"} & set(events)
    assert metrics["safety"]["phase"] == "emergency_stop" and "ended emergency_stop" in stderr
    assert metrics["link"]["telemetry_late"] > 50  # the queued samples were dated by the vehicle's clock, not taken for fresh


# -- two hosts, one vehicle -------------------------------------------------------------------------------
def test_a_second_flight_on_the_same_vehicle_refuses_before_it_sends_anything(tmp_path):
    record_path, first_out, second_out = tmp_path / "vehicle.csv", tmp_path / "first", tmp_path / "second"
    with virtual_crazyflie(duration_s=60.0, log_path=record_path) as vcf:
        first = fly_process(vcf, first_out, "--profile", profile_csv(tmp_path, (0, 0.5)), "--duration", "8")
        try:
            wait_for_rows(first_out, lambda log: log["phase"] == PHASE_CODES["flying"], 20.0)
            packets_before = vcf.state().packets_in
            second = fly_process(vcf, second_out, "--profile", profile_csv(tmp_path, (0, 0.5), name="second.csv"))
            assert_one_line_error(ended(second, 30), vcf.uri, "already being flown", f"pid {first.pid}", str(first_out),
                                  "one vehicle, one pilot")
            _, first_stderr = first.communicate(timeout=30)
        finally:
            first.kill()
        events = [text for _, text in vcf.state().events]
        packets_from_the_first = vcf.state().packets_in - packets_before
    assert first.returncode == 0, first_stderr  # the first flew on, landed and disarmed
    assert not second_out.exists() and packets_from_the_first > 0
    assert not any("second peer" in text for text in events), events  # the second never sent a packet
    assert phases(read_log(first_out))[-1] == "disarmed"
    with VehicleLock(vcf.uri):  # released by the first on its way out
        pass
