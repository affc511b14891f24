"""Checkpoint selection (``cfdeploy train --select-by``) and training on several calibrations at once.

A training measures its policy every ``--select-every`` steps on the plant's
own tests and exports the best checkpoint; the card says which, with every
checkpoint's figures. ``--calibration`` given more than once trains on a
vehicle drawn about each calibration in turn.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest
from cli_helpers import assert_one_line_error, cfdeploy
from repo_paths import ROOT

from cfdeploy.criteria.model_runs import ModelRuns
from cfdeploy.criteria.training_cost import training_cost
from cfdeploy.training.envs import EnvOptions, PlantEnv
from cfdeploy.training.selection import flight_shortfall, lqi_iacer
from cfdeploy.training.vehicle_randomisation import read_calibration
from sim.plants.crazyflie_calibration import DEFAULT_CALIBRATION


def _actions(path, observations):
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    name = session.get_inputs()[0].name
    return np.array([session.run(None, {name: o.reshape(1, -1)})[0][0] for o in observations])


@pytest.mark.train
def test_the_exported_policy_is_the_best_checkpoint_and_the_card_lists_each(tmp_path):
    out = tmp_path / "sel"
    proc = cfdeploy("train", "--plant", "nmp", "--algo", "td3", "--fast", "--steps", 2000, "--select-by", "acceptance",
                    "--select-every", 1000, "--out", out)
    assert proc.returncode == 0, proc.stderr
    record = json.loads((out / "td3.train.json").read_text())
    selection = record["selection"]
    checkpoints = selection["checkpoints"]
    assert selection["criterion"] == "acceptance" and [c["step"] for c in checkpoints] == [1000, 2000]
    best = min(checkpoints, key=lambda c: (round(c["shortfall"], 9), c["tiebreak"]))
    assert selection["best_step"] == best["step"]
    assert f"checkpoint of step {best['step']:,}" in proc.stderr and "checkpoint 1,000:" in proc.stderr
    # What was exported acts as the best checkpoint did, and not as the other (learning starts after 1000 steps).
    rng = np.random.default_rng(0)
    width = ort.InferenceSession(str(out / "td3.onnx"), providers=["CPUExecutionProvider"]).get_inputs()[0].shape[1]
    observations = rng.normal(0.0, 0.5, size=(32, width)).astype(np.float32)
    exported = _actions(out / "td3.onnx", observations)
    for c in checkpoints:
        theirs = _actions(out / "checkpoints" / c["onnx"], observations)
        assert np.allclose(theirs, exported, atol=1e-6) == (c["step"] == best["step"]), c["step"]
    assert (out / "td3.zip").is_file() and (out / "td3.last.zip").is_file()
    # The card in the exported file says the same.
    run = cfdeploy("inspect", out / "td3.onnx")
    assert run.returncode == 0 and "selection" in run.stdout


@pytest.mark.train
def test_until_met_stops_at_the_first_checkpoint_that_meets_and_exports_it(tmp_path):
    out = tmp_path / "until"
    proc = cfdeploy("train", "--plant", "nmp", "--algo", "td3", "--fast", "--steps", 8000, "--select-by", "acceptance",
                    "--select-every", 1000, "--until-met", "--out", out)
    assert proc.returncode == 0, proc.stderr
    record = json.loads((out / "td3.train.json").read_text())
    selection = record["selection"]
    met = [c for c in selection["checkpoints"] if c["meets"]]
    assert len(met) == 1 and selection["checkpoints"][-1] is not None and selection["checkpoints"][-1]["meets"]
    assert record["steps"] == selection["stopped_at"] == selection["best_step"] == met[0]["step"] < 8000
    assert "--until-met: stopped there" in proc.stderr
    accepted = cfdeploy("models", "accept", out / "td3.onnx")
    assert accepted.returncode == 0, accepted.stdout


@pytest.mark.parametrize("args, words", [
    (["--select-by", "reward"], ["--select-by", "reward", "acceptance"]),
    (["--select-by", "flight"], ["flight", "crazyflie", "nmp"]),
    (["--select-by", "acceptance", "--select-every", "0"], ["--select-every", "at least 1"]),
    (["--algo", "tdmpc2", "--select-by", "acceptance"], ["--select-by", "TD-MPC2"]),
    (["--until-met"], ["--until-met", "--select-by"]),
    (["--select-by", "acceptance", "--select-calibration", "default"], ["--select-calibration", "flight"]),
])
def test_a_bad_selection_is_one_line_and_exit_2(args, words, tmp_path):
    base = ["train", "--plant", "nmp", "--steps", 100, "--out", tmp_path / "x"]
    if "--algo" not in args:
        base += ["--algo", "td3"]
    assert_one_line_error(cfdeploy(*base, *args), *words)
    assert not (tmp_path / "x").exists()


def test_the_lqi_meets_the_flight_targets_on_the_dry_run_and_a_td3_of_the_reduced_model_does_not():
    from cfdeploy.criteria.flight_targets import realistic_metrics

    lqi = lqi_iacer(None)
    assert flight_shortfall(realistic_metrics("lqi"), lqi)[0] == 0.0
    reduced = ROOT / "tests" / "data" / "models" / "crazyflie_td3_reduced_model.onnx"
    shortfall, text = flight_shortfall(realistic_metrics(reduced), lqi)
    assert shortfall > 0.5 and "M_p" in text  # it misses the targets (tests/data/models/README.md)


def _fitted_like(tmp_path):
    values = json.loads(DEFAULT_CALIBRATION.read_text())
    values.update(name="heavier", mass_kg=values["mass_kg"] * 1.3)
    path = tmp_path / "heavier.json"
    path.write_text(json.dumps(values))
    return path


def test_several_calibrations_train_on_each_in_turn_through_its_own_thrust_law(tmp_path):
    other = _fitted_like(tmp_path)
    env = PlantEnv("crazyflie", EnvOptions(vehicle="realistic", calibration=[None, str(other)]))
    weights = {0: read_calibration(None)[0].weight_n, 1: read_calibration(other)[0].weight_n}
    seen = set()
    for k in range(16):
        env.reset(seed=300 + k)
        index = int(env.episode_info["vehicle"]["calibration"])
        seen.add(index)
        assert env.plant.hover_thrust_n == pytest.approx(weights[index])
    assert seen == {0, 1}
    described = env.vehicle_record()["vehicle"]
    assert [c["calibration"] for c in described["calibrations"]] == [read_calibration(None)[0].name, "heavier"]


def test_a_missing_calibration_to_select_by_is_one_line(tmp_path):
    proc = cfdeploy("train", "--plant", "crazyflie", "--algo", "td3", "--select-by", "flight", "--select-calibration",
                    tmp_path / "nowhere.json", "--steps", 10, "--out", tmp_path / "x")
    assert_one_line_error(proc, "--select-calibration", "nowhere.json")


def test_cli_takes_several_calibrations_and_default_names_the_shipped_one(tmp_path):
    from cfdeploy.cli.train import _vehicle_options

    other = _fitted_like(tmp_path)
    assert _vehicle_options("crazyflie", "realistic", [Path("default"), other]) == {
        "vehicle": "realistic", "calibration": [None, str(other)]}
    proc = cfdeploy("train", "--plant", "crazyflie", "--algo", "td3", "--vehicle", "realistic", "--calibration", "default",
                    "--calibration", tmp_path / "missing.json", "--steps", 10, "--out", tmp_path / "x")
    assert_one_line_error(proc, "--calibration", "missing.json")


@pytest.mark.train
def test_selection_by_cost_exports_the_accepted_checkpoint_of_lowest_training_cost(tmp_path):
    out = tmp_path / "cost"
    proc = cfdeploy("train", "--plant", "nmp", "--algo", "ppo", "--fast", "--steps", 3000, "--select-by", "cost",
                    "--select-every", 1000, "--out", out)
    assert proc.returncode == 0, proc.stderr
    selection = json.loads((out / "ppo.train.json").read_text())["selection"]
    checkpoints = selection["checkpoints"]
    assert selection["criterion"] == "cost" and len(checkpoints) >= 3
    # Each checkpoint's tiebreak is its J on the nominal step, measured as the bench measures it.
    for c in checkpoints:
        runs = ModelRuns(out / "checkpoints" / c["onnx"], "nmp")
        assert c["tiebreak"] == pytest.approx(training_cost("nmp", runs.result()).J, rel=1e-9)
        assert c["summary"].startswith("J ")
    best = min(checkpoints, key=lambda c: (round(c["shortfall"], 9), c["tiebreak"]))
    assert selection["best_step"] == best["step"]
