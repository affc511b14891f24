"""Flights through real pymavlink against the virtual MAVLink vehicle on 127.0.0.1 (no mocks).

Each test starts its own virtual autopilot (ArduPilot Copter unless it says
PX4) on a free port and flies it in real time with the shipped TD3, in this
process, through the CLI's entry point where the user's view (one line, the
exit code) is the point. Profiles are short; every vehicle stops by itself
after ``duration_s`` whatever happens to a test.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import select
import socket
import threading
import time
import tty

import numpy as np
import pytest
from cli_helpers import assert_one_line_error, cfdeploy
from pymavlink import mavutil
from run_files import PHASE_NAMES, phases, profile_csv, read_log
from virtual_vehicles import free_tcp_port, free_udp_port, virtual_mavlink_vehicle

from cfdeploy.session.flight import PHASE_CODES, FlightConfig, fly, prepare_flight, trained_mass_kg
from cfdeploy.vehicles.mavlink import load_mavlink_calibration
from sim.devices.crazyflie import LinkFaults
from sim.devices.mavlink import DEFAULT_CALIBRATION as PLANT_CALIBRATION
from sim.devices.mavlink import HOST, VirtualMavlinkVehicle
from sim.plants.crazyflie_calibration import load_calibration


# -- helpers ------------------------------------------------------------------------------------
def vehicle(duration_s: float = 30.0, **options) -> VirtualMavlinkVehicle:
    """A virtual autopilot that outlives any flight here (ArduPilot Copter unless ``autopilot="px4"``)."""
    return virtual_mavlink_vehicle(duration_s=duration_s, **options)


class RestoreLost(VirtualMavlinkVehicle):
    """A virtual ArduPilot whose link loses the first ``params`` PARAM_SETs and the first ``modes`` DO_SET_MODEs
    that come once it has disarmed after a flight: the tool's putting back, on a lossy link."""

    def __init__(self, params: int, modes: int, **options) -> None:
        super().__init__(port=0, duration_s=30.0, **options)
        self.drop, self.dropped = {"PARAM_SET": params, "DO_SET_MODE": modes}, {"PARAM_SET": 0, "DO_SET_MODE": 0}

    def _handle(self, msg, now: float) -> None:
        kind = msg.get_type()
        if kind == "COMMAND_LONG" and msg.command == mavutil.mavlink.MAV_CMD_DO_SET_MODE:
            kind = "DO_SET_MODE"
        if kind in self.dropped and self.autopilot.ever_armed and not self.autopilot.armed and self.dropped[kind] < self.drop[kind]:
            self.dropped[kind] += 1
            return
        super()._handle(msg, now)


@contextlib.contextmanager
def serial_port_to(v: VirtualMavlinkVehicle):
    """A pseudo-terminal pair: its slave is the serial device the tool opens (pyserial, through pymavlink); its
    master relays the bytes to and from the vehicle's UDP port, as a serial-to-UDP bridge does."""
    master, slave = os.openpty()
    tty.setraw(slave)
    relay = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    relay.bind((HOST, 0))
    stop = threading.Event()

    def forward() -> None:
        while not stop.is_set():
            readable, _, _ = select.select([master, relay], [], [], 0.05)
            try:
                if master in readable:
                    relay.sendto(os.read(master, 4096), (HOST, v.port))
                if relay in readable:
                    os.write(master, relay.recv(4096))
            except OSError:
                return

    thread = threading.Thread(target=forward, daemon=True)
    thread.start()
    try:
        yield os.ttyname(slave)
    finally:
        stop.set()
        thread.join(1.0)
        relay.close()
        os.close(master)
        os.close(slave)


def first_step_overshoot_pct(log) -> float:
    """How far past the first reference the vehicle went, from the floor: percent of the step (z at takeoff to r1)."""
    phase = log["phase"].to_numpy()
    takeoff = int(np.argmax(phase == PHASE_CODES["liftoff"]))  # from the floor, where the take-off's thrust ramp began
    flying = np.nonzero(phase == PHASE_CODES["flying"])[0]
    r1, z0 = log["r"].iloc[flying[0]], log["y"].iloc[takeoff]
    return 100.0 * (log["y"].iloc[takeoff:flying[-1]].max() - r1) / (r1 - z0)


