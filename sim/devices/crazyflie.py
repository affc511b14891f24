"""A virtual Crazyflie: a UDP peer that stock cflib connects to with ``udp://``.

It runs the realistic altitude plant (``sim.plants.crazyflie_realistic``) in
real time and answers as the firmware does, so the code that flies a real
Crazyflie through cflib flies this one unchanged::

    with VirtualCrazyflie(port=0, duration_s=30) as vcf:        # port 0: any free port
        with SyncCrazyflie(vcf.uri) as scf: ...

    python -m sim.devices.crazyflie --port 19850 --loss 0.3 --mute-at 3 --duration 60

What it answers (read from cflib 0.1.34's own source; docs/crazyflie.md, "What cflib
needs from a peer"); every request gets its reply, because cflib's UDP driver
never resends:

- link port 15: ch 0 echo (cflib pings every 0.1 s once connected), ch 1 link
  source ("Bitcraze Crazyflie"), ch 2 sink; the null packet 0xFF (cflib's scan
  probe) is answered with a null packet.
- platform port 13 ch 1: protocol version (cmd 0), firmware version (cmd 1),
  device type (cmd 2); ch 0 platform commands (legacy arming, crash recovery).
- log port 5: TOC info and items (v1 and v2) on ch 0; create, append, delete,
  start, stop, reset (v1 and v2) on ch 1, each answered ``[cmd, id, errno]``;
  every started block streams on ch 2 as ``[id, t0, t1, t2, values...]`` with
  a 24-bit millisecond timestamp, at its requested period (10 ms minimum).
- memory port 4: the count is 0; reads and writes answer ENOENT.
- param port 2: TOC info and items (v1 and v2) on ch 0; read on ch 1
  (``[id_lo, id_hi, 0, value]``); write on ch 2, echoed with the stored value;
  ch 3 misc (set by name, extended type, default value, persistence: none).
- commander port 3 ch 0: the legacy setpoint ``<fffH`` (roll, -pitch, yaw rate,
  thrust) with the firmware's thrust lock, low-thrust cut and clip.
- generic commander port 7: ch 0 setpoints (type 0 stop; other types are not
  modelled by an altitude plant and act as stop), ch 1 meta (notify setpoint stop).
- emergency stop and its keepalive watchdog: supervisor port 9 ch 1 (cmd 3, 4;
  cflib's route for protocol version >= 12) and localization port 6 ch 1
  (bytes 3, 4; cflib's route below 12). Supervisor port 9 ch 0 cmd 0x0C answers
  the state bit field; ch 1 cmd 1 arms/disarms, cmd 2 recovers.

The firmware's safety behaviour (``Firmware``): the legacy thrust is locked after
boot, and again after a notify-stop or a watchdog shutdown, until a setpoint with
thrust 0 arrives; thrust below 1000 is 0, above 60000 is 60000. More than 0.5 s
without a setpoint levels out and keeps the last thrust; more than 2 s stops the
motors, and if they were running the vehicle is locked until ``reboot()``
(further setpoints are ignored). Emergency stop cuts the motors and locks;
once the emergency-stop watchdog has been fed, it must be fed at least every
1 s or it stops the motors and locks.

Link faults (``LinkFaults``; they and the UDP server are ``sim.devices.udp``'s):
packet loss (seeded, each datagram in each direction, from ``loss_from_s`` on),
added one-way latency and jitter (each direction; order kept), going mute at a
time (socket open, nothing received or sent), dying at a time (socket closed:
cflib sees the link fail). Battery sag through ``set_battery_sag`` or the param
``sim.vbatSag``.

The log variable ``supervisor.info`` (uint16) carries the bits cflib's
``Supervisor`` decodes: 0 can be armed (not locked), 1 is armed, 2 is auto-armed
(always: a Crazyflie 2.1+ arms itself), 3 can fly (armed and not locked),
4 is flying (motors running), 6 is locked; tumbled (5) and crashed (7) are
never set. The same field answers the supervisor port's state request.

Packet loss and cflib: cflib's UDP driver never resends, and connecting is a
chain of some 60 request/reply pairs, so with loss from the start the chain
breaks at the first lost packet and cflib waits forever (``open_link`` of
``SyncCrazyflie`` never returns); a tool must connect under its own timeout.
Loss that starts after connecting (``loss_from_s``, or ``set_faults``) thins
the log stream and the setpoints instead.

It binds 127.0.0.1 only and stops by itself after ``duration_s``. This module
never imports ``cfdeploy``.
"""

from __future__ import annotations

import argparse
import math
import random
import struct
import sys
from dataclasses import dataclass, field, replace
from pathlib import Path

