"""Run-time assurance: a policy under the monitor, the recovery controller ready (cfdeploy.assurance).

The monitor's prediction is checked against a sweep of the biases it claims
to bound; the switch on the realistic vehicle (the dry run of a flight): the
kept reduced-model TD3, which overshoots the second step by over 60 %, is
handed to the recovery before it does and flies every step under 25 %; a
policy that emits NaN is recovered, not stopped; the shipped flight
controllers are never handed over and fly as without it; what the user gets
wrong is one line and exit 2. A flight of the virtual Crazyflie under the
recovery is in tests/vehicles/test_flight_assurance.py.
"""

from __future__ import annotations

import json
import math
import random

import numpy as np
import pytest
from cli_helpers import assert_one_line_error, cfdeploy
from repo_paths import MODELS, ROOT
from run_files import read_log

from cfdeploy.assurance.prediction import Envelope
from cfdeploy.assurance.setup import assure, recovery_controller
from cfdeploy.assurance.switch import POLICY, RECOVERY
from cfdeploy.controllers.load import load_policy
from cfdeploy.runtime.clock import SimulatedClock
from cfdeploy.runtime.loop import DivergenceMonitor, run_loop
from cfdeploy.runtime.observation import ObservationBuilder
from cfdeploy.runtime.profiles import builtin_profile
from cfdeploy.safety import SafetyLimits, crazyflie_thrust_calibration
from cfdeploy.vehicles.plant import PlantBackend
from sim.plants import PLANTS, make_plant
from sim.plants.crazyflie_calibration import default_calibration

KEPT_TD3 = ROOT / "tests" / "data" / "models" / "crazyflie_td3_reduced_model.onnx"
SPEC = PLANTS["crazyflie"].spec


def crazyflie_assurance(policy=None, **options):
    policy = policy or load_policy(MODELS / "crazyflie" / "td3.onnx", SPEC)
    builder = ObservationBuilder(policy.card.observations, "y", 0.01)
    cal = default_calibration()
    return assure(policy, builder, recovery_controller("lqi", SPEC), SPEC, 0.01, calibration=cal, limits=SafetyLimits(),
                  thrust=crazyflie_thrust_calibration(cal), **options)


def sim(tmp_path, *args, name="run"):
    out = tmp_path / name
    proc = cfdeploy("sim", "--vehicle", "realistic", "--no-margins", "--out", out, *args)
    assert proc.returncode == 0, proc.stderr
    return json.loads((out / "metrics.json").read_text()), out


def steps_mp(metrics) -> list[float]:
    return [s["M_p"] for s in metrics["segments"]]


# -- the prediction ------------------------------------------------------------------------------------------------
def test_the_two_extreme_biases_bound_the_prediction_of_every_bias_between():
    predictor = crazyflie_assurance().predictor
    rng = random.Random(3)
    for _ in range(60):
        z, vz = rng.uniform(0.2, 1.5), rng.uniform(-1.5, 1.5)
        rotor, u_next, r = rng.uniform(-0.1, 0.1), rng.uniform(-0.2, 0.2), rng.choice((0.5, 1.0))
        envelope = Envelope(r - 0.1, r + 0.1, 2.0, 0.0)
        worst, _ = predictor.worst([z, vz], rotor, r, u_next, envelope)
        swept = min(predictor._run([z, vz], rotor, r, u_next, b, envelope)[0]
                    for b in np.linspace(-predictor.bias, predictor.bias, 11))
        assert worst <= swept + 1e-9, (z, vz, rotor, u_next, worst, swept)


def test_the_model_stops_on_the_floor_and_a_vehicle_resting_there_is_inside():
    predictor = crazyflie_assurance().predictor
    margin, _ = predictor.worst([0.0, 0.0], -0.05, 0.0, -0.05, Envelope(0.0, 0.1, 2.0, 0.0))
    assert margin >= 0.0  # pushed down on the floor, it stays on it
    assert predictor.worst_state[0] == pytest.approx(0.0)