def setpoint_periods_ms(v: VirtualMavlinkVehicle, t_from: float, t_to: float) -> np.ndarray:
    arrivals = np.array(v.setpoint_arrivals)
    arrivals = arrivals[(arrivals >= t_from) & (arrivals <= t_to)]
    return np.diff(arrivals) * 1e3


# -- the normal flight ------------------------------------------------------------------------------
@pytest.mark.realtime
def test_a_profile_flight_over_udpin_takes_off_tracks_lands_disarms_and_restores_the_autopilot(tmp_path):
    gcs_port = free_udp_port()
    with vehicle(gcs=(HOST, gcs_port)) as v:  # it streams to the GCS port, as SITL does: the tool listens there
        out = tmp_path / "run"
        config = FlightConfig(policy="td3", profile=profile_csv(tmp_path, (0, 0.4), (1.5, 0.7)), duration_s=3.0,
                              uri=f"mavlink:udpin:{HOST}:{gcs_port}", out=out)
        outcome = fly(prepare_flight(config))
        state = v.state()
        events = [text for _, text in state.events]
        periods = setpoint_periods_ms(v, 2.0, state.t_s - 3.0)  # the vehicle's view, while the policy flies
    assert outcome.exit_code == 0, outcome.metrics["events"]
    log = read_log(out)
    assert phases(log) == ["armed", "liftoff", "takeoff", "flying", "landing", "landed", "disarmed"]
    assert (log["tick"].to_numpy() == np.arange(len(log))).all()
    # It flew, followed the profile and came back down: the vehicle agrees.
    flying = log[log["phase"] == PHASE_CODES["flying"]]
    profile_t = flying["t"] - flying["t"].iloc[0]
    assert abs(flying["y"][profile_t < 1.5].iloc[-20:].mean() - 0.4) < 0.1
    assert 0.55 < flying["y"][profile_t > 1.5].max() < 1.0
    assert not state.armed and state.z_m < 0.02 and state.land_complete
    assert "armed in GUIDED_NOGPS" in events and "disarmed (commanded)" in events
    # For the flight: GUID_OPTIONS bit 3 (raw throttle) and a 0.5 s setpoint timeout; then all put back, the mode too.
    assert "GUID_OPTIONS = 8" in events and "GUID_TIMEOUT = 0.5" in events
    assert state.params["GUID_OPTIONS"] == 0 and state.params["GUID_TIMEOUT"] == 3.0 and state.mode == "STABILIZE"
    # Thrust is throttle through the calibration, scaled from the 27 g policy to the 450 g vehicle.
    manifest, metrics = (json.loads((outcome.path / f).read_text()) for f in ("manifest.json", "metrics.json"))
    calibration = load_mavlink_calibration()
    assert manifest["calibration"]["thrust_scale"] == pytest.approx(calibration.mass_kg / trained_mass_kg())
    assert abs(flying["cmd"].median() - calibration.hover_throttle) < 0.05
    assert abs(flying["thrust"].median() - calibration.weight_n) < 0.1 * calibration.weight_n
    backend = manifest["backend"]
    assert backend["autopilot"] == "ArduPilot" and backend["autopilot_version"] == "4.5.7"
    assert backend["parameters"]["MOT_THST_HOVER"] == pytest.approx(calibration.hover_throttle, abs=0.01)
    changes = backend["parameter_changes"]
    assert changes["GUID_OPTIONS"] == {"was": 0, "set": 8, "changed": True, "verified": True, "restored": True}
    assert changes["GUID_TIMEOUT"]["set"] == 0.5 and changes["GUID_TIMEOUT"]["restored"] is True
    assert metrics["link"]["armed_at_end"] is False  # by the autopilot's own HEARTBEAT
    assert backend["message_intervals"]["LOCAL_POSITION_NED"] == {"interval_us": 10000.0, "result": "ACCEPTED"}
    # The link: every altitude sample arrived, the loop acted on it at once, a setpoint every 10 ms.
    # (p99s get room: the 2 cores are shared, and a busy neighbour can hold a tick for a period or two.)
    link = metrics["link"]
    assert link["telemetry_loss"] < 0.05 and link["telemetry_age_ms_p50"] < 2.0 and link["telemetry_age_ms_p99"] < 25.0
    assert link["round_trip_ms"] < 20.0
    assert metrics["timing"]["period_ms_p50"] == pytest.approx(10.0, abs=0.5)
    assert np.median(periods) == pytest.approx(10.0, abs=0.5) and np.percentile(periods, 99) < 25.0
    assert any(e["reason"].startswith("disarmed on the ground") for e in link["autopilot_events"])


