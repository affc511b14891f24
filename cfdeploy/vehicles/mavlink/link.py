"""The link to one autopilot: the receive thread on its pymavlink connection, and what it keeps.

``Link`` runs the receive thread (on a connection ``connection.py`` opened), which stamps every message on the loop's clock and
keeps, under one condition variable, what the backend asks about: the
vehicle's HEARTBEAT, its altitude (LOCAL_POSITION_NED, a sample only when its
time_boot_ms is newer than the last one's), battery, heading and landed state,
COMMAND_ACKs, PARAM_VALUEs, STATUSTEXTs, AUTOPILOT_VERSION and the TIMESYNC
round trip; it sends our GCS HEARTBEAT at 5 Hz and a TIMESYNC once a second. It also
carries the requests that wait for their answer (a command and its ACK, a
parameter read or set and its PARAM_VALUE), retried, each under its own
timeout. Sends come from the loop's thread and the receive thread under one
lock. What the answers mean for the flight is the backend's.
"""

from __future__ import annotations

import struct
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from cfdeploy.runtime.telemetry import SampledLink, Telemetry
from cfdeploy.vehicles.mavlink.connection import first_line
from cfdeploy.vehicles.mavlink.protocol import UINT16_MAX, VERSION_TYPES, mavlink

# Our GCS HEARTBEAT at 5 Hz, not MAVLink's usual 1 Hz: the autopilot's link-loss failsafe (FS_GCS_TIMEOUT,
# COM_DL_LOSS_T) counts these, and at 1 Hz a 30 % lossy link would miss five in a row about once in 7 minutes.
HEARTBEAT_PERIOD_S = 0.2
TIMESYNC_PERIOD_S = 1.0
RECEIVE_POLL_S = 0.02
STATUSTEXT_WAIT_S = 0.3  # after a refusal, for the autopilot's reason
REPLY_TIMEOUT_S = 0.5  # one request and its answer on the link
RETRIES = 3
LINK_SILENT_S = 2.5  # no HEARTBEAT for this long: no link to send anything over


@dataclass(frozen=True)
class Heartbeat:
    t_s: float
    autopilot: int
    vehicle_type: int
    base_mode: int
    custom_mode: int
    system_status: int

    @property
    def armed(self) -> bool:
        return bool(self.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)


@dataclass
class AltitudeCount:
    """What the loss figure is made of: fresh samples, repeats ignored, and the vehicle time they span."""

    received: int = 0
    repeats: int = 0  # a repeat or out of order: not fresh
    first_vehicle_ms: int | None = None
    span_ms: int = 0


@dataclass
class VehicleReport:
    """The slower streams, newest value of each (None until one arrived)."""

    vbat_cell_v: float | None = None  # per cell: the safety limits are a LiPo cell's
    global_alt: tuple[float, float] | None = None  # (arrival, relative_alt_m) of GLOBAL_POSITION_INT
    global_count: int = 0
    yaw_rad: float | None = None
    landed_state: int | None = None


