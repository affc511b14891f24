"""Logs from elsewhere: a real Crazyflie flight nobody here wrote, imported and measured like any run.

Also the log reader under fuzzing: whatever bytes it is handed, it returns a
table or one BadInput line, never a traceback.
"""

from __future__ import annotations

import functools
import json
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from cli_helpers import assert_one_line_error, cfdeploy
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from repo_paths import REAL_FLIGHT

from cfdeploy.record import read_log, read_table
from cfdeploy.record.foreign_columns import guess_columns
from cfdeploy.runtime.errors import BadInput
from cfdeploy.session.importer import import_log


@pytest.fixture(scope="module")
def real_flight(tmp_path_factory):
    """The real flight imported once through the CLI, as a user would."""
    tmp = tmp_path_factory.mktemp("import")
    run_dir = tmp / "real"
    proc = cfdeploy("report", "--import", REAL_FLIGHT, "--controller", "td3", "--import-out", run_dir, "--out", tmp / "real.html")
    return proc, run_dir, tmp / "real.html"


def test_the_import_says_what_it_mapped(real_flight):
    proc, run_dir, _ = real_flight
    assert proc.returncode == 0, proc.stderr
    for line in ("time <- 'Time' [s]", "y <- 'Altitude' [m]", "ref <- 'Reference' [m]", "u <- 'Thrust' [N]", "0.2649 N"):
        assert line in proc.stderr, line
    assert {p.name for p in run_dir.iterdir()} == {"log.csv", "manifest.json", "metrics.json", "plot.png"}
    manifest = json.loads((run_dir / "manifest.json").read_text())
    assert manifest["kind"] == "import" and manifest["plant"]["name"] == "crazyflie"
    assert manifest["source"]["file"] == REAL_FLIGHT.name and manifest["source"]["rows"] == 1371
    assert manifest["profile"]["steps"] == [[0.0, 1.0]]  # 1.0 m from the start


def test_the_real_flight_is_measured_with_the_same_metrics(real_flight):
    _, run_dir, _ = real_flight
    log = pd.read_csv(run_dir / "log.csv")
    assert len(log) == 1371
    metrics = json.loads((run_dir / "metrics.json").read_text())
    overall = metrics["overall"]
    # From 3 cm to 1 m: a rise of about 1.5 s, a 23 % overshoot, settled in the last second of the 15 s.
    assert 1.0 < overall["t_r"] < 2.5
    assert 10.0 < overall["M_p"] < 40.0
    assert overall["t_s"] is not None and 5.0 < overall["t_s"] < 15.0
    assert overall["e_ss"] < 0.02
    # u is the deviation from hover: the script's Thrust (0 to 0.6 N) minus m g.
    assert overall["u_max"] == pytest.approx(0.6 - 0.027 * 9.81, abs=1e-3)
    assert log["u [N]"].min() < 0 < log["u [N]"].max()


def test_the_timing_shows_the_sleep_paced_loop(real_flight):
    _, run_dir, report = real_flight
    timing = json.loads((run_dir / "metrics.json").read_text())["timing"]
    assert timing["period_ms_p50"] == pytest.approx(10.84, abs=0.1)  # not the 10 ms it aimed for
    assert timing["period_ms_p99"] > timing["period_ms_p50"]
    assert timing["period_ms_max"] == pytest.approx(97.9, abs=0.5)  # the script's first tick
    assert 89.0 < timing["rate_hz_effective"] < 93.0
    assert timing["ticks_missing"] == pytest.approx(129, abs=2)  # of the 1500 a 100 Hz loop would have run
    text = report.read_text()
    assert "Timing integrity" in text and "10.84" in text and "91.33" in text


def test_metrics_follow_the_logs_own_time_stamps(tmp_path):
    # A first-order step response sampled unevenly: 5 ms apart for 2 s, then 50 ms apart.
    tau = 0.5
    t = np.concatenate([np.arange(0.0, 2.0, 0.005), np.arange(2.0, 6.0, 0.05)])
    y = 1.0 - np.exp(-t / tau)
    u = np.where(t < 2.0, 1.0, 0.0)
    csv = tmp_path / "uneven.csv"
    pd.DataFrame({"time_ms": t * 1e3, "z": y, "setpoint": 1.0, "u": u}).to_csv(csv, index=False)
    outcome = import_log(csv, plant="nmp", out=tmp_path / "run")
    assert outcome.mapping == {"time": "time_ms", "y": "z", "ref": "setpoint", "u": "u"}
    overall = outcome.metrics["overall"]
    assert overall["t_r"] == pytest.approx(tau * math.log(9.0), rel=2e-3)
    # ISE of e = exp(-t/tau) over 6 s is tau/2 (1 - exp(-24)), whatever the spacing of the samples.
    assert overall["ISE"] == pytest.approx(tau / 2.0, rel=2e-3)
    assert overall["IACE"] == pytest.approx(2.0, rel=1e-6)  # the command held for its real 2 s
    timing = outcome.metrics["timing"]
    assert timing["period_ms_p50"] == pytest.approx(5.0) and timing["period_ms_max"] == pytest.approx(50.0)


def test_columns_override_the_guess(tmp_path):
    outcome = import_log(REAL_FLIGHT, columns={"time": "Time (s)", "y": "Altitude", "ref": "1.0", "u": "action"}, out=tmp_path / "run")
    assert outcome.mapping == {"time": "Time", "y": "Altitude", "ref": "constant 1", "u": "Action"}
    assert outcome.metrics["overall"]["u_max"] == pytest.approx(1.0)  # the raw action, no hover thrust taken off
    assert not any("hover" in note for note in outcome.notes)


