"""`cfdeploy bench`: the benchmark study's tables, on short subsets (one plant, one or two controllers)."""

from __future__ import annotations

import json
import os
import re

import numpy as np
import pytest
from cli_helpers import assert_one_line_error, cfdeploy
from repo_paths import MODELS

from cfdeploy.criteria.study_figures import twin_of
from cfdeploy.session.simulate import SimConfig, execute, prepare
from cfdeploy.study.bench import BenchConfig, BenchTest, Job, plan, run_job
from cfdeploy.study.model_table import ALGORITHM_ORDER, shipped_models, shipped_twins
from sim.plants.crazyflie_calibration import default_calibration
from sim.plants.realistic_vehicle import RealisticVehicle

PNG = b"\x89PNG\r\n\x1a\n"


# One bench for the three tests below, about 3 s: each is marked slow for its share.
@pytest.fixture(scope="module")
def nmp_bench(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench") / "nmp"
    proc = cfdeploy("bench", "--plant", "nmp", "--controllers", "lqi,td3", "--seeds", "2", "--jobs", "2", "--out", out)
    return proc, out


@pytest.mark.slow
def test_the_bench_writes_its_report(nmp_bench):
    proc, out = nmp_bench
    assert proc.returncode == 0, proc.stderr
    names = {p.name for p in out.iterdir()}
    assert {"bench.html", "bench.md", "bench.json"} <= names
    pngs = sorted(p for p in out.iterdir() if p.suffix == ".png")
    assert len(pngs) == 2 and all(p.read_bytes()[:8] == PNG for p in pngs)  # a figure per test
    html = (out / "bench.html").read_text()
    assert html.count("data:image/png;base64,") == 2 and not re.search(r'(src|href)="(?!data:)', html)
    assert "2 worker processes" in html


@pytest.mark.slow
def test_one_table_per_test_with_a_row_per_controller(nmp_bench):
    _, out = nmp_bench
    text = (out / "bench.md").read_text()
    assert "**nmp, nominal, step profile (noise-free: one run)**" in text
    assert "**nmp, perturbed, step profile (2 seeds)**" in text
    perturbed = text.split("**nmp, perturbed, step profile (2 seeds)**")[1]
    rows = [line for line in perturbed.splitlines() if line.startswith("| lqi |") or line.startswith("| td3 |")][:2]
    assert len(rows) == 2 and all("±" in row for row in rows)  # mean and spread over the seeds
    shipped = {path.stem for path in shipped_models()["nmp"]}
    missing = [a for a in ALGORITHM_ORDER if a not in shipped]
    assert (f"nmp: not shipped: {', '.join(missing)}" in text) if missing else ("nmp: not shipped" not in text)


@pytest.mark.slow
def test_the_bench_agrees_with_cfdeploy_sim(nmp_bench, tmp_path):
    # The nominal row and its margins are what `cfdeploy sim` measures for the same controller.
    _, out = nmp_bench
    summary = json.loads((out / "bench.json").read_text())["summary"]
    row = summary["nmp/nominal/step"]["td3"]
    metrics = execute(prepare(SimConfig(plant="nmp", policy="td3", out=tmp_path / "sim"))).metrics
    for key in ("t_r", "M_p", "ISE", "IACE", "GM_dB", "DM_s"):
        assert row[key]["mean"] == pytest.approx(metrics["overall"][key], rel=1e-9), key
    # The perturbed test repeats the margins of the nominal loop, and its noise differs by seed.
    perturbed = summary["nmp/perturbed/step"]["td3"]
    assert perturbed["GM_dB"]["mean"] == row["GM_dB"]["mean"]
    assert perturbed["ISE"]["n"] == 2 and perturbed["ISE"]["sd"] > 0


def test_the_default_bench_covers_the_study():
    the_plan = plan(BenchConfig())
    runs = {(j.test.key, j.controller, j.seed) for j in the_plan.jobs if j.kind == "run"}
    shipped = shipped_models()
    twins = shipped_twins(shipped["crazyflie"])
    assert {"lqi", "ppo"} <= twins  # the study controllers shipped: lqi_study.onnx, ppo_study.onnx
    for plant, paths in shipped.items():
        for path in paths:
            if plant == "crazyflie" and path.stem in twins:  # a flight controller beside its study one: a flight's dry run
                assert ("crazyflie/nominal/multistep/realistic", path.stem, 0) in runs
                assert ("crazyflie/nominal/multistep", path.stem, 0) not in runs
                continue
            assert (f"{plant}/nominal/{'multistep' if plant == 'crazyflie' else 'step'}", path.stem, 0) in runs
    assert ("auv/operational/step", "lqi", 4) in runs  # the AUV's operational test, 5 seeds
    assert ("crazyflie/nominal/multistep/realistic", "td3", 4) in runs  # the realistic vehicle
    assert ("crazyflie/nominal/multistep", "td3", 1) not in runs  # noise-free tests run once
    margins = [j for j in the_plan.jobs if j.kind == "margins"]
    # A margin job per controller and model it runs on: the Crazyflie's on both, except a flight controller and its
    # study one, on one each.
    on_both = [p for p in shipped["crazyflie"] if p.stem not in twins and twin_of(p.stem) is None]
    assert len(margins) == sum(len(p) for p in shipped.values()) + len(on_both)
    assert the_plan.jobs[0].cost >= the_plan.jobs[-1].cost  # the longest first


def test_the_realistic_vehicle_flies_the_flight_thrust_law():
    vehicle = RealisticVehicle()
    cal = default_calibration()
    assert vehicle.command(0.0) == pytest.approx(cal.hover_cmd(), abs=1)  # hover thrust = the weight
    assert vehicle.command(-1.0) == 0.0 and vehicle.command(1.0) == 60000.0
    assert vehicle.command(900 * cal.newtons_per_cmd - cal.weight_n) == 0.0  # the firmware cuts under 1000
    model = vehicle.linearize()
    assert model.B[2] == pytest.approx(1.0 / cal.thrust_tau_s)  # one newton of deviation, through the lag


def test_realistic_runs_differ_by_seed_and_still_track():
    test = BenchTest("crazyflie", "nominal", "multistep", vehicle="realistic")
    model = str(MODELS / "crazyflie" / "lqi.onnx")
    results = [run_job(Job("run", test, "lqi", model, seed)) for seed in (0, 1)]
    for result in results:
        assert result["stable"] and result["overall"]["t_s"] is not None
        assert [round(s["r_to"], 3) for s in result["segments"]] == [0.5, 1.0, 0.5]
    assert results[0]["overall"]["IACER"] != results[1]["overall"]["IACER"]  # the estimator's noise, seeded
    assert np.isfinite(results[0]["overall"]["ISE"])


@pytest.mark.parametrize(
    "args, words",
    [
        (["--plant", "boat"], ["unknown plant 'boat'"]),
        (["--controllers", "sac"], ["no shipped controller 'sac'", "lqi"]),
        (["--seeds", "0"], ["--seeds"]),
        (["--jobs", "0"], ["--jobs"]),
    ],
)
def test_bad_bench_options_are_one_line(tmp_path, args, words):
    assert_one_line_error(cfdeploy("bench", *args, "--out", tmp_path / "b"), *words, match_case=True)
    assert not (tmp_path / "b").exists()


def test_the_bench_runs_a_worker_per_cpu_by_default():
    assert BenchConfig().jobs == len(os.sched_getaffinity(0))
