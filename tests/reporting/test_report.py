"""`cfdeploy report`: one run, a simulation beside a flight, several runs; and every kind of bad run directory."""

from __future__ import annotations

import base64
import json
import re
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from cli_helpers import assert_one_line_error, cfdeploy
from repo_paths import REAL_FLIGHT, ROOT
from run_files import profile_csv
from virtual_vehicles import virtual_crazyflie

from cfdeploy.analysis.compare import align_responses, manifest_differences, metric_difference, tolerances
from cfdeploy.analysis.metrics import METRIC_KEYS, run_metrics
from cfdeploy.record import RUN_FORMAT, write_json
from cfdeploy.reporting.report import build_report, load_runs
from cfdeploy.session.flight import FlightConfig, fly, prepare_flight

PNG = b"\x89PNG\r\n\x1a\n"


def sim(out: Path, *args: str) -> Path:
    proc = cfdeploy("sim", *args, "--out", out)
    assert proc.returncode == 0, proc.stderr
    return out


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("runs")
    sim(root / "nmp", "--plant", "nmp", "--controller", "lqi")
    sim(root / "cf", "--plant", "crazyflie", "--controller", "lqi", "--no-margins")
    return root


def delayed_copy(src: Path, dst: Path, ticks: int) -> Path:
    """The same run with its response ``ticks`` later (reference and clock untouched), measured again."""
    shutil.copytree(src, dst)
    log = pd.read_csv(src / "log.csv")
    for column in log.columns:
        if column.split(" [")[0] in ("y", "y_meas", "u") or column.startswith("obs."):
            values = log[column].to_numpy()
            log[column] = np.concatenate([np.full(ticks, values[0]), values[:-ticks]])
    log.to_csv(dst / "log.csv", index=False, float_format="%.10g")
    t, r, y, u = (log[c].to_numpy() for c in ("t [s]", "r [m]", "y [m]", "u [N]"))
    measured = run_metrics(t, r, y, u, period_s=0.01)
    stable = measured.pop("stable")
    metrics = json.loads((src / "metrics.json").read_text())
    metrics.update({"stable": stable, **measured})
    write_json(dst / "metrics.json", metrics)
    return dst


# -- one run ---------------------------------------------------------------------------------------------


def test_one_run_as_a_self_contained_html_file(runs, tmp_path):
    out = tmp_path / "one.html"
    proc = cfdeploy("report", runs / "cf", "--out", out)
    assert proc.returncode == 0, proc.stderr
    assert str(out) in proc.stderr
    for word in ("tracking:", "control signal:", "robustness:", "IACE", "GM_dB", "Timing integrity", "loop period"):
        assert word in proc.stdout, word  # the terminal's rich tables
    text = out.read_text()
    images = re.findall(r'<img [^>]*src="([^"]+)"', text)
    assert len(images) == 1 and images[0].startswith("data:image/png;base64,")
    assert base64.b64decode(images[0].split(",", 1)[1])[:8] == PNG
    assert not re.search(r'(src|href)="(?!data:)', text)  # nothing outside the file
    assert "step 2: 0.5 -&gt; 1" in text and "ISE" in text


def test_one_run_as_markdown_with_its_plot_beside_it(runs, tmp_path):
    out = tmp_path / "md" / "one.md"
    proc = cfdeploy("report", runs / "nmp", "--out", out)
    assert proc.returncode == 0, proc.stderr
    text = out.read_text()
    links = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", text)
    assert links and all((out.parent / link).read_bytes()[:8] == PNG for link in links)
    # The NMP run has margins: they are in the table, with the method named.
    assert "| robustness: |" in text and "| GM_dB | 32.5" in text and "empirical margins" in text


def test_a_nominal_run_is_reported_with_J_over_J_star_and_the_optimum_beside_it(runs, tmp_path):
    out = tmp_path / "j" / "one.md"
    proc = cfdeploy("report", runs / "nmp", "--out", out)
    assert proc.returncode == 0, proc.stderr
    text = out.read_text()
    line = next(line for line in text.splitlines() if line.startswith("J (training cost)"))
    J, ratio = (float(x) for x in re.match(r"J \(training cost\) ([\d.]+), J/J\* ([\d.]+): J\* = 3.066", line).groups())
    assert ratio == pytest.approx(J / 3.0662, rel=1e-3) and J > 100  # the LQI: designed for another integral
    assert "J/J*" in proc.stdout