@pytest.mark.realtime
def test_a_px4_flight_switches_to_offboard_after_streaming_and_disarms_on_the_floor(tmp_path):
    with vehicle(autopilot="px4") as v:
        out = tmp_path / "run"
        config = FlightConfig(policy="td3", profile=profile_csv(tmp_path, (0, 0.4)), duration_s=1.0, uri=v.uri, out=out)
        outcome = fly(prepare_flight(config))
        state = v.state()
    assert outcome.exit_code == 0, outcome.metrics["events"]
    assert phases(read_log(out))[-3:] == ["landing", "landed", "disarmed"]
    events = [text for _, text in state.events]
    assert "mode ALTCTL -> OFFBOARD (commanded)" in events and "armed in OFFBOARD" in events
    assert not state.armed and state.z_m < 0.02 and state.mode == "ALTCTL"
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["backend"]["autopilot"] == "PX4" and manifest["backend"]["control"]["mode"] == "OFFBOARD"


@pytest.mark.realtime
def test_a_flight_over_a_serial_port_takes_off_lands_and_disarms(tmp_path):
    """pyserial is a dependency: mavlink:/dev/... once failed with "No module named 'serial'"."""
    with vehicle() as v, serial_port_to(v) as device:
        proc = cfdeploy("fly", "--policy", "td3", "--profile", profile_csv(tmp_path, (0, 0.4)), "--duration", 1,
                        "--uri", f"mavlink:{device},115200", "--connect-timeout", 5, "--out", tmp_path / "run")
        state = v.state()
    assert proc.returncode == 0, proc.stderr
    assert phases(read_log(tmp_path / "run"))[-3:] == ["landing", "landed", "disarmed"]
    assert state.ever_armed and not state.armed and state.mode == "STABILIZE" and state.params["GUID_OPTIONS"] == 0
    manifest = json.loads((tmp_path / "run" / "manifest.json").read_text())
    assert manifest["backend"]["connection"] == {"kind": "serial", "device": device, "host": None, "port": None, "baud": 115200}


# -- a real autopilot's take-off: spool-up and the land detector ---------------------------------------
@pytest.mark.realtime
def test_the_virtual_ardupilot_spools_up_and_holds_the_vehicle_landed_for_a_second_after_the_throttle_rises():
    """MOT_SPOOL_TIME 0.5 s at idle, then the take-off throttle slews up (TKOFF_SLEW_TIME 2 s for 0 to 1) until it
    lifts: with this plant's ground effect (twice the thrust at the floor) at about a fifth throttle, 0.9 s in."""
    with vehicle(duration_s=10, params={"GUID_OPTIONS": 8}) as v:
        conn = mavutil.mavlink_connection(f"udpout:{HOST}:{v.port}", source_system=255, source_component=190, dialect="ardupilotmega")
        try:
            conn.mav.heartbeat_send(6, 8, 0, 0, 4)
            assert conn.wait_heartbeat(timeout=2) is not None
            conn.mav.command_long_send(1, 1, 176, 0, 1, 20, 0, 0, 0, 0, 0)  # GUIDED_NOGPS
            conn.mav.command_long_send(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)  # arm
            assert v.wait_for(lambda s: s.armed and s.mode == "GUIDED_NOGPS", 1.0)
            t0, samples = time.monotonic(), []
            while time.monotonic() < t0 + 2.5:  # throttle 0.6, well over hover (0.44), from t0 on
                conn.mav.set_attitude_target_send(0, 1, 1, 7, [1, 0, 0, 0], 0, 0, 0, 0.6)
                state = v.state()
                samples.append((time.monotonic() - t0, state.z_m, state.throttle))
                time.sleep(0.01)
        finally:
            conn.close()
    t, z, throttle = (np.array(column) for column in zip(*samples))
    assert (throttle[t < 0.45] <= 0.05 + 1e-9).all()  # spooling up (MOT_SPOOL_TIME 0.5 s): idle
    assert (z[t < 0.8] < 0.005).all()  # still on the floor most of a second after the throttle rose
    assert z[-1] > 0.2  # then it flies


