"""The virtual Crazyflie: the firmware, the plant and the CRTP services, on ``sim.devices.udp``'s UDP server.

``VirtualCrazyflie`` runs the realistic altitude plant
(``sim.plants.crazyflie_realistic``) in real time behind the firmware
(``firmware``) and hands every CRTP packet to the service of its port (``link``,
``log``, ``param``, ``memory``, ``commander``, ``supervisor``); every request
gets its reply, because cflib's UDP driver never resends. A datagram longer
than a CRTP packet is dropped (no radio carries it), and the null packet
0xFF, cflib's scan probe, is answered with a null packet. One peer has the
link at a time: while it is heard from, a second host's packets are ignored
and noted (``VirtualDevice._take_peer``), so it cannot silently take the
vehicle over.

What the vehicle shows besides its replies: ``state()``, a ``VehicleState``
snapshot for tests and the command line, the values of its log
variables (``_log_values``), and, given a ``log_path``, its own record
(``sim.devices.vehicle_record``): at every physics step its true z and vz, the rotor
thrust, the motor command the firmware applies, armed, locked, the
commander's watchdog, and the firmware's events. Battery sag, fault injection, comes through
``set_battery_sag``, the param ``sim.vbatSag``, or the calibration.
"""

from __future__ import annotations

import math
import random
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sim.devices.crazyflie.commander import CommanderService, GenericCommanderService
from sim.devices.crazyflie.crtp import MAX_DATA, NULL_HEADER, Packet, Port
from sim.devices.crazyflie.firmware import Firmware, pm_state
from sim.devices.crazyflie.link import PROTOCOL_VERSION, LinkService, PlatformService
from sim.devices.crazyflie.log import LogService
from sim.devices.crazyflie.memory import MemoryService
from sim.devices.crazyflie.param import ParamService
from sim.devices.crazyflie.power import POWER_PREFIX, power_command, what_it_does
from sim.devices.crazyflie.supervisor import LocalizationService, SupervisorService
from sim.devices.link_faults import LinkFaults
from sim.devices.udp import HOST, VirtualDevice
from sim.devices.vehicle_record import DeviceEvent
from sim.plants.crazyflie_calibration import CrazyflieCalibration, default_calibration
from sim.plants.crazyflie_realistic import CrazyflieRealistic

DEFAULT_PORT = 19850


@dataclass(frozen=True)
class VehicleState:
    """A snapshot of the virtual vehicle, for tests and for the command line."""

    t_s: float
    z_m: float
    vz_mps: float
    z_estimate_m: float
    vz_estimate_mps: float
    thrust_n: float
    vbat_v: float
    battery_sag_v: float
    motor_cmd: int
    motors_on: bool
    last_thrust: int | None
    thrust_locked: bool
    locked: bool
    lock_reason: str
    armed: bool
    emergency_stopped: bool
    watchdog: str
    supervisor_info: int
    setpoint_count: int  # since the device started, over every boot
    unsupported_setpoint_count: int
    log_blocks_started: int
    packets_in: int
    packets_out: int
    dropped_in: int
    dropped_out: int
    muted: bool
    dead: bool
    socket_open: bool
    running: bool
    events: tuple[DeviceEvent, ...] = field(default=())


