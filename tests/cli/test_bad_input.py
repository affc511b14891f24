"""Bad input that used to slip through, and runs that fail after their directory is written: one line each, never a traceback.

Each test drives the CLI in this process (``cli_helpers.cfdeploy``). Exit
codes (README, "Exit codes"): 2 for input refused before anything is written,
1 for a run whose loop was stopped early (diverged, or a non-finite value) or
that failed after its directory was claimed (the manifest says "failed").
"""

from __future__ import annotations

import json
import math
import sys
import time
import warnings

import pytest
from cli_helpers import assert_one_line_error, cfdeploy
from repo_paths import REAL_FLIGHT, ROOT
from run_files import profile_csv
from virtual_vehicles import free_udp_port

import cfdeploy.session.simulate as simulate
from cfdeploy.record import read_table
from cfdeploy.runtime.errors import BadInput
from cfdeploy.session.flight import FlightConfig, prepare_flight
from sim.perturbations import InputGain, MeasurementNoise, StepDisturbance
from sim.plants import make_plant

SIM_RUN = ROOT / "tests" / "data" / "format1_runs" / "v0.1-sim-nmp-lqi"  # a run directory to report, read only


def manifest(run_dir) -> dict:
    return json.loads((run_dir / "manifest.json").read_text())


# -- a run too long to hold ------------------------------------------------------------------------------


def test_a_run_too_long_for_memory_is_refused_before_anything_is_written(tmp_path):
    out = tmp_path / "run"
    start = time.monotonic()
    line = assert_one_line_error(cfdeploy("sim", "--duration", "1e9", "--out", out), "--duration", "10,000,000 ticks")
    assert time.monotonic() - start < 10  # refused, not run for minutes
    assert "1e+11 ticks" in line
    assert not out.exists()


def test_the_tick_bound_counts_the_rate(tmp_path):
    # 100 001 s at 100 Hz is over ten million ticks: refused.
    assert_one_line_error(cfdeploy("sim", "--duration", "100001", "--out", tmp_path / "run"), "--duration", "100 Hz")
    assert simulate.MAX_TICKS == 10_000_000


# -- a run that fails after its directory is claimed -------------------------------------------------------


def test_an_exception_in_the_loop_marks_the_manifest_failed(tmp_path, monkeypatch):
    real_loop = simulate.closed_loop

    def exhausted(run, plant, profile, sink=None, **options):
        class Sink:  # the tenth row is where memory ran out
            rows = 0

            def append(self, row):
                sink.append(row)
                self.rows += 1
                if self.rows == 10:
                    raise MemoryError

        return real_loop(run, plant, profile, sink=Sink(), **options)

    monkeypatch.setattr(simulate, "closed_loop", exhausted)
    out = tmp_path / "run"
    line = assert_one_line_error(cfdeploy("sim", "--plant", "nmp", "--no-margins", "--out", out), "the run failed", "MemoryError",
                                 str(out), exit_code=1)
    assert "marked failed" in line
    written = manifest(out)
    assert written["status"] == "failed" and written["exit_code"] == 1 and written["finished_utc"]
    assert written["error"]["line"] == "MemoryError"
    assert len((out / "log.csv").read_text().splitlines()) == 1 + 10  # the header and every row up to it
    assert not (out / "metrics.json").exists()


def test_an_exception_while_measuring_marks_the_manifest_failed(tmp_path, monkeypatch):
    def broken(*args, **kwargs):
        raise RuntimeError("the margins exploded")

    monkeypatch.setattr(simulate, "measure_run", broken)
    out = tmp_path / "run"
    assert_one_line_error(cfdeploy("sim", "--plant", "nmp", "--no-margins", "--out", out), "RuntimeError: the margins exploded", exit_code=1)
    written = manifest(out)
    assert written["status"] == "failed"
    assert written["error"]["line"] == "RuntimeError: the margins exploded"
    assert "broken" in written["error"]["where"]
    assert len((out / "log.csv").read_text().splitlines()) > 100  # the whole run is logged