@pytest.mark.realtime
@pytest.mark.parametrize("policy", ["td3", "lqi"])
def test_the_take_off_waits_out_the_autopilots_spool_up_and_the_first_step_overshoots_under_25_percent(tmp_path, policy):
    # TKOFF_SLEW_TIME 4 s: the vehicle sits on the floor for about 1.4 s after the throttle rises (2 s: about 1 s).
    with vehicle(params={"TKOFF_SLEW_TIME": 4.0}) as v:
        config = FlightConfig(policy=policy, profile=profile_csv(tmp_path, (0, 0.5)), duration_s=4.0, uri=v.uri, out=tmp_path / "run")
        outcome = fly(prepare_flight(config))
    assert outcome.exit_code == 0, outcome.metrics["events"]
    log = read_log(tmp_path / "run")
    liftoff = log[log["phase"] == PHASE_CODES["liftoff"]]
    on_floor = liftoff[liftoff["y"] < liftoff["y"].iloc[0] + 0.02]
    assert on_floor["t"].iloc[-1] - on_floor["t"].iloc[0] > 1.0  # it did sit there, on the take-off's own thrust ramp
    assert liftoff["u"].isna().all()  # the policy was not asked meanwhile: nothing of it wound up
    takeoff = log[log["phase"] == PHASE_CODES["takeoff"]]
    assert abs(takeoff["obs.integral_e"].dropna().iloc[0]) < 1e-3  # its integral starts at the lift-off
    assert abs(outcome.metrics["safety"]["hover"]["difference_pct"]) < 10.0  # the vehicle is its calibration
    assert first_step_overshoot_pct(log) < 25.0
    assert outcome.metrics["segments"][0]["M_p"] < 25.0


@pytest.mark.realtime
@pytest.mark.parametrize("weight", [0.8, 1.25])
def test_a_vehicle_whose_hover_is_not_its_calibrations_takes_off_on_the_hover_it_finds(tmp_path, weight):
    """The plant 20 % lighter or 25 % heavier than --calibration says (and its autopilot's MOT_THST_HOVER with it):
    the take-off's ramp finds the hover, the flight flies on it and says how far it was off."""
    from dataclasses import replace

    plant = load_calibration(PLANT_CALIBRATION)
    with vehicle(calibration=replace(plant, mass_kg=plant.mass_kg * weight)) as v:
        config = FlightConfig(policy="td3", profile=profile_csv(tmp_path, (0, 0.5)), duration_s=5.0, uri=v.uri, out=tmp_path / "run")
        outcome = fly(prepare_flight(config))
    assert outcome.exit_code == 0, outcome.metrics["events"]
    assert outcome.metrics["segments"][0]["M_p"] < 25.0
    takeoff = json.loads((tmp_path / "run" / "manifest.json").read_text())["hover"]
    assert takeoff["difference_pct"] == pytest.approx(100.0 * (weight - 1.0), abs=6.0)


# -- the trap: armable, but no altitude ---------------------------------------------------------------
@pytest.mark.realtime
def test_an_armable_vehicle_that_never_sends_an_altitude_is_refused_and_never_armed(tmp_path):
    with vehicle(origin_at_s=None) as v:  # ArduPilot without an EKF origin: no LOCAL_POSITION_NED, zeros elsewhere
        t0 = time.monotonic()
        proc = cfdeploy("fly", "--policy", "td3", "--uri", v.uri, "--connect-timeout", 1.5, "--out", tmp_path / "run")
        elapsed = time.monotonic() - t0
        state = v.state()
    assert_one_line_error(proc, "no altitude", "LOCAL_POSITION_NED", "EKF origin", "refusing to take off")
    assert elapsed < 4.0
    assert not state.ever_armed and state.setpoint_count == 0
    assert state.mode == "STABILIZE" and state.params["GUID_OPTIONS"] == 0  # nothing was changed on it
    assert not (tmp_path / "run").exists()


