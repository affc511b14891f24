"""The virtual MAVLink vehicle on the wire: the autopilot and the plant behind MAVLink 2, on a UDP server.

``VirtualMavlinkVehicle`` is a ``VirtualDevice`` (``sim.devices.udp``: the
socket on 127.0.0.1, the serve thread, the link faults) that flies the
realistic altitude plant in real time under the virtual autopilot
(``sim.devices.mavlink.autopilot``), encodes what it sends and parses what it
receives with pymavlink, and answers each message as the autopilot does (the
package's docstring says what it models). This module never imports ``cfdeploy``.
"""

from __future__ import annotations

import math
import struct
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from sim.devices.link_faults import LinkFaults
from sim.devices.mavlink.autopilot import ACCEPTED, COMPONENT_ID, REAL32, SYSTEM_ID, UNSUPPORTED, Autopilot
from sim.devices.udp import HOST, VirtualDevice
from sim.plants.crazyflie_calibration import CALIBRATIONS_DIR, CMD_FULL, CrazyflieCalibration, load_calibration
from sim.plants.crazyflie_realistic import CrazyflieRealistic

DEFAULT_PORT = 14555
DEFAULT_GCS_PORT = 14550
DEFAULT_CALIBRATION = CALIBRATIONS_DIR / "quad250_plant.json"
MIN_INTERVAL_S = 0.0025  # 400 Hz: the fastest ArduPilot's main loop streams
FORCE_DISARM = 21196  # MAV_CMD_COMPONENT_ARM_DISARM's param2 that disarms in the air (MAVLink gives it no name)
ARDUPILOT_VERSION = (4, 5, 7)
PX4_VERSION = (1, 15, 0)
ORIGIN = (47.397742, 8.545594, 488.0)  # lat, lon (deg), alt (m, AMSL) of the EKF origin once set

# The streams that MAV_CMD_SET_MESSAGE_INTERVAL can set, with their default periods (s; None: off).
STREAMS = {
    mavlink2.MAVLINK_MSG_ID_SYS_STATUS: 0.5,
    mavlink2.MAVLINK_MSG_ID_ATTITUDE: 0.25,
    mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 0.25,
    mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 0.25,
    mavlink2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
}


@dataclass(frozen=True)
class MavlinkVehicleState:
    """A snapshot of the virtual vehicle, for tests and the command line."""

    t_s: float
    z_m: float
    vz_mps: float
    z_estimate_m: float
    throttle: float
    mode: str
    armed: bool
    ever_armed: bool
    land_complete: bool
    origin_set: bool
    timed_out: bool
    setpoint_count: int
    last_thrust: float
    params: dict[str, float]
    failsafes: tuple[tuple[float, str], ...]
    packets_in: int
    packets_out: int
    dropped_in: int
    dropped_out: int
    muted: bool
    dead: bool
    running: bool
    events: tuple[tuple[float, str], ...] = field(default=())


class _Outbox:
    """The file pymavlink's encoder writes to: each frame becomes one datagram."""

    def __init__(self) -> None:
        self.frames: list[bytes] = []

    def write(self, data: bytes) -> None:
        self.frames.append(bytes(data))