def test_the_hand_over_is_bumpless_the_recoverys_first_command_is_the_policys_last():
    a = crazyflie_assurance()
    x, r = [0.93, -0.74], 0.5
    for u in (-0.17, 0.0, 0.08):
        a.rec_builder.reset()
        integral = a.predictor.bumpless_integral(x, r, u)
        assert a.predictor.command([*x], r, integral) == pytest.approx(u, abs=1e-12)
    # beyond the recovery's bounds: its first command is its bound
    assert a.predictor.command(x, r, a.predictor.bumpless_integral(x, r, 5.0)) == pytest.approx(a.predictor.high)


# -- the switch on the realistic vehicle -----------------------------------------------------------------------------
@pytest.mark.slow
def test_the_kept_td3_flies_every_step_under_25_percent_under_the_recovery_and_over_60_without(tmp_path):
    bare, _ = sim(tmp_path, "--policy", KEPT_TD3, name="bare")
    assured, out = sim(tmp_path, "--policy", KEPT_TD3, "--recovery", "lqi", name="assured")
    assert max(steps_mp(bare)) > 60.0, steps_mp(bare)
    assert max(steps_mp(assured)) <= 25.0, steps_mp(assured)
    summary = assured["assurance"]
    assert summary["handovers"] >= 1 and 0.0 < summary["recovery_share"] < 1.0
    handovers = [e for e in assured["events"] if e["kind"] == "handover"]
    assert len(handovers) == summary["handovers"] and all("predicted" in e["reason"] for e in handovers)
    log = read_log(out)
    ctl = log["ctl"].to_numpy()
    assert set(np.unique(ctl[np.isfinite(ctl)])) == {POLICY, RECOVERY}
    # bumpless: on the tick the recovery takes over, its command is the policy's last (within its bounds)
    u = log["u"].to_numpy()
    first = [i for i in range(1, len(ctl)) if ctl[i] == RECOVERY and ctl[i - 1] == POLICY]
    assert first and all(abs(u[i] - u[i - 1]) < 1e-6 for i in first), [(u[i - 1], u[i]) for i in first]
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["assurance"]["recovery"]["algorithm"] == "lqi" and manifest["assurance"]["latch"] is False


@pytest.mark.slow
def test_the_report_and_replay_say_which_ticks_the_recovery_flew(tmp_path):
    metrics, run = sim(tmp_path, "--policy", KEPT_TD3, "--recovery", "lqi")
    proc = cfdeploy("report", run, "--out", tmp_path / "report.md")
    assert proc.returncode == 0, proc.stderr
    text = (tmp_path / "report.md").read_text()
    line = next(line for line in text.splitlines() if "run-time assurance" in line)
    assert f"{metrics['assurance']['handovers']} hand-over(s)" in line and "shaded in the plot" in line
    proc = cfdeploy("replay", run, "--policy", KEPT_TD3)
    assert proc.returncode == 0, proc.stderr
    assert "recovery (run-time assurance)" in proc.stdout and "0 ticks beyond the bound" in proc.stdout


@pytest.mark.slow
@pytest.mark.parametrize("policy", ["td3", "ddpg", "ppo"])
def test_a_fit_to_fly_controller_is_never_handed_over_and_flies_as_without(tmp_path, policy):
    bare, _ = sim(tmp_path, "--policy", policy, name="bare")
    assured, _ = sim(tmp_path, "--policy", policy, "--recovery", "lqi", name="assured")
    assert assured["assurance"]["handovers"] == 0, [e["reason"] for e in assured["events"] if e["kind"] == "handover"]
    assert np.allclose(steps_mp(assured), steps_mp(bare), atol=1.0)


@pytest.mark.slow
def test_latch_keeps_the_recovery_in_control_to_the_end(tmp_path):
    metrics, out = sim(tmp_path, "--policy", KEPT_TD3, "--recovery", "lqi", "--latch")
    summary = metrics["assurance"]
    assert summary["handovers"] == 1 and summary["hand_backs"] == 0
    ctl = read_log(out)["ctl"].to_numpy()
    i = int(np.flatnonzero(ctl == RECOVERY)[0])
    assert (ctl[i:][np.isfinite(ctl[i:])] == RECOVERY).all()
    assert max(steps_mp(metrics)) <= 25.0