@pytest.mark.realtime
def test_fly_waits_for_an_ardupilot_ekf_origin_saying_so(tmp_path, caplog):
    """An ArduPilot sends no altitude until its EKF origin is set (SITL: about 40 s after boot): the default
    connect timeout for mavlink: (60 s) covers it, and the wait says what it waits for."""
    caplog.set_level(logging.INFO, logger="cfdeploy.vehicles.mavlink")
    with vehicle(origin_at_s=7.0) as v:
        t0 = time.monotonic()
        proc = cfdeploy("fly", "--policy", "td3", "--profile", profile_csv(tmp_path, (0, 0.4)), "--duration", 1,
                        "--uri", v.uri, "--out", tmp_path / "run")
        state = v.state()
    assert proc.returncode == 0, proc.stderr
    assert time.monotonic() - t0 > 7.0 and state.ever_armed and not state.armed
    waits = [r.getMessage() for r in caplog.records if r.name == "cfdeploy.vehicles.mavlink"]
    assert any(w.startswith("waiting ") and w.endswith(" of 60 s for ArduPilot's EKF origin (no LOCAL_POSITION_NED yet)") for w in waits), waits
    assert "60" in cfdeploy("fly", "--help").stdout.split("--connect-timeout")[1].split("--")[0]


# -- link loss ------------------------------------------------------------------------------------
@pytest.mark.realtime
def test_link_loss_in_flight_is_logged_exits_1_and_the_autopilots_own_failsafes_land_it(tmp_path):
    # ArduPilot's GCS failsafe off (FS_GCS_ENABLE 0, its default): the tool turns it on for the flight (5: LAND);
    # FS_GCS_TIMEOUT 2 s is under the tool's 5 s, so it is kept. GUID_TIMEOUT is the tool's 0.5 s.
    with vehicle(faults=LinkFaults(mute_at_s=7.0), params={"FS_GCS_TIMEOUT": 2.0}) as v:  # in flight by then
        proc = cfdeploy("fly", "--policy", "td3", "--profile", profile_csv(tmp_path, (0, 0.4)), "--duration", 10,
                        "--uri", v.uri, "--out", tmp_path / "run")
        # The tool is gone; the vehicle is alone. It holds its altitude, then lands and disarms by itself.
        assert v.wait_for(lambda s: any(kind == "guided_timeout" for _, kind in s.failsafes), 2.0)
        holding = v.state()
        time.sleep(1.0)
        held = v.state()
        assert v.wait_for(lambda s: not s.armed, 10.0)
        final = v.state()
    assert proc.returncode == 1, proc.stderr
    assert "stale_telemetry" in proc.stderr or "link_lost" in proc.stderr
    # What the log says is what this vehicle does, named with its parameters: not a Crazyflie's firmware.
    assert "firmware" not in proc.stderr and "FS_GCS_ENABLE 5" in proc.stderr and "GUID_TIMEOUT 0.5 s" in proc.stderr, proc.stderr
    assert "not put back on the vehicle" in proc.stderr and "FS_GCS_ENABLE stays 5, not put back to 0" in proc.stderr
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    [stop] = [e for e in metrics["events"] if e["action"] == "emergency_stop"]
    assert stop["kind"] in ("stale_telemetry", "link_lost") and "firmware" not in stop["reason"]
    log = read_log(tmp_path / "run")
    assert PHASE_NAMES[int(log.iloc[-1]["phase"])] == "emergency_stop" and log.iloc[-1]["meas_age"] <= 150.0
    events = metrics["link"]["autopilot_events"]
    assert any(e["reason"].startswith("emergency stop in the air") for e in events)
    assert {e["reason"].split()[0] for e in events if e["kind"] == "parameter_restore_failed"} == {"GUID_OPTIONS", "GUID_TIMEOUT", "FS_GCS_ENABLE"}
    # Its own failsafes, not a fall: level at the altitude it had, then (ArduPilot's GCS failsafe) its own landing.
    assert holding.armed and holding.mode == "GUIDED_NOGPS" and holding.z_m > 0.25
    assert abs(held.z_m - holding.z_m) < 0.1 and abs(held.vz_mps) < 0.2
    assert [kind for _, kind in final.failsafes] == ["guided_timeout", "gcs"]
    assert final.mode == "LAND" and final.z_m < 0.02 and final.params["FS_GCS_ENABLE"] == 5