class VirtualMavlinkVehicle(VirtualDevice):
    """The virtual vehicle: the autopilot and the plant behind MAVLink 2, on a ``VirtualDevice``'s UDP server.

    Parameters
    ----------
    port : UDP port on 127.0.0.1 it binds (0: any free one; read ``port`` or ``uri``).
    gcs : (host, port) it streams to until someone talks to it (SITL's --out), or None.
    autopilot : "ardupilot" (Copter 4.5) or "px4".
    calibration : the plant's calibration (default: ``quad250_plant.json``).
    battery_cells : SYS_STATUS reports cells x the plant's per-cell voltage.
    origin_at_s : when its EKF origin is set (LOCAL_POSITION_NED starts); None: never.
    params : parameter values to start with (e.g. {"GUID_TIMEOUT": 1.0}).
    readonly_params : parameters that refuse PARAM_SET.
    prearm_failure : a reason every arm request fails with ("PreArm: ..."), or None.
    faults : link faults (``LinkFaults``).
    duration_s : it stops by itself this long after ``start``.
    seed : seed of the plant's estimator noise.
    log_path : write the vehicle's own record there (CSV, ``sim.devices.vehicle_record``), or None.
    """

    _noun = "virtual vehicle"
    _thread_prefix = "virtual-mavlink"
    _address_format = "udp {host}:{port}"
    _recv_bytes = 4096
    _record_columns = ("z_m", "vz_mps", "thrust_n", "throttle", "armed", "mode")

    def __init__(
        self,
        port: int = DEFAULT_PORT,
        *,
        gcs: tuple[str, int] | None = None,
        autopilot: str = "ardupilot",
        calibration: CrazyflieCalibration | None = None,
        battery_cells: int = 3,
        origin_at_s: float | None = 0.0,
        params: dict[str, float] | None = None,
        readonly_params: tuple[str, ...] = (),
        prearm_failure: str | None = None,
        faults: LinkFaults | None = None,
        duration_s: float = 60.0,
        seed: int = 0,
        plant_step_s: float = 0.001,
        heading_rad: float = 0.0,
        log_path: str | Path | None = None,
    ) -> None:
        if faults is not None and faults.telemetry_gap_at_s is not None:
            raise ValueError("a telemetry gap (telemetry_gap_at_s) is a fault of the virtual Crazyflie only")
        super().__init__(port, faults=faults, duration_s=duration_s, log_path=log_path)
        if gcs is not None and not 1 <= int(gcs[1]) <= 65535:
            raise ValueError(f"a GCS port is between 1 and 65535, not {gcs[1]}")
        if origin_at_s is not None and not (math.isfinite(origin_at_s) and origin_at_s >= 0):
            raise ValueError(f"the EKF origin time must be a finite time >= 0 s (or never), not {origin_at_s}")
        if int(battery_cells) < 1:
            raise ValueError(f"battery cells must be 1 or more, not {battery_cells}")
        self.calibration = calibration or load_calibration(DEFAULT_CALIBRATION)
        self.plant = CrazyflieRealistic(self.calibration, step_s=plant_step_s, seed=seed)
        hover = self.calibration.weight_n / self.calibration.thrust_full_n
        self.autopilot = Autopilot(autopilot, hover, params=params, readonly=readonly_params, origin_at_s=origin_at_s,
                                   prearm_failure=prearm_failure)
        self.kind = autopilot
        self.battery_cells = int(battery_cells)
        self.heading_rad = float(heading_rad)
        self.gcs = (str(gcs[0]), int(gcs[1])) if gcs is not None else None
        self._outbox = _Outbox()
        self._mav = mavlink2.MAVLink(self._outbox, srcSystem=SYSTEM_ID, srcComponent=COMPONENT_ID)
        self._parser = mavlink2.MAVLink(None, srcSystem=SYSTEM_ID, srcComponent=COMPONENT_ID)
        self._parser.robust_parsing = True
        self._plant_time_s = 0.0
        self._intervals: dict[int, float | None] = dict(STREAMS)
        self._next_due: dict[int, float] = {msg_id: 0.0 for msg_id in STREAMS}
        self._next_heartbeat = 0.0
        self.setpoint_arrivals: list[float] = []  # vehicle time of each SET_ATTITUDE_TARGET handled

    @property
    def uri(self) -> str:
        """What ``cfdeploy fly --uri`` takes to talk to it (we listen; the tool sends first)."""
        return f"mavlink:udpout:{HOST}:{self.port}"

    @property
    def gcs_uri(self) -> str | None:
        """Where it streams on its own, for ``mavlink:udpin`` (None without ``gcs``)."""
        return f"mavlink:udpin:{self.gcs[0]}:{self.gcs[1]}" if self.gcs else None

    # -- what tests and the command line use ---------------------------------------------------------
    def state(self) -> MavlinkVehicleState:
        with self._lock:
            ap, plant = self.autopilot, self.plant
            true, est = plant.signals_true(), plant.signals()
            return MavlinkVehicleState(
                t_s=self._plant_time_s, z_m=true["z"], vz_mps=true["vz"], z_estimate_m=est["z"], throttle=ap.throttle,
                mode=ap.mode, armed=ap.armed, ever_armed=ap.ever_armed, land_complete=ap.land_complete,
                origin_set=ap.origin_set, timed_out=ap.timed_out, setpoint_count=ap.setpoint_count,
                last_thrust=ap.setpoint_thrust, params={k: float(v[0]) for k, v in ap.params.items()},
                failsafes=tuple(ap.failsafes), events=tuple(ap.events), **self._link_state(),
            )

    # -- the loop (VirtualDevice's hooks) ------------------------------------------------------------
    def _serve(self, now: float) -> None:
        self._advance_plant(now)
        self._process_incoming(now)
        self._update_autopilot(now)
        self._stream(now)

    def _note(self, now: float, text: str) -> None:
        self.autopilot.events.append((now, text))

    def _streams_due(self) -> float:
        due = self._next_heartbeat
        for msg_id, interval in self._intervals.items():
            if interval is not None:
                due = min(due, self._next_due[msg_id])
        return due

    def _advance_plant(self, now: float) -> None:
        dt = now - self._plant_time_s
        if dt > 0.0:
            self.plant.advance(self.autopilot.throttle * CMD_FULL, dt)
            self._plant_time_s = now
        self._write_record(now)

    def _record_values(self) -> tuple[Any, ...]:
        ap, true = self.autopilot, self.plant.signals_true()
        return (true["z"], true["vz"], true["thrust_n"], ap.throttle, ap.armed, ap.mode)

    def _event_list(self) -> list[tuple[float, str]]:
        return self.autopilot.events

    def _update_autopilot(self, now: float) -> None:
        est = self.plant.signals()
        in_contact = self.plant.output <= 1e-4 and abs(self.plant.signals_true()["vz"]) < 0.05
        self.autopilot.update(now, est["z"], est["vz"], in_contact)
        while self.autopilot.statustext:
            severity, text = self.autopilot.statustext.popleft()
            self._emit("statustext", severity, text.encode()[:50])

    # -- the link ------------------------------------------------------------------------------------
    def _on_datagram(self, datagram: bytes, addr: tuple[str, int], now: float) -> None:
        self._client = addr
        try:
            messages = self._parser.parse_buffer(datagram) or []
        except mavlink2.MAVError:
            return
        for msg in messages:
            if msg.get_type() != "BAD_DATA":
                self._handle(msg, now)

    def _emit(self, name: str, *args: Any) -> None:
        """Encode one message (pymavlink's encoder) and queue it as one datagram, through the faults."""
        getattr(self._mav, f"{name}_send")(*args)
        frames, self._outbox.frames = self._outbox.frames, []
        addr = self._client or self.gcs
        now = self.elapsed_s()
        for frame in frames:
            self._queue_out(frame, addr, now)

    # -- the messages it sends -----------------------------------------------------------------------
    def _boot_ms(self, now: float) -> int:
        return int(now * 1000.0) & 0xFFFFFFFF

    def _stream(self, now: float) -> None:
        if now >= self._next_heartbeat:
            self._next_heartbeat = now + 1.0
            self._send_heartbeat()
        for msg_id, interval in self._intervals.items():
            if interval is None or self._next_due[msg_id] > now:
                continue
            self._send_message(msg_id, now)
            self._next_due[msg_id] += interval
            if self._next_due[msg_id] <= now:  # fell behind (a stalled thread): skip, do not burst
                self._next_due[msg_id] = now + interval

    def _send_heartbeat(self) -> None:
        ap = self.autopilot
        autopilot = mavlink2.MAV_AUTOPILOT_PX4 if self.kind == "px4" else mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA
        status = mavlink2.MAV_STATE_ACTIVE if ap.armed else mavlink2.MAV_STATE_STANDBY
        self._emit("heartbeat", mavlink2.MAV_TYPE_QUADROTOR, autopilot, ap.base_mode, ap.custom_mode, status, 3)

    def _send_message(self, msg_id: int, now: float) -> bool:
        """One message by id; False if it is not one this vehicle sends (or not now: no LOCAL_POSITION_NED before the origin)."""
        ap, est = self.autopilot, self.plant.signals()
        t_ms = self._boot_ms(now)
        if msg_id == mavlink2.MAVLINK_MSG_ID_HEARTBEAT:
            self._send_heartbeat()
        elif msg_id == mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            if not ap.origin_set:
                return False  # ArduPilot: nothing until the EKF origin is set
            self._emit("local_position_ned", t_ms, 0.0, 0.0, -est["z"], 0.0, 0.0, -est["vz"])
        elif msg_id == mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            if ap.origin_set:
                lat, lon, alt = ORIGIN
                heading_cdeg = int(math.degrees(self.heading_rad) * 100) % 36000
                self._emit("global_position_int", t_ms, int(lat * 1e7), int(lon * 1e7), int((alt + est["z"]) * 1000),
                           int(est["z"] * 1000), 0, 0, int(-est["vz"] * 100), heading_cdeg)
            else:
                self._emit("global_position_int", t_ms, 0, 0, 0, 0, 0, 0, 0, 65535)  # zeros before the origin
        elif msg_id == mavlink2.MAVLINK_MSG_ID_SYS_STATUS:
            voltage_mv = int(round(self.plant.vbat * self.battery_cells * 1000.0))
            self._emit("sys_status", 0, 0, 0, 100, min(voltage_mv, 65534), -1, -1, 0, 0, 0, 0, 0, 0)
        elif msg_id == mavlink2.MAVLINK_MSG_ID_ATTITUDE:
            self._emit("attitude", t_ms, 0.0, 0.0, self.heading_rad, 0.0, 0.0, 0.0)
        elif msg_id == mavlink2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            landed = mavlink2.MAV_LANDED_STATE_ON_GROUND if (ap.land_complete or not ap.armed) else mavlink2.MAV_LANDED_STATE_IN_AIR
            self._emit("extended_sys_state", 0, landed)
        elif msg_id == mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            major, minor, patch = PX4_VERSION if self.kind == "px4" else ARDUPILOT_VERSION
            caps = (mavlink2.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mavlink2.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                    | (mavlink2.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE if self.kind == "px4"
                       else mavlink2.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST))
            self._emit("autopilot_version", caps, (major << 24) | (minor << 16) | (patch << 8) | 255, 0, 0, 0,
                       list(b"virtual\0"), [0] * 8, [0] * 8, 0, 0, 0)
        else:
            return False
        return True

    def _param_value(self, name: str) -> None:
        ap = self.autopilot
        names = list(ap.params)
        value, kind = ap.params[name]
        wire = float(value)
        if self.kind == "px4" and kind != REAL32:  # PX4: the integer's bytes in the float
            wire = struct.unpack("<f", struct.pack("<i", int(value)))[0]
        self._emit("param_value", name.encode(), wire, kind, len(names), names.index(name))

    # -- the messages it handles ---------------------------------------------------------------------
    def _for_us(self, msg: Any) -> bool:
        return getattr(msg, "target_system", 0) in (0, SYSTEM_ID) and getattr(msg, "target_component", 0) in (0, COMPONENT_ID)

    def _handle(self, msg: Any, now: float) -> None:
        kind = msg.get_type()
        ap = self.autopilot
        if kind == "HEARTBEAT":
            if msg.type == mavlink2.MAV_TYPE_GCS:
                ap.gcs_heartbeat(now)
        elif kind == "COMMAND_LONG" and self._for_us(msg):
            self._command(msg, now)
        elif kind == "SET_MODE" and msg.target_system in (0, SYSTEM_ID):
            result = ap.set_mode(now, ap.mode_of(int(msg.custom_mode)))
            self._emit("command_ack", mavlink2.MAVLINK_MSG_ID_SET_MODE, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())
        elif kind == "SET_ATTITUDE_TARGET" and self._for_us(msg):
            self.setpoint_arrivals.append(now)
            if ap.mode in ("GUIDED_NOGPS", "OFFBOARD") or self.kind == "px4":
                ap.attitude_target(now, int(msg.type_mask), float(msg.thrust))
        elif kind == "PARAM_REQUEST_READ" and self._for_us(msg):
            name = str(msg.param_id).rstrip("\x00")
            if msg.param_index >= 0:
                names = list(ap.params)
                name = names[msg.param_index] if msg.param_index < len(names) else ""
            if name in ap.params:
                self._param_value(name)  # an unknown name: no answer, as ArduPilot
        elif kind == "PARAM_REQUEST_LIST" and self._for_us(msg):
            for name in ap.params:
                self._param_value(name)
        elif kind == "PARAM_SET" and self._for_us(msg):
            name = str(msg.param_id).rstrip("\x00")
            if name in ap.params:
                value = float(msg.param_value)
                if self.kind == "px4" and ap.params[name][1] != REAL32:
                    value = float(struct.unpack("<i", struct.pack("<f", value))[0])
                ap.set_param(now, name, value)
                self._param_value(name)
        elif kind == "TIMESYNC" and msg.tc1 == 0:
            self._emit("timesync", time.monotonic_ns(), msg.ts1)

    def _command(self, msg: Any, now: float) -> None:
        ap = self.autopilot
        command = int(msg.command)
        then: int | None = None  # a message to send after the ACK
        if command == mavlink2.MAV_CMD_COMPONENT_ARM_DISARM:
            result = ap.arm(now, msg.param1 >= 0.5, int(round(msg.param2)) == FORCE_DISARM)
        elif command == mavlink2.MAV_CMD_DO_SET_MODE:
            if not int(msg.param1) & mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                result = UNSUPPORTED
            elif self.kind == "ardupilot":
                result = ap.set_mode(now, ap.mode_name(int(msg.param2)))
            else:
                result = ap.set_mode(now, ap.mode_name(int(msg.param2), int(msg.param3)))
        elif command == mavlink2.MAV_CMD_NAV_LAND:
            result = ap.set_mode(now, "LAND" if self.kind == "ardupilot" else "AUTO.LAND")
        elif command == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL:
            msg_id, interval_us = int(msg.param1), float(msg.param2)
            if msg_id not in STREAMS:
                result = UNSUPPORTED
            else:
                result = ACCEPTED
                if interval_us < 0:
                    self._intervals[msg_id] = None
                elif interval_us == 0:
                    self._intervals[msg_id] = STREAMS[msg_id]
                else:
                    self._intervals[msg_id] = max(interval_us / 1e6, MIN_INTERVAL_S)
                self._next_due[msg_id] = now
        elif command == mavlink2.MAV_CMD_REQUEST_MESSAGE:
            msg_id = int(msg.param1)
            known = msg_id in STREAMS or msg_id in (mavlink2.MAVLINK_MSG_ID_HEARTBEAT, mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
            result, then = (ACCEPTED, msg_id) if known else (UNSUPPORTED, None)
        elif command == mavlink2.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            result, then = ACCEPTED, mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION
        else:
            result = UNSUPPORTED
        self._emit("command_ack", command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())
        if then is not None:
            self._send_message(then, now)


def serve_in_foreground(vehicle: VirtualMavlinkVehicle) -> str:
    """Serve a started vehicle until its duration ends, it dies, or Ctrl-C; stop it; return a summary line."""
    vehicle.serve_until_done()
    s = vehicle.state()
    how = "died" if s.dead else "stopped"
    failsafes = ", ".join(kind for _, kind in s.failsafes) or "none"
    return (
        f"{how} at t = {s.t_s:.1f} s{' (muted before)' if s.muted else ''}: z = {s.z_m:.3f} m, {s.mode}, "
        f"{'armed' if s.armed else 'disarmed'}{' (never armed)' if not s.ever_armed else ''}, failsafes: {failsafes}, "
        f"{s.setpoint_count} setpoints, {s.packets_in} packets in, {s.packets_out} out"
    )
