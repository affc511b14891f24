"""The virtual vehicles' own records: their true state at every physics step, written by the vehicle, flushed as it goes.

What a vehicle did while the host could not see it is in no host-side log:
the record is how a test (or a user, ``cfdeploy emulate --log FILE.csv``)
sees it. Driven through the real cflib over UDP on loopback.
"""

from __future__ import annotations

import time

import pytest
from cli_helpers import assert_one_line_error, cfdeploy
from virtual_vehicles import HOVER_PLUS, free_udp_port, link, read_vehicle_record, record_events, unlock, virtual_crazyflie

from sim.devices.crazyflie import SHUTDOWN_S


@pytest.mark.realtime
def test_the_record_shows_a_climb_the_watchdog_and_the_fall_as_the_vehicle_lived_them(tmp_path):
    path = tmp_path / "vehicle.csv"
    with virtual_crazyflie(duration_s=15.0, log_path=path) as vcf, link(vcf) as scf:
        cf = scf.cf
        unlock(vcf, cf)
        t0 = time.monotonic()
        while time.monotonic() - t0 < 0.4:
            cf.commander.send_setpoint(0.0, 0.0, 0.0, HOVER_PLUS)
            time.sleep(0.01)
        # The host goes silent: the firmware keeps the last thrust, then cuts and locks after 2 s.
        assert vcf.wait_for(lambda s: s.locked, SHUTDOWN_S + 1.0)
        state = vcf.state()
        # Flushed as it goes: the file already holds the lock, while the vehicle still runs.
        live = read_vehicle_record(path)
        assert live["locked"].iloc[-1] == 1 and state.t_s - live["t_s"].iloc[-1] < 0.05
        assert vcf.wait_for(lambda s: s.z_m == 0.0, 3.0)  # the fall
    record = read_vehicle_record(path)
    assert list(record.columns) == ["t_s", "z_m", "vz_mps", "thrust_n", "motor_cmd", "armed", "locked", "watchdog", "events"]
    t = record["t_s"].to_numpy()
    assert (t[1:] > t[:-1]).all() and (t[1:] - t[:-1]).max() < 0.05  # every physics step, a row (a loaded host: 50 ms)
    events = [text for _, text in record_events(record)]
    assert events[0] == "boot" and "commander watchdog: level out, thrust kept" in events
    assert "locked: commander watchdog: no setpoint for 2 s while flying" in events
    flying = record[record["motor_cmd"] == HOVER_PLUS]
    cut_t = float(record.loc[record["locked"] == 1, "t_s"].iloc[0])
    assert flying["t_s"].iloc[-1] < cut_t and cut_t - flying["t_s"].iloc[0] > SHUTDOWN_S  # the last thrust kept for 2 s
    apex = record["z_m"].max()
    assert apex > 1.0  # 2 s at 45000 climbs: the vehicle's truth, which no host saw
    after = record[record["t_s"] > cut_t]
    assert (after["motor_cmd"] == 0).all() and after["z_m"].iloc[-1] == 0.0
    impact = -after["vz_mps"].min()
    assert impact > 3.0  # it fell from the apex with the motors off


@pytest.mark.realtime
def test_emulate_log_writes_the_record_of_either_vehicle_and_refuses_a_path_it_cannot_write(tmp_path):
    for options, columns in ((("--port", 0), "motor_cmd"), (("--mavlink", "--port", 0, "--gcs-port", free_udp_port()), "throttle")):
        path = tmp_path / f"{options[0].strip('-')}.csv"
        proc = cfdeploy("emulate", *options, "--duration", 0.3, "--log", path)
        assert proc.returncode == 0, proc.stderr
        assert "its own record" in proc.stdout
        record = read_vehicle_record(path)
        assert columns in record.columns and len(record) > 20 and record["t_s"].iloc[-1] > 0.25
        assert record["events"].iloc[0].startswith("boot")
    assert_one_line_error(cfdeploy("emulate", "--port", 0, "--log", tmp_path / "no" / "such" / "dir.csv"), "record", "dir.csv")