from sim.devices.crtp import (
    LOG_TYPE_BY_ID,
    LOG_TYPES,
    MAX_DATA,
    NULL_HEADER,
    PARAM_TYPES,
    Packet,
    Port,
    TocEntry,
    log_toc_item,
    pack_value,
    param_toc_item,
    toc_crc,
)
from sim.plants.crazyflie_realistic import CrazyflieCalibration, CrazyflieRealistic, default_calibration, load_calibration
from sim.devices.udp import HOST, TICK_S, LinkFaults, VirtualDevice, link_faults_from_args  # noqa: F401 - TICK_S stays importable from here

DEFAULT_PORT = 19850
PROTOCOL_VERSION = 12  # what cflib 0.1.34 knows as current (supervisor port)
FIRMWARE_VERSION = "2025.12 (virtual)"
DEVICE_TYPE = "Crazyflie 2.1+ (virtual)"

# Firmware constants (crtp_commander_rpyt.c, commander.h, supervisor).
MIN_THRUST = 1000
MAX_THRUST = 60000
LEVEL_OUT_S = 0.5  # COMMANDER_WDT_TIMEOUT_STABILIZE
SHUTDOWN_S = 2.0  # COMMANDER_WDT_TIMEOUT_SHUTDOWN
ESTOP_WATCHDOG_S = 1.0  # DEFAULT_EMERGENCY_STOP_TIMEOUT
MIN_LOG_PERIOD_S = 0.01
LOG_MAX_BLOCKS = 16
LOG_MAX_OPS = 128
LOG_BLOCK_BYTES = MAX_DATA - 4  # 26: id and the 3-byte timestamp come first

# errno values the firmware answers with (cflib maps them to messages).
ENOENT, E2BIG, ENOMEM, EEXIST, ENOEXEC = 2, 7, 12, 17, 8

# supervisor.info bits, as cflib's Supervisor decodes them.
BIT_CAN_BE_ARMED, BIT_IS_ARMED, BIT_AUTO_ARMED, BIT_CAN_FLY, BIT_IS_FLYING = 0, 1, 2, 3, 4
BIT_IS_TUMBLED, BIT_IS_LOCKED, BIT_IS_CRASHED = 5, 6, 7


