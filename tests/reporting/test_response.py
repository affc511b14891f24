"""How a run's loop ended: settled, not settled (stable, held out of the band) or unstable, through the real loop."""

from __future__ import annotations

import json

import pytest
from repo_paths import ROOT

from cfdeploy.analysis.metrics import response_label
from cfdeploy.record import Metrics
from cfdeploy.session.closed_loop import closed_loop
from cfdeploy.session.simulate import PerturbationOptions, SimConfig, measure_run, prepare
from sim.perturbations import InputGain, compose


def _run(plant: str = "nmp", gain: float | None = None, **perturb) -> dict:
    run = prepare(SimConfig(plant=plant, controller="lqi", margins=False, perturb=PerturbationOptions(**perturb)))
    plant_ = run.plant if gain is None else compose(run.plant, [(InputGain, {"gain": gain})])
    return measure_run(run, closed_loop(run, plant_, run.profile), margins=False).to_dict()  # as metrics.json has it


def test_a_loop_held_out_of_the_band_by_noise_is_stable_and_not_settled():
    clean = _run()
    assert clean["stable"] and clean["settled"] and response_label(clean["status"], clean["stable"], clean["settled"]) == "settled"
    # Noise of 0.2 on the unit step from the start: the loop stays bounded, its output never stays in 2 % of the step.
    noisy = _run(noise_sigma=0.2, noise_time_s=0.0)
    assert noisy["status"] == "complete" and noisy["stable"] is True and noisy.get("instability") is None
    assert noisy["settled"] is False and noisy["overall"]["t_s"] is None
    assert response_label(noisy["status"], noisy["stable"], noisy["settled"]) == "not settled"


def test_a_gain_past_the_margin_makes_the_loop_unstable():
    # The nmp LQI's gain margin is 32.6 dB (x 43); at x 60 its error swings at the actuator's limits for ever.
    run = _run(gain=60.0)
    assert run["status"] == "complete" and run["stable"] is False and "oscillation" in run["instability"]
    assert response_label(run["status"], run["stable"], run["settled"]) == "unstable"


def test_a_diverging_loop_is_unstable():
    # A force on body 2 fifty times what the actuator can push back: the output runs past the divergence bound.
    run = _run(plant="tms", disturbance=50.0, disturbance_entry="plant")
    assert run["status"] == "unstable" and run["stable"] is False
    assert response_label(run["status"], run["stable"], run["settled"]) == "unstable"


@pytest.mark.parametrize("name", ["v0.1-sim-nmp-lqi", "v0.1-flight-td3"])
def test_an_older_run_without_settled_still_says_how_it_ended(name):
    path = ROOT / "tests" / "data" / "format1_runs" / name / "metrics.json"
    raw = json.loads(path.read_text())
    assert "settled" not in raw
    metrics = Metrics.from_dict(raw, path)
    expected = "settled" if all(s.get("t_s") is not None for s in raw["segments"] if s["r_from"] != s["r_to"]) else "not settled"
    assert metrics.response == (expected if raw.get("stable") else "unstable")
    assert metrics.to_dict() == raw  # read back, it writes what it read