@pytest.mark.realtime
def test_a_px4_that_loses_the_link_lands_by_its_data_link_loss_failsafe(tmp_path):
    # NAV_DLL_ACT 0 (off) and COM_DL_LOSS_T 10 s: the tool sets 3 (Land) and 5 s for the flight.
    with vehicle(autopilot="px4", faults=LinkFaults(mute_at_s=7.0)) as v:  # in flight by then
        proc = cfdeploy("fly", "--policy", "td3", "--profile", profile_csv(tmp_path, (0, 0.4)), "--duration", 10,
                        "--uri", v.uri, "--out", tmp_path / "run")
        assert v.wait_for(lambda s: not s.armed, 10.0)
        final = v.state()
    assert proc.returncode == 1, proc.stderr
    assert "firmware" not in proc.stderr and "NAV_DLL_ACT 3" in proc.stderr and "COM_DL_LOSS_T 5 s" in proc.stderr, proc.stderr
    assert [kind for _, kind in final.failsafes] == ["offboard_loss", "data_link_loss"]
    assert final.mode == "AUTO.LAND" and final.z_m < 0.02
    assert final.params["NAV_DLL_ACT"] == 3 and final.params["COM_DL_LOSS_T"] == 5


@pytest.mark.realtime
def test_putting_the_vehicle_back_is_retried_on_a_lossy_link(tmp_path):
    with RestoreLost(params=3, modes=3) as v:  # the first 3 of each lost: one try for the mode, or three per parameter, are not enough
        proc = cfdeploy("fly", "--policy", "td3", "--profile", profile_csv(tmp_path, (0, 0.4)), "--duration", 1,
                        "--uri", v.uri, "--out", tmp_path / "run")
        assert v.wait_for(lambda s: s.mode == "STABILIZE", 1.0)
        state = v.state()
    assert proc.returncode == 0, proc.stderr
    assert v.dropped == {"PARAM_SET": 3, "DO_SET_MODE": 3}
    assert state.params["GUID_OPTIONS"] == 0 and state.params["GUID_TIMEOUT"] == 3.0 and state.params["FS_GCS_ENABLE"] == 0
    events = json.loads((tmp_path / "run" / "metrics.json").read_text())["link"]["autopilot_events"]
    assert [e["kind"] for e in events if "restore" in e["kind"]] == ["parameter_restored"] * 3 + ["mode_restored"]


@pytest.mark.realtime
def test_a_flight_under_30_percent_loss_lands_disarms_and_puts_everything_back(tmp_path):
    # Loss from 3 s (once set up and armed), each datagram each way: the mode and parameters go back all the same,
    # and the autopilot's link-loss failsafe (5 s without our 5 Hz heartbeat) never fires by chance.
    with vehicle(faults=LinkFaults(loss=0.3, loss_from_s=3.0)) as v:
        proc = cfdeploy("fly", "--policy", "td3", "--profile", profile_csv(tmp_path, (0, 0.4)), "--duration", 3,
                        "--uri", v.uri, "--out", tmp_path / "run")
        state = v.state()
    assert proc.returncode == 0, proc.stderr
    assert state.dropped_in > 50 and not state.failsafes and not state.armed and state.mode == "STABILIZE"
    assert {k: state.params[k] for k in ("GUID_OPTIONS", "GUID_TIMEOUT", "FS_GCS_ENABLE")} == {"GUID_OPTIONS": 0, "GUID_TIMEOUT": 3, "FS_GCS_ENABLE": 0}


