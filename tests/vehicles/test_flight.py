"""Flights through the real cflib against the virtual Crazyflie on 127.0.0.1 (no mocks).

Each test starts its own virtual vehicle on a free port (``port=0``) and flies
it in real time, in this process (``cfdeploy.session.flight.fly``) or, where signals
and SIGKILL matter, as ``python -m cfdeploy fly`` in a subprocess. Profiles
are short so the file stays fast; every vehicle stops by itself after
``duration_s`` whatever happens to a test.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from cli_helpers import assert_one_line_error, cfdeploy
from policies import nan_above
from repo_paths import MODELS, ROOT
from run_files import PHASE_NAMES, phases, profile_csv, read_log, wait_for_phase
from virtual_vehicles import free_udp_port, virtual_crazyflie

from cfdeploy.controllers.load import read_card
from cfdeploy.safety import SafetyLimits
from cfdeploy.session.flight import PHASE_CODES, FlightConfig, fly, prepare_flight
from sim.devices.crazyflie import LinkFaults, VirtualCrazyflie

pytestmark = pytest.mark.realtime
CRAZYFLIE_MODELS = MODELS / "crazyflie"


# -- helpers ------------------------------------------------------------------------------------
def vehicle(duration_s: float = 40.0, **faults) -> VirtualCrazyflie:
    """A virtual Crazyflie that outlives any flight here, with the link faults named (``LinkFaults``'s fields)."""
    return virtual_crazyflie(duration_s=duration_s, faults=LinkFaults(**faults))


def flight(vcf: VirtualCrazyflie, tmp_path: Path, profile: str, duration_s: float, policy: str = "td3", on_connected=None, **config):
    """Fly in this process; the outcome and log.csv (units stripped from the column names)."""
    out = tmp_path / "run"
    config = FlightConfig(policy=policy, profile=profile, duration_s=duration_s, uri=vcf.uri, out=out, **config)
    outcome = fly(prepare_flight(config), on_connected=on_connected)
    return outcome, read_log(out)


def assert_every_tick(log: pd.DataFrame) -> None:
    """One row per tick, none missing, in time order."""
    assert len(log) > 0
    assert (log["tick"].to_numpy() == np.arange(len(log))).all()
    assert (np.diff(log["t"].to_numpy()) > 0).all()


def landed(vcf: VirtualCrazyflie, timeout_s: float = 1.5) -> bool:
    return vcf.wait_for(lambda s: not s.motors_on and s.z_m < 0.02, timeout_s)


# -- the normal flight ------------------------------------------------------------------------------
def test_a_multistep_flight_with_td3_takes_off_flies_lands_and_disarms(tmp_path):
    with vehicle() as vcf:
        profile = profile_csv(tmp_path, (0, 0.5), (2, 1.0), (4, 0.5))
        outcome, log = flight(vcf, tmp_path, profile, duration_s=6.0)
        assert outcome.exit_code == 0, outcome.metrics["events"]
        assert landed(vcf)
        state = vcf.state()
        assert state.setpoint_count >= len(log) - 5  # every tick sent its setpoint (loopback loses none)
    assert phases(log) == ["armed", "liftoff", "takeoff", "flying", "landing", "landed", "disarmed"]
    assert_every_tick(log)
    metrics, manifest = (json.loads((outcome.path / f).read_text()) for f in ("metrics.json", "manifest.json"))
    assert len(log) == metrics["timing"]["ticks"]
    # The takeoff is a ramp from the floor, not a step; the profile is tracked; never near the geofence.
    takeoff = log[log["phase"] == PHASE_CODES["takeoff"]]
    assert takeoff["r"].iloc[0] < 0.05 and takeoff["r"].diff().max() < 0.01
    flying = log[log["phase"] == PHASE_CODES["flying"]]
    assert [round(s["r_to"], 3) for s in metrics["segments"]] == [0.5, 1.0, 0.5]
    profile_t = flying["t"] - flying["t"].iloc[0]
    assert 0.85 < flying["y"][(profile_t > 2) & (profile_t < 4)].max() < 1.4  # climbed to the second level
    assert abs(flying["y"].iloc[-1] - 0.5) < 0.2  # on its way back down to the third (2 s holds: not settled)
    assert metrics["safety"]["phase"] == "disarmed" and not metrics["safety"]["failsafe"]
    # Thrust is sent in command units through the calibration: hover near 38.8k for 29 g.
    hover_cmd = manifest["calibration"]["hover_cmd"]
    assert abs(flying["cmd"].median() - hover_cmd) < 0.1 * hover_cmd
    link = metrics["link"]
    assert link["telemetry_age_ms_p50"] < 2.0 and link["telemetry_loss"] < 0.05 and link["round_trip_ms"] is not None
    assert manifest["backend"]["protocol_version"] == 12 and "virtual" in manifest["backend"]["firmware_version"]
    assert manifest["controller"]["card_sha256"] == read_card(CRAZYFLIE_MODELS / "td3.onnx").sha256()
    assert manifest["calibration"]["name"] == "cf21plus_default" and manifest["limits"]["max_z_m"] == 2.0
    assert (outcome.path / "plot.png").is_file()


# -- refusing to start --------------------------------------------------------------------------
def test_no_vehicle_at_the_uri_and_a_bad_uri_are_one_line_within_5_s(tmp_path):
    for uri, words in (
        (f"udp://127.0.0.1:{free_udp_port()}", ("no vehicle answered",)),
        ("udp://127.0.0.1", ("not a Crazyflie URI",)),
        ("tcp://127.0.0.1:19850", ("not a Crazyflie URI",)),
        ("radio://0/200/2M", ("channel",)),
    ):
        t0 = time.monotonic()
        proc = cfdeploy("fly", "--policy", "td3", "--uri", uri, "--out", tmp_path / "run")
        assert time.monotonic() - t0 < 5.0
        assert_one_line_error(proc, *words)
        assert not (tmp_path / "run").exists()


def test_a_peer_that_never_answers_times_out_with_one_line(tmp_path):
    with vehicle(mute_at_s=0.0) as vcf:  # the socket is there, nothing comes back: cflib alone would wait forever
        t0 = time.monotonic()
        proc = cfdeploy("fly", "--policy", "td3", "--uri", vcf.uri, "--connect-timeout", 1, "--out", tmp_path / "run")
        assert time.monotonic() - t0 < 3.0
    assert_one_line_error(proc, "no vehicle answered", "within 1 s")


# -- faults in flight -----------------------------------------------------------------------------
def test_a_mute_link_is_an_emergency_stop_within_150_ms_and_the_keepalive_cuts_the_motors(tmp_path):
    with vehicle(mute_at_s=2.5) as vcf:
        outcome, log = flight(vcf, tmp_path, profile_csv(tmp_path, (0, 0.5)), duration_s=5.0)
        # Nothing reaches a mute vehicle, our emergency stop included: the keepalive's watchdog cuts it.
        assert vcf.wait_for(lambda s: s.locked and not s.motors_on, 1.5)
        assert "emergency-stop watchdog" in vcf.state().lock_reason
    assert outcome.exit_code == 1
    [stop] = [e for e in outcome.metrics["events"] if e["action"] == "emergency_stop"]
    assert stop["kind"] in ("stale_telemetry", "link_lost")
    assert_every_tick(log)
    last = log.iloc[-1]
    assert PHASE_NAMES[int(last["phase"])] == "emergency_stop" and last["t"] == pytest.approx(stop["t_s"])
    assert last["meas_age"] <= 150.0  # the failsafe came within 150 ms of the last telemetry packet


def test_the_vehicle_dying_mid_flight_is_an_emergency_stop(tmp_path):
    with vehicle(die_at_s=2.5) as vcf:
        outcome, log = flight(vcf, tmp_path, profile_csv(tmp_path, (0, 0.5)), duration_s=5.0)
        assert vcf.state().dead
    assert outcome.exit_code == 1
    [stop] = [e for e in outcome.metrics["events"] if e["action"] == "emergency_stop"]
    assert stop["kind"] in ("link_lost", "stale_telemetry")
    assert_every_tick(log)
    assert log.iloc[-1]["meas_age"] <= 150.0
    assert PHASE_NAMES[int(log.iloc[-1]["phase"])] == "emergency_stop"


def test_a_policy_that_returns_nan_is_replaced_by_a_failsafe_landing(tmp_path):
    policy = nan_above(0.3, tmp_path / "nan_above.onnx")
    with vehicle() as vcf:
        outcome, log = flight(vcf, tmp_path, profile_csv(tmp_path, (0, 0.5)), duration_s=3.0, policy=str(policy))
        assert landed(vcf)
    assert outcome.exit_code == 1
    assert any(e["kind"] == "touchdown" for e in outcome.metrics["events"])  # landed under control, not cut
    assert phases(log)[:3] == ["armed", "liftoff", "takeoff"]
    assert phases(log)[-3:] == ["failsafe_landing", "landed", "disarmed"]
    [event] = [e for e in outcome.metrics["events"] if e["kind"] == "non_finite_action"]
    assert "nan" in event["reason"].lower()
    assert_every_tick(log)
    assert np.isnan(log["u"]).any() and np.isfinite(log["thrust"]).all()  # NaN never reached the vehicle


def test_a_geofence_breach_lands_under_control(tmp_path):
    # A profile above the fence is refused on the ground (prepare_flight); in the air the fence still guards against
    # what no check can foresee (an overshoot, a flyaway): here it is lowered under the profile after the check.
    with vehicle() as vcf:
        checked = prepare_flight(FlightConfig(policy="td3", profile=profile_csv(tmp_path, (0, 0.8)), duration_s=4.0, uri=vcf.uri,
                                              out=tmp_path / "run"))
        limits = replace(checked.limits, max_z_m=0.6, ceiling_z_m=1.2)
        outcome = fly(replace(checked, limits=limits))
        log = read_log(tmp_path / "run")
        assert landed(vcf)
    assert outcome.exit_code == 1
    assert [e["kind"] for e in outcome.metrics["events"] if e["action"] == "failsafe_landing"] == ["geofence_z"]
    assert phases(log)[-3:] == ["failsafe_landing", "landed", "disarmed"]
    assert log["y"].max() < limits.ceiling_z_m
    assert_every_tick(log)


def test_30_percent_packet_loss_after_connect_never_flies_away(tmp_path):
    with vehicle(seed=3) as vcf:
        outcome, log = flight(vcf, tmp_path, profile_csv(tmp_path, (0, 0.5)), duration_s=3.0,
                              on_connected=lambda path: vcf.set_faults(loss=0.3, loss_from_s=0.0))
        assert vcf.wait_for(lambda s: not s.motors_on, 2.5)
        state = vcf.state()
    assert state.dropped_in > 100 and state.dropped_out > 100
    assert outcome.exit_code in (0, 1)
    assert log["y"].max() < SafetyLimits().max_z_m
    assert PHASE_NAMES[int(log.iloc[-1]["phase"])] in ("disarmed", "emergency_stop")
    loss = outcome.metrics["link"]["telemetry_loss"]
    assert 0.15 < loss < 0.45  # the estimate from the vehicle's timestamps sees the 30 %
    assert_every_tick(log)


# -- signals, in a subprocess ---------------------------------------------------------------------
def start_flight(vcf: VirtualCrazyflie, tmp_path: Path, profile: str, duration_s: float) -> tuple[subprocess.Popen, Path]:
    out = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "cfdeploy", "fly", "--policy", "td3", "--profile", profile, "--duration", str(duration_s),
         "--uri", vcf.uri, "--out", str(out)],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    return proc, out