class NanAfter:
    """A policy that flies as ``policy`` does, then answers NaN from ``t_s`` on (every tick is 10 ms)."""

    def __init__(self, policy, t_s: float):
        self.policy, self.card, self.ticks, self.after = policy, policy.card, 0, int(round(t_s / 0.01))

    def reset(self):
        self.policy.reset()

    def act(self, obs):
        self.ticks += 1
        return math.nan if self.ticks > self.after else self.policy.act(obs)

    def linear_gain(self):
        return None

    def describe(self):
        return {"algorithm": "nan-after"}


def test_a_policy_that_emits_nan_after_5_s_is_recovered_not_stopped():
    policy = NanAfter(load_policy(MODELS / "crazyflie" / "td3.onnx", SPEC), 5.0)
    builder = ObservationBuilder(policy.card.observations, "y", 0.01)
    assurance = assure(policy, builder, recovery_controller("lqi", SPEC), SPEC, 0.01)
    profile = builtin_profile("multistep", SPEC)
    with PlantBackend(make_plant("crazyflie")) as backend:
        result = run_loop(backend, policy, builder, profile, SimulatedClock(), 100.0, "y",
                          monitor=DivergenceMonitor(SPEC.divergence_bound), assured=assurance)
    assert result.status == "complete" and not result.events  # no fault: the loop never saw the NaN
    [handover] = assurance.stats.events
    assert handover.kind == "handover" and "nan" in handover.reason and handover.t_s == pytest.approx(5.0, abs=0.02)
    u = result.array("u")
    assert np.isfinite(u).all()
    y, r = result.array("y"), result.array("r")
    assert abs(y[-1] - r[-1]) < 0.01  # the recovery flew the rest of the profile


# -- what the user gets wrong ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("args, words", [
    (("--policy", "td3", "--recovery", "pid"), ("--recovery pid", "lqi")),
    (("--policy", "td3", "--recovery", str(MODELS / "tms" / "lqi.onnx")), ("tms", "not the crazyflie")),
    (("--policy", "td3", "--recovery", str(MODELS / "crazyflie" / "ppo.onnx")), ("not linear",)),
    (("--recovery", "lqi"), ("--recovery", "--policy")),
    (("--policy", "td3", "--latch"), ("--latch", "--recovery")),
    (("--plant", "nmp", "--policy", "td3", "--recovery", "lqi"), ("--recovery", "crazyflie", "nmp")),
])
def test_a_bad_recovery_is_one_line_and_exit_2(tmp_path, args, words):
    proc = cfdeploy("sim", "--out", tmp_path / "run", *args)
    assert_one_line_error(proc, *words)
    assert not (tmp_path / "run").exists()


def test_fly_refuses_a_bad_recovery_before_connecting(tmp_path):
    proc = cfdeploy("fly", "--policy", "td3", "--recovery", "pid", "--uri", "udp://127.0.0.1:9", "--out", tmp_path / "run")
    assert_one_line_error(proc, "--recovery pid")


def test_the_written_out_prediction_is_the_general_one():
    predictor = crazyflie_assurance().predictor
    rng = random.Random(5)
    for _ in range(40):
        x = [rng.uniform(0.0, 1.5), rng.uniform(-1.5, 1.5)]
        args = (rng.uniform(-0.1, 0.1), rng.choice((0.5, 1.0)), rng.choice((rng.uniform(-0.2, 0.2), math.nan)),
                rng.uniform(-predictor.bias, predictor.bias), Envelope(0.4, 1.1, 2.0, 0.0), rng.choice((math.inf, 0.05)))
        fast = predictor._run_z_vz(list(x), *args)
        assert predictor._run_n(list(x), *args) == pytest.approx(fast, abs=1e-9)