def test_column_names_of_common_loggers_are_recognised():
    assert guess_columns(["timestamp_ms", "stateEstimate.z", "z_ref", "cmd"]) == {
        "time": "timestamp_ms", "y": "stateEstimate.z", "ref": "z_ref", "u": "cmd"}
    assert guess_columns(["t", "y", "r", "u"]) == {"time": "t", "y": "y", "ref": "r", "u": "u"}
    # "Position Error" is not the output, "Integral Error" not the reference.
    found = guess_columns(["Time", "Position Error", "Integral Error", "Height", "Target", "PWM"])
    assert found == {"time": "Time", "y": "Height", "ref": "Target", "u": "PWM"}


@pytest.mark.parametrize(
    "content, words",
    [
        (b"", ["empty"]),
        (b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR", ["not a text CSV"]),
        (b"time,z,ref\n", ["no rows"]),
        (b"time,velocity,ref\n0,0,1\n0.01,0,1\n", ["no column for the output"]),
        (b"time,z\n0,0\n0.01,0.1\n", ["no column for the reference", "ref=VALUE"]),
        (b"t,z,ref\n0,0,1\n0.02,0.1,1\n0.01,0.2,1\n", ["time goes backwards"]),
        (b"t,z,ref\n0,0,1\n0.01,abc,1\n0.02,0.2,1\n", ["line 3", "'abc'", "'z'"]),
        (b"t,z,ref\n0,0,1\n0.01,0.1\n0.02,0.2,1\n", ["line 3", "2 values", "corrupt"]),
    ],
)
def test_a_bad_log_is_one_line_naming_the_file(tmp_path, content, words):
    log = tmp_path / "foreign.csv"
    log.write_bytes(content)
    proc = cfdeploy("report", "--import", log, "--import-out", tmp_path / "run", "--out", tmp_path / "r.html")
    assert_one_line_error(proc, "foreign.csv", *words)
    assert not (tmp_path / "run").exists() and not (tmp_path / "r.html").exists()


@pytest.mark.parametrize(
    "args, words",
    [
        (["--columns", "height=z"], ["unknown role 'height'"]),
        (["--columns", "y"], ["ROLE=COLUMN"]),
        (["--columns", "y=Altitude,u=Nope"], ["u=Nope", "no such column", "'PWM'"]),
        (["--plant", "boat"], ["unknown plant 'boat'"]),
        (["--rate", "-3"], ["--rate"]),
    ],
)
def test_bad_import_options_are_one_line(tmp_path, args, words):
    proc = cfdeploy("report", "--import", REAL_FLIGHT, *args, "--import-out", tmp_path / "run", "--out", tmp_path / "r.html")
    assert_one_line_error(proc, *words)


def test_a_missing_log_and_import_options_without_import(tmp_path):
    assert_one_line_error(cfdeploy("report", "--import", tmp_path / "nowhere.csv"), "no log at", "nowhere.csv")
    assert_one_line_error(cfdeploy("report", "--columns", "y=z", tmp_path), "--columns applies to --import")


def test_a_torn_last_line_is_left_out_with_a_note(tmp_path):
    text = REAL_FLIGHT.read_text()
    torn = tmp_path / "torn.csv"
    torn.write_text(text[: len(text) - 30])  # cut inside the last row
    table = read_table(torn)
    assert table.rows == 1370 and "cut short" in table.notes[0]


# -- the reader under fuzzing ---------------------------------------------------------------------------

FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


def _read_or_bad_input(path: Path):
    try:
        return read_table(path, allow_text=True), read_log(path)
    except BadInput as exc:
        message = str(exc)
        assert message and "\n" not in message and str(path) in message
        return None


@FUZZ
@given(data=st.binary(max_size=400))
def test_any_bytes_are_read_or_refused_in_one_line(tmp_path, data):
    path = tmp_path / "fuzz.csv"
    path.write_bytes(data)
    _read_or_bad_input(path)


_cell = st.one_of(st.floats(allow_nan=True, allow_infinity=True).map(repr), st.text(alphabet=",;\t\"'#x-1.e \n", max_size=6))


@FUZZ
@given(header=st.lists(st.text(alphabet="tzyru[]()ms ,;.", min_size=0, max_size=8), min_size=1, max_size=5),
       rows=st.lists(st.lists(_cell, min_size=0, max_size=6), max_size=6))
def test_csv_like_text_is_read_or_refused_in_one_line(tmp_path, header, rows):
    path = tmp_path / "fuzz.csv"
    path.write_text("\n".join([",".join(header), *(",".join(r) for r in rows)]) + "\n")
    _read_or_bad_input(path)


@functools.lru_cache(maxsize=1)
def _real_flight_table():
    return read_table(REAL_FLIGHT)


@FUZZ
@given(cut=st.integers(min_value=0, max_value=4000))
def test_a_log_cut_anywhere_reads_as_its_whole_rows(tmp_path, cut):
    # A killed writer leaves any prefix of the file: what is read is a prefix of its rows, never garbage.
    text = REAL_FLIGHT.read_text()[:4000]
    full = _real_flight_table()
    path = tmp_path / "cut.csv"
    path.write_text(text[:cut])
    result = _read_or_bad_input(path)
    if result is not None:
        table, _ = result
        n = table.rows
        for name in set(table.columns) & {"Time", "Altitude"}:
            got, want = table.columns[name], full.columns[name][:n]
            # The last row kept may be a number cut short but still a number ("0.97" of "0.9702..."): only it may differ.
            assert np.array_equal(got[: n - 1], want[: n - 1])
