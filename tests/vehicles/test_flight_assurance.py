"""Run-time assurance in flight: the policy under the monitor, through the real cflib, against the virtual Crazyflie.

The kept reduced-model TD3 (it overshoots the multistep's second step by over
60 % on the realistic vehicle) flies the multistep with ``--recovery lqi``:
the monitor hands the vehicle to the LQI before the step 1 -> 0.5 m undershoots
past its band, every step stays under 25 %, and the flight lands and disarms
with exit 0, no failsafe: its hand-overs are events, the log says who flew
each tick. The same on the virtual MAVLink vehicle (ArduPilot). A policy that
turns NaN is recovered, not landed.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from policies import nan_above
from repo_paths import ROOT
from run_files import phases, profile_csv, read_log
from virtual_vehicles import virtual_crazyflie, virtual_mavlink_vehicle

from cfdeploy.assurance.switch import POLICY, RECOVERY
from cfdeploy.session.flight import FlightConfig, fly, prepare_flight
from sim.devices.crazyflie import LinkFaults

pytestmark = pytest.mark.realtime
KEPT_TD3 = ROOT / "tests" / "data" / "models" / "crazyflie_td3_reduced_model.onnx"
FAILSAFES = {"geofence_z", "geofence_vz", "non_finite_action", "not_following", "stale_telemetry", "link_lost", "ceiling"}


def assured_flight(tmp_path, policy, profile="multistep", duration_s=None):
    with virtual_crazyflie(duration_s=90.0, faults=LinkFaults()) as vcf:
        config = FlightConfig(policy=str(policy), profile=profile, duration_s=duration_s, uri=vcf.uri, out=tmp_path / "run",
                              recovery="lqi")
        outcome = fly(prepare_flight(config))
    return outcome, read_log(tmp_path / "run")


def test_the_kept_td3_flies_the_multistep_under_the_recovery_lands_and_exits_0(tmp_path):
    outcome, log = assured_flight(tmp_path, KEPT_TD3)
    metrics = outcome.metrics
    assert outcome.exit_code == 0, [(e["kind"], e["reason"]) for e in metrics["events"]]
    assert phases(log)[-3:] == ["landing", "landed", "disarmed"]
    assert not FAILSAFES & {e["kind"] for e in metrics["events"]}
    assert max(s["M_p"] for s in metrics["segments"]) <= 25.0, [s["M_p"] for s in metrics["segments"]]
    summary = metrics["assurance"]
    handovers = [e for e in metrics["events"] if e["kind"] == "handover"]
    assert summary["handovers"] == len(handovers) >= 1
    ctl = log["ctl"].to_numpy()
    assert {POLICY, RECOVERY} <= set(np.unique(ctl[np.isfinite(ctl)]))
    manifest = json.loads((outcome.path / "manifest.json").read_text())
    assert manifest["assurance"]["recovery"]["algorithm"] == "lqi"


def test_a_policy_that_turns_nan_is_recovered_not_landed(tmp_path):
    policy = nan_above(0.8, tmp_path / "nan_above.onnx")
    outcome, log = assured_flight(tmp_path, policy, profile_csv(tmp_path, (0, 0.5), (3, 1.0)), duration_s=8.0)
    metrics = outcome.metrics
    assert outcome.exit_code == 0, [(e["kind"], e["reason"]) for e in metrics["events"]]
    kinds = [e["kind"] for e in metrics["events"]]
    assert "non_finite_action" not in kinds and "handover" in kinds
    [handover] = [e for e in metrics["events"] if e["kind"] == "handover"]
    assert "nan" in handover["reason"]
    flying = log[log["ctl"] == RECOVERY]
    assert abs(flying["y"].iloc[-1] - 1.0) < 0.1  # the recovery flew it to the second level
    assert np.isfinite(log["thrust"]).all()


def test_the_kept_td3_under_the_recovery_on_a_mavlink_vehicle(tmp_path):
    with virtual_mavlink_vehicle(duration_s=120.0) as v:
        config = FlightConfig(policy=str(KEPT_TD3), profile="multistep", uri=v.uri, out=tmp_path / "run", recovery="lqi",
                              connect_timeout_s=30.0)
        outcome = fly(prepare_flight(config))
    metrics = outcome.metrics
    assert outcome.exit_code == 0, [(e["kind"], e["reason"]) for e in metrics["events"]]
    assert max(s["M_p"] for s in metrics["segments"]) <= 25.0, [s["M_p"] for s in metrics["segments"]]
    assert metrics["assurance"]["handovers"] >= 1 and metrics["safety"]["phase"] == "disarmed"
    assert "ctl" in read_log(tmp_path / "run").columns