def test_ctrl_c_lands_under_control_and_exits_non_zero(tmp_path):
    with vehicle() as vcf:
        proc, out = start_flight(vcf, tmp_path, profile_csv(tmp_path, (0, 0.4)), 20.0)
        try:
            wait_for_phase(out, "takeoff", 15.0)
            time.sleep(1.0)
            proc.send_signal(signal.SIGINT)
            _, stderr = proc.communicate(timeout=15)
        finally:
            proc.kill()
        assert landed(vcf)
        assert not vcf.state().locked or "keepalive" in vcf.state().lock_reason
    assert proc.returncode == 1, stderr
    metrics = json.loads((out / "metrics.json").read_text())
    [stop] = [e for e in metrics["events"] if e["kind"] == "stop_requested"]
    assert stop["action"] == "failsafe_landing" and "SIGINT" in stop["reason"]
    log = read_log(out)
    assert phases(log)[-3:] == ["failsafe_landing", "landed", "disarmed"]
    assert_every_tick(log)


def test_sigkill_loses_at_most_the_last_100_ms_of_the_log(tmp_path):
    with vehicle() as vcf:
        proc, out = start_flight(vcf, tmp_path, profile_csv(tmp_path, (0, 0.4)), 20.0)
        try:
            wait_for_phase(out, "takeoff", 15.0)
            time.sleep(0.7)
            killed_unix = time.time()
            os.kill(proc.pid, signal.SIGKILL)
            proc.communicate(timeout=5)
        finally:
            proc.kill()
        # The host is gone: the emergency-stop keepalive stops, and the firmware cuts within 1 s.
        assert vcf.wait_for(lambda s: not s.motors_on, 1.5)
    manifest = json.loads((out / "manifest.json").read_text())
    log = read_log(out)
    assert_every_tick(log)
    last_unix = manifest["t0_unix"] + log["t"].iloc[-1]
    assert killed_unix - last_unix <= 0.1 + 0.01  # 0.01: the wall and monotonic clocks' offset, read once


# -- cfdeploy emulate -----------------------------------------------------------------------------
def test_emulate_runs_the_virtual_crazyflie_in_the_foreground_and_checks_its_options():
    proc = cfdeploy("emulate", "--port", 0, "--duration", 0.3)
    assert proc.returncode == 0, proc.stderr
    assert "udp://127.0.0.1:" in proc.stdout and "motors off" in proc.stdout
    assert_one_line_error(cfdeploy("emulate", "--port", 0, "--loss", 2), "loss")