def test_a_run_that_is_not_a_nominal_benchmark_has_no_J_star(runs, tmp_path):
    noisy = sim(tmp_path / "noisy", "--plant", "nmp", "--controller", "lqi", "--no-margins", "--noise", "0.05")
    for run in (noisy, runs / "nmp"):  # a perturbed run; and a run beside another (the optimum is one run's)
        proc = cfdeploy("report", *([run] if run == noisy else [run, noisy]), "--out", tmp_path / f"{run.name}.md")
        assert proc.returncode == 0, proc.stderr
        assert "J/J*" not in (tmp_path / f"{run.name}.md").read_text()


# -- a run beside another ------------------------------------------------------------------------------


def test_a_delayed_copy_is_found_and_aligned(runs, tmp_path):
    late = delayed_copy(runs / "cf", tmp_path / "late", ticks=25)  # 0.25 s at 100 Hz
    proc = cfdeploy("report", runs / "cf", late, "--out", tmp_path / "pair.html")
    assert proc.returncode == 0, proc.stderr
    assert "responds 0.250 s later than A (offset +0.250 s" in " ".join(proc.stdout.split())
    doc = build_report(load_runs([runs / "cf", late]))
    assert doc.data["alignment"]["offset_s"] == pytest.approx(0.25, abs=0.003)
    assert doc.data["alignment"]["aligned_rms"] < 1e-3  # once aligned, the two are the same run
    # A pure delay leaves the rise time alone and costs tracking error.
    assert "t_r" not in doc.data["matters"] and "ISE" in doc.data["matters"]
    reverse = build_report(load_runs([late, runs / "cf"]))
    assert reverse.data["alignment"]["offset_s"] == pytest.approx(-0.25, abs=0.003)


def test_the_real_flight_beside_a_sim_of_its_profile(tmp_path):
    real = tmp_path / "real"
    # The TD3 trained from scratch on the reduced model (the kind of controller that flew the real log), 1.0 m from the
    # floor for 15 s: the shipped one begins from the LQI and rises as slowly as the real vehicle.
    reduced = shutil.copy(ROOT / "tests" / "data" / "models" / "crazyflie_td3_reduced_model.onnx", tmp_path / "td3.onnx")
    step = sim(tmp_path / "sim", "--policy", reduced, "--profile", "step", "--no-margins")
    assert json.loads((step / "manifest.json").read_text())["profile"]["steps"] == [[0.0, 1.0]]
    proc = cfdeploy("report", "--import", REAL_FLIGHT, "--controller", "td3", "--import-out", real, step, "--out", tmp_path / "r.md")
    assert proc.returncode == 0, proc.stderr
    doc = build_report(load_runs([real, step]))
    assert doc.title == "sim td3 vs import td3"  # the simulation is the reference, A
    # The real vehicle rises and settles later than the model says, and works its thrust far harder.
    for key in ("t_r", "t_s", "IACE"):
        assert key in doc.data["matters"], key
    assert 0.2 < doc.data["alignment"]["offset_s"] < 2.0
    text = (tmp_path / "r.md").read_text()
    assert "later than A" in text and "not measured in flight" in text and "has no model card hash" in text


@pytest.fixture(scope="module")
def flight_and_sim(tmp_path_factory):
    root = tmp_path_factory.mktemp("flight")
    profile = profile_csv(root, (0, 0.5), (2, 0.8))
    with virtual_crazyflie(duration_s=40) as vcf:
        outcome = fly(prepare_flight(FlightConfig(policy="td3", profile=profile, duration_s=4, uri=vcf.uri, out=root / "flight")))
    assert outcome.exit_code == 0
    return root / "flight", sim(root / "sim", "--policy", "td3", "--profile", profile, "--duration", "4", "--no-margins")


