"""Reference profiles: the built-in ones, CSV files, and the one-line errors for bad ones."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from cfdeploy.runtime.errors import BadInput
from cfdeploy.runtime.profiles import load_profile
from sim.plants import plant_spec

CRAZYFLIE = plant_spec("crazyflie")
AUV = plant_spec("auv")


def test_builtin_multistep_for_the_crazyflie_is_the_studys_profile() -> None:
    profile = load_profile("multistep", CRAZYFLIE)
    assert profile.times_s == (0.0, 10.0, 20.0)
    assert profile.references == (0.5, 1.0, 0.5)
    assert profile.duration_s == 30.0
    # The level in force at, just before and just after each switch.
    assert [profile.reference(t) for t in (0.0, 9.99, 10.0, 15.0, 19.99, 20.0, 29.99)] == [0.5, 0.5, 1.0, 1.0, 1.0, 0.5, 0.5]


def test_builtin_multistep_is_scaled_to_the_plants_reference() -> None:
    profile = load_profile("multistep", AUV)  # the AUV's step is 10 deg
    assert profile.times_s == (0.0, 10.0, 20.0)
    assert profile.references == pytest.approx((5.0, 10.0, 5.0))
    assert profile.duration_s == 30.0


def test_builtin_step_and_duration_override() -> None:
    step = load_profile("step", plant_spec("nmp"))
    assert step.times_s == (0.0,) and step.references == (1.0,) and step.duration_s == 25.0
    assert load_profile("multistep", CRAZYFLIE, duration_s=12.5).duration_s == 12.5


def _write(tmp_path: Path, text: str | bytes, name: str = "profile.csv") -> Path:
    path = tmp_path / name
    if isinstance(text, bytes):
        path.write_bytes(text)
    else:
        path.write_text(text)
    return path


def test_csv_profile_is_read(tmp_path: Path) -> None:
    path = _write(tmp_path, "time_s,reference\n0,0.2\n5.5,1.5\n\n12,0.8\n", "hops.csv")
    profile = load_profile(str(path), CRAZYFLIE)
    assert profile.name == "hops"
    assert profile.times_s == (0.0, 5.5, 12.0)
    assert profile.references == (0.2, 1.5, 0.8)
    assert profile.duration_s == 22.0  # the last step plus 10 s
    assert profile.reference(6.0) == 1.5
    assert load_profile(str(path), CRAZYFLIE, duration_s=40.0).duration_s == 40.0


def test_csv_profile_saved_by_a_spreadsheet_is_read(tmp_path: Path) -> None:
    # "CSV UTF-8" from a spreadsheet starts with a byte-order mark and ends lines with CRLF.
    path = _write(tmp_path, b"\xef\xbb\xbftime_s,reference\r\n0,0.5\r\n10,1.0\r\n")
    profile = load_profile(str(path), CRAZYFLIE)
    assert profile.times_s == (0.0, 10.0) and profile.references == (0.5, 1.0)


@pytest.mark.parametrize(
    ("content", "names"),
    [
        ("time,ref\n0,0.5\n", ["header", "time_s,reference"]),
        ("0,0.5\n10,1.0\n", ["header"]),
        ("time_s,reference\n0,0.5\n10,high\n", ["line 3", "not two numbers"]),
        ("time_s,reference\n0,0.5\n10\n", ["line 3", "time_s,reference"]),
        ("time_s,reference\n0,0.5\n10,1.0\n5,0.5\n", ["line 4", "increase"]),
        ("time_s,reference\n0,0.5\n10,1.0\n10,0.5\n", ["line 4", "increase"]),
        ("time_s,reference\n0,0.5\n10,nan\n", ["line 3", "finite"]),
        ("time_s,reference\n0,0.5\ninf,1.0\n", ["line 3", "finite"]),
        ("", ["header"]),
        ("time_s,reference\n", ["no steps"]),
        ("time_s,reference\n2,0.5\n10,1.0\n", ["first step", "time_s = 0"]),
        (bytes(range(256)) * 8, ["not a text CSV"]),
        (b"\x00" * 200_000, ["not a text CSV"]),  # a zero-filled file: no line ends at all
    ],
    ids=["bad header", "no header", "not a number", "one cell", "decreasing times", "repeated time", "nan", "inf",
         "empty", "header only", "first step not at 0", "binary", "zeros"],
)
def test_malformed_profile_raises_bad_input_naming_the_problem(tmp_path: Path, content: str | bytes, names: list[str]) -> None:
    path = _write(tmp_path, content, "bad.csv")
    with pytest.raises(BadInput) as info:
        load_profile(str(path), CRAZYFLIE)
    message = str(info.value)
    assert "bad.csv" in message
    for name in names:
        assert name in message
    assert "\n" not in message


def test_a_name_that_is_neither_builtin_nor_a_file_is_bad_input(tmp_path: Path) -> None:
    with pytest.raises(BadInput, match="neither a built-in profile"):
        load_profile(str(tmp_path / "missing.csv"), CRAZYFLIE)


@pytest.mark.parametrize("reference", [3.0, -0.5])
def test_reference_outside_the_plants_range_is_bad_input(tmp_path: Path, reference: float) -> None:
    path = _write(tmp_path, f"time_s,reference\n0,0.5\n10,{reference}\n")
    with pytest.raises(BadInput) as info:
        load_profile(str(path), CRAZYFLIE)  # the Crazyflie follows 0 to 2.5 m
    message = str(info.value)
    assert f"{reference:g}" in message and "t = 10 s" in message and "[0, 2.5] m" in message


def test_builtin_profile_scaled_past_the_range_is_bad_input() -> None:
    with pytest.raises(BadInput, match="outside what the crazyflie plant can follow"):
        load_profile("multistep", CRAZYFLIE, step_reference=3.0)  # 1.5, 3.0, 1.5 m


@pytest.mark.parametrize("duration", [0.0, -5.0, math.nan, math.inf])
def test_non_positive_or_non_finite_duration_is_bad_input(duration: float) -> None:
    with pytest.raises(BadInput, match="--duration"):
        load_profile("step", CRAZYFLIE, duration_s=duration)


def test_the_identification_profile_steps_both_ways_then_chirps_within_the_fence():
    profile = load_profile("ident", plant_spec("crazyflie"))
    levels, times = np.array(profile.references), np.array(profile.times_s)
    assert profile.name == "ident" and profile.duration_s == 20.0
    assert levels.max() == pytest.approx(1.0) and levels.min() == pytest.approx(0.3)
    assert (np.diff(levels) > 0).any() and (np.diff(levels) < 0).any()  # steps up and down
    holds = np.diff(times)
    chirp = holds[(times[:-1] >= 12.0)][:-1]  # the half-periods, before the last hold
    assert len(chirp) >= 8 and chirp[0] > chirp[-1] and chirp.min() >= 0.2 - 1e-9  # they shrink, never below 0.2 s
    assert np.all(np.diff(levels) != 0)  # every step changes the reference
