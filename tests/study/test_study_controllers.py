"""The Crazyflie's two kinds of controller: a flight controller, <algo>.onnx (on the flight weights, what flies), and a
study controller, <algo>_study.onnx (the reduced model, the study's weights), set beside the study's figures for its
algorithm; the bench runs each on its own tests and the tables name them by their weights."""

from __future__ import annotations

import json
import shutil

import pytest
from cli_helpers import cfdeploy
from repo_paths import MODELS

from cfdeploy.controllers.load import read_card
from cfdeploy.criteria.judgement import WITHIN, study_bound
from cfdeploy.criteria.study_figures import compare, figure_name, study_nominal, study_twin, study_twins, twin_of
from cfdeploy.study.bench import BenchConfig, plan
from cfdeploy.study.model_table import catalog_markdown, flies, on_study_weights, order_key, row_name, shipped_models

CRAZYFLIE = MODELS / "crazyflie"
REDUCED = ("crazyflie/nominal/multistep", "crazyflie/perturbed/multistep")
REALISTIC = "crazyflie/nominal/multistep/realistic"


def _runs(the_plan) -> set[tuple[str, str]]:
    return {(j.test.key, j.controller) for j in the_plan.jobs if j.kind == "run"}


def test_a_study_controller_is_named_and_placed_by_its_algorithm():
    assert study_twin("ppo") == "ppo_study" and twin_of("ppo_study") == "ppo" and twin_of("lqi_study") == "lqi"
    assert twin_of("ppo") is None and twin_of("sac_study") is None  # not an algorithm of the study's
    assert study_twins(["lqi", "lqi_study", "td3", "ppo", "ppo_study"]) == {"lqi", "ppo"}
    assert row_name("ppo_study", {"ppo"}) == "ppo (study weights)" and row_name("ppo", {"ppo"}) == "ppo (flight weights)"
    assert row_name("ppo", {"lqi"}) == "ppo" and row_name("td3", {"lqi", "ppo"}) == "td3"
    assert figure_name("ppo_study", {"ppo"}) == "ppo" and figure_name("ppo", {"ppo"}) is None and figure_name("td3", {"ppo"}) == "td3"
    assert not flies("ppo_study") and flies("ppo")
    stems = [p.stem for p in shipped_models()["crazyflie"]]
    assert stems == sorted(stems, key=order_key) and stems.index("ppo_study") == stems.index("ppo") + 1


def test_the_shipped_study_controllers_are_on_the_study_weights():
    assert on_study_weights(CRAZYFLIE / "ppo_study.onnx") and on_study_weights(CRAZYFLIE / "lqi_study.onnx")
    assert not on_study_weights(CRAZYFLIE / "ppo.onnx") and not on_study_weights(CRAZYFLIE / "lqi.onnx")
    card = read_card(CRAZYFLIE / "ppo_study.onnx")
    assert card.plant == "crazyflie" and card.algorithm == "ppo"
    assert card.training["steps"] == 200_000 and card.training["seed"] == 1 and not card.training.get("vehicle")  # reduced model
    record = json.loads((CRAZYFLIE / "ppo_study.train.json").read_text())
    assert record["steps"] == 200_000 and (CRAZYFLIE / "ppo_study.curve.png").is_file()


def _strings(value):
    if isinstance(value, str):
        yield value
    elif isinstance(value, dict):
        for item in value.values():
            yield from _strings(item)
    elif isinstance(value, list):
        for item in value:
            yield from _strings(item)


def test_no_shipped_record_names_a_path_of_the_machine_it_was_trained_on():
    for path in sorted(MODELS.glob("*/*.train.json")):
        absolute = [s for s in _strings(json.loads(path.read_text())) if s.startswith(("/", "~")) or s[1:3] == ":\\"]
        assert not absolute, (path.name, absolute)


def test_the_bench_runs_the_study_ppo_on_the_reduced_model_and_the_flight_ppo_on_the_realistic_vehicle():
    the_plan = plan(BenchConfig(plants=["crazyflie"], controllers=["ppo"]))  # ppo: both of the Crazyflie's PPOs
    assert [c for c, _ in the_plan.controllers["crazyflie"]] == ["ppo", "ppo_study"]
    runs = _runs(the_plan)
    assert all((key, "ppo_study") in runs for key in REDUCED) and (REALISTIC, "ppo_study") not in runs
    assert (REALISTIC, "ppo") in runs and not any((key, "ppo") in runs for key in REDUCED)
    margins = [(j.test.vehicle, j.controller) for j in the_plan.jobs if j.kind == "margins"]
    assert sorted(margins) == [("realistic", "ppo"), ("reduced", "ppo_study")]
    # J*_bound within the study's PPO bound, once, for the study PPO.
    optima = {j.controller: j.bound for j in the_plan.jobs if j.kind == "optimum"}
    assert optima == {"": None, "ppo": study_bound(study_nominal().figure("crazyflie", "ppo"))}
    # The study's PPO figure goes beside the study PPO, none beside the flight PPO.
    assert compare("crazyflie", "ppo_study", 18.0, 3.3, {}).study == study_nominal().figure("crazyflie", "ppo")
    assert compare("crazyflie", "ppo", 0.4, 2.9, {}, twins={"ppo"}).study is None
    # The study PPO alone, by its own name.
    alone = _runs(plan(BenchConfig(plants=["crazyflie"], controllers=["ppo_study"])))
    assert {c for _, c in alone} == {"ppo_study"} and {k for k, _ in alone} == set(REDUCED)