def test_a_plot_that_fails_keeps_the_runs_status_and_says_so(tmp_path, monkeypatch):
    def broken(*args, **kwargs):
        raise ValueError("no figure today")

    monkeypatch.setattr(simulate, "plot_run", broken)
    out = tmp_path / "run"
    assert_one_line_error(cfdeploy("sim", "--plant", "nmp", "--no-margins", "--out", out), "ended complete", "plot failed",
                          "no figure today", exit_code=1)
    written = manifest(out)
    assert written["status"] == "complete" and "no figure today" in written["error"]["line"]
    assert json.loads((out / "metrics.json").read_text())["status"] == "complete"


def test_ctrl_c_while_measuring_marks_the_manifest_interrupted(tmp_path, monkeypatch):
    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(simulate, "measure_run", interrupted)
    out = tmp_path / "run"
    proc = cfdeploy("sim", "--plant", "nmp", "--no-margins", "--out", out)
    assert proc.returncode == 130 and "Traceback" not in proc.stderr
    assert manifest(out)["status"] == "interrupted"


# -- non-finite perturbation numbers ------------------------------------------------------------------------


@pytest.mark.parametrize(
    "args, option",
    [
        (["--noise", "inf"], "--noise"),
        (["--noise", "nan"], "--noise"),
        (["--disturbance", "nan"], "--disturbance"),
        (["--disturbance", "-inf"], "--disturbance"),
        (["--disturbance", "0.1", "--disturbance-time", "nan"], "--disturbance-time"),
        (["--noise", "0.01", "--noise-time", "inf"], "--noise-time"),
        (["--scenario", "perturbed", "--noise-time", "nan"], "--noise-time"),  # the scenario's noise, started at nan
        (["--delay", "nan"], "--delay"),
        (["--saturation", "inf"], "--saturation"),
        (["--saturation", "-1"], "--saturation"),
        (["--rate-limit", "nan"], "--rate-limit"),
        (["--scale", "m=nan"], "--scale"),
        (["--R", "inf"], "--R"),
        (["--Q", "nan,0,1"], "--Q"),
    ],
)
def test_non_finite_numbers_are_refused_naming_the_option(tmp_path, args, option):
    out = tmp_path / "run"
    line = assert_one_line_error(cfdeploy("sim", *args, "--out", out), option)
    assert "controller" not in line  # the option, not the controller, is to blame
    assert not out.exists()


@pytest.mark.parametrize(
    "wrapper, kwargs",
    [
        (StepDisturbance, {"size": math.nan}),
        (StepDisturbance, {"size": 1.0, "t_on_s": math.nan}),  # used to drop the disturbance without a word
        (MeasurementNoise, {"sigma": math.inf}),
        (MeasurementNoise, {"sigma": 0.1, "t_on_s": math.nan}),
        (InputGain, {"gain": math.nan}),
    ],
)
def test_the_perturbations_themselves_refuse_non_finite_numbers(wrapper, kwargs):
    with pytest.raises(ValueError, match="finite"):
        wrapper(make_plant("nmp"), **kwargs)


# -- a profile above the geofence ---------------------------------------------------------------------------


def test_a_profile_above_the_geofence_is_refused_on_the_ground_before_connecting(tmp_path):
    profile = profile_csv(tmp_path, (0.0, 0.5), (5.0, 2.4))
    uri = f"udp://127.0.0.1:{free_udp_port()}"  # nothing answers: connecting would wait out the timeout
    start = time.monotonic()
    proc = cfdeploy("fly", "--policy", "td3.onnx", "--profile", profile, "--uri", uri, "--connect-timeout", "30",
                    "--out", tmp_path / "run")
    assert_one_line_error(proc, "geofence", "2.4 m", "max_z_m", "2 m")
    assert time.monotonic() - start < 20
    assert not (tmp_path / "run").exists()