class Link(SampledLink):
    """One autopilot on one pymavlink connection: the receive thread, what it keeps, and the requests.

    Parameters
    ----------
    clock : the loop's clock (``now()`` in seconds); every message is stamped on it.
    watchdog_s : ``link_alive`` turns False when the newest altitude is older than this.
    battery_cells : SYS_STATUS's voltage is divided by this (the safety limits are per cell).
    on_heartbeat : called by the receive thread, under ``cond``, with (previous, new, now) for
        each HEARTBEAT of the vehicle; it returns why the link now counts as lost, or None.
    on_tick : called by the receive thread after every message or poll, with the clock's time.
    """

    def __init__(self, clock: Any, watchdog_s: float, battery_cells: int, *,
                 on_heartbeat: Callable[[Heartbeat | None, Heartbeat, float], str | None] | None = None,
                 on_tick: Callable[[float], None] | None = None) -> None:
        self.clock = clock
        self.watchdog_s = watchdog_s
        self.battery_cells = battery_cells
        self.on_heartbeat = on_heartbeat
        self.on_tick = on_tick
        self.conn: Any = None
        self._cond = threading.Condition()
        self._send_lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._closed = False
        self.ints_bytewise = False  # PX4 sends an integer parameter's bytes in the float (set once the autopilot is known)
        # what the receive thread keeps (under cond)
        self.target: tuple[int, int] | None = None  # (system, component) of the autopilot
        self.heartbeat: Heartbeat | None = None
        self._sample: Telemetry | None = None  # the newest LOCAL_POSITION_NED, up-positive, stamped when it arrived
        self.altitude = AltitudeCount()
        self.report = VehicleReport()
        self.acks: dict[int, tuple[int, float]] = {}
        self.params: dict[str, tuple[float, int, float]] = {}  # name -> (value, MAV_PARAM_TYPE, arrival)
        self.statustext: deque[tuple[float, int, str]] = deque(maxlen=50)
        self.version: dict[str, Any] = {}
        self._timesync_sent: dict[int, float] = {}
        self.rtt_ms: list[float] = []
        self.bad_data = 0
        self.last_rx_t: float | None = None
        self._final_counts: tuple[int | None, int | None] = (None, None)
        self._lost_reason: str | None = None
        self.socket_error: str | None = None
        self._next_heartbeat = 0.0
        self._next_timesync = 0.0

    @property
    def cond(self) -> threading.Condition:
        """The lock (and condition) that what the receive thread keeps is under; notified on every change."""
        return self._cond

    # -- the connection ----------------------------------------------------------------------------
    def start(self, conn: Any) -> None:
        """Run the receive thread on an opened connection."""
        self.conn = conn
        self._thread = threading.Thread(target=self._receive_loop, name="mavlink-receive", daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stop the receive thread and close the connection. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(0.5)
        conn, self.conn = self.conn, None
        if conn is not None:
            self._final_counts = (getattr(conn, "mav_count", None), getattr(conn, "mav_loss", None))
            try:
                conn.close()
            except Exception:
                pass

    def packet_counts(self) -> tuple[int | None, int | None]:
        """pymavlink's (packets received, sequence numbers lost), kept past ``close``."""
        conn = self.conn
        if conn is None:
            return self._final_counts
        return getattr(conn, "mav_count", None), getattr(conn, "mav_loss", None)

    def lives(self) -> bool:
        """No socket error and something heard from the vehicle lately (a mute link still gets one try)."""
        last = self.last_rx_t
        return self.socket_error is None and last is not None and self.clock.now() - last <= LINK_SILENT_S

    def set_lost(self, reason: str, socket_error: bool = False) -> None:
        with self._cond:
            self._lost_reason = self._lost_reason or reason
            if socket_error:
                self.socket_error = self.socket_error or reason
            self._cond.notify_all()

    # -- sending -------------------------------------------------------------------------------------
    def send(self, method: str, *args: Any) -> bool:
        """One message through pymavlink's ``conn.mav.<method>``; False when it could not go."""
        conn = self.conn
        if conn is None or self._closed:
            return False
        try:
            with self._send_lock:
                getattr(conn.mav, method)(*args)
            return True
        except Exception as exc:  # a serial or TCP link that broke under us
            self.set_lost(f"send failed: {first_line(exc)}", socket_error=True)
            return False

    def send_command(self, command: int, *params: float, confirmation: int = 0) -> bool:
        """One COMMAND_LONG to the autopilot (the params after the given ones 0), its ACK not awaited."""
        target = self.target
        if target is None:
            return False
        padded = [float(p) for p in params] + [0.0] * (7 - len(params))
        return self.send("command_long_send", target[0], target[1], command, confirmation, *padded)

    # -- requests and their answers ----------------------------------------------------------------------
    def wait(self, predicate: Callable[[], bool], until_monotonic: float) -> bool:
        with self._cond:
            while not predicate():
                remaining = until_monotonic - time.monotonic()
                if remaining <= 0 or self.socket_error is not None:
                    return predicate()
                self._cond.wait(min(remaining, 0.05))
            return True

    def command(self, command: int, *params: float, retries: int = RETRIES) -> int | None:
        """COMMAND_LONG to the autopilot; its final COMMAND_ACK result, or None when none came."""
        if self.target is None:
            return None
        for attempt in range(retries):
            with self._cond:
                self.acks.pop(command, None)
            if not self.send_command(command, *params, confirmation=attempt):
                return None

            def answered() -> bool:
                ack = self.acks.get(command)
                return ack is not None and ack[0] != mavlink.MAV_RESULT_IN_PROGRESS

            if self.wait(answered, time.monotonic() + REPLY_TIMEOUT_S):
                return self.acks[command][0]
        return None

    def read_param(self, name: str, fresh: bool = False) -> float | None:
        """The parameter's value (asked again when ``fresh``, else as last heard), or None when it did not answer."""
        target = self.target
        if target is None:
            return None
        for _ in range(RETRIES):
            asked = self.clock.now()
            if not fresh:
                with self._cond:
                    if name in self.params:
                        return self.params[name][0]
            self.send("param_request_read_send", target[0], target[1], name.encode(), -1)
            if self.wait(lambda asked=asked: name in self.params and self.params[name][2] >= asked,
                         time.monotonic() + REPLY_TIMEOUT_S):
                return self.params[name][0]
        return None

    def set_param(self, name: str, value: float, retries: int = RETRIES) -> float | None:
        """PARAM_SET with the type the autopilot gave it; the value its PARAM_VALUE answers with, or None."""
        target = self.target
        param_type = self.params[name][1]
        wire = float(value)
        if self._bytewise(param_type):  # PX4: an integer's bytes in the float, as it sends them
            wire = struct.unpack("<f", struct.pack("<i", int(round(value))))[0]
        for _ in range(retries):
            asked = self.clock.now()
            self.send("param_set_send", target[0], target[1], name.encode(), wire, param_type)
            if self.wait(lambda asked=asked: name in self.params and self.params[name][2] >= asked,
                         time.monotonic() + REPLY_TIMEOUT_S):
                return self.params[name][0]
        return None

    def request_heartbeat(self) -> None:
        """Ask for a HEARTBEAT now (ACK not awaited: the HEARTBEAT itself is the answer)."""
        self.send_command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_HEARTBEAT)

    def wait_armed(self, armed: bool, until_monotonic: float, since_s: float) -> bool:
        """Wait for a HEARTBEAT newer than ``since_s`` that says ``armed``."""
        return self.wait(lambda: self.heartbeat is not None and self.heartbeat.t_s >= since_s and self.heartbeat.armed == armed,
                         until_monotonic)

    def recent_statustext(self, since_s: float) -> str:
        """What the autopilot said since ``since_s``, for a refusal's line. It may follow the ACK (ArduPilot
        queues its STATUSTEXT), so wait a moment for it."""
        self.wait(lambda: any(t >= since_s for t, _, _ in list(self.statustext)), time.monotonic() + STATUSTEXT_WAIT_S)
        texts = [text for t, _, text in list(self.statustext) if t >= since_s]
        return f" (the autopilot says: {'; '.join(texts[-2:])})" if texts else ""

    # -- the receive thread -------------------------------------------------------------------------
    def _receive_loop(self) -> None:
        conn = self.conn
        handlers = {
            "LOCAL_POSITION_NED": self._on_local_position, "GLOBAL_POSITION_INT": self._on_global_position,
            "SYS_STATUS": self._on_sys_status, "ATTITUDE": self._on_attitude, "EXTENDED_SYS_STATE": self._on_extended_state,
            "COMMAND_ACK": self._on_ack, "PARAM_VALUE": self._on_param, "AUTOPILOT_VERSION": self._on_version,
            "TIMESYNC": self._on_timesync,
        }
        while not self._stop.is_set():
            try:
                msg = conn.recv_match(blocking=True, timeout=RECEIVE_POLL_S)
            except Exception as exc:  # the socket or the serial port failed
                if not self._stop.is_set():
                    self.set_lost(f"the link failed: {first_line(exc)}", socket_error=True)
                return
            now = self.clock.now()
            if msg is not None:
                try:
                    self._dispatch(msg, now, handlers)
                except Exception:  # a malformed message must not end the thread
                    self.bad_data += 1
            self._periodic(now)

    def _dispatch(self, msg: Any, now: float, handlers: dict[str, Callable[[Any, float], None]]) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            self.bad_data += 1
            return
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if kind == "HEARTBEAT":
            self._on_heartbeat(msg, src, now)
            return
        target = self.target
        if target is None or src[0] != target[0]:
            return  # another system on the link
        self.last_rx_t = now
        if kind == "STATUSTEXT":
            self.statustext.append((now, int(msg.severity), str(msg.text).rstrip("\x00").strip()))
            return
        if src[1] != target[1]:
            return
        handler = handlers.get(kind)
        if handler is not None:
            handler(msg, now)

    def _on_heartbeat(self, msg: Any, src: tuple[int, int], now: float) -> None:
        if msg.type == mavlink.MAV_TYPE_GCS or msg.autopilot == mavlink.MAV_AUTOPILOT_INVALID:
            return  # ground stations, gimbals, companions
        with self._cond:
            if self.target is None:
                self.target = src
            if src != self.target:
                return
            previous = self.heartbeat
            self.last_rx_t = now
            hb = Heartbeat(now, int(msg.autopilot), int(msg.type), int(msg.base_mode), int(msg.custom_mode), int(msg.system_status))
            self.heartbeat = hb
            lost = self.on_heartbeat(previous, hb, now) if self.on_heartbeat is not None else None
            if lost is not None:
                self._lost_reason = self._lost_reason or lost
            self._cond.notify_all()

    def _on_local_position(self, msg: Any, now: float) -> None:
        vehicle_ms = int(msg.time_boot_ms)
        count = self.altitude
        with self._cond:
            previous = self._sample
            if previous is not None and vehicle_ms <= previous.vehicle_ms:
                count.repeats += 1  # a repeat or out of order: not fresh
                return
            if previous is None:
                count.first_vehicle_ms = vehicle_ms
            else:
                count.span_ms += vehicle_ms - previous.vehicle_ms
            count.received += 1
            # NED: z and vz are down-positive; the loop works up-positive.
            self._sample = Telemetry(now, -float(msg.z), -float(msg.vz), seq=0 if previous is None else previous.seq + 1,
                                     vehicle_ms=vehicle_ms, arrived_s=now)
            self._cond.notify_all()

    def _on_global_position(self, msg: Any, now: float) -> None:
        self.report.global_alt = (now, msg.relative_alt / 1000.0)
        self.report.global_count += 1

    def _on_sys_status(self, msg: Any, now: float) -> None:
        if msg.voltage_battery != UINT16_MAX and msg.voltage_battery > 0:
            with self._cond:
                self.report.vbat_cell_v = msg.voltage_battery / 1000.0 / self.battery_cells
                self._cond.notify_all()

    def _on_attitude(self, msg: Any, now: float) -> None:
        self.report.yaw_rad = float(msg.yaw)

    def _on_extended_state(self, msg: Any, now: float) -> None:
        self.report.landed_state = int(msg.landed_state)

    def _on_ack(self, msg: Any, now: float) -> None:
        with self._cond:
            self.acks[int(msg.command)] = (int(msg.result), now)
            self._cond.notify_all()

    def _on_param(self, msg: Any, now: float) -> None:
        name = str(msg.param_id).rstrip("\x00")
        value, param_type = float(msg.param_value), int(msg.param_type)
        if self._bytewise(param_type):
            value = float(struct.unpack("<i", struct.pack("<f", value))[0])  # PX4 sends the integer's bytes in the float
        with self._cond:
            self.params[name] = (value, param_type, now)
            self._cond.notify_all()

    def _bytewise(self, param_type: int) -> bool:
        """Whether a parameter of this type travels as its bytes in PARAM_VALUE's float (PX4's integers)."""
        capabilities = self.version.get("capabilities", 0)
        return bool(capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE or self.ints_bytewise) \
            and param_type != mavlink.MAV_PARAM_TYPE_REAL32

    def _on_version(self, msg: Any, now: float) -> None:
        v = int(msg.flight_sw_version)
        custom = bytes(msg.flight_custom_version).rstrip(b"\0")
        with self._cond:
            self.version = {
                "flight_sw_version": f"{(v >> 24) & 0xFF}.{(v >> 16) & 0xFF}.{(v >> 8) & 0xFF}"
                                     + ("" if (v & 0xFF) == 255 else f"-{VERSION_TYPES.get(v & 0xFF, v & 0xFF)}"),
                "flight_custom_version": custom.decode("ascii", "replace") if custom.isascii() else custom.hex(),
                "capabilities": int(msg.capabilities),
            }
            self._cond.notify_all()

    def _on_timesync(self, msg: Any, now: float) -> None:
        if msg.tc1 != 0:  # an answer to one of ours (tc1 = 0 is the autopilot asking us)
            sent = self._timesync_sent.pop(int(msg.ts1), None)
            if sent is not None:
                self.rtt_ms.append((now - sent) * 1e3)

    def _periodic(self, now: float) -> None:
        if now >= self._next_heartbeat:
            self._next_heartbeat = now + HEARTBEAT_PERIOD_S
            self.send("heartbeat_send", mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE)
        if self.target is not None and now >= self._next_timesync:
            self._next_timesync = now + TIMESYNC_PERIOD_S
            stamp = time.monotonic_ns()
            self._timesync_sent = {k: v for k, v in self._timesync_sent.items() if now - v < 5.0}
            self._timesync_sent[stamp] = now
            self.send("timesync_send", 0, stamp)
        if self.on_tick is not None:
            self.on_tick(now)