@pytest.mark.realtime
def test_a_flight_beside_its_simulation(flight_and_sim, tmp_path):
    flight, simulated = flight_and_sim
    proc = cfdeploy("report", flight, simulated, "--out", tmp_path / "f.html")
    assert proc.returncode == 0, proc.stderr
    doc = build_report(load_runs([flight, simulated]))
    assert doc.title == "sim td3 vs flight td3"
    flat = " ".join(proc.stdout.split())
    assert "telemetry packet loss" in flat and "radio round trip" in flat and "events: flight td3" in flat
    fields = {row[0] for row in manifest_differences(json.loads((simulated / "manifest.json").read_text()),
                                                     json.loads((flight / "manifest.json").read_text()))}
    assert {"kind", "loop.clock", "calibration"} <= fields
    a, b = load_runs([simulated, flight])
    assert b.t[0] == 0.0 and b.t[-1] == pytest.approx(4.0, abs=0.05)  # the profile part of the flight, from its start
    assert abs(doc.data["alignment"]["offset_s"]) <= doc.data["alignment"]["max_lag_s"]


# -- several runs ----------------------------------------------------------------------------------------


@pytest.mark.slow
def test_several_runs_one_column_each_and_the_spread_of_repeats(tmp_path):
    # The flight LQI's weights: the study's make an LQI that the perturbed test's 20 ms delay destabilises.
    flight = ("--plant", "crazyflie", "--Q", "5,0.5,10", "--R", "20", "--no-margins")
    paths = [sim(tmp_path / f"s{seed}", *flight, "--scenario", "perturbed", "--seed", str(seed)) for seed in range(3)]
    other = sim(tmp_path / "nominal", *flight)
    proc = cfdeploy("report", *paths, other, "--out", tmp_path / "all.md")
    assert proc.returncode == 0, proc.stderr
    text = (tmp_path / "all.md").read_text()
    header = next(line for line in text.splitlines() if line.startswith("| metric |"))
    assert header.count("sim lqi #") == 4 and "mean ± sd (n=3)" in header
    ise = [json.loads((p / "metrics.json").read_text())["overall"]["ISE"] for p in paths]
    row = next(line for line in text.splitlines() if line.startswith("| ISE |"))
    assert f"{np.mean(ise):.4g} ± {np.std(ise, ddof=1):.2g}" in row


# -- the thresholds --------------------------------------------------------------------------------------


def test_what_matters_is_relative_and_absolute():
    tol = tolerances(step=1.0, period_s=0.01, u_range=0.4)
    assert metric_difference("t_r", 1.0, 1.3, tol).matters
    assert not metric_difference("t_r", 0.05, 0.065, tol).matters  # +30 %, but 15 ms is under two periods
    assert not metric_difference("ISE", 1.0, 1.15, tol).matters  # 15 %
    assert metric_difference("GM_dB", 20.0, 16.0, tol).matters and not metric_difference("GM_dB", 20.0, 18.0, tol).matters
    assert metric_difference("t_s", 4.0, None, tol).matters  # settled in one run only
    assert not metric_difference("t_s", None, None, tol).matters


def test_alignment_on_uneven_noisy_samples():
    t = np.arange(0.0, 15.0, 0.01)
    rng = np.random.default_rng(0)
    t_b = np.cumsum(rng.uniform(0.0104, 0.0112, 1371))
    response = lambda t: np.where(t > 0, 1.0 - np.exp(-np.clip(t, 0, None) / 0.4), 0.0)  # noqa: E731
    found = align_responses(t, response(t), t_b, response(t_b - 0.4) + rng.normal(0.0, 0.003, len(t_b)))
    assert found.offset_s == pytest.approx(0.4, abs=0.02)


# -- bad input -------------------------------------------------------------------------------------------


def _broken(tmp_path: Path, runs: Path, name: str, edit) -> Path:
    path = tmp_path / name
    shutil.copytree(runs / "cf", path)
    edit(path)
    return path


