"""The virtual Crazyflie, driven through the real cflib over UDP on loopback (no mocks).

Every test starts its own vehicle on a free port (``port=0``), so each one
boots with the firmware's thrust lock engaged, and every vehicle stops by
itself after ``duration_s`` whatever happens to the test.
"""

from __future__ import annotations

import re
import socket
import subprocess
import sys
import threading
import time
import warnings

import cflib.crtp
import pytest
from cflib.crazyflie import Crazyflie
from cflib.crazyflie.log import LogConfig
from cflib.crazyflie.syncLogger import SyncLogger
from cflib.crtp.udpdriver import UdpDriver
from cli_helpers import assert_one_line_error
from virtual_vehicles import HOVER_PLUS, link, send_one, unlock, virtual_crazyflie

from sim.devices.crazyflie import (
    BIT_IS_LOCKED,
    LEVEL_OUT_S,
    SHUTDOWN_S,
    Firmware,
    LinkFaults,
    VirtualCrazyflie,
)

# cflib.crtp.init_drivers() appends its drivers on every call: once per process.
if UdpDriver not in cflib.crtp.CLASSES:
    cflib.crtp.init_drivers()


def vehicle(duration_s: float = 15.0, **options) -> VirtualCrazyflie:
    """A virtual Crazyflie for a short session over the link (``options``: ``faults``, ``protocol_version``, ...)."""
    return virtual_crazyflie(duration_s=duration_s, **options)


def send_for(cf: Crazyflie, thrust: int, seconds: float, period_s: float = 0.01) -> None:
    """Stream legacy setpoints at 100 Hz on absolute deadlines."""
    t0 = time.monotonic()
    k = 0
    while time.monotonic() - t0 < seconds:
        cf.commander.send_setpoint(0.0, 0.0, 0.0, thrust)
        k += 1
        time.sleep(max(0.0, t0 + k * period_s - time.monotonic()))


def log_config(name: str, period_ms: int, *variables: str) -> LogConfig:
    config = LogConfig(name=name, period_in_ms=period_ms)
    for variable in variables:
        config.add_variable(variable)
    return config


# -- connecting ---------------------------------------------------------------------------------
@pytest.mark.realtime
def test_cflib_connects_fully_within_two_seconds():
    with vehicle() as vcf:
        t0 = time.monotonic()
        with link(vcf) as scf:
            assert time.monotonic() - t0 < 2.0
            assert scf.is_params_updated()
            cf = scf.cf
            assert cf.platform.get_protocol_version() == 12
            for name in ("stateEstimate.z", "stateEstimate.vz", "pm.vbat", "supervisor.info", "range.zrange"):
                assert cf.log.toc.get_element_by_complete_name(name) is not None, name
            assert cf.log.toc.get_element_by_complete_name("pm.vbat").ctype == "float"
            assert cf.log.toc.get_element_by_complete_name("supervisor.info").ctype == "uint16_t"
            assert cf.log.toc.get_element_by_complete_name("range.zrange").ctype == "uint16_t"
            assert cf.param.get_value("stabilizer.estimator") == "2"
            assert cf.supervisor.can_fly and not cf.supervisor.is_locked