# -- the firmware's commander and supervisor ------------------------------------------
class Firmware:
    """The commander and supervisor logic of the firmware, without I/O.

    Every method takes the time ``now_s`` on the vehicle's clock; ``update``
    runs the watchdogs. ``motor_cmd`` is what the motors get.
    """

    def __init__(self) -> None:
        self.reboot(0.0)

    def reboot(self, now_s: float) -> None:
        self.thrust_locked = True  # the legacy commander's lock, until a zero-thrust setpoint
        self.priority_disabled = True  # no active setpoint source (boot, notify-stop, timeout)
        self.armed = True  # a Crazyflie 2.1+ arms itself
        self.locked = False  # the supervisor's lock: only a reboot clears it
        self.lock_reason = ""
        self.emergency_stopped = False
        self.setpoint_thrust = 0  # after the lock, the cut and the clip
        self.attitude = (0.0, 0.0, 0.0)  # roll, pitch, yaw rate of the last setpoint
        self.setpoint_time_s: float | None = None
        self.watchdog = "none"  # none | ok | level_out | shutdown
        self.estop_deadline_s: float | None = None
        self.setpoint_count = 0
        self.unsupported_setpoint_count = 0
        self.last_thrust: int | None = None  # the raw thrust of the last legacy setpoint
        self.events: list[tuple[float, str]] = [(now_s, "boot")]

    # -- what the motors get --------------------------------------------------------
    @property
    def motor_cmd(self) -> int:
        if self.locked or not self.armed or self.watchdog in ("none", "shutdown"):
            return 0
        return self.setpoint_thrust

    @property
    def flying(self) -> bool:
        return self.motor_cmd > 0

    def info_bits(self) -> int:
        """The supervisor.info bit field (the bits cflib's Supervisor decodes)."""
        bits = 1 << BIT_AUTO_ARMED
        if not self.locked:
            bits |= 1 << BIT_CAN_BE_ARMED
            if self.armed:
                bits |= 1 << BIT_IS_ARMED | 1 << BIT_CAN_FLY
        if self.flying:
            bits |= 1 << BIT_IS_FLYING
        if self.locked:
            bits |= 1 << BIT_IS_LOCKED
        return bits

    # -- commands ---------------------------------------------------------------------
    def legacy_setpoint(self, now_s: float, roll: float, pitch: float, yawrate: float, thrust: int) -> None:
        self.setpoint_count += 1
        self.last_thrust = int(thrust)
        if self.locked:
            return
        if self.priority_disabled:
            self.thrust_locked = True
        if thrust == 0:
            self.thrust_locked = False
        if self.thrust_locked or thrust < MIN_THRUST:
            applied = 0
        else:
            applied = min(int(thrust), MAX_THRUST)
        self._accept(now_s, applied, (roll, pitch, yawrate))

    def stop_setpoint(self, now_s: float) -> None:
        """The generic commander's stop: a fresh setpoint with the motors off."""
        self.setpoint_count += 1
        if not self.locked:
            self._accept(now_s, 0, (0.0, 0.0, 0.0))

    def unsupported_setpoint(self, now_s: float, kind: int) -> None:
        """A generic setpoint type an altitude plant cannot follow: counted, acts as stop."""
        self.unsupported_setpoint_count += 1
        self.events.append((now_s, f"generic setpoint type {kind} is not modelled: motors off"))
        self.stop_setpoint(now_s)

    def _accept(self, now_s: float, thrust: int, attitude: tuple[float, float, float]) -> None:
        self.setpoint_thrust = thrust
        self.attitude = attitude
        self.setpoint_time_s = now_s
        self.priority_disabled = False
        self.watchdog = "ok"

    def notify_setpoint_stop(self, now_s: float, remain_valid_ms: int) -> None:
        """The setpoint stays valid ``remain_valid_ms`` more, and the thrust locks again."""
        if self.setpoint_time_s is not None:
            # The firmware ages the setpoint so that the shutdown timeout falls due in
            # remain_valid_ms. (It also caps the setback at its tick count, to spare an
            # unsigned counter; a float clock needs no cap, and with it a vehicle booted
            # under 2 s ago would ignore the stop.)
            self.setpoint_time_s = now_s - (SHUTDOWN_S - remain_valid_ms / 1000.0)
        self.priority_disabled = True
        self.events.append((now_s, f"notify setpoint stop (valid {remain_valid_ms} ms more)"))

    def emergency_stop(self, now_s: float, reason: str = "emergency stop") -> None:
        self.emergency_stopped = True
        self._lock(now_s, reason)

    def feed_emergency_stop_watchdog(self, now_s: float) -> None:
        self.estop_deadline_s = now_s + ESTOP_WATCHDOG_S

    def arm(self, now_s: float, do_arm: bool) -> bool:
        if self.locked:
            return False
        self.armed = bool(do_arm)
        self.events.append((now_s, "armed" if do_arm else "disarmed"))
        return True

    def _lock(self, now_s: float, reason: str) -> None:
        if not self.locked:
            self.locked = True
            self.lock_reason = reason
            self.events.append((now_s, f"locked: {reason}"))
        self.setpoint_thrust = 0

    # -- the watchdogs ------------------------------------------------------------------
    def update(self, now_s: float) -> None:
        if self.estop_deadline_s is not None and now_s > self.estop_deadline_s:
            self.estop_deadline_s = None
            self.emergency_stop(now_s, "emergency-stop watchdog: no keepalive for 1 s")
        if self.setpoint_time_s is None:
            self.watchdog = "none"
            return
        age = now_s - self.setpoint_time_s
        if age > SHUTDOWN_S:
            if self.watchdog != "shutdown":
                if self.flying:
                    self._lock(now_s, "commander watchdog: no setpoint for 2 s while flying")
                self.events.append((now_s, "commander watchdog: motors off"))
                self.watchdog = "shutdown"
                self.setpoint_thrust = 0
                self.priority_disabled = True
        elif age > LEVEL_OUT_S:
            if self.watchdog != "level_out":
                self.events.append((now_s, "commander watchdog: level out, thrust kept"))
            self.watchdog = "level_out"
            self.attitude = (0.0, 0.0, 0.0)
        else:
            self.watchdog = "ok"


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
    setpoint_count: int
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
    events: tuple[tuple[float, str], ...] = field(default=())


@dataclass
class _LogBlock:
    ops: list[tuple[int, str]]  # (TOC index, fetch-as type)
    period_s: float = 0.1
    started: bool = False
    next_due_s: float = 0.0

    def size(self) -> int:
        return sum(_size(fetch) for _, fetch in self.ops)


def _size(ctype: str) -> int:
    return struct.calcsize(LOG_TYPES[ctype][1])