def test_an_algorithm_without_a_study_controller_runs_every_test(tmp_path):
    # As the shipped TD-MPC2: one file, on every test, the reduced model's and the realistic vehicle's.
    runs = _runs(plan(BenchConfig(plants=["crazyflie"], controllers=["tdmpc2"])))
    assert runs == {(key, "tdmpc2") for key in (*REDUCED, REALISTIC)}
    # And the PPO, where no ppo_study.onnx ships beside it.
    (tmp_path / "crazyflie").mkdir()
    shutil.copy(CRAZYFLIE / "ppo.onnx", tmp_path / "crazyflie" / "ppo.onnx")
    runs = _runs(plan(BenchConfig(plants=["crazyflie"], models_root=tmp_path)))
    assert runs == {(key, "ppo") for key in (*REDUCED, REALISTIC)}


def test_a_study_controller_off_the_study_weights_is_noted(tmp_path):
    (tmp_path / "crazyflie").mkdir()
    shutil.copy(CRAZYFLIE / "ppo.onnx", tmp_path / "crazyflie" / "ppo_study.onnx")  # the flight weights under a study name
    notes = plan(BenchConfig(plants=["crazyflie"], models_root=tmp_path)).notes
    assert any("ppo_study.onnx is a study controller, but its card is not on the study's weights" in n for n in notes)


@pytest.mark.slow  # a bench of the Crazyflie's two PPOs with J* and J*_bound (about 10 s)
def test_the_bench_sets_the_study_ppo_beside_the_studys_ppo(tmp_path):
    out = tmp_path / "bench"
    proc = cfdeploy("bench", "--plant", "crazyflie", "--controllers", "ppo", "--seeds", "1", "--jobs", "1", "--out", out)
    assert proc.returncode == 0, proc.stderr
    data = json.loads((out / "bench.json").read_text())
    assert set(data["summary"][REDUCED[0]]) == set(data["summary"][REDUCED[1]]) == {"ppo_study"}
    assert set(data["summary"][REALISTIC]) == {"ppo"}
    verdict = data["study"]["verdicts"]["crazyflie"]["ppo_study"]
    assert verdict["study"] == {"M_p": 49.9, "t_s": 4.1} and verdict["verdict"] == "within"
    judged = data["optimum"]["crazyflie"]["judged"]["ppo_study"]
    assert judged["label"] == WITHIN and judged["J_star_bound"] == data["optimum"]["crazyflie"]["optima"]["ppo"]["J"]
    text = (out / "bench.md").read_text()
    rows = [line for line in text.splitlines() if line.startswith("| ppo (study weights) |")]
    assert len(rows) == 4  # the nominal and perturbed tests, beside the study, judged by both
    assert any(line.startswith("| ppo (flight weights) |") for line in text.splitlines())
    assert "A study controller, its algorithm's name with _study" in text and "ppo_study.onnx beside ppo.onnx" in text


@pytest.mark.slow  # the models table of the Crazyflie's two PPOs (about 6 s)
def test_the_models_table_names_the_two_ppos_and_flies_only_the_flight_one(tmp_path):
    (tmp_path / "crazyflie").mkdir()
    for name in ("ppo.onnx", "ppo_study.onnx"):
        shutil.copy(CRAZYFLIE / name, tmp_path / "crazyflie" / name)
    text = catalog_markdown(tmp_path)
    assert "ppo_study.onnx beside ppo.onnx" in text
    beside = text.split("### beside the study")[1].split("###")[0]
    study = next(line for line in beside.splitlines() if line.startswith("| ppo (study weights) |"))
    flight = next(line for line in beside.splitlines() if line.startswith("| ppo (flight weights) |"))
    assert "| 49.9 |" in study and WITHIN in study  # beside the study's PPO, within its bound
    assert "| 49.9 |" not in flight  # the flight PPO: no figure of the study's beside it
    realistic = text.split("### realistic vehicle")[1]
    assert "| ppo |" in realistic and "ppo_study" not in realistic and "study weights" not in realistic