@pytest.mark.realtime
def test_the_log_streams_at_100_hz_with_monotonic_timestamps():
    with vehicle() as vcf, link(vcf) as scf:
        fast = log_config("fast", 10, "stateEstimate.z", "stateEstimate.vz", "pm.vbat")
        stamps, values = [], []
        with SyncLogger(scf, fast) as logger:
            t0 = time.monotonic()
            for timestamp, data, _ in logger:
                stamps.append(timestamp)
                values.append(data)
                if time.monotonic() - t0 >= 1.0:
                    break
        assert 90 <= len(stamps) <= 110
        assert all(b > a for a, b in zip(stamps, stamps[1:]))
        gaps = sorted(b - a for a, b in zip(stamps, stamps[1:]))
        assert gaps[len(gaps) // 2] == 10  # ms, the firmware's tick
        assert all(abs(v["stateEstimate.z"]) < 0.02 for v in values)  # on the floor, noise of mm
        assert all(4.0 < v["pm.vbat"] <= 4.1 for v in values)


@pytest.mark.realtime
def test_a_slower_block_streams_at_its_own_period():
    with vehicle() as vcf, link(vcf) as scf:
        received = []
        slow = log_config("slow", 50, "supervisor.info", "range.zrange")
        slow.data_received_cb.add_callback(lambda ts, data, conf: received.append(data))
        scf.cf.log.add_config(slow)
        slow.start()
        time.sleep(0.5)
        slow.stop()
        assert 7 <= len(received) <= 12
        assert received[-1]["supervisor.info"] & (1 << BIT_IS_LOCKED) == 0
        assert received[-1]["range.zrange"] < 10  # mm: on the floor


# -- setpoints ----------------------------------------------------------------------------------
@pytest.mark.realtime
def test_thrust_is_locked_until_a_zero_setpoint_then_the_vehicle_climbs():
    with vehicle() as vcf, link(vcf) as scf:
        cf = scf.cf
        send_for(cf, 40000, 0.3)
        state = vcf.state()
        assert state.setpoint_count >= 20 and state.last_thrust == 40000
        assert state.thrust_locked and state.motor_cmd == 0 and state.z_m == 0.0
        unlock(vcf, cf)
        send_for(cf, HOVER_PLUS, 0.6)
        state = vcf.state()
        assert state.motors_on and state.motor_cmd == HOVER_PLUS
        assert state.z_m > 0.05 and state.z_estimate_m > 0.03


@pytest.mark.realtime
def test_thrust_below_1000_is_zero_and_thrust_is_clipped_at_60000():
    with vehicle() as vcf, link(vcf) as scf:
        cf = scf.cf
        unlock(vcf, cf)
        send_one(vcf, cf, 999)
        assert vcf.state().motor_cmd == 0
        send_one(vcf, cf, 1000)
        assert vcf.state().motor_cmd == 1000
        send_one(vcf, cf, 65535)
        assert vcf.state().motor_cmd == 60000
        with pytest.raises(ValueError):  # cflib itself refuses what the radio protocol cannot carry
            cf.commander.send_setpoint(0.0, 0.0, 0.0, 65536)


@pytest.mark.realtime
def test_watchdog_levels_out_keeping_thrust_then_cuts_and_locks():
    with vehicle() as vcf, link(vcf) as scf:
        cf = scf.cf
        unlock(vcf, cf)
        send_for(cf, HOVER_PLUS, 0.3)
        t_last = time.monotonic()
        assert vcf.wait_for(lambda s: s.watchdog == "level_out", LEVEL_OUT_S + 0.3)
        assert time.monotonic() - t_last >= LEVEL_OUT_S - 0.02
        state = vcf.state()
        assert state.motor_cmd == HOVER_PLUS and not state.locked  # levelled out, last thrust kept
        assert vcf.wait_for(lambda s: s.locked, SHUTDOWN_S + 0.5)
        assert SHUTDOWN_S - 0.05 <= time.monotonic() - t_last <= SHUTDOWN_S + 0.3
        state = vcf.state()
        assert not state.motors_on and state.watchdog == "shutdown"
        assert "watchdog" in state.lock_reason
        # Locked until reboot: a zero setpoint and a new thrust change nothing.
        send_one(vcf, cf, 0)
        send_for(cf, HOVER_PLUS, 0.1)
        assert vcf.state().motor_cmd == 0 and vcf.state().locked
        assert cf.supervisor.is_locked
        vcf.reboot()  # the only way out; the thrust lock is back after it
        assert not vcf.state().locked and vcf.state().thrust_locked
        send_one(vcf, cf, HOVER_PLUS)
        assert vcf.state().motor_cmd == 0
        unlock(vcf, cf)
        send_one(vcf, cf, HOVER_PLUS)
        assert vcf.state().motor_cmd == HOVER_PLUS


@pytest.mark.realtime
def test_notify_setpoint_stop_ends_the_stream_and_relocks_the_thrust():
    with vehicle() as vcf, link(vcf) as scf:
        cf = scf.cf
        unlock(vcf, cf)
        send_one(vcf, cf, 0)  # landed: motors off
        cf.commander.send_notify_setpoint_stop()
        assert vcf.wait_for(lambda s: s.watchdog == "shutdown", 0.3)
        assert not vcf.state().locked  # the motors were off: nothing to lock
        send_for(cf, 40000, 0.1)
        assert vcf.state().motor_cmd == 0  # the thrust lock is back
        unlock(vcf, cf)
        send_one(vcf, cf, 40000)
        assert vcf.state().motor_cmd == 40000
        # While the motors run, the setpoint stays valid for remain_valid_milliseconds, then stops them.
        t0 = time.monotonic()
        cf.commander.send_notify_setpoint_stop(remain_valid_milliseconds=300)
        assert vcf.wait_for(lambda s: not s.motors_on, 1.0)
        assert 0.25 <= time.monotonic() - t0 <= 0.6
        assert vcf.state().locked  # stopped in the air: the supervisor locks, as the firmware does


@pytest.mark.realtime
def test_the_generic_stop_setpoint_stops_the_motors():
    with vehicle() as vcf, link(vcf) as scf:
        cf = scf.cf
        unlock(vcf, cf)
        send_one(vcf, cf, HOVER_PLUS)
        count = vcf.state().setpoint_count
        cf.commander.send_stop_setpoint()
        assert vcf.wait_for(lambda s: s.setpoint_count > count, 1.0)
        state = vcf.state()
        assert state.motor_cmd == 0 and not state.locked and state.watchdog == "ok"


# -- params --------------------------------------------------------------------------------------
@pytest.mark.realtime
def test_params_read_and_write_with_echo():
    with vehicle() as vcf, link(vcf) as scf:
        param = scf.cf.param
        assert param.get_value("stabilizer.controller") == "1"
        assert param.get_value("deck.bcFlow2") == "1"
        echoed = {}
        done = threading.Event()

        def updated(name, value):
            echoed[name] = value
            if len(echoed) == 2:
                done.set()

        param.add_update_callback(group="sim", name="vbatSag", cb=updated)
        param.add_update_callback(group="stabilizer", name="controller", cb=updated)
        param.set_value("sim.vbatSag", 0.3)
        param.set_value("stabilizer.controller", 2)
        assert done.wait(2.0)
        assert float(echoed["sim.vbatSag"]) == pytest.approx(0.3)
        assert echoed["stabilizer.controller"] == "2"
        assert param.get_value("stabilizer.controller") == "2"
        assert vcf.state().battery_sag_v == pytest.approx(0.3)
        with pytest.raises(AttributeError):  # read-only: cflib refuses before sending
            param.set_value("deck.bcFlow2", 0)


# -- emergency stop ----------------------------------------------------------------------------------
@pytest.mark.parametrize("protocol_version", [12, 11], ids=["supervisor-port", "localization-port"])
@pytest.mark.realtime
def test_emergency_stop_cuts_the_motors_and_locks(protocol_version):
    with vehicle(protocol_version=protocol_version) as vcf, link(vcf) as scf:
        cf = scf.cf
        unlock(vcf, cf)
        send_for(cf, HOVER_PLUS, 0.2)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the localization route is deprecated in cflib
            cf.loc.send_emergency_stop()
        assert vcf.wait_for(lambda s: s.locked, 0.5)
        state = vcf.state()
        assert state.emergency_stopped and not state.motors_on
        assert ("supervisor" if protocol_version >= 12 else "localization") in state.lock_reason
        send_for(cf, HOVER_PLUS, 0.1)
        assert vcf.state().motor_cmd == 0


@pytest.mark.realtime
def test_the_emergency_stop_keepalive_stops_the_motors_within_a_second_of_silence():
    with vehicle(protocol_version=11) as vcf, link(vcf) as scf:
        cf = scf.cf
        unlock(vcf, cf)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # cflib routes it through localization, deprecated there
            t0 = time.monotonic()
            while time.monotonic() - t0 < 1.2:  # fed every 0.3 s, with setpoints at 100 Hz
                fed_at = vcf.elapsed_s()
                cf.loc.send_emergency_stop_watchdog()
                send_for(cf, HOVER_PLUS, 0.3)
        assert not vcf.state().locked and vcf.state().motors_on
        send_for(cf, HOVER_PLUS, 1.2)  # setpoints keep coming, the keepalive does not
        state = vcf.state()
        assert state.locked and state.emergency_stopped and not state.motors_on
        stopped_at = next(t for t, event in state.events if event.startswith("locked"))
        assert 1.0 <= stopped_at - fed_at <= 1.3


# -- link faults --------------------------------------------------------------------------------------
@pytest.mark.realtime
def test_30_percent_loss_from_the_start_fails_to_connect_cleanly():
    # cflib's UDP driver never resends and its connection is a chain of about 60
    # request/reply pairs: at 30 % loss each way the chain breaks, cflib waits
    # forever, and only our own timeout ends it. It fails cleanly: close_link returns.
    with vehicle(faults=LinkFaults(loss=0.3, seed=1)) as vcf:
        cf = Crazyflie()
        connected = threading.Event()
        cf.connected.add_callback(lambda uri: connected.set())
        cf.open_link(vcf.uri)
        assert not connected.wait(2.0)
        t0 = time.monotonic()
        cf.close_link()
        # close_link waits out two 1 s timeouts (the UDP receive thread's recv, the incoming
        # handler's queue get): 1.0 or 2.0 s by their phase, so 2.0 itself is a pass.
        assert time.monotonic() - t0 < 2.5
        state = vcf.state()
        assert state.dropped_in + state.dropped_out >= 1  # the chain broke at a lost packet


@pytest.mark.realtime
def test_30_percent_loss_after_connecting_thins_the_stream():
    with vehicle() as vcf, link(vcf) as scf:
        received = []
        fast = log_config("fast", 10, "stateEstimate.z")
        fast.data_received_cb.add_callback(lambda ts, data, conf: received.append(ts))
        scf.cf.log.add_config(fast)
        fast.start()  # before the loss: cflib would not resend a lost start request
        assert vcf.wait_for(lambda s: s.log_blocks_started == 1, 1.0)
        vcf.set_faults(loss=0.3, loss_from_s=0.0)
        received.clear()
        before = vcf.state()
        send_for(scf.cf, 0, 1.0)  # 100 setpoints up while 100 log packets come down
        vcf.set_faults(loss=0.0)
        after = vcf.state()
        assert 50 <= len(received) <= 88  # about 70 of 100
        assert 15 <= after.dropped_in - before.dropped_in <= 50
        assert 50 <= after.setpoint_count - before.setpoint_count <= 88


@pytest.mark.realtime
def test_latency_and_jitter_delay_the_round_trip():
    with vehicle(faults=LinkFaults(latency_ms=5.0, jitter_ms=2.0)) as vcf, link(vcf) as scf:
        latencies = []
        scf.cf.link_statistics.latency_updated.add_callback(latencies.append)
        time.sleep(1.0)  # cflib pings every 0.1 s and reports the p95 round trip (ms)
        assert latencies
        assert 9.0 <= latencies[-1] <= 40.0


@pytest.mark.realtime
def test_mute_stops_all_traffic_but_keeps_the_socket_open():
    with vehicle() as vcf, link(vcf) as scf:
        cf = scf.cf
        fast = log_config("fast", 10, "stateEstimate.z")
        cf.log.add_config(fast)
        fast.start()
        arrivals: list[float] = []
        lost = threading.Event()
        cf.packet_received.add_callback(lambda pk: arrivals.append(time.monotonic()))
        cf.connection_lost.add_callback(lambda uri, msg: lost.set())
        time.sleep(0.2)
        assert arrivals
        mute_at = vcf.elapsed_s() + 0.2
        vcf.set_faults(mute_at_s=mute_at)
        assert vcf.wait_for(lambda s: s.muted, 1.0)
        t_muted = time.monotonic()
        count = vcf.state().setpoint_count
        send_for(cf, 0, 0.6)
        assert not [t for t in arrivals if t > t_muted + 0.05]  # cflib may still be draining its queue
        state = vcf.state()
        assert state.socket_open and state.running and state.setpoint_count == count
        assert not lost.is_set()  # cflib never notices a mute peer: the tool needs its own watchdog


@pytest.mark.realtime
def test_dying_closes_the_socket_and_cflib_loses_the_link():
    with vehicle() as vcf:
        with link(vcf) as scf:
            lost = threading.Event()
            scf.cf.connection_lost.add_callback(lambda uri, msg: lost.set())
            vcf.set_faults(die_at_s=vcf.elapsed_s() + 0.2)
            assert lost.wait(3.0)  # cflib's next ping meets a closed port
            state = vcf.state()
            assert state.dead and not state.socket_open and not state.running


@pytest.mark.realtime
def test_the_vehicle_stops_by_itself_after_its_duration():
    vcf = VirtualCrazyflie(port=0, duration_s=0.3).start()
    try:
        assert vcf.join(2.0)
        assert not vcf.state().socket_open
    finally:
        vcf.stop()


@pytest.mark.realtime
def test_the_command_line_runs_answers_a_scan_probe_and_stops_by_itself():
    process = subprocess.Popen(
        [sys.executable, "-m", "cfdeploy", "emulate", "--port", "0", "--duration", "1.5", "--sag", "0.2"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        line = process.stdout.readline()
        port = int(re.search(r"udp://127\.0\.0\.1:(\d+)", line).group(1))
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
            probe.settimeout(1.0)
            probe.sendto(b"\xff", ("127.0.0.1", port))  # what cflib's UDP scan sends
            assert probe.recv(64)
        out, err = process.communicate(timeout=5.0)
        assert process.returncode == 0, err
        assert "stopped at t = " in out
    finally:
        if process.poll() is None:
            process.kill()
            process.wait(2.0)


def test_a_datagram_longer_than_a_crtp_packet_is_dropped_and_the_vehicle_answers_on():
    with VirtualCrazyflie(port=0) as vcf, socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as host:
        host.settimeout(1.0)
        host.sendto(bytes([0xF0]) + b"x" * 40, ("127.0.0.1", vcf.port))  # an echo request no radio could carry
        host.sendto(b"\xff", ("127.0.0.1", vcf.port))  # then the scan probe
        assert host.recv(64)
        assert vcf.running
        assert any("41-byte datagram" in text for _, text in vcf.firmware.events)


def test_the_command_line_refuses_bad_faults_in_one_line():
    result = subprocess.run(
        [sys.executable, "-m", "cfdeploy", "emulate", "--port", "0", "--loss", "2", "--duration", "1"],
        capture_output=True,
        text=True,
        timeout=10.0,
    )
    assert_one_line_error(result, "loss", match_case=True)


# -- the firmware logic alone (no link) --------------------------------------------------------
def test_firmware_notify_stop_keeps_the_setpoint_for_the_requested_time():
    fw = Firmware()
    fw.legacy_setpoint(10.0, 0, 0, 0, 0)
    fw.legacy_setpoint(10.0, 0, 0, 0, 40000)
    fw.notify_setpoint_stop(10.0, 300)
    fw.update(10.29)
    assert fw.motor_cmd == 40000
    fw.update(10.31)
    assert fw.motor_cmd == 0 and fw.locked
    fresh = Firmware()
    fresh.legacy_setpoint(1.0, 0, 0, 0, 0)
    fresh.update(3.5)  # silent for 2.5 s with the motors off: no lock
    assert fresh.watchdog == "shutdown" and not fresh.locked
