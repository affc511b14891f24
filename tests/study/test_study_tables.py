"""The study's own figures beside ours: the data file, the verdict, and the bench's tables that show them."""

from __future__ import annotations

import json
import math
from importlib import resources

import pytest

from cfdeploy.criteria.study_figures import LEARNED, StudyFigure, compare, study_nominal, verdict
from cfdeploy.study.bench import BenchConfig, run_bench
from cfdeploy.study.bench_report import write_bench
from sim.plants import PLANTS


def test_the_data_file_ships_with_the_package_and_covers_every_plant_and_learned_algorithm():
    assert (resources.files("cfdeploy.criteria") / "data" / "study_nominal.json").is_file()
    table = study_nominal()
    assert "Agyei, Sarhadi, Polani" in table.source and "nominal" in table.test
    assert table.units["M_p"] == "% of the step" and table.units["t_s"] == "s"
    for plant in PLANTS:
        for algorithm in LEARNED:
            figure = table.figure(plant, algorithm)
            assert figure is not None, (plant, algorithm)
            assert math.isfinite(figure.M_p) and figure.M_p >= 0.0 and figure.t_s > 0.0
    # Every table has an LQI column: its whole row is kept.
    for plant in PLANTS:
        lqi = table.figure(plant, "lqi")
        assert lqi is not None and {"t_r", "ISE", "ITAE", "IACE", "IACER", "u_max"} <= set(lqi.row), plant
    assert table.figure("tms", "lqi").row["IACE"] == 15.18 and table.figure("nmp", "lqi") == StudyFigure(0.0, 7.7)
    assert table.figure("nmp", "mine") is None  # a controller of ours


def test_the_bound_is_five_points_of_overshoot_and_a_tenth_more_settling_time():
    table = study_nominal()
    study = StudyFigure(M_p=10.0, t_s=4.0)
    assert verdict(table, study, M_p=15.0, t_s=4.4, holds={"perturbed": True}).within
    over = verdict(table, study, M_p=17.5, t_s=4.0, holds={"perturbed": True})
    assert not over.within and over.M_p_excess == pytest.approx(2.5) and "2.5 points" in over.text
    slow = verdict(table, study, M_p=0.0, t_s=6.0, holds={})
    assert not slow.within and slow.t_s_ratio == pytest.approx(1.5) and "1.50 x" in slow.text
    unsettled = verdict(table, study, M_p=0.0, t_s=None, holds={})
    assert not unsettled.within and "never settles" in unsettled.text
    lost = verdict(table, study, M_p=0.0, t_s=1.0, holds={"perturbed": True, "operational": False})
    assert not lost.within and lost.short == ["operational not held"]
    assert compare("nmp", "lqi", 0.0, 7.8, {}).verdict.within  # the study's LQI: 0 % and 7.7 s
    assert compare("nmp", "mine", 0.0, 7.8, {}).verdict is None  # nothing to compare with


@pytest.fixture(scope="module")
def nmp_bench(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench-study")
    result = run_bench(BenchConfig(plants=["nmp"], controllers=["lqi", "ddpg", "td3"], seeds=1, jobs=1))
    write_bench(result, out)
    return out


@pytest.mark.slow
def test_the_bench_puts_the_study_beside_ours_and_marks_what_is_worse(nmp_bench):
    data = json.loads((nmp_bench / "bench.json").read_text())
    table = study_nominal()
    study = data["study"]
    assert study["source"] == table.source and study["figures"]["nmp"]["ddpg"] == {"M_p": 0.0, "t_s": 6.1}
    verdicts = study["verdicts"]["nmp"]
    nominal = data["summary"]["nmp/nominal/step"]
    for controller in ("lqi", "ddpg", "td3"):
        assert verdicts[controller]["ours"]["M_p"] == nominal[controller]["M_p"]["mean"]
        assert verdicts[controller]["holds"] == {"perturbed": data["summary"]["nmp/perturbed/step"][controller]["stable"] == [1, 1]}
    assert verdicts["lqi"]["verdict"] == "within" and verdicts["lqi"]["study"] == {"M_p": 0.0, "t_s": 7.7}
    for controller, figure in (("ddpg", table.figure("nmp", "ddpg")), ("td3", table.figure("nmp", "td3"))):
        ours = verdicts[controller]
        worse = (ours["ours"]["M_p"] > figure.M_p + 5.0 or ours["ours"]["t_s"] > 1.1 * figure.t_s or not all(ours["holds"].values()))
        assert ours["verdict"] == ("worse" if worse else "within"), controller
        assert ours["M_p_over_bound_points"] == pytest.approx(ours["ours"]["M_p"] - (figure.M_p + 5.0))
    # The shipped DDPG is within the study's bound (0.6 %, 3.5 s against 0 % and 6.1 s); the TD3 is not (6.4 %, 6.4 s
    # against 0.1 % and 3.3 s).
    assert verdicts["ddpg"]["verdict"] == "within" and verdicts["td3"]["verdict"] == "worse"
    text = (nmp_bench / "bench.md").read_text()
    rows = text.split("**nmp, nominal, step profile: ours beside the study's**")[1].split("\n\n")[1].splitlines()
    ddpg_row = next(row for row in rows if row.startswith("| ddpg |"))
    td3_row = next(row for row in rows if row.startswith("| td3 |"))
    lqi_row = next(row for row in rows if row.startswith("| lqi |"))
    assert "| 0 | " in ddpg_row and "| 6.1 |" in ddpg_row  # the study's figures beside ours
    assert "within" in ddpg_row and "✗" not in ddpg_row
    assert "✗ worse: M_p +" in td3_row and td3_row.endswith("** ! |")  # marked in every rendering
    assert "✗" not in lqi_row and "| 7.7 |" in lqi_row and lqi_row.endswith("| within |")
    assert "Agyei, Sarhadi, Polani" in text and "at most 1.1 times" in text
    html = (nmp_bench / "bench.html").read_text()
    assert html.count('<td class="matters" title="a difference that matters">✗ worse: M_p +') == 1
