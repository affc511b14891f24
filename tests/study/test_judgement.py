"""A learned controller judged by both: within the study's bound, not dominated (J at or below J*_bound), or dominated;
J and J/J* in the bench and the models table; the Crazyflie's LQI on the study's weights beside its flight LQI."""

from __future__ import annotations

import json
import math
import sys

import pytest
from cli_helpers import assert_one_line_error, cfdeploy, ended
from repo_paths import MODELS, ROOT

from cfdeploy.controllers.load import read_card
from cfdeploy.criteria.judgement import COST_TOLERANCE, DOMINATED, NOT_DOMINATED, WITHIN, judge, nominal_benchmark_reason, study_bound
from cfdeploy.criteria.model_runs import ModelRuns
from cfdeploy.criteria.study_figures import StudyFigure, compare, study_nominal
from cfdeploy.study.bench import BenchConfig, plan
from cfdeploy.study.model_table import row_name, shipped_models, study_lines

J_STAR, J_BOUND = 3.0, 9.0


# -- the labels, on synthetic figures -------------------------------------------------------------------


@pytest.mark.parametrize("within, J, label", [
    (True, 50.0, WITHIN),  # within the bound, whatever its J: the study's verdict comes first
    (True, 2.0, WITHIN),
    (False, 4.0, NOT_DOMINATED),  # outside it, and cheaper than anything within it
    (False, J_BOUND, NOT_DOMINATED),  # at J*_bound exactly: nothing within the bound is better
    (False, J_BOUND * (1 + COST_TOLERANCE / 2), NOT_DOMINATED),  # a solver's rounding above it
    (False, J_BOUND * 1.001, DOMINATED),  # something within the bound is better at its own cost
    (False, 100.0, DOMINATED),
    (False, math.inf, DOMINATED),  # a diverged run
])
def test_the_label_of_a_learned_controller(within, J, label):
    judged = judge(within, J, J_STAR, J_BOUND)
    assert judged.label == label
    assert judged.ratio == pytest.approx(J / J_STAR) if math.isfinite(J) else judged.ratio is None
    assert judged.text.startswith(label)


def test_no_label_where_it_cannot_be_told():
    assert judge(None, 4.0, J_STAR, J_BOUND).label is None  # the study has no figure (the LQI, a controller of ours)
    assert judge(False, None, J_STAR, J_BOUND).label is None  # no J (a log without the states)
    assert judge(False, 4.0, J_STAR, None).label is None  # no J*_bound (CasADi missing, or no input meets the bound)
    assert judge(True, None, None, None).label == WITHIN  # within needs neither
    assert judge(False, 6.0, J_STAR, J_BOUND).to_dict() == {
        "label": NOT_DOMINATED, "J": 6.0, "J_star": J_STAR, "J_star_bound": J_BOUND, "J_over_J_star": 2.0,
        "J_over_J_star_bound": pytest.approx(6.0 / 9.0)}


def test_the_study_bound_of_a_figure():
    table = study_nominal()
    bound = study_bound(StudyFigure(M_p=0.1, t_s=3.3), table)
    assert bound.max_overshoot_pct == pytest.approx(0.1 + table.M_p_points)
    assert bound.max_settling_s == pytest.approx(3.3 * table.t_s_ratio)


# -- the Crazyflie's two LQIs ---------------------------------------------------------------------------


def test_the_crazyflie_ships_an_lqi_on_the_study_weights_beside_its_flight_lqi():
    study, flight = read_card(MODELS / "crazyflie" / "lqi_study.onnx"), read_card(MODELS / "crazyflie" / "lqi.onnx")
    assert study.algorithm == flight.algorithm == "lqi"
    assert study.cost["weights"] == "study" and flight.cost["weights"] == "flight"
    from sim.plants import PLANTS
    spec = PLANTS["crazyflie"].spec
    assert study.cost["Q"] == pytest.approx(list(spec.Q)) and study.cost["R"] == spec.R
    assert study.export["parity_max_abs_error"] < 1e-5
    paths = shipped_models()["crazyflie"]
    assert [p.stem for p in paths][:2] == ["lqi", "lqi_study"]  # each once, side by side
    assert row_name("lqi_study", {"lqi"}) == "lqi (study weights)" and row_name("lqi", {"lqi"}) == "lqi (flight weights)"
    assert row_name("lqi", ()) == "lqi"


def test_the_bench_judges_the_study_lqi_on_the_reduced_model_and_flies_the_flight_lqi():
    the_plan = plan(BenchConfig(plants=["crazyflie"], controllers=["lqi"]))
    runs = {(j.test.key, j.controller) for j in the_plan.jobs if j.kind == "run"}
    assert ("crazyflie/nominal/multistep", "lqi_study") in runs and ("crazyflie/perturbed/multistep", "lqi_study") in runs
    assert ("crazyflie/nominal/multistep/realistic", "lqi") in runs
    assert ("crazyflie/nominal/multistep", "lqi") not in runs and ("crazyflie/nominal/multistep/realistic", "lqi_study") not in runs
    # The study's LQI figure goes beside the LQI on its weights, none beside the flight LQI.
    assert compare("crazyflie", "lqi_study", 20.0, 4.0, {}).study.M_p == study_nominal().figure("crazyflie", "lqi").M_p
    assert compare("crazyflie", "lqi", 0.3, 3.0, {}, twins={"lqi"}).study is None
    optima = [j for j in the_plan.jobs if j.kind == "optimum"]
    assert [(j.controller, j.bound) for j in optima] == [("", None)]  # J* alone: no learned controller asked for