# The log TOC: what a flight reads. Values come from ``VirtualCrazyflie._log_sample``.
LOG_TOC: tuple[TocEntry, ...] = (
    TocEntry("stateEstimate", "x", "float"),
    TocEntry("stateEstimate", "y", "float"),
    TocEntry("stateEstimate", "z", "float"),
    TocEntry("stateEstimate", "vz", "float"),
    TocEntry("kalman", "varZ", "float"),
    TocEntry("range", "zrange", "uint16_t"),
    TocEntry("pm", "vbat", "float"),
    TocEntry("pm", "state", "int8_t"),
    TocEntry("supervisor", "info", "uint16_t"),
    TocEntry("stabilizer", "roll", "float"),
    TocEntry("stabilizer", "pitch", "float"),
    TocEntry("stabilizer", "yaw", "float"),
    TocEntry("stabilizer", "thrust", "float"),
    TocEntry("motor", "m1", "uint32_t"),
    TocEntry("motor", "m2", "uint32_t"),
    TocEntry("motor", "m3", "uint32_t"),
    TocEntry("motor", "m4", "uint32_t"),
)

# The param TOC, with default values. sim.vbatSag exists only on the virtual vehicle.
PARAM_TOC: tuple[tuple[TocEntry, float], ...] = (
    (TocEntry("stabilizer", "estimator", "uint8_t"), 2),  # 2: Kalman
    (TocEntry("stabilizer", "controller", "uint8_t"), 1),  # 1: PID
    (TocEntry("stabilizer", "stop", "uint8_t"), 0),  # non-zero: emergency stop
    (TocEntry("commander", "enHighLevel", "uint8_t"), 0),
    (TocEntry("supervisor", "tmblChckEn", "uint8_t"), 1),
    (TocEntry("deck", "bcFlow2", "uint8_t", read_only=True), 1),  # a flow deck: range.zrange
    (TocEntry("sim", "vbatSag", "float"), 0.0),  # battery sag (V at full thrust), fault injection
)

