"""The run-directory format: typed records written by one writer, read back by one reader, old runs included.

tests/data/format1_runs holds two run directories written by cfdeploy 0.1
before the code was restructured (a simulation of the nmp plant under LQI, a
flight of the shipped TD3 against the virtual Crazyflie): every version must
keep reading them.
"""

from __future__ import annotations

import json

import pytest
from cli_helpers import cfdeploy
from repo_paths import ROOT

from cfdeploy.record import Manifest, Metrics, read_run
from cfdeploy.record.run_data import load_run, load_runs
from cfdeploy.runtime.errors import BadInput
from cfdeploy.runtime.events import Event

OLD = ROOT / "tests" / "data" / "format1_runs"


def test_a_simulation_written_before_the_restructuring_reads_with_its_metrics():
    run = read_run(OLD / "v0.1-sim-nmp-lqi")
    assert run.manifest.kind == "sim" and run.manifest.plant_name == "nmp"
    assert run.manifest.scenario_name == "nominal" and run.manifest.controller_name == "lqi"
    assert run.manifest.period_s == pytest.approx(0.1)
    assert run.metrics is not None and run.metrics.status == "complete" and run.metrics.stable is True
    raw = json.loads((OLD / "v0.1-sim-nmp-lqi" / "metrics.json").read_text())
    assert run.metrics.overall["ISE"] == pytest.approx(raw["overall"]["ISE"])
    assert run.metrics.margins is not None and run.metrics.timing["ticks"] == raw["timing"]["ticks"]


def test_a_flight_written_before_the_restructuring_reads_with_its_events_and_phases():
    data = load_run(OLD / "v0.1-flight-td3")
    assert data.kind == "flight" and data.real and data.plant == "crazyflie" and data.controller == "td3"
    assert data.manifest.phase_codes["flying"] == 3
    assert all(isinstance(e, Event) for e in data.events) and [e.kind for e in data.events][:2] == ["armed", "takeoff"]
    assert data.metrics.exit_code == 0 and data.metrics.safety is not None and data.link is not None
    assert len(data.t) > 100 and data.t[0] == 0.0  # the FLYING phase only, from the profile's start


def test_records_written_and_read_back_are_the_same_files():
    for name in ("v0.1-sim-nmp-lqi", "v0.1-flight-td3"):
        for record, cls in (("manifest.json", Manifest), ("metrics.json", Metrics)):
            raw = json.loads((OLD / name / record).read_text())
            again = cls.from_dict(raw, OLD / name / record).to_dict()
            assert again == raw, (name, record, set(again) ^ set(raw))


def test_the_old_simulation_and_flight_report_side_by_side(tmp_path):
    proc = cfdeploy("report", OLD / "v0.1-sim-nmp-lqi", "--out", tmp_path / "one.md")
    assert proc.returncode == 0, proc.stderr
    assert "ISE" in proc.stdout and (tmp_path / "one.md").is_file()
    proc = cfdeploy("report", OLD / "v0.1-flight-td3", "--out", tmp_path / "flight.html")
    assert proc.returncode == 0, proc.stderr
    assert "flight td3" in proc.stdout


def test_a_manifest_without_a_plant_is_one_line(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    for name in ("log.csv", "metrics.json"):
        (run / name).write_bytes((OLD / "v0.1-sim-nmp-lqi" / name).read_bytes())
    manifest = json.loads((OLD / "v0.1-sim-nmp-lqi" / "manifest.json").read_text())
    del manifest["plant"]
    (run / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(BadInput, match="names no plant"):
        load_runs([run])


def test_a_dry_run_on_the_realistic_vehicle_reports_beside_a_flight(tmp_path):
    # The realistic Crazyflie is the reduced plant's vehicle with a calibration: its dry run and a flight are one plant.
    dry = tmp_path / "dry"
    proc = cfdeploy("sim", "--policy", "td3", "--vehicle", "realistic", "--profile", "step", "--duration", "4", "--no-margins",
                    "--out", dry)
    assert proc.returncode == 0, proc.stderr
    manifest = json.loads((dry / "manifest.json").read_text())
    assert manifest["plant"]["name"] == "crazyflie" and manifest["plant"]["model"] == "crazyflie_realistic"
    proc = cfdeploy("report", dry, OLD / "v0.1-flight-td3", "--out", tmp_path / "cmp.md")
    assert proc.returncode == 0, proc.stderr
    assert "sim td3 vs flight td3" in proc.stdout and "M_p" in proc.stdout