def test_the_bench_solves_each_plants_optimum_once_and_each_learned_bound():
    the_plan = plan(BenchConfig(plants=["nmp"]))
    optima = [j for j in the_plan.jobs if j.kind == "optimum"]
    assert sorted(j.controller for j in optima) == sorted(["", *[p.stem for p in shipped_models()["nmp"] if p.stem != "lqi"]])
    td3 = next(j for j in optima if j.controller == "td3")
    assert td3.bound == study_bound(study_nominal().figure("nmp", "td3"))


# -- bad input ------------------------------------------------------------------------------------------


def test_an_optimum_of_a_plant_that_has_none_is_one_line():
    proc = ended(__import__("subprocess").Popen([sys.executable, "-m", "cfdeploy.criteria.optimum", "--plant", "nope"], cwd=ROOT,
                                                stdout=-1, stderr=-1, text=True), 120)
    assert_one_line_error(proc, "no optimum for plant 'nope'", match_case=True)


def test_a_bench_of_a_test_without_an_optimum_is_refused_before_it_runs(monkeypatch, tmp_path):
    import cfdeploy.criteria.optimum as optimum_module

    monkeypatch.setattr(optimum_module, "TESTS", ())  # a plant whose nominal test has no optimum defined
    proc = cfdeploy("bench", "--plant", "nmp", "--controllers", "lqi", "--out", tmp_path / "b")
    assert_one_line_error(proc, "no optimum for the 'nominal' test", match_case=True)
    assert not (tmp_path / "b").exists()


# -- J and J/J* where a user reads them -----------------------------------------------------------------


@pytest.mark.slow  # a bench of two nmp controllers with J* and J*_bound (about 5 s)
def test_the_bench_prints_J_and_J_over_J_star_with_J_star(tmp_path):
    out = tmp_path / "bench"
    proc = cfdeploy("bench", "--plant", "nmp", "--controllers", "lqi,ppo", "--seeds", "1", "--jobs", "2", "--out", out)
    assert proc.returncode == 0, proc.stderr
    data = json.loads((out / "bench.json").read_text())["optimum"]["nmp"]
    J_star = data["optima"][""]["J"]
    assert J_star == pytest.approx(3.066, abs=1e-3)  # tests/study/test_optimum.py checks the figure itself
    ppo = data["judged"]["ppo"]
    assert ppo["J_over_J_star"] == pytest.approx(ppo["J"] / J_star)
    assert ppo["label"] in (WITHIN, NOT_DOMINATED, DOMINATED)
    assert data["judged"]["lqi"]["label"] is None and data["judged"]["lqi"]["J"] > 100  # the LQI: J/J* only
    text = (out / "bench.md").read_text()
    assert "nmp: J* = 3.066" in text and "| controller | J | J/J* | J*_bound | J/J*_bound | judged by both |" in text
    row = next(line for line in text.splitlines() if line.startswith("| ppo | ") and "J" not in line and line.count("|") == 7)
    assert f"| {ppo['label']} |" in row
    assert "Judged by both:" in proc.stdout and "J/J*" in proc.stdout


@pytest.mark.slow  # the nominal runs of two nmp controllers with margins (about 3 s)
def test_the_models_table_has_J_over_J_star_beside_J_and_a_J_star_line():
    paths = [MODELS / "nmp" / "lqi.onnx", MODELS / "nmp" / "ppo.onnx"]
    lines = study_lines("nmp", paths, {p: ModelRuns(p, "nmp") for p in paths}, ["perturbed"])
    header = next(line for line in lines if line.startswith("| controller"))
    columns = [c.strip() for c in header.strip("|").split("|")]
    assert columns[columns.index("J (training cost)") + 1] == "J/J*" and columns[-1] == "judged by both"
    ppo = [c.strip() for c in next(line for line in lines if line.startswith("| ppo |")).strip("|").split("|")]
    J, ratio = float(ppo[columns.index("J (training cost)")]), float(ppo[columns.index("J/J*")])
    assert ratio == pytest.approx(J / 3.0662, rel=1e-3)
    assert ppo[-1] in (WITHIN, NOT_DOMINATED, DOMINATED)
    assert any(line.startswith("J* = 3.066") for line in lines)


def test_a_run_is_judged_beside_the_optimum_only_on_its_plants_nominal_benchmark(tmp_path):
    from cfdeploy.record.run_data import load_run

    proc = cfdeploy("sim", "--plant", "nmp", "--controller", "lqi", "--no-margins", "--noise", "0.1", "--out", tmp_path / "noisy")
    assert proc.returncode == 0, proc.stderr
    assert "not the nominal plant" in nominal_benchmark_reason(load_run(tmp_path / "noisy"))
    proc = cfdeploy("sim", "--plant", "nmp", "--controller", "lqi", "--no-margins", "--scenario", "perturbed", "--out", tmp_path / "p")
    assert "has no optimum" in nominal_benchmark_reason(load_run(tmp_path / "p"))