def test_the_shipped_profiles_stay_under_the_geofence():
    for name in ("step", "multistep", "ident"):
        flight = prepare_flight(FlightConfig(policy="td3.onnx", profile=name, uri="udp://127.0.0.1:19850"))
        assert max(flight.profile.references) <= flight.limits.max_z_m


# -- train without its extra ---------------------------------------------------------------------------------


@pytest.mark.parametrize("missing", ["torch", "stable_baselines3"])
def test_train_without_the_train_extra_says_which_extra_to_install(tmp_path, monkeypatch, missing):
    monkeypatch.setitem(sys.modules, missing, None)  # "import torch" now fails as if it were not installed
    proc = cfdeploy("train", "--plant", "nmp", "--algo", "td3", "--steps", "10", "--out", tmp_path / "training")
    assert_one_line_error(proc, "pip install -e '.[train]'", f"{missing} is missing")
    assert not (tmp_path / "training").exists()


def test_a_package_of_the_extra_that_fails_to_import_during_training_is_one_line(tmp_path, monkeypatch):
    import cfdeploy.training.train as training

    def no_torch(*args, **kwargs):
        raise ModuleNotFoundError("No module named 'torch'", name="torch")

    monkeypatch.setattr(training, "train", no_torch)
    proc = cfdeploy("train", "--plant", "nmp", "--algo", "td3", "--steps", "10", "--out", tmp_path / "training")
    assert_one_line_error(proc, "pip install -e '.[train]'", "torch is missing")


def test_train_errors_before_training_are_one_line(tmp_path):
    # The progress bar starts with the training: an unknown plant prints nothing before its line.
    proc = cfdeploy("train", "--plant", "boat", "--algo", "td3", "--steps", "10", "--out", tmp_path / "training")
    assert_one_line_error(proc, "unknown plant 'boat'")


# -- the smaller ones ----------------------------------------------------------------------------------------


@pytest.mark.slow
def test_a_fly_error_is_its_one_line_without_a_blank_line_before_it(tmp_path):
    uri = f"udp://127.0.0.1:{free_udp_port()}"
    proc = cfdeploy("fly", "--policy", "td3.onnx", "--uri", uri, "--connect-timeout", "0.5", "--out", tmp_path / "run")
    assert_one_line_error(proc, "no vehicle answered")
    assert proc.stderr.startswith("cfdeploy: error: "), repr(proc.stderr[:40])  # rich's Progress ended with a newline


def test_a_diverged_run_leaks_no_numpy_warnings(tmp_path):
    # An output disturbance of 1e200: the loop stops at once, and the integrals of the error overflow to inf.
    out = tmp_path / "run"
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        proc = cfdeploy("sim", "--disturbance", "1e200", "--disturbance-at", "output", "--no-margins", "--out", out)
    assert [str(w.message) for w in caught if issubclass(w.category, RuntimeWarning)] == []
    assert "Warning" not in proc.stderr
    assert proc.returncode == 1 and manifest(out)["status"] == "unstable"


@pytest.mark.parametrize("option", ["--plant", "--controller", "--profile", "--policy"])
def test_an_empty_name_is_not_the_default(tmp_path, option):
    out = tmp_path / "run"
    assert_one_line_error(cfdeploy("sim", option, "", "--out", out), option, "empty")
    assert not out.exists()


@pytest.mark.parametrize(
    "args",
    [
        ["sim", "--seed", "-1"],
        ["sim", "--policy", "tdmpc2.onnx", "--seed", "-1"],  # was a numpy traceback from the planner's generator
        ["train", "--plant", "nmp", "--algo", "td3", "--seed", "-1"],
        ["emulate", "--seed", "-1", "--duration", "0.1"],
    ],
)
def test_a_negative_seed_names_seed(args):
    assert_one_line_error(cfdeploy(*args), "--seed")


@pytest.mark.parametrize(
    "args, option",
    [
        (["--autopilot", "px4"], "--autopilot"),
        (["--gcs-port", "14551"], "--gcs-port"),
        (["--origin-at", "40"], "--origin-at"),
        (["--no-origin"], "--no-origin"),
    ],
)
def test_mavlink_options_without_mavlink_are_refused(args, option):
    assert_one_line_error(cfdeploy("emulate", *args, "--port", "0", "--duration", "0.1"), option, "--mavlink")