@pytest.mark.realtime
def test_what_could_not_be_put_back_is_said_on_stderr_recorded_and_exits_1(tmp_path):
    with RestoreLost(params=0, modes=10**6) as v:  # the tool's mode change never arrives after the flight
        proc = cfdeploy("fly", "--policy", "td3", "--profile", profile_csv(tmp_path, (0, 0.4)), "--duration", 1,
                        "--uri", v.uri, "--out", tmp_path / "run")
        state = v.state()
    assert proc.returncode == 1, proc.stderr
    [line] = [line for line in proc.stderr.splitlines() if line.startswith("not put back on the vehicle: ")]
    assert line == "not put back on the vehicle: mode GUIDED_NOGPS, not put back to STABILIZE (no answer to 20 tries); set it right from a ground station"
    assert state.mode == "GUIDED_NOGPS" and not state.armed and state.params["FS_GCS_ENABLE"] == 0  # (the parameters went back)
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    kinds = [e["kind"] for e in metrics["link"]["autopilot_events"]]
    assert kinds.count("parameter_restored") == 3 and kinds.count("mode_restore_failed") == 1
    assert metrics["safety"]["phase"] == "disarmed"


# -- refusing to start ----------------------------------------------------------------------------
@pytest.mark.parametrize("uri, words", [
    ("mavlink:bogus:xyz", ("not a pymavlink connection", "mavlink:udpin:HOST:PORT")),
    ("mavlink:udpin:999.1.1.1:14550", ("999.1.1.1", "not an IPv4 address")),
    ("mavlink:", ("names no connection",)),
    ("mavlink:udpin:127.0.0.1:70000", ("between 1 and 65535", "70000")),
    ("mavlink:udpout:127.0.0.1", ("needs HOST:PORT",)),
    ("mavlink:/dev/ttyNOSUCH0,57600", ("no serial device",)),
    ("udpin:127.0.0.1:14550", ("starts with mavlink:",)),
    ("mavlink:udpin:10.254.254.254:14550", ("cannot listen on",)),  # a valid address this machine does not have
])
def test_a_bad_connection_string_is_one_line_and_exit_2_within_seconds(tmp_path, uri, words):
    t0 = time.monotonic()
    proc = cfdeploy("fly", "--policy", "td3", "--uri", uri, "--out", tmp_path / "run")
    assert time.monotonic() - t0 < 3.0
    assert_one_line_error(proc, *words)
    assert not (tmp_path / "run").exists()


@pytest.mark.realtime
def test_no_vehicle_at_the_connection_is_one_line_within_the_connect_timeout(tmp_path):
    for uri, words in ((f"mavlink:udpout:{HOST}:{free_udp_port()}", ("no vehicle answered", "within 1 s")),
                       (f"mavlink:udpin:{HOST}:{free_udp_port()}", ("no vehicle answered", "HEARTBEAT")),
                       (f"mavlink:tcp:{HOST}:{free_tcp_port()}", ("cannot reach", "refused"))):
        t0 = time.monotonic()
        proc = cfdeploy("fly", "--policy", "td3", "--uri", uri, "--connect-timeout", 1, "--out", tmp_path / "run")
        assert time.monotonic() - t0 < 3.0
        assert_one_line_error(proc, *words)


@pytest.mark.parametrize("options, words", [
    ({"readonly_params": ("GUID_OPTIONS",)}, ("GUID_OPTIONS = 8", "climb rate")),
    ({"readonly_params": ("FS_GCS_ENABLE",)}, ("FS_GCS_ENABLE = 5", "link-loss failsafe", "refusing to fly")),
    ({"params": {"MOT_THST_HOVER": 0.25}}, ("hover throttle", "MOT_THST_HOVER = 0.250")),
    ({"prearm_failure": "Battery below minimum arming voltage"}, ("refused to arm", "PreArm: Battery below")),
])
@pytest.mark.realtime
def test_an_autopilot_that_cannot_fly_thrust_control_is_refused_and_left_as_it_was(tmp_path, options, words):
    with vehicle(**options) as v:
        proc = cfdeploy("fly", "--policy", "td3", "--uri", v.uri, "--connect-timeout", 2, "--out", tmp_path / "run")
        assert v.wait_for(lambda s: s.mode == "STABILIZE" and s.params["GUID_OPTIONS"] == 0 and s.params["GUID_TIMEOUT"] == 3.0, 1.0)
        state = v.state()
    assert_one_line_error(proc, *words)
    assert not state.armed and state.setpoint_count < 40  # at most the zero-thrust setpoints before arming


