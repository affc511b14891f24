"""`cfdeploy sim` as a user runs it: a real process, its exit code, its run directory."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest
from cli_helpers import assert_one_line_error, cfdeploy
from repo_paths import ROOT

from cfdeploy.analysis.metrics import METRIC_KEYS

TIMING_KEYS = {"late_ms_p50", "late_ms_p99", "late_ms_max", "period_ms_p50", "period_ms_p99", "overruns"}


def cfdeploy_process(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    """Run the CLI as a separate process, as a user's shell does."""
    return subprocess.run([sys.executable, "-m", "cfdeploy", *args], capture_output=True, text=True, timeout=timeout, cwd=ROOT)


# One run for the four tests below, about 4 s: each is marked slow for its share.
@pytest.fixture(scope="module")
def nmp_run(tmp_path_factory) -> tuple[subprocess.CompletedProcess, Path]:
    out = tmp_path_factory.mktemp("runs") / "nmp"
    return cfdeploy("sim", "--plant", "nmp", "--controller", "lqi", "--out", str(out)), out


@pytest.mark.slow
def test_sim_writes_the_whole_run_directory(nmp_run):
    proc, out = nmp_run
    assert proc.returncode == 0, proc.stderr
    assert {p.name for p in out.iterdir()} == {"log.csv", "manifest.json", "metrics.json", "plot.png"}
    assert (out / "plot.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert str(out) in proc.stderr  # says where the run is


@pytest.mark.slow
def test_metrics_json_has_the_benchmark_keys_overall_and_per_step(nmp_run):
    _, out = nmp_run
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["status"] == "complete" and metrics["stable"] is True
    assert set(metrics["overall"]) == set(METRIC_KEYS)
    assert len(metrics["segments"]) == 1
    assert set(METRIC_KEYS) <= set(metrics["segments"][0])
    assert TIMING_KEYS <= set(metrics["timing"])
    overall = metrics["overall"]
    # The NMP plant undershoots first and LQI brings it to the reference within the episode.
    assert overall["M_u"] > 0.5
    assert overall["e_ss"] < 0.02 and overall["t_s"] < 25.0
    assert overall["GM_dB"] > 6.0 and overall["DM_s"] > 0.1
    assert metrics["margins"]["linear"] is not None and metrics["margins"]["empirical"]["stable"]
    assert metrics["timing"]["period_ms_p50"] == pytest.approx(100.0)
    assert metrics["timing"]["overruns"] == 0


@pytest.mark.slow
def test_log_opens_in_pandas_with_units_in_the_header(nmp_run):
    _, out = nmp_run
    log = pd.read_csv(out / "log.csv")
    assert len(log) == 250  # 25 s at 10 Hz
    for column in ("t [s]", "r [-]", "y [-]", "y_meas [-]", "u [-]", "late [ms]", "compute [ms]", "meas_age [ms]"):
        assert column in log.columns
    assert log["t [s]"].iloc[-1] == pytest.approx(24.9)
    assert log["y [-]"].min() < 0  # the undershoot is in the log too


@pytest.mark.slow
def test_manifest_says_what_ran(nmp_run):
    _, out = nmp_run
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["status"] == "complete"
    assert manifest["plant"]["name"] == "nmp"
    assert manifest["scenario"]["name"] == "nominal"
    assert manifest["controller"]["algorithm"] == "lqi"
    assert len(manifest["controller"]["card_sha256"]) == 64
    assert manifest["controller"]["card"]["cost"] == {"Q": [0.0, 0.0, 1.0], "R": 1.0, "weights": "study"}
    assert manifest["loop"]["clock"] == "simulated" and manifest["loop"]["rate_hz"] == 10.0
    assert manifest["profile"]["steps"] == [[0.0, 1.0]]
    assert "numpy" in manifest["backend"]["versions"]


def test_json_prints_metrics_json_to_stdout(tmp_path):
    out = tmp_path / "run"
    proc = cfdeploy("sim", "--plant", "tms", "--no-margins", "--json", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout) == json.loads((out / "metrics.json").read_text())


def test_default_run_is_the_crazyflie_multistep(tmp_path):
    proc = cfdeploy("sim", "--no-margins", "--json", "--out", str(tmp_path / "run"))
    metrics = json.loads(proc.stdout)
    steps = [(s["r_from"], s["r_to"]) for s in metrics["segments"]]
    assert steps == [(0.0, 0.5), (0.5, 1.0), (1.0, 0.5)]
    assert all(s["t_s"] is not None and s["t_s"] < 10.0 for s in metrics["segments"])


def test_perturbation_options_reach_the_plant(tmp_path):
    nominal = json.loads(cfdeploy("sim", "--plant", "nmp", "--no-margins", "--json", "--out", str(tmp_path / "a")).stdout)
    delayed = json.loads(
        cfdeploy("sim", "--plant", "nmp", "--no-margins", "--json", "--delay", "0.5", "--out", str(tmp_path / "b")).stdout
    )
    manifest = json.loads((tmp_path / "b" / "manifest.json").read_text())
    assert {"kind": "input_delay", "delay_s": 0.5} in manifest["plant"]["perturbations"]
    assert delayed["overall"]["ISE"] > nominal["overall"]["ISE"] * 1.1


def test_a_profile_file_is_followed(tmp_path):
    profile = tmp_path / "climb.csv"
    profile.write_text("time_s,reference\n0,0.3\n5,0.8\n")
    proc = cfdeploy("sim", "--profile", str(profile), "--no-margins", "--json", "--out", str(tmp_path / "run"))
    assert proc.returncode == 0, proc.stderr
    metrics = json.loads(proc.stdout)
    assert [(s["r_from"], s["r_to"]) for s in metrics["segments"]] == [(0.0, 0.3), (0.3, 0.8)]
    assert metrics["segments"][-1]["t_end"] == pytest.approx(15.0)


@pytest.mark.parametrize(
    "args, words",
    [
        (["--plant", "boat"], ["plant", "boat"]),
        (["--plant", "nmp", "--scenario", "operational"], ["scenario", "operational"]),
        (["--delay", "-0.1"], ["--delay"]),
        (["--scale", "mass=2"], ["mass"]),
        (["--scale", "m"], ["--scale"]),
        (["--plant", "nmp", "--Q", "1,2"], ["Q", "3"]),
        (["--rate", "-5"], ["--rate"]),
        (["--noise", "-1"], ["sigma"]),
        (["--disturbance-at", "roof"], ["--disturbance-at"]),
        (["--profile", "nowhere.csv"], ["nowhere.csv"]),
        (["--no-such-option"], ["--no-such-option"]),
        (["--duration", "abc"], ["--duration"]),
        (["--vehicle", "boat"], ["--vehicle", "boat"]),
        (["--plant", "nmp", "--vehicle", "realistic"], ["realistic", "nmp"]),
        (["--vehicle", "realistic", "--calibration", "nowhere.json"], ["--calibration", "nowhere.json"]),
        (["--vehicle", "realistic", "--scale", "m=1.2"], ["--scale", "mass_kg"]),
        (["--calibration", "nowhere.json"], ["--calibration", "--vehicle realistic"]),
    ],
)
def test_bad_input_is_one_line_and_exit_code_2(tmp_path, args, words):
    out = tmp_path / "run"
    assert_one_line_error(cfdeploy("sim", *args, "--out", str(out)), *words, match_case=True)
    assert not out.exists()  # nothing half-written


@pytest.mark.parametrize(
    "content, words",
    [
        ("time,ref\n0,1\n", ["header"]),
        ("time_s,reference\n0,abc\n", ["line 2", "not two numbers"]),
        ("time_s,reference\n0,0.5\n10,0.2\n5,0.6\n", ["line 4", "increase"]),
        ("time_s,reference\n0,5.0\n", ["outside", "2.5"]),
        ("time_s,reference\n", ["no steps"]),
        ("time_s,reference\n0,nan\n", ["finite"]),
    ],
)
def test_malformed_profile_file_names_the_problem(tmp_path, content, words):
    profile = tmp_path / "bad.csv"
    profile.write_text(content)
    assert_one_line_error(cfdeploy("sim", "--profile", str(profile), "--out", str(tmp_path / "run")), *words, match_case=True)


@pytest.mark.slow
def test_the_dry_run_of_a_flight_flies_the_realistic_vehicle_with_its_calibration(tmp_path):
    """cfdeploy sim --vehicle realistic: the thrust map, lag, ground effect and a noisy estimate, as cfdeploy fly meets them."""
    heavy = json.loads((ROOT / "sim" / "plants" / "calibrations" / "cf21plus_default.json").read_text())
    heavy["mass_kg"] *= 1.2
    calibration = tmp_path / "heavy.json"
    calibration.write_text(json.dumps(heavy))
    runs = {}
    for name, extra in (("reduced", []), ("realistic", ["--vehicle", "realistic"]),
                        ("heavy", ["--vehicle", "realistic", "--calibration", str(calibration)])):
        out = tmp_path / name
        proc = cfdeploy("sim", "--policy", "td3.onnx", "--profile", "multistep", "--no-margins", *extra, "--out", str(out))
        assert proc.returncode == 0, proc.stderr
        runs[name] = (json.loads((out / "manifest.json").read_text()), json.loads((out / "metrics.json").read_text()),
                      pd.read_csv(out / "log.csv"))
    manifest, metrics, log = runs["realistic"]
    assert manifest["plant"]["name"] == "crazyflie" and manifest["plant"]["model"] == "crazyflie_realistic"
    assert manifest["plant"]["calibration"] == manifest["plant"]["vehicle"] == "cf21plus_default"
    assert metrics["status"] == "complete" and metrics["stable"]
    assert [round(s["r_to"], 3) for s in metrics["segments"]] == [0.5, 1.0, 0.5]
    assert runs["reduced"][0]["plant"]["name"] == "crazyflie"
    # The realistic vehicle measures through a delayed, noisy estimate: what the policy saw is not the truth.
    y, y_meas = log.filter(like="y [").iloc[:, 0], log.filter(like="y_meas").iloc[:, 0]
    assert (y - y_meas).abs().max() > 1e-3
    heavy_manifest, heavy_metrics, _ = runs["heavy"]
    assert heavy_manifest["plant"]["parameters"]["mass_kg"] == pytest.approx(heavy["mass_kg"])
    assert heavy_metrics["overall"]["ISE"] != metrics["overall"]["ISE"]


def test_existing_run_is_never_overwritten(tmp_path):
    out = tmp_path / "run"
    assert cfdeploy("sim", "--plant", "nmp", "--no-margins", "--out", str(out)).returncode == 0
    before = (out / "log.csv").read_bytes()
    assert_one_line_error(cfdeploy("sim", "--plant", "tms", "--no-margins", "--out", str(out)), "not empty", match_case=True)
    assert (out / "log.csv").read_bytes() == before


def test_a_diverging_loop_is_a_result_marked_unstable(tmp_path):
    # A force on body 2 fifty times what the actuator can push back: the output runs away.
    out = tmp_path / "run"
    proc = cfdeploy("sim", "--plant", "tms", "--disturbance", "50", "--disturbance-at", "plant", "--no-margins", "--out", str(out))
    assert proc.returncode == 1, proc.stderr  # a loop stopped before the profile's end exits 1, its directory complete
    assert "unstable" in proc.stderr
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["status"] == "unstable" and metrics["stable"] is False
    assert metrics["events"][0]["kind"] == "unstable"
    log = pd.read_csv(out / "log.csv")
    assert log["t [s]"].iloc[-1] == pytest.approx(metrics["events"][0]["t_s"])  # every tick up to the end is logged
    assert json.loads((out / "manifest.json").read_text())["status"] == "unstable"


@pytest.mark.slow
def test_a_limit_cycle_is_marked_unstable(tmp_path):
    # An aggressive LQI without anti-windup in the AUV's operational test (saturation, rate limit, Rohrs' Gu).
    out = tmp_path / "run"
    proc = cfdeploy("sim", "--plant", "auv", "--scenario", "operational", "--Q", "0,0,10,10", "--no-margins", "--json", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    metrics = json.loads(proc.stdout)
    assert metrics["stable"] is False
    assert metrics["overall"]["t_s"] is None  # never settles
    assert metrics["overall"]["u_max"] == pytest.approx(20.0)  # pinned at the rudder limit


@pytest.mark.realtime
def test_realtime_run_keeps_its_deadlines(tmp_path):
    out = tmp_path / "run"
    proc = cfdeploy("sim", "--realtime", "--duration", "1", "--no-margins", "--json", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    timing = json.loads(proc.stdout)["timing"]
    # Every deadline of the 1 s run is accounted for: run, or skipped as an overrun on a loaded machine.
    assert timing["ticks"] + timing["overruns"] == 100
    log = pd.read_csv(out / "log.csv")
    # Each tick starts after its own deadline (tick x 10 ms) and within one period of it: no drift.
    offset = log["t [s]"] - log["tick"] * 0.01
    assert (offset >= -1e-9).all() and (offset < 0.01).all()
    assert (log["late [ms]"] - offset * 1e3).abs().max() < 1e-6


def test_help_lists_the_commands():
    proc = cfdeploy_process("--help")
    assert proc.returncode == 0 and "sim" in proc.stdout


@pytest.mark.slow
def test_a_real_process_gets_exit_code_2_and_one_line(tmp_path):
    proc = cfdeploy_process("sim", "--plant", "boat", "--out", str(tmp_path / "run"))
    assert proc.returncode == 2
    assert proc.stderr.strip() == "cfdeploy: error: unknown plant 'boat'; choose one of crazyflie, nmp, tms, auv"
