"""cfdeploy replay: every logged command recomputed through a policy, tick by tick.

A virtual flight of the shipped TD3 (real time, on 127.0.0.1) replays with no
difference beyond float32 rounding over the ticks the policy decided, and
every take-off and landing tick is marked as decided by its phase; the
study's real flight, imported, gives a figure per tick.
"""

from __future__ import annotations

import csv

import numpy as np
import pytest
from cli_helpers import assert_one_line_error, cfdeploy
from repo_paths import REAL_FLIGHT
from run_files import profile_csv
from virtual_vehicles import virtual_crazyflie

from cfdeploy.session.flight import FlightConfig, fly, prepare_flight
from cfdeploy.session.replay import POLICY, ROUNDING_SHARE, replay_run


@pytest.fixture(scope="module")
def flown(tmp_path_factory):
    """A 4.5 s step profile flown by the shipped TD3 against the virtual Crazyflie."""
    folder = tmp_path_factory.mktemp("flight")
    with virtual_crazyflie(duration_s=40.0) as vcf:
        config = FlightConfig(policy="td3", profile=profile_csv(folder, (0, 0.5), (2.0, 0.8)), duration_s=4.5, uri=vcf.uri,
                              out=folder / "run")
        outcome = fly(prepare_flight(config))
    assert outcome.exit_code == 0
    return folder / "run"


@pytest.mark.realtime
def test_a_virtual_flight_of_td3_replays_within_float_rounding(flown):
    result = replay_run(flown, "td3")
    assert result.bound == pytest.approx(ROUNDING_SHARE * 0.4)  # td3's action range: +-0.2 N
    decided = np.array(result.decided_by, dtype=object)
    assert (decided == POLICY).sum() > 200
    assert result.unexplained.sum() == 0 and result.largest[0] <= result.bound
    # Every take-off and landing tick is marked with its phase, never as the policy's.
    phase = np.array([name.split(" (")[0] for name in result.decided_by], dtype=object)
    with open(flown / "log.csv") as f:
        codes = [int(float(row["phase [code]"])) for row in csv.DictReader(f)]
    names = {2: "takeoff", 4: "landing", 7: "failsafe_landing"}
    airborne_other = [i for i, c in enumerate(codes) if c in names]
    assert airborne_other and all(phase[i] == names[codes[i]] for i in airborne_other)
    # The logged action is the policy's on every tick it ran, whoever decided what was sent.
    ran = np.isfinite(result.u_policy)
    assert np.max(np.abs(result.u_logged[ran] - result.u_policy[ran])) <= result.bound


@pytest.mark.realtime
def test_the_replay_command_prints_the_figure_and_writes_every_tick(flown, tmp_path):
    proc = cfdeploy("replay", flown, "--policy", "td3", "--out", tmp_path / "ticks.csv")
    assert proc.returncode == 0, proc.stderr
    assert "largest unexplained difference" in proc.stdout and "0 ticks beyond the bound" in proc.stdout
    with open(tmp_path / "ticks.csv") as f:
        rows = list(csv.DictReader(f))
    assert {row["decided_by"] for row in rows} >= {"policy", "takeoff"}


def test_the_imported_real_flight_gives_a_figure_per_tick(tmp_path):
    run = tmp_path / "imported"
    proc = cfdeploy("report", "--import", REAL_FLIGHT, "--import-out", run, "--controller", "td3", "--out", tmp_path / "r.md")
    assert proc.returncode == 0, proc.stderr
    result = replay_run(run, "td3")
    assert len(result.tick) == 1371 and np.all(np.isfinite(result.difference))
    assert any("rebuilt from the log's r and y" in note for note in result.notes)
    assert any("src.velocity" in note for note in result.notes)
    proc = cfdeploy("replay", run, "--policy", "td3")
    assert proc.returncode == 0 and "largest unexplained difference" in proc.stdout


def test_a_run_with_another_card_says_what_differs(tmp_path):
    run = tmp_path / "sim"
    assert cfdeploy("sim", "--plant", "nmp", "--policy", "lqi", "--out", run, "--no-margins").returncode == 0
    same = replay_run(run, "lqi")
    assert same.card_differences == [] and same.unexplained.sum() == 0
    other = replay_run(run, "td3")
    assert any(line.startswith("observations:") for line in other.card_differences)
    assert any("rebuilt" in note for note in other.notes)  # e is not in the lqi's log: rebuilt from r and y
    proc = cfdeploy("replay", run, "--policy", "td3")
    assert proc.returncode == 0 and "the run's card differs: observations" in proc.stderr


def test_what_cannot_be_replayed_is_one_line(tmp_path):
    assert_one_line_error(cfdeploy("replay", tmp_path / "nothing", "--policy", "td3"), "no run directory")