def test_a_calibration_that_cannot_lift_the_vehicle_is_refused_naming_the_field(tmp_path):
    bad = tmp_path / "heavy.json"
    bad.write_text(json.dumps({"name": "heavy", "mass_kg": 2.0, "hover_throttle": 0.5, "max_thrust_n": 10.0, "battery_cells": 3}))
    assert_one_line_error(cfdeploy("fly", "--policy", "td3", "--uri", "mavlink:udpin:127.0.0.1:14550", "--calibration", bad),
                          "max_thrust_n", "does not lift")


# -- the virtual vehicle as ArduPilot is ------------------------------------------------------------
@pytest.mark.realtime
def test_without_guid_options_bit_3_the_thrust_is_a_climb_rate():
    """The same SET_ATTITUDE_TARGET thrust 0.5: a climb rate of 0 (it stays down), or raw throttle over hover (it lifts)."""
    for guid_options, lifts in ((0, False), (8, True)):
        with vehicle(duration_s=10, params={"GUID_OPTIONS": guid_options}) as v:
            conn = mavutil.mavlink_connection(f"udpout:{HOST}:{v.port}", source_system=255, source_component=190, dialect="ardupilotmega")
            try:
                conn.mav.heartbeat_send(6, 8, 0, 0, 4)
                assert conn.wait_heartbeat(timeout=2) is not None
                conn.mav.command_long_send(1, 1, 176, 0, 1, 20, 0, 0, 0, 0, 0)  # GUIDED_NOGPS
                conn.mav.command_long_send(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)  # arm
                assert v.wait_for(lambda s: s.armed and s.mode == "GUIDED_NOGPS", 1.0)
                t_end = time.monotonic() + 2.5  # (its motors spool up, then its take-off throttle slews: it lifts after 1 s or so)
                while time.monotonic() < t_end:
                    conn.mav.set_attitude_target_send(0, 1, 1, 7, [1, 0, 0, 0], 0, 0, 0, 0.5)
                    time.sleep(0.02)
                z = v.state().z_m
            finally:
                conn.close()
        assert (z > 0.2) is lifts, (guid_options, z)


@pytest.mark.realtime
def test_emulate_runs_the_virtual_mavlink_vehicle_and_checks_its_options():
    proc = cfdeploy("emulate", "--mavlink", "--port", 0, "--gcs-port", free_udp_port(), "--duration", 0.3)
    assert proc.returncode == 0, proc.stderr
    assert "mavlink:udpin:127.0.0.1:" in proc.stdout and "mavlink:udpout:127.0.0.1:" in proc.stdout
    assert "disarmed (never armed)" in proc.stdout
    assert_one_line_error(cfdeploy("emulate", "--mavlink", "--port", 0, "--loss", 2), "loss")
    assert_one_line_error(cfdeploy("emulate", "--mavlink", "--port", 0, "--autopilot", "inav"), "autopilot")


def test_the_two_calibrations_of_the_virtual_vehicle_agree():
    """The tool's calibration (quad250_mavlink.json) describes the plant the virtual vehicle flies (quad250_plant.json)."""
    tool, plant = load_mavlink_calibration(), load_calibration(PLANT_CALIBRATION)
    assert tool.mass_kg == plant.mass_kg and tool.max_thrust_n == pytest.approx(plant.thrust_full_n)
    assert tool.hover_throttle == pytest.approx(plant.weight_n / plant.thrust_full_n, abs=0.001)
    assert tool.throttle(tool.weight_n) == pytest.approx(tool.hover_throttle)
    assert tool.throttle(tool.max_thrust_n * 2) == 1.0 and tool.throttle(float("nan")) == 0.0