PM_LOW_POWER_V = 3.2  # pm.state turns 3 (low power) below this loaded voltage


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
    """

    _noun = "virtual Crazyflie"
    _thread_prefix = "virtual-crazyflie"
    _address_format = "udp://{host}:{port}"
    _recv_bytes = 64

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
    ) -> None:
        super().__init__(port, faults=faults, duration_s=duration_s)
        self.calibration = calibration or default_calibration()
        self.protocol_version = int(protocol_version)
        self.plant = CrazyflieRealistic(self.calibration, step_s=plant_step_s, seed=seed)
        self.firmware = Firmware()
        self._seed = int(seed)
        self._plant_time_s = 0.0
        self._log_blocks: dict[int, _LogBlock] = {}
        self._params = [value for _, value in PARAM_TOC]
        self._log_items = [log_toc_item(entry) for entry in LOG_TOC]
        self._param_items = [param_toc_item(entry) for entry, _ in PARAM_TOC]
        self._log_crc = toc_crc(self._log_items)
        self._param_crc = toc_crc(self._param_items)
        self._range_rng = random.Random(self._seed + 1)
        self._set_sag(self.calibration.vbat_sag_v)
        self._handlers = {
            Port.LINK: self._link,
            Port.PLATFORM: self._platform,
            Port.LOG: self._log,
            Port.MEM: self._mem,
            Port.PARAM: self._param,
            Port.COMMANDER: self._commander,
            Port.COMMANDER_GENERIC: self._commander_generic,
            Port.LOCALIZATION: self._localization,
            Port.SUPERVISOR: self._supervisor,
        }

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
                setpoint_count=fw.setpoint_count,
                unsupported_setpoint_count=fw.unsupported_setpoint_count,
                log_blocks_started=sum(1 for b in self._log_blocks.values() if b.started),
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
            now = self.elapsed_s()
            self._advance_plant(now)
            self.firmware.reboot(now)
            self._log_blocks.clear()
            self._params = [value for _, value in PARAM_TOC]
            self._set_sag(self.calibration.vbat_sag_v)

    def _set_sag(self, sag_v: float) -> None:
        self.plant.set_battery_sag(sag_v)
        index = next(i for i, (entry, _) in enumerate(PARAM_TOC) if entry.complete_name == "sim.vbatSag")
        self._params[index] = float(sag_v)

    # -- the loop (VirtualDevice's hooks) -------------------------------------------------------
    def _serve(self, now: float) -> None:
        self._advance_plant(now)
        self._process_incoming(now)
        self._stream_logs(now)

    def _streams_due(self) -> float:
        return min((block.next_due_s for block in self._log_blocks.values() if block.started), default=math.inf)

    def _note(self, now: float, text: str) -> None:
        self.firmware.events.append((now, text))

    def _wind_down(self) -> None:
        with self._lock:
            self._advance_plant(self.elapsed_s())

    def _advance_plant(self, now: float) -> None:
        """Run the plant up to ``now`` with the motors' present command, then the watchdogs."""
        dt = now - self._plant_time_s
        if dt > 0.0:
            self.plant.advance(self.firmware.motor_cmd, dt)
            self._plant_time_s = now
        self.firmware.update(now)

    # -- the link ----------------------------------------------------------------------------
    def _on_datagram(self, datagram: bytes, addr: tuple[str, int], now: float) -> None:
        if datagram[0] == NULL_HEADER and len(datagram) == 1:
            self._send(Packet(0xF, 3), now, addr)  # the scan probe: any answer will do
            return
        if len(datagram) > 1 + MAX_DATA:  # no radio carries it: dropped, as the firmware never sees it
            self.firmware.events.append((now, f"dropped a {len(datagram)}-byte datagram (a CRTP packet is at most {1 + MAX_DATA})"))
            return
        self._client = addr
        for reply in self._dispatch(Packet.decode(datagram), now):
            self._send(reply, now)

    def _send(self, packet: Packet, now: float, addr: tuple[str, int] | None = None) -> None:
        self._queue_out(packet, addr or self._client, now)

    def _encode(self, packet: Packet) -> bytes:
        return packet.encode()

    # -- the services -------------------------------------------------------------------------
    def _dispatch(self, pk: Packet, now: float) -> list[Packet]:
        handler = self._handlers.get(pk.port)
        if handler is None:
            return []  # console, high-level commander: nothing to answer
        try:
            return handler(pk, now)
        except (IndexError, struct.error):
            self.firmware.events.append((now, f"malformed packet on port {pk.port} channel {pk.channel}"))
            return []

    def _link(self, pk: Packet, now: float) -> list[Packet]:
        if pk.channel == 0:  # echo
            return [Packet(Port.LINK, 0, pk.data)]
        if pk.channel == 1:  # link source: who is there
            return [Packet(Port.LINK, 1, b"Bitcraze Crazyflie".ljust(MAX_DATA, b"\0"))]
        return []  # ch 2: sink

    def _platform(self, pk: Packet, now: float) -> list[Packet]:
        data = pk.data
        if pk.channel == 1 and data:
            if data[0] == 0:
                return [Packet(Port.PLATFORM, 1, bytes((0, self.protocol_version)))]
            if data[0] == 1:
                return [Packet(Port.PLATFORM, 1, b"\x01" + FIRMWARE_VERSION.encode()[: MAX_DATA - 1])]
            if data[0] == 2:
                return [Packet(Port.PLATFORM, 1, b"\x02" + DEVICE_TYPE.encode()[: MAX_DATA - 1])]
        if pk.channel == 0 and data:
            if data[0] == 1 and len(data) > 1:  # legacy arming request
                self.firmware.arm(now, bool(data[1]))
            elif data[0] == 2:  # legacy crash recovery: nothing crashed that a reboot would not fix
                pass
        return []

    # log port 5 ------------------------------------------------------------------------------
    def _log(self, pk: Packet, now: float) -> list[Packet]:
        data = pk.data
        if pk.channel == 0:
            return self._toc(Port.LOG, data, self._log_items, self._log_crc, extra=bytes((LOG_MAX_BLOCKS, LOG_MAX_OPS)))
        if pk.channel != 1 or not data:
            return []
        cmd = data[0]
        if cmd == 5:  # reset: every block goes
            self._log_blocks.clear()
            return [Packet(Port.LOG, 1, bytes((5, 0, 0)))]
        block_id = data[1]
        if cmd in (0, 6, 1, 7):
            err = self._log_add(cmd, block_id, data[2:])
        elif cmd == 2:  # delete
            err = 0 if self._log_blocks.pop(block_id, None) is not None else ENOENT
        elif cmd == 3:  # start, period in 10 ms units
            block = self._log_blocks.get(block_id)
            if block is None:
                err = ENOENT
            else:
                block.period_s = max(MIN_LOG_PERIOD_S, data[2] * 0.01 if len(data) > 2 else 0.0)
                block.started = True
                block.next_due_s = now + block.period_s
                err = 0
        elif cmd == 4:  # stop
            block = self._log_blocks.get(block_id)
            err = ENOENT if block is None else 0
            if block is not None:
                block.started = False
        else:
            err = ENOEXEC
        return [Packet(Port.LOG, 1, bytes((cmd, block_id, err)))]

    def _log_add(self, cmd: int, block_id: int, items: bytes) -> int:
        v2 = cmd in (6, 7)
        width = 3 if v2 else 2
        ops: list[tuple[int, str]] = []
        for i in range(0, len(items) - width + 1, width):
            type_byte = items[i]
            index = items[i + 1] | (items[i + 2] << 8) if v2 else items[i + 1]
            fetch = LOG_TYPE_BY_ID.get(type_byte & 0x0F)
            if index >= len(LOG_TOC) or fetch is None:
                return ENOENT  # raw memory addresses are not modelled either
            ops.append((index, fetch))
        if cmd in (0, 6):  # create
            if block_id in self._log_blocks:
                return EEXIST
            if len(self._log_blocks) >= LOG_MAX_BLOCKS:
                return ENOMEM
            block = _LogBlock(ops=ops)
        else:  # append
            block = self._log_blocks.get(block_id)
            if block is None:
                return ENOENT
            block = _LogBlock(ops=block.ops + ops, period_s=block.period_s, started=block.started, next_due_s=block.next_due_s)
        if block.size() > LOG_BLOCK_BYTES:
            return E2BIG
        if sum(len(b.ops) for i, b in self._log_blocks.items() if i != block_id) + len(block.ops) > LOG_MAX_OPS:
            return ENOMEM
        self._log_blocks[block_id] = block
        return 0

    def _log_sample(self, now: float) -> dict[int, float]:
        plant, fw = self.plant, self.firmware
        est = plant.signals()
        z_true = plant.output
        zrange_mm = 1000.0 * z_true + self._range_rng.gauss(0.0, 1.0)
        vbat = plant.vbat
        cmd = float(fw.motor_cmd)
        roll, pitch, _ = fw.attitude
        values = {
            "stateEstimate.x": 0.0,
            "stateEstimate.y": 0.0,
            "stateEstimate.z": est["z"],
            "stateEstimate.vz": est["vz"],
            "kalman.varZ": self.calibration.estimate_noise_z_m**2,
            "range.zrange": max(0.0, zrange_mm),
            "pm.vbat": vbat,
            "pm.state": 3.0 if vbat < PM_LOW_POWER_V else 0.0,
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
        return {i: values[entry.complete_name] for i, entry in enumerate(LOG_TOC)}

    def _stream_logs(self, now: float) -> None:
        due = [(block_id, b) for block_id, b in self._log_blocks.items() if b.started and b.next_due_s <= now]
        if not due:
            return
        sample = self._log_sample(now)
        stamp = int(now * 1000.0) & 0xFFFFFF
        header = struct.pack("<I", stamp)[:3]
        for block_id, block in due:
            payload = b"".join(pack_value(LOG_TYPES[fetch][1], sample[index]) for index, fetch in block.ops)
            self._send(Packet(Port.LOG, 2, bytes((block_id,)) + header + payload), now)
            block.next_due_s += block.period_s
            if block.next_due_s <= now:  # fell behind (a stalled thread): skip, do not burst
                block.next_due_s = now + block.period_s

    # memory port 4 -----------------------------------------------------------------------------
    def _mem(self, pk: Packet, now: float) -> list[Packet]:
        data = pk.data
        if not data:
            return []
        if pk.channel == 0:
            if data[0] == 0:  # version of the memory protocol
                return [Packet(Port.MEM, 0, bytes((0, 1)))]
            if data[0] == 1:  # how many memories: none
                return [Packet(Port.MEM, 0, bytes((1, 0)))]
            if data[0] == 2:  # details of a memory that does not exist
                return [Packet(Port.MEM, 0, bytes((2, data[1] if len(data) > 1 else 0)))]
            return []
        if pk.channel in (1, 2):  # read / write: [id, addr (4)...] -> [id, addr, ENOENT]
            return [Packet(Port.MEM, pk.channel, bytes(data[:5]) + bytes((ENOENT,)))]
        return []

    # param port 2 -------------------------------------------------------------------------------
    def _param(self, pk: Packet, now: float) -> list[Packet]:
        data = pk.data
        v2 = self.protocol_version >= 4
        if pk.channel == 0:
            return self._toc(Port.PARAM, data, self._param_items, self._param_crc)
        if pk.channel == 1:  # read
            index, key = self._param_index(data, v2)
            if index is None:
                return [Packet(Port.PARAM, 1, key + bytes((ENOENT,)))]
            value = self._param_bytes(index)
            return [Packet(Port.PARAM, 1, key + (b"\0" if v2 else b"") + value)]
        if pk.channel == 2:  # write, answered with the value now stored
            index, key = self._param_index(data, v2)
            if index is None:
                return [Packet(Port.PARAM, 2, key)]
            entry, _ = PARAM_TOC[index]
            if not entry.read_only:
                fmt = PARAM_TYPES[entry.ctype][1]
                raw = data[len(key):len(key) + struct.calcsize(fmt)]
                self._param_set(index, struct.unpack(fmt, raw)[0], now)
            return [Packet(Port.PARAM, 2, key + self._param_bytes(index))]
        if pk.channel == 3 and data:
            return self._param_misc(data, now)
        return []

    def _param_index(self, data: bytes, v2: bool) -> tuple[int | None, bytes]:
        key = bytes(data[:2] if v2 else data[:1])
        index = struct.unpack("<H", key)[0] if v2 else key[0]
        return (index if index < len(PARAM_TOC) else None), key

    def _param_bytes(self, index: int) -> bytes:
        entry, _ = PARAM_TOC[index]
        return pack_value(PARAM_TYPES[entry.ctype][1], self._params[index])

    def _param_set(self, index: int, value: float, now: float) -> None:
        entry, _ = PARAM_TOC[index]
        self._params[index] = value
        name = entry.complete_name
        if name == "sim.vbatSag":
            self.plant.set_battery_sag(max(0.0, float(value)) if math.isfinite(value) else 0.0)
            self._params[index] = self.plant.sag_v
        elif name == "stabilizer.stop" and value:
            self.firmware.emergency_stop(now, "param stabilizer.stop")

    def _param_misc(self, data: bytes, now: float) -> list[Packet]:
        cmd = data[0]
        if cmd == 0:  # set by name: [0, group NUL name NUL, type, value] -> [0, group NUL name NUL, errno]
            parts = data[1:].split(b"\0", 2)
            if len(parts) < 3 or not parts[2]:
                return []
            names = parts[0] + b"\0" + parts[1] + b"\0"
            complete = f"{parts[0].decode(errors='replace')}.{parts[1].decode(errors='replace')}"
            index = next((i for i, (e, _) in enumerate(PARAM_TOC) if e.complete_name == complete), None)
            if index is None:
                return [Packet(Port.PARAM, 3, b"\0" + names + bytes((ENOENT,)))]
            entry, _ = PARAM_TOC[index]
            if entry.read_only:
                return [Packet(Port.PARAM, 3, b"\0" + names + bytes((1,)))]  # EPERM
            fmt = PARAM_TYPES[entry.ctype][1]
            raw = parts[2][1:1 + struct.calcsize(fmt)]
            self._param_set(index, struct.unpack(fmt, raw)[0], now)
            return [Packet(Port.PARAM, 3, b"\0" + names + b"\0")]
        key = bytes(data[1:3])
        index = struct.unpack("<H", key)[0] if len(key) == 2 else len(PARAM_TOC)
        known = index < len(PARAM_TOC)
        if cmd == 7:  # extended type v2: none of ours is persistent
            return [Packet(Port.PARAM, 3, bytes((7,)) + key + (b"\0\0" if known else bytes((ENOENT,))))]
        if cmd == 2:  # extended type v1
            return [Packet(Port.PARAM, 3, bytes((2,)) + key + b"\0")]
        if cmd in (6, 8):  # default value
            if not known:
                return [Packet(Port.PARAM, 3, bytes((cmd,)) + key + bytes((ENOENT,)))]
            entry, default = PARAM_TOC[index]
            value = pack_value(PARAM_TYPES[entry.ctype][1], default)
            return [Packet(Port.PARAM, 3, bytes((cmd,)) + key + (b"\0" if cmd == 8 else b"") + value)]
        if cmd in (3, 4, 5):  # persistent store / state / clear: nothing is persistent
            return [Packet(Port.PARAM, 3, bytes((cmd,)) + key + bytes((ENOENT,)))]
        return []

    def _toc(self, port: Port, data: bytes, items: list[bytes], crc: int, extra: bytes = b"") -> list[Packet]:
        """TOC info and items, v1 (1-byte ids) and v2 (2-byte ids), for log and param alike."""
        if not data:
            return []
        cmd = data[0]
        if cmd == 3:  # info v2: count (2), crc (4), then the log's limits
            return [Packet(port, 0, struct.pack("<BHI", 3, len(items), crc) + extra)]
        if cmd == 1:  # info v1
            return [Packet(port, 0, struct.pack("<BBI", 1, min(len(items), 255), crc) + extra)]
        if cmd == 2:  # item v2
            index = data[1] | (data[2] << 8)
            body = items[index] if index < len(items) else b""
            return [Packet(port, 0, struct.pack("<BH", 2, index) + body)]
        if cmd == 0:  # item v1
            index = data[1]
            body = items[index] if index < len(items) else b""
            return [Packet(port, 0, bytes((0, index)) + body)]
        return []

    # commanders and the supervisor ------------------------------------------------------------------
    def _commander(self, pk: Packet, now: float) -> list[Packet]:
        if pk.channel == 0 and len(pk.data) >= 14:
            roll, minus_pitch, yawrate, thrust = struct.unpack("<fffH", pk.data[:14])
            self.firmware.legacy_setpoint(now, roll, -minus_pitch, yawrate, thrust)
        return []

    def _commander_generic(self, pk: Packet, now: float) -> list[Packet]:
        data = pk.data
        if not data:
            return []
        if pk.channel == 0:
            if data[0] == 0:
                self.firmware.stop_setpoint(now)
            else:
                self.firmware.unsupported_setpoint(now, data[0])
        elif pk.channel == 1 and data[0] == 0:  # meta: notify setpoint stop
            remain_ms = struct.unpack("<I", data[1:5])[0] if len(data) >= 5 else 0
            self.firmware.notify_setpoint_stop(now, remain_ms)
        return []

    def _localization(self, pk: Packet, now: float) -> list[Packet]:
        if pk.channel == 1 and pk.data:
            if pk.data[0] == 3:
                self.firmware.emergency_stop(now, "emergency stop (localization port)")
            elif pk.data[0] == 4:
                self.firmware.feed_emergency_stop_watchdog(now)
        return []

    def _supervisor(self, pk: Packet, now: float) -> list[Packet]:
        data = pk.data
        if not data:
            return []
        fw = self.firmware
        if pk.channel == 0 and data[0] == 0x0C:
            return [Packet(Port.SUPERVISOR, 0, bytes((0x8C,)) + struct.pack("<H", fw.info_bits()))]
        if pk.channel == 1:
            if data[0] == 0x01:
                success = fw.arm(now, bool(data[1]) if len(data) > 1 else True)
                return [Packet(Port.SUPERVISOR, 1, bytes((0x81, int(success), int(fw.armed))))]
            if data[0] == 0x02:  # crash recovery: a locked vehicle needs a reboot
                recovered = not fw.locked
                return [Packet(Port.SUPERVISOR, 1, bytes((0x82, int(recovered), int(recovered))))]
            if data[0] == 0x03:
                fw.emergency_stop(now, "emergency stop (supervisor port)")
            elif data[0] == 0x04:
                fw.feed_emergency_stop_watchdog(now)
        return []


# -- the command line ---------------------------------------------------------------------------------
def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m sim.devices.crazyflie",
        description="A virtual Crazyflie on udp://127.0.0.1:PORT that stock cflib connects to.",
    )
    parser.add_argument("--port", type=int, default=DEFAULT_PORT, help="UDP port on 127.0.0.1 (0: any free one)")
    parser.add_argument("--duration", type=float, default=60.0, help="stop by itself after this many seconds")
    parser.add_argument("--loss", type=float, default=0.0, help="packet loss rate, each direction (0..1)")
    parser.add_argument("--loss-from", type=float, default=0.0, help="loss starts at this time (s)")
    parser.add_argument("--latency-ms", type=float, default=0.0, help="added one-way latency, each direction")
    parser.add_argument("--jitter-ms", type=float, default=0.0, help="latency jitter, +/- this many ms")
    parser.add_argument("--mute-at", type=float, default=None, help="go mute at this time (s): socket open, no traffic")
    parser.add_argument("--die-at", type=float, default=None, help="die at this time (s): socket closed")
    parser.add_argument("--sag", type=float, default=None, help="battery sag, extra volts dropped at full thrust")
    parser.add_argument("--calibration", type=Path, default=None, help="vehicle calibration JSON")
    parser.add_argument("--seed", type=int, default=0, help="seed of the noise, loss and jitter")
    parser.add_argument("--protocol-version", type=int, default=PROTOCOL_VERSION, help="CRTP protocol version to report")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        calibration = load_calibration(args.calibration) if args.calibration else default_calibration()
        if args.sag is not None:
            if not (math.isfinite(args.sag) and args.sag >= 0):
                raise ValueError(f"battery sag must be a number >= 0 V, not {args.sag}")
            calibration = replace(calibration, vbat_sag_v=args.sag)
        faults = link_faults_from_args(args)
        vcf = VirtualCrazyflie(
            args.port,
            calibration=calibration,
            faults=faults,
            duration_s=args.duration,
            seed=args.seed,
            protocol_version=args.protocol_version,
        )
        vcf.start()
    except (ValueError, OSError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(f"virtual Crazyflie on {vcf.uri} for {args.duration:g} s (Ctrl-C stops it)", flush=True)
    print(serve_in_foreground(vcf), flush=True)
    return 0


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


if __name__ == "__main__":
    sys.exit(main())