@pytest.mark.parametrize(
    "args, words",
    [
        (["--telemetry-gap-at", "5"], ("telemetry gap", "telemetry_gap_s")),  # a start without a length
        (["--telemetry-gap", "0.3"], ("telemetry gap", "telemetry_gap_at_s")),  # a length without a start
        (["--telemetry-gap-at", "5", "--telemetry-gap", "-1"], ("telemetry_gap_s",)),
        (["--mavlink", "--telemetry-gap-at", "5", "--telemetry-gap", "0.3"], ("--telemetry-gap", "virtual Crazyflie only")),
    ],
)
def test_a_telemetry_gap_needs_its_start_and_its_length_and_a_crazyflie(args, words):
    assert_one_line_error(cfdeploy("emulate", *args, "--port", "0", "--duration", "0.1"), *words)


def test_report_refuses_its_out_name_before_printing_anything(tmp_path):
    proc = cfdeploy("report", SIM_RUN, "--out", tmp_path / "x.txt")
    assert_one_line_error(proc, "x.txt", ".html", ".md")
    assert proc.stdout == ""  # the whole report used to be printed first
    # Nor is a log imported first.
    proc = cfdeploy("report", "--import", REAL_FLIGHT, "--import-out", tmp_path / "imported", "--out", tmp_path / "x.txt")
    assert_one_line_error(proc, "x.txt")
    assert not (tmp_path / "imported").exists()


# -- logs in other encodings ---------------------------------------------------------------------------------


def _latin1_log(tmp_path):
    """The real flight's log with a Latin-1 column: "température (°C)", as an older Windows logger writes it."""
    lines = REAL_FLIGHT.read_text().splitlines()
    text = "\n".join([lines[0] + ",température (°C)"] + [line + ",21.5" for line in lines[1:]]) + "\n"
    path = tmp_path / "latin1.csv"
    path.write_bytes(text.encode("latin-1"))
    return path


@pytest.mark.parametrize("encoding, words", [("utf-16", ["UTF-16", "byte-order mark"]), ("utf-16-le", ["UTF-16-LE", "no byte-order mark"]),
                                             ("utf-16-be", ["UTF-16-BE"]), ("utf-32", ["UTF-32"])])
def test_a_utf16_log_is_read_with_a_note(tmp_path, encoding, words):
    path = tmp_path / "unicode.csv"
    path.write_bytes(REAL_FLIGHT.read_text().encode(encoding))
    table, original = read_table(path), read_table(REAL_FLIGHT)
    assert table.rows == original.rows and table.names == original.names
    assert all((table.columns[n] == original.columns[n]).all() for n in original.columns)
    assert all(word in table.notes[0] for word in words)


def test_a_latin1_log_is_read_with_a_note(tmp_path):
    table = read_table(_latin1_log(tmp_path))
    assert table.units["température"] == "°C" and (table.columns["température"] == 21.5).all()
    assert "Latin-1" in table.notes[0]


def test_a_latin1_log_imports_through_the_cli_with_its_note(tmp_path):
    proc = cfdeploy("report", "--import", _latin1_log(tmp_path), "--import-out", tmp_path / "imported", "--out", tmp_path / "r.html")
    assert proc.returncode == 0, proc.stderr
    assert "read as Latin-1" in proc.stderr
    assert manifest(tmp_path / "imported")["status"] == "imported"


@pytest.mark.parametrize("data", [b"\xff\xd8\xff\xe0\x10\x4a\x46\x49\x46\x01\x02\x03\x80\x81" * 20, b"\xfe\xff\xd8\x00"])
def test_binary_bytes_are_still_not_a_text_csv(tmp_path, data):
    path = tmp_path / "photo.csv"
    path.write_bytes(data)
    with pytest.raises(BadInput, match="photo.csv"):
        read_table(path)