@pytest.mark.parametrize(
    "name, edit, words",
    [
        ("no-manifest", lambda p: (p / "manifest.json").unlink(), ["no-manifest", "no manifest.json"]),
        ("bad-manifest", lambda p: (p / "manifest.json").write_text("{\"format\": 1,"), ["bad-manifest", "not valid JSON"]),
        ("newer", lambda p: (p / "manifest.json").write_text(json.dumps({"format": RUN_FORMAT + 1, "plant": {"name": "crazyflie"}})),
         ["newer cfdeploy", f"run format {RUN_FORMAT + 1}"]),
        ("empty-log", lambda p: (p / "log.csv").write_text(""), ["empty-log", "log.csv", "empty"]),
        ("corrupt-log", lambda p: (p / "log.csv").write_bytes(b"\xff\xd8\xff\xe0" + bytes(range(256)) * 4), ["corrupt-log", "log.csv", "not a text CSV"]),
        ("garbled-log", lambda p: (p / "log.csv").write_text("tick,t [s],y [m]\n0,0,0\n1,0.01\n2,0.02,0.1\n"), ["log.csv, line 3", "corrupt"]),
        ("no-y", lambda p: (p / "log.csv").write_text("tick,t [s],r [m]\n0,0,0.5\n1,0.01,0.5\n"), ["log.csv", "no 'y' column"]),
        ("no-log", lambda p: (p / "log.csv").unlink(), ["no log at", "no-log"]),
    ],
)
def test_a_bad_run_directory_is_one_line(runs, tmp_path, name, edit, words):
    path = _broken(tmp_path, runs, name, edit)
    proc = cfdeploy("report", path, "--out", tmp_path / "r.html")
    assert_one_line_error(proc, *words)
    assert not (tmp_path / "r.html").exists()


def test_missing_runs_and_mixed_plants_and_a_bad_out_are_one_line(runs, tmp_path):
    assert_one_line_error(cfdeploy("report", tmp_path / "nowhere"), "no run directory at", "nowhere")
    assert_one_line_error(cfdeploy("report", runs / "nmp", runs / "cf"), "different plants", "nmp is nmp", "cf is crazyflie")
    assert_one_line_error(cfdeploy("report", runs / "cf", "--out", tmp_path / "r.pdf"), "r.pdf", ".html", ".md")
    assert_one_line_error(cfdeploy("report", REAL_FLIGHT), "is a file", "--import")
    assert_one_line_error(cfdeploy("report"), "run directories", "--import")


def test_a_killed_run_is_a_flagged_partial_report(runs, tmp_path):
    def kill(path: Path) -> None:
        (path / "metrics.json").unlink()
        text = (path / "log.csv").read_text()
        half = text.index("\n", len(text) // 2) + 1
        (path / "log.csv").write_text(text[: half + 5])  # a row cut after 5 characters, half way through the run

    path = _broken(tmp_path, runs, "killed", kill)
    proc = cfdeploy("report", path, "--out", tmp_path / "k.html")
    assert proc.returncode == 0, proc.stderr
    flat = " ".join(proc.stdout.split())
    assert "partial:" in flat and "cut short" in flat and "measured from log.csv" in flat
    html = (tmp_path / "k.html").read_text()
    assert "Partial report" in html and "cut short" in html
    run = load_runs([path])[0]
    assert run.metrics.overall["t_r"] is not None and len(run.metrics.segments) == 2  # half of the multi-step


def test_a_log_without_the_command_reports_the_rest(runs, tmp_path):
    def drop_u(path: Path) -> None:
        log = pd.read_csv(path / "log.csv")
        log.drop(columns=["u [N]"]).to_csv(path / "log.csv", index=False)
        (path / "metrics.json").unlink()

    path = _broken(tmp_path, runs, "no-u", drop_u)
    proc = cfdeploy("report", path, "--out", tmp_path / "u.html")
    assert proc.returncode == 0, proc.stderr
    assert "control-signal metrics are left out" in " ".join(proc.stdout.split())
    overall = load_runs([path])[0].metrics.overall
    assert overall["IACE"] is None and overall["u_max"] is None and overall["ISE"] > 0
    assert set(overall) == set(METRIC_KEYS)


def test_one_unreadable_run_among_several_is_left_out_and_said(runs, tmp_path):
    bad = _broken(tmp_path, runs, "corrupt", lambda p: (p / "log.csv").write_bytes(b"\x00\x01\x02"))
    proc = cfdeploy("report", runs / "cf", bad, "--out", tmp_path / "two.html")
    assert proc.returncode == 0, proc.stderr
    assert "cfdeploy: warning: left out:" in proc.stderr and "corrupt" in proc.stderr
    assert "left out" in (tmp_path / "two.html").read_text()
