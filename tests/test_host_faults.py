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
from repo_paths import ROOT
from run_files import read_log
from virtual_vehicles import read_vehicle_record, record_events, virtual_crazyflie

from cfdeploy.safety import SafetyLimits, crazyflie_dead_man_envelope
from sim.devices.crazyflie import VirtualCrazyflie
from sim.plants.crazyflie_realistic import default_calibration

pytestmark = pytest.mark.realtime
LIMITS = SafetyLimits()
ENVELOPE_TOP_M = crazyflie_dead_man_envelope(default_calibration()).top_m(LIMITS.ceiling_z_m, LIMITS.max_impact_m_s)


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
    assert apex < ENVELOPE_TOP_M < LIMITS.ceiling_z_m, apex  # without the envelope: 4.3 m (the issue saw 2.77 m)
    assert impact < LIMITS.max_impact_m_s, impact  # without it: 8.2 m/s
    # The host's own log ends at the kill, flushed (the flight's run directory is all a user has of the host's side).
    log = read_log(out)
    assert json.loads((out / "manifest.json").read_text())["dead_man_envelope"]["hold_s"] == 1.0
    assert (log["r"] > 0.99).any()