class VirtualCrazyflie(VirtualDevice):
    """The virtual vehicle: the firmware and the plant behind CRTP, on a ``VirtualDevice``'s UDP server.

    Parameters
    ----------
    port : UDP port on 127.0.0.1 (0: any free port; read ``port`` or ``uri``).
    calibration : the vehicle's calibration (default: the Crazyflie 2.1+ defaults).
    faults : link faults (``LinkFaults``).
    duration_s : the server stops by itself this long after ``start``.
    seed : seed of the plant's estimator noise and the range sensor's noise.
    protocol_version : what the platform service reports (cflib picks its
        emergency-stop route by it: >= 12 supervisor port, below localization).
    log_path : write the vehicle's own record there (CSV, ``sim.devices.vehicle_record``), or None.
    """

    _noun = "virtual Crazyflie"
    _thread_prefix = "virtual-crazyflie"
    _address_format = "udp://{host}:{port}"
    _recv_bytes = 64
    _record_columns = ("z_m", "vz_mps", "thrust_n", "motor_cmd", "armed", "locked", "watchdog")

    def __init__(
        self,
        port: int = DEFAULT_PORT,
        *,
        calibration: CrazyflieCalibration | None = None,
        faults: LinkFaults | None = None,
        duration_s: float = 60.0,
        seed: int = 0,
        protocol_version: int = PROTOCOL_VERSION,
        plant_step_s: float = 0.001,
        log_path: str | Path | None = None,
    ) -> None:
        super().__init__(port, faults=faults, duration_s=duration_s, log_path=log_path)
        self.calibration = calibration or default_calibration()
        self.protocol_version = int(protocol_version)
        self.plant = CrazyflieRealistic(self.calibration, step_s=plant_step_s, seed=seed)
        self.firmware = Firmware()
        self._seed = int(seed)
        self._plant_time_s = 0.0
        self._acc_z_g = 1.0  # the accelerometer's z (g): 1 at rest
        self._range_rng = random.Random(self._seed + 1)
        self._telemetry_silent = False  # inside a telemetry gap (LinkFaults.telemetry_gap_at_s) now
        self.reboots = 0  # how often the STM32 has booted since start (the power switch, reboot())
        self._setpoints_before_boot = 0  # the firmware counts its setpoints from boot; the state, since start
        # One object per CRTP service, as cflib's client has them (cf.log, cf.param, cf.commander...).
        self.log = LogService(self._log_values)
        self.param = ParamService(self.protocol_version, self._param_written)
        self.commander = CommanderService(self.firmware)
        services = (
            LinkService(),
            PlatformService(self.protocol_version, self.firmware),
            self.log,
            MemoryService(),
            self.param,
            self.commander,
            GenericCommanderService(self.firmware),
            LocalizationService(self.firmware),
            SupervisorService(self.firmware),
        )
        self._handlers = {service.port: service.handle for service in services}
        # The legacy commander's port goes through a method, so that a subclass can watch the setpoints
        # (benchmarks/flight_link.py times them).
        self._handlers[Port.COMMANDER] = self._commander
        self._set_sag(self.calibration.vbat_sag_v)

    @property
    def uri(self) -> str:
        return f"udp://{HOST}:{self.port}"

    # -- what tests and the command line use ---------------------------------------------
    def state(self) -> VehicleState:
        with self._lock:
            fw, plant = self.firmware, self.plant
            true, est = plant.signals_true(), plant.signals()
            return VehicleState(
                t_s=self._plant_time_s,
                z_m=true["z"],
                vz_mps=true["vz"],
                z_estimate_m=est["z"],
                vz_estimate_mps=est["vz"],
                thrust_n=true["thrust_n"],
                vbat_v=true["vbat"],
                battery_sag_v=plant.sag_v,
                motor_cmd=fw.motor_cmd,
                motors_on=fw.motor_cmd > 0,
                last_thrust=fw.last_thrust,
                thrust_locked=fw.thrust_locked,
                locked=fw.locked,
                lock_reason=fw.lock_reason,
                armed=fw.armed,
                emergency_stopped=fw.emergency_stopped,
                watchdog=fw.watchdog,
                supervisor_info=fw.info_bits(),
                setpoint_count=self._setpoints_before_boot + fw.setpoint_count,
                unsupported_setpoint_count=fw.unsupported_setpoint_count,
                log_blocks_started=self.log.blocks_started,
                socket_open=self._sock is not None,
                events=tuple(fw.events),
                **self._link_state(),
            )

    def set_battery_sag(self, sag_v: float) -> None:
        with self._lock:
            self._set_sag(sag_v)

    def reboot(self) -> None:
        """Power-cycle the firmware (the only way out of the locked state); the plant keeps its state."""
        with self._lock:
            self._boot(self.elapsed_s())

    def _boot(self, now: float) -> None:
        """The STM32 boots (under the lock): the firmware as after power-on, no log blocks, the params as stored."""
        self._advance_plant(now)
        self._setpoints_before_boot += self.firmware.setpoint_count
        self.firmware.reboot(now)
        self.log.reset()
        self.param.reset()
        self._set_sag(self.calibration.vbat_sag_v)
        self.reboots += 1

    def _power(self, command: int, args: bytes, addr: tuple[str, int], now: float) -> None:
        """A power-switch command (``power.py``): the radio chip does it and echoes it, whoever sent it."""
        action = what_it_does(command, args)
        if action == "on" and not self.firmware.powered:
            self._boot(now)
            self.firmware.note(now, "power: the STM32 booted (power switch)")
        elif action == "on":  # a reset into the firmware while it runs: a reboot
            self._boot(now)
            self.firmware.note(now, "power: the STM32 rebooted (power switch)")
        elif action in ("off", "all_off") and self.firmware.powered:
            self._advance_plant(now)
            self.firmware.power_off(now, "the STM32 is off (power switch)" if action == "off" else "all off (power switch)")
            self.log.reset()
        self._queue_out(Packet(0xF, 3, bytes((POWER_PREFIX, command))), addr, now)  # header 0xFF: the echo

    def _set_sag(self, sag_v: float) -> None:
        self.plant.set_battery_sag(sag_v)
        self.param.store("sim.vbatSag", float(sag_v))

    def _param_written(self, name: str, value: float, now: float) -> float:
        """What a client's param write does to the vehicle; the value the param then holds."""
        if name == "sim.vbatSag":
            self.plant.set_battery_sag(max(0.0, float(value)) if math.isfinite(value) else 0.0)
            return self.plant.sag_v
        if name == "stabilizer.stop" and value:
            self.firmware.emergency_stop(now, "param stabilizer.stop")
        return value

    def _log_values(self) -> dict[str, float]:
        """Every log variable's value now (``log.LOG_TOC``), by complete name."""
        plant, fw = self.plant, self.firmware
        est = plant.signals()
        z_true = plant.output
        zrange_mm = 1000.0 * z_true + self._range_rng.gauss(0.0, 1.0)
        vbat = plant.vbat
        cmd = float(fw.motor_cmd)
        roll, pitch, _ = fw.attitude
        return {
            "stateEstimate.x": 0.0,
            "stateEstimate.y": 0.0,
            "stateEstimate.z": est["z"],
            "stateEstimate.vz": est["vz"],
            "kalman.varZ": self.calibration.estimate_noise_z_m**2,
            "range.zrange": max(0.0, zrange_mm),
            "pm.vbat": vbat,
            "acc.z": self._acc_z_g,
            "pm.state": float(pm_state(vbat)),
            "supervisor.info": float(fw.info_bits()),
            "stabilizer.roll": roll if fw.flying else 0.0,
            "stabilizer.pitch": pitch if fw.flying else 0.0,
            "stabilizer.yaw": 0.0,
            "stabilizer.thrust": cmd,
            "motor.m1": cmd,
            "motor.m2": cmd,
            "motor.m3": cmd,
            "motor.m4": cmd,
        }

    # -- the loop (VirtualDevice's hooks) -------------------------------------------------------
    def _serve(self, now: float) -> None:
        self._advance_plant(now)
        self._process_incoming(now)
        silent = self.faults.telemetry_silent(now)
        if silent != self._telemetry_silent:
            self._telemetry_silent = silent
            self.firmware.note(now, "telemetry silent: the log blocks stream nothing, every request still answered" if silent
                               else "telemetry back: the log blocks stream again")
        for packet in self.log.stream(now) if self.firmware.powered else ():
            if not silent:  # the blocks keep their schedule through a gap: they resume on it
                self._send(packet, now)

    def _streams_due(self) -> float:
        return self.log.next_due_s()

    def _note(self, now: float, text: str) -> None:
        self.firmware.note(now, text)

    def _wind_down(self) -> None:
        with self._lock:
            self._advance_plant(self.elapsed_s())

    def _advance_plant(self, now: float) -> None:
        """Run the plant up to ``now`` with the motors' present command, then the watchdogs."""
        dt = now - self._plant_time_s
        if dt > 0.0:
            vz_before = float(self.plant.x[1])
            self.plant.advance(self.firmware.motor_cmd, dt)
            self._plant_time_s = now
            # The accelerometer reads specific force along z, in g: 1 at rest or in a hover, more in a climb's push.
            gravity = self.calibration.gravity_mps2
            self._acc_z_g = 1.0 + (float(self.plant.x[1]) - vz_before) / dt / gravity
        self.firmware.update(now)
        self._write_record(now)

    def _record_values(self) -> tuple[Any, ...]:
        fw, true = self.firmware, self.plant.signals_true()
        return (true["z"], true["vz"], true["thrust_n"], fw.motor_cmd, fw.armed, fw.locked, fw.watchdog)

    def _event_list(self) -> list[DeviceEvent]:
        return self.firmware.events

    # -- the link ----------------------------------------------------------------------------
    def _on_datagram(self, datagram: bytes, addr: tuple[str, int], now: float) -> None:
        power = power_command(datagram)
        if power is not None:
            self._power(*power, addr, now)
            return
        if not self.firmware.powered:
            return  # the STM32 is off: only the radio chip's power switch answers
        if datagram[0] == NULL_HEADER and len(datagram) == 1:
            self._send(Packet(0xF, 3), now, addr)  # the scan probe: any answer will do
            return
        if len(datagram) > 1 + MAX_DATA:  # no radio carries it: dropped, as the firmware never sees it
            self.firmware.note(now, f"dropped a {len(datagram)}-byte datagram (a CRTP packet is at most {1 + MAX_DATA})")
            return
        if not self._take_peer(addr, now):
            return  # a second host while the first is connected: one vehicle, one pilot
        for reply in self._dispatch(Packet.decode(datagram), now):
            self._send(reply, now)

    def _send(self, packet: Packet, now: float, addr: tuple[str, int] | None = None) -> None:
        self._queue_out(packet, addr or self._client, now)

    def _encode(self, packet: Packet) -> bytes:
        return packet.encode()

    def _dispatch(self, pk: Packet, now: float) -> list[Packet]:
        handler = self._handlers.get(pk.port)
        if handler is None:
            return []  # console, high-level commander: nothing to answer
        try:
            return handler(pk, now)
        except (IndexError, struct.error):
            self.firmware.note(now, f"malformed packet on port {pk.port} channel {pk.channel}")
            return []

    def _commander(self, pk: Packet, now: float) -> list[Packet]:
        """The legacy commander's packets (port 3), to its service."""
        return self.commander.handle(pk, now)


def serve_in_foreground(vcf: VirtualCrazyflie) -> str:
    """Serve a started vehicle until its duration ends, it dies, or Ctrl-C; stop it; return a summary line."""
    vcf.serve_until_done()
    state = vcf.state()
    how = "died" if state.dead else "stopped"
    return (
        f"{how} at t = {state.t_s:.1f} s{' (muted before)' if state.muted else ''}: "
        f"z = {state.z_m:.3f} m, motors {'on' if state.motors_on else 'off'}, "
        f"{'locked (' + state.lock_reason + ')' if state.locked else 'not locked'}, "
        f"{state.setpoint_count} setpoints, {state.packets_in} packets in, {state.packets_out} out"
    )
