"""The MAVLink backend: a PX4 or ArduPilot multirotor, through pymavlink, as a flight backend.

It owns the link and nothing else, like the cflib backend: the flight loop
(``cfdeploy.session.flight``) owns time and the safety machine owns every decision.
``--uri mavlink:<pymavlink connection string>`` selects it (``udpin:HOST:PORT``,
``udpout:HOST:PORT``, ``tcp:HOST:PORT``, ``tcpin:HOST:PORT``, or a serial device
``/dev/ttyACM0[,BAUD]``); the string is checked before anything is opened.

What it does, in order (docs/mavlink.md has the why of each step):

- ``open``: the connection under its own deadline (``connect_timeout_s``); a
  receive thread that stamps every message on the loop's clock; our own GCS
  HEARTBEAT at 1 Hz; the vehicle's HEARTBEAT, which says the autopilot (PX4 or
  ArduPilot; anything else is refused) and the frame (a multirotor, or refused);
  AUTOPILOT_VERSION; the parameters it needs (ArduPilot: GUID_OPTIONS,
  MOT_THST_HOVER, GUID_TIMEOUT...; PX4: MPC_THR_HOVER, COM_OF_LOSS_T...), the
  autopilot's hover throttle checked against the calibration's;
  LOCAL_POSITION_NED and GLOBAL_POSITION_INT at the loop rate, SYS_STATUS,
  ATTITUDE and EXTENDED_SYS_STATE slower, with MAV_CMD_SET_MESSAGE_INTERVAL.
  Then it waits for a fresh altitude: the loop never closes on one that has not
  arrived, and a vehicle that sends none within the connect timeout (ArduPilot
  sends no LOCAL_POSITION_NED before its EKF origin is set, and zeros in
  GLOBAL_POSITION_INT) is refused with one line, before anything is changed on
  it. Only then is it set up for thrust control, each parameter verified by
  reading it back: its setpoint timeout (GUID_TIMEOUT, PX4's COM_OF_LOSS_T)
  down to 0.5 s for the flight, since until it runs out the autopilot keeps the
  last throttle of a host that died; ArduPilot gets GUID_OPTIONS bit 3 (raw
  throttle; without it the thrust field means a climb rate) and mode
  GUIDED_NOGPS. Then zero-thrust setpoints stream at 20 Hz until the loop takes
  over (PX4 needs them for a second before OFFBOARD).
- ``arm`` (before the first tick): PX4 switches to OFFBOARD; both arm with
  MAV_CMD_COMPONENT_ARM_DISARM, confirmed by the autopilot's own HEARTBEAT.
- ``apply(thrust_n)``: one SET_ATTITUDE_TARGET per tick (type_mask 7: body
  rates ignored; a level quaternion at the heading the vehicle had when armed;
  the thrust as normalised throttle through the vehicle calibration). The
  pre-stream stops at the first one, so a host that stops deciding leaves the
  autopilot's own setpoint timeout to act (GUID_TIMEOUT: altitude hold;
  COM_OF_LOSS_T: PX4's offboard-loss action).
- ``link_alive``: no socket error, the autopilot still in our mode (a mode the
  pilot or a failsafe picked ends our control), and the newest altitude at most
  ``watchdog_s`` old. Each LOCAL_POSITION_NED is a sample only if its
  time_boot_ms is newer than the last one's (a repeat is not fresh).
- ``emergency_stop`` (the machine's motors-off failsafe) never cuts the motors
  of a MAVLink vehicle in the air: on the ground it disarms; in the air it hands
  the vehicle to the autopilot (mode LAND, its own landing on its own
  estimate); with no link nothing arrives, and the autopilot's setpoint timeout
  acts. After the pilot or a failsafe took the vehicle, it sends nothing.
- ``disarm`` (the machine's DISARMED, on the floor) and ``safe_stop`` (every
  exit): disarm only on the ground, retrying while the autopilot's land detector
  settles; possibly airborne (an exception in the loop), LAND; no link, leave
  it to the autopilot's failsafe. On the ground and disarmed, the parameters it
  changed and the mode are put back as they were.

Sends come from the loop's thread (setpoints) and the receive thread
(heartbeat, time sync, pre-stream) under one lock; nothing the loop calls
waits on the link, except ``arm`` and ``safe_stop``, outside the ticks.
"""

from __future__ import annotations

import dataclasses
import ipaddress
import json
import math
import os
import re
import struct
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from cfdeploy.runtime.backend import Measurement, SampledLink
from cfdeploy.runtime.errors import BadInput
from cfdeploy.safety import G0_M_S2, ThrustCalibration
from sim.plants.calibration import checked_fields
from sim.plants.crazyflie_realistic import CALIBRATIONS_DIR

SCHEME = "mavlink:"
DEFAULT_CALIBRATION = CALIBRATIONS_DIR / "quad250_mavlink.json"
EXPECTED = (
    "mavlink:udpin:HOST:PORT (e.g. mavlink:udpin:127.0.0.1:14550, where SITL and telemetry bridges send), "
    "mavlink:udpout:HOST:PORT, mavlink:tcp:HOST:PORT, mavlink:tcpin:HOST:PORT, "
    "or mavlink:SERIAL_DEVICE[,BAUD] (e.g. mavlink:/dev/ttyACM0,115200)"
)

GCS_SYSTEM_ID = 255  # what ground stations use; ArduPilot's SYSID_MYGCS default
GCS_COMPONENT_ID = 190  # MAV_COMP_ID_MISSIONPLANNER
HEARTBEAT_PERIOD_S = 1.0
TIMESYNC_PERIOD_S = 1.0
PRESTREAM_PERIOD_S = 0.05  # 20 Hz: PX4 wants more than 2 Hz
PX4_PRESTREAM_S = 1.1  # PX4 switches to OFFBOARD only after a second of setpoints
RECEIVE_POLL_S = 0.02
STATUSTEXT_WAIT_S = 0.3  # after a refusal, for the autopilot's reason
REPLY_TIMEOUT_S = 0.5  # one request and its answer on the link
RETRIES = 3
CONFIRM_TIMEOUT_S = 2.0  # for a HEARTBEAT to confirm armed / disarmed
DISARM_TIMEOUT_S = 3.0  # the autopilot's land detector takes about 1 s to agree it is down
DISARM_RETRY_S = 0.25
LINK_SILENT_S = 2.5  # no HEARTBEAT for this long: no link to send anything over
HOVER_TOLERANCE = 0.1  # |calibration's hover throttle - the autopilot's| allowed
TYPE_MASK_ATTITUDE_THRUST = 7  # ignore the body rates: fly the quaternion and the thrust
GUID_OPTIONS_RAW_THRUST = 8  # ArduPilot's GUID_OPTIONS bit 3: SET_ATTITUDE_TARGET thrust is raw throttle
# The autopilot's setpoint timeout for the flight (GUID_TIMEOUT, COM_OF_LOSS_T; put back after): until it runs out the
# autopilot keeps the last throttle, so a host that dies mid-climb climbs on for that long (3 s by ArduPilot's default).
# 0.5 s is 50 missed setpoints at 100 Hz, never jitter; the keepalive's role on a Crazyflie.
SETPOINT_TIMEOUT_S = 0.5
UINT16_MAX = 65535

# MAVLink numbers (common.xml), spelled out so checking a URI never imports pymavlink.
MAV_AUTOPILOT_ARDUPILOTMEGA, MAV_AUTOPILOT_PX4, MAV_AUTOPILOT_INVALID = 3, 12, 8
MAV_TYPE_GCS = 6
MULTIROTOR_TYPES = {2: "quadrotor", 3: "coaxial", 13: "hexarotor", 14: "octorotor", 15: "tricopter", 29: "dodecarotor", 35: "decarotor"}
MAV_MODE_FLAG_SAFETY_ARMED, MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 128, 1
MAV_CMD_DO_SET_MODE, MAV_CMD_COMPONENT_ARM_DISARM = 176, 400  # a disarm is never forced (21196): that cuts in the air
MAV_CMD_SET_MESSAGE_INTERVAL, MAV_CMD_REQUEST_MESSAGE = 511, 512
MAV_RESULT = {0: "ACCEPTED", 1: "TEMPORARILY_REJECTED", 2: "DENIED", 3: "UNSUPPORTED", 4: "FAILED", 5: "IN_PROGRESS", 6: "CANCELLED"}
MAV_RESULT_ACCEPTED, MAV_RESULT_IN_PROGRESS = 0, 5
MAV_PARAM_TYPE_REAL32 = 9
MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE = 16
MSG_ID = {"HEARTBEAT": 0, "SYS_STATUS": 1, "ATTITUDE": 30, "LOCAL_POSITION_NED": 32, "GLOBAL_POSITION_INT": 33,
          "AUTOPILOT_VERSION": 148, "EXTENDED_SYS_STATE": 245}
LANDED_STATE = {0: "undefined", 1: "on_ground", 2: "in_air", 3: "takeoff", 4: "landing"}
VERSION_TYPE = {0: "dev", 64: "alpha", 128: "beta", 192: "rc", 255: "official"}

ARDUPILOT = "ArduPilot"
PX4 = "PX4"
AUTOPILOTS = {MAV_AUTOPILOT_ARDUPILOTMEGA: ARDUPILOT, MAV_AUTOPILOT_PX4: PX4}
ARDUCOPTER_MODES = {0: "STABILIZE", 1: "ACRO", 2: "ALT_HOLD", 3: "AUTO", 4: "GUIDED", 5: "LOITER", 6: "RTL", 9: "LAND",
                    16: "POSHOLD", 17: "BRAKE", 20: "GUIDED_NOGPS", 21: "SMART_RTL"}
PX4_MAIN_MODES = {1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 4: "AUTO", 5: "ACRO", 6: "OFFBOARD", 7: "STABILIZED", 8: "RATTITUDE"}
PX4_AUTO_SUB_MODES = {1: "READY", 2: "TAKEOFF", 3: "LOITER", 4: "MISSION", 5: "RTL", 6: "LAND", 8: "FOLLOW_TARGET", 9: "PRECLAND"}


@dataclass(frozen=True)
class AutopilotProfile:
    """What differs between the two autopilots, in one place (docs/mavlink.md, "PX4 and ArduPilot")."""

    name: str
    control_mode: str  # the mode thrust control runs in
    land_mode: str
    hover_param: str  # the autopilot's own hover throttle
    timeout_param: str  # how long without a setpoint before its own failsafe
    required_params: tuple[str, ...]
    optional_params: tuple[str, ...]
    setpoint_loss: str  # what the autopilot does when the setpoints stop, in words

    def mode_args(self, mode: str) -> tuple[float, float]:
        """(param2, param3) of MAV_CMD_DO_SET_MODE for ``mode``."""
        if self.name == ARDUPILOT:
            return float(_ARDUPILOT_MODE_NUMBERS[mode]), 0.0
        main, sub = _PX4_MODE_NUMBERS[mode]
        return float(main), float(sub)

    def custom_mode(self, mode: str) -> int:
        """The HEARTBEAT's custom_mode while in ``mode``."""
        if self.name == ARDUPILOT:
            return _ARDUPILOT_MODE_NUMBERS[mode]
        main, sub = _PX4_MODE_NUMBERS[mode]
        return (main << 16) | (sub << 24)


_ARDUPILOT_MODE_NUMBERS = {name: number for number, name in ARDUCOPTER_MODES.items()}
_PX4_MODE_NUMBERS = {"OFFBOARD": (6, 0), "AUTO.LAND": (4, 6), "ALTCTL": (2, 0), "POSCTL": (3, 0)}

PROFILES = {
    ARDUPILOT: AutopilotProfile(
        ARDUPILOT, "GUIDED_NOGPS", "LAND", "MOT_THST_HOVER", "GUID_TIMEOUT", ("GUID_OPTIONS", "MOT_THST_HOVER", "GUID_TIMEOUT"),
        ("FS_GCS_ENABLE", "DISARM_DELAY"),
        "after GUID_TIMEOUT without a setpoint it levels and holds altitude (climb rate 0)",
    ),
    PX4: AutopilotProfile(
        PX4, "OFFBOARD", "AUTO.LAND", "MPC_THR_HOVER", "COM_OF_LOSS_T", ("MPC_THR_HOVER", "COM_OF_LOSS_T"),
        ("COM_OBL_RC_ACT", "COM_DISARM_LAND"),
        "after COM_OF_LOSS_T without a setpoint it leaves OFFBOARD for its offboard-loss action (COM_OBL_RC_ACT)",
    ),
}


def mode_name(autopilot: str | None, custom_mode: int) -> str:
    """A HEARTBEAT's custom_mode in words."""
    if autopilot == ARDUPILOT:
        return ARDUCOPTER_MODES.get(custom_mode, f"mode {custom_mode}")
    if autopilot == PX4:
        main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
        name = PX4_MAIN_MODES.get(main, f"main mode {main}")
        return f"AUTO.{PX4_AUTO_SUB_MODES.get(sub, sub)}" if main == 4 else name
    return f"mode {custom_mode}"


# -- the vehicle calibration ------------------------------------------------------------------


@dataclass(frozen=True)
class MavlinkCalibration:
    """A MAVLink vehicle's thrust calibration (SI units; throttle normalised 0..1).

    The policy's total thrust (N) becomes throttle through three measured
    points: (0 N, 0), (the weight, ``hover_throttle``) and (``max_thrust_n``, 1),
    linear between them. With hover_throttle = weight / max_thrust_n it is the
    straight line thrust / max_thrust_n; otherwise the hover point, where the
    policy flies, is exact.
    """

    name: str
    mass_kg: float  # take-off mass
    hover_throttle: float  # the normalised throttle that hovers it out of ground effect
    max_thrust_n: float  # total thrust at throttle 1
    battery_cells: int  # series cells: the battery is checked per cell (the safety limits are a LiPo cell's)
    notes: str = ""

    @property
    def weight_n(self) -> float:
        return self.mass_kg * G0_M_S2

    def throttle(self, thrust_n: float) -> float:
        """Total thrust ``thrust_n`` (N) as normalised throttle, within [0, 1]."""
        if not math.isfinite(thrust_n) or thrust_n <= 0.0:
            return 0.0
        weight, hover = self.weight_n, self.hover_throttle
        if thrust_n <= weight:
            return hover * thrust_n / weight
        return min(hover + (1.0 - hover) * (thrust_n - weight) / (self.max_thrust_n - weight), 1.0)

    def thrust_calibration(self) -> ThrustCalibration:
        """What the safety machine needs: hover is the weight; ``newtons_per_unit`` is N per throttle 1.0 at hover."""
        return ThrustCalibration(
            hover_thrust_n=self.weight_n, max_thrust_n=self.max_thrust_n, newtons_per_unit=self.weight_n / self.hover_throttle,
            name=self.name,
        )

    def numbers(self) -> dict[str, float]:
        return {"mass_kg": self.mass_kg, "hover_throttle": self.hover_throttle, "max_thrust_n": self.max_thrust_n,
                "battery_cells": self.battery_cells, "weight_n": self.weight_n}


_CALIBRATION_TEXT = ("name", "notes")


def mavlink_calibration_from_dict(values: Any, source: str = "calibration") -> MavlinkCalibration:
    """A checked calibration from the JSON file's content; ValueError in one line naming the bad field."""
    numbers = [f.name for f in dataclasses.fields(MavlinkCalibration) if f.name not in _CALIBRATION_TEXT]
    checked = checked_fields(values, MavlinkCalibration, source, text=_CALIBRATION_TEXT, positive=numbers,
                             whole=("battery_cells",), kind=" for a MAVLink vehicle")
    if not checked["hover_throttle"] < 1.0:
        raise ValueError(f"{source}: field 'hover_throttle' is normalised throttle, between 0 and 1, not {checked['hover_throttle']!r}")
    calibration = MavlinkCalibration(**checked)
    if not calibration.max_thrust_n > calibration.weight_n:
        raise ValueError(
            f"{source}: max_thrust_n {calibration.max_thrust_n:g} N does not lift the vehicle's weight "
            f"{calibration.weight_n:.3g} N ({calibration.mass_kg:g} kg)"
        )
    return calibration


def load_mavlink_calibration(path: str | Path = DEFAULT_CALIBRATION) -> MavlinkCalibration:
    path = Path(path)
    try:
        values = json.loads(path.read_text())
    except FileNotFoundError:
        raise ValueError(f"no calibration file at {path}") from None
    except json.JSONDecodeError as error:
        raise ValueError(f"{path}: not valid JSON ({error.msg}, line {error.lineno})") from None
    return mavlink_calibration_from_dict(values, source=str(path))


# -- the connection string ------------------------------------------------------------------


_NETWORK_KINDS = {"udpin": "udpin", "udp": "udpin", "udpout": "udpout", "udpbcast": "udpbcast", "tcp": "tcp", "tcpin": "tcpin"}
_SERIAL = re.compile(r"^(?:serial:)?(?P<device>/dev/[^,:]+|COM\d+)(?:[,:](?P<baud>\d+))?$", re.IGNORECASE)
_HOSTNAME = re.compile(r"^(?=.{1,253}$)[A-Za-z0-9](?:[A-Za-z0-9-]{0,61}[A-Za-z0-9])?(?:\.[A-Za-z0-9](?:[A-Za-z0-9-]{0,61}[A-Za-z0-9])?)*$")


@dataclass(frozen=True)
class Connection:
    """A checked ``mavlink:`` URI."""

    uri: str  # as given, "mavlink:..."
    kind: str  # udpin, udpout, udpbcast, tcp, tcpin, serial
    device: str  # what pymavlink's mavlink_connection takes
    host: str | None = None
    port: int | None = None
    baud: int | None = None

    def describe(self) -> dict[str, Any]:
        return {"kind": self.kind, "device": self.device, "host": self.host, "port": self.port, "baud": self.baud}


def is_mavlink_uri(uri: str) -> bool:
    return str(uri).strip().startswith(SCHEME)


def parse_connection(uri: str) -> Connection:
    """``uri`` (mavlink:<pymavlink connection string>) checked, or BadInput naming the problem. Opens nothing."""
    text = str(uri).strip()
    if not text.startswith(SCHEME):
        raise BadInput(f"--uri {text!r} is not a MAVLink URI; expected {EXPECTED}")
    rest = text[len(SCHEME):]
    if not rest:
        raise BadInput(f"--uri {text!r} names no connection after 'mavlink:'; expected {EXPECTED}")
    serial = _SERIAL.match(rest)
    if serial:
        device = serial["device"]
        baud = int(serial["baud"]) if serial["baud"] else 115200
        if not 50 <= baud <= 20_000_000:
            raise BadInput(f"--uri {text}: a serial baud rate is between 50 and 20000000, not {baud}")
        if device.startswith("/dev/") and not os.path.exists(device):
            raise BadInput(f"--uri {text}: there is no serial device {device} (is the autopilot plugged in?)")
        return Connection(text, "serial", device, baud=baud)
    kind, sep, address = rest.partition(":")
    if not sep or kind not in _NETWORK_KINDS:
        raise BadInput(f"--uri {text!r}: {kind!r} is not a pymavlink connection; expected {EXPECTED}")
    host, sep, port_text = address.rpartition(":")
    if not sep or not host or not port_text:
        raise BadInput(f"--uri {text}: {kind} needs HOST:PORT (e.g. mavlink:{kind}:127.0.0.1:14550)")
    if not port_text.isdigit():
        raise BadInput(f"--uri {text}: the port must be a number between 1 and 65535, not {port_text!r}")
    port = int(port_text)
    if not 1 <= port <= 65535:
        raise BadInput(f"--uri {text}: a port is between 1 and 65535, not {port}")
    if "[" in host or ":" in host:
        raise BadInput(f"--uri {text}: pymavlink connects over IPv4 only, not to {host}")
    if re.fullmatch(r"[0-9.]+", host):
        try:
            ipaddress.IPv4Address(host)
        except ValueError:
            raise BadInput(f"--uri {text}: {host} is not an IPv4 address (four numbers 0 to 255)") from None
    elif not _HOSTNAME.match(host):
        raise BadInput(f"--uri {text}: {host!r} is not a host name or an IPv4 address")
    return Connection(text, _NETWORK_KINDS[kind], f"{kind}:{host}:{port}", host=host, port=port)


def check_connection_string(uri: str) -> str:
    """``uri`` if it is a well-formed mavlink: URI, else BadInput."""
    return parse_connection(uri).uri


# -- the backend -----------------------------------------------------------------------------


@dataclass(frozen=True)
class AltitudeSample:
    """One LOCAL_POSITION_NED, up-positive, stamped on the loop's clock when it arrived."""

    seq: int
    t_s: float  # arrival, on the loop's clock
    vehicle_ms: int  # its time_boot_ms
    z_m: float
    vz_m_s: float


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
        return bool(self.base_mode & MAV_MODE_FLAG_SAFETY_ARMED)


def _first_line(text: Any) -> str:
    return next((line.strip() for line in str(text).splitlines() if line.strip()), str(type(text).__name__))


class MavlinkBackend(SampledLink):
    """A MAVLink multirotor through pymavlink. ``apply(thrust_n, now)`` takes TOTAL thrust in newtons.

    Parameters
    ----------
    uri : mavlink:<pymavlink connection string> (checked before anything is opened).
    calibration : the vehicle's thrust calibration (``MavlinkCalibration``).
    clock : the loop's clock (``now()`` in seconds); every message is stamped on it.
    connect_timeout_s : the HEARTBEAT and the first fresh altitude must come within this.
    rate_hz : the loop's rate: LOCAL_POSITION_NED and GLOBAL_POSITION_INT are asked for at it.
    watchdog_s : ``link_alive`` turns False when the newest altitude is older than this.
    hover_tolerance : refuse when the autopilot's hover throttle and the calibration's differ by more.
    """

    name = "mavlink"
    paced_by_telemetry = True

    def __init__(
        self,
        uri: str,
        calibration: MavlinkCalibration,
        clock: Any,
        *,
        connect_timeout_s: float = 5.0,
        rate_hz: float = 100.0,
        watchdog_s: float = 0.1,
        hover_tolerance: float = HOVER_TOLERANCE,
    ) -> None:
        self.connection = parse_connection(uri)
        self.uri = self.connection.uri
        if not (connect_timeout_s > 0 and math.isfinite(connect_timeout_s)):
            raise BadInput(f"--connect-timeout must be a number of seconds > 0, not {connect_timeout_s!r}")
        if not (rate_hz > 0 and math.isfinite(rate_hz)):
            raise BadInput(f"the loop rate must be a positive number of Hz, not {rate_hz!r}")
        self.calibration = calibration
        self.clock = clock
        self.connect_timeout_s = float(connect_timeout_s)
        self.rate_hz = float(rate_hz)
        self.watchdog_s = float(watchdog_s)
        self.hover_tolerance = float(hover_tolerance)
        self.conn: Any = None
        self.profile: AutopilotProfile | None = None
        self._send_lock = threading.Lock()
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        # what the receive thread keeps (under _cond)
        self._target: tuple[int, int] | None = None
        self._hb: Heartbeat | None = None
        self._first_hb: Heartbeat | None = None
        self._sample: AltitudeSample | None = None
        self._first_vehicle_ms: int | None = None
        self._vehicle_span_ms = 0
        self._received = 0
        self._repeats = 0
        self._vbat_cell_v: float | None = None
        self._global: tuple[float, float] | None = None  # (arrival, relative_alt_m)
        self._global_count = 0
        self._yaw_rad: float | None = None
        self._landed_state: int | None = None
        self._acks: dict[int, tuple[int, float]] = {}
        self._params: dict[str, tuple[float, int, float]] = {}
        self._statustext: deque[tuple[float, int, str]] = deque(maxlen=50)
        self._version: dict[str, Any] = {}
        self._timesync_sent: dict[int, float] = {}
        self._rtt_ms: list[float] = []
        self._bad_data = 0
        self._last_rx_t: float | None = None
        self._final_counts: tuple[int | None, int | None] = (None, None)
        self._lost_reason: str | None = None
        self._socket_error: str | None = None
        # setup and control state
        self.events: list[dict[str, Any]] = []
        self.parameters: dict[str, float] = {}
        self.parameter_changes: dict[str, dict[str, Any]] = {}
        self.message_intervals: dict[str, dict[str, Any]] = {}
        self._control_mode: int | None = None  # custom_mode we fly in, once the autopilot accepted it
        self._mode_confirmed = False
        self._left_mode: str | None = None
        self._mode_changed_by_us = False
        self._prestream = False
        self._prestream_t0: float | None = None
        self._next_prestream = 0.0
        self._next_heartbeat = 0.0
        self._next_timesync = 0.0
        self._q = (1.0, 0.0, 0.0, 0.0)
        self._opened = False
        self._armed_by_us = False
        self._thrust_sent = False  # a positive throttle since arming: the vehicle may be in the air
        self._disarm_requested = False  # the machine said: on the floor, disarm
        self._handed_over = False  # emergency stop: no more setpoints, the autopilot decides
        self._stopped = False
        self._closed = False
        self.last_cmd = 0.0
        self.setpoints_sent = 0

    # -- small helpers -------------------------------------------------------------------------
    @property
    def autopilot(self) -> str | None:
        return self.profile.name if self.profile is not None else None

    def _label(self) -> str:
        version = self._version.get("flight_sw_version")
        return f"{self.autopilot or 'the vehicle'}{' ' + version if version else ''} at {self.uri}"

    def _event(self, text: str) -> None:
        self.events.append({"t_s": self.clock.now(), "text": text})

    def _send(self, method: str, *args: Any) -> bool:
        conn = self.conn
        if conn is None or self._closed:
            return False
        try:
            with self._send_lock:
                getattr(conn.mav, method)(*args)
            return True
        except Exception as exc:  # a serial or TCP link that broke under us
            self._set_lost(f"send failed: {_first_line(exc)}", socket_error=True)
            return False

    def _set_lost(self, reason: str, socket_error: bool = False) -> None:
        with self._cond:
            self._lost_reason = self._lost_reason or reason
            if socket_error:
                self._socket_error = self._socket_error or reason
            self._cond.notify_all()

    def _wait(self, predicate: Callable[[], bool], until_monotonic: float) -> bool:
        with self._cond:
            while not predicate():
                remaining = until_monotonic - time.monotonic()
                if remaining <= 0 or self._socket_error is not None:
                    return predicate()
                self._cond.wait(min(remaining, 0.05))
            return True

    def _recent_statustext(self, since_s: float) -> str:
        """What the autopilot said since ``since_s``, for a refusal's line. It may follow the ACK (ArduPilot
        queues its STATUSTEXT), so wait a moment for it."""
        self._wait(lambda: any(t >= since_s for t, _, _ in list(self._statustext)), time.monotonic() + STATUSTEXT_WAIT_S)
        texts = [text for t, _, text in list(self._statustext) if t >= since_s]
        return f" (the autopilot says: {'; '.join(texts[-2:])})" if texts else ""

    # -- connecting ------------------------------------------------------------------------------
    def open(self) -> None:
        deadline = time.monotonic() + self.connect_timeout_s
        try:
            self.conn = self._open_connection(deadline)
            self._thread = threading.Thread(target=self._receive_loop, name="mavlink-receive", daemon=True)
            self._thread.start()
            if not self._wait(lambda: self._hb is not None, deadline):
                why = f": {self._socket_error}" if self._socket_error else f" within {self.connect_timeout_s:g} s (no HEARTBEAT from an autopilot)"
                raise BadInput(f"no vehicle answered at {self.uri}{why}")
            self._identify()
            self._request_version()
            self._read_parameters()
            self._check_hover()
            self._request_streams()
            self._wait_for_altitude(deadline)
            self._set_up_thrust_control()
            self._prestream_t0 = self.clock.now()
            self._prestream = True
            self._opened = True
        except BaseException:
            self._undo_setup()
            self.close()
            raise

    def _open_connection(self, deadline: float) -> Any:
        os.environ.setdefault("MAVLINK20", "1")  # pymavlink picks its wire protocol from this when imported
        from pymavlink import mavutil

        if getattr(mavutil.mavlink, "WIRE_PROTOCOL_VERSION", "2.0") != "2.0":
            os.environ["MAVLINK20"] = "1"
            mavutil.set_dialect(mavutil.current_dialect)
        c = self.connection
        result: dict[str, Any] = {}

        def connect() -> None:
            try:
                kwargs: dict[str, Any] = {"source_system": GCS_SYSTEM_ID, "source_component": GCS_COMPONENT_ID,
                                          "autoreconnect": False, "dialect": "ardupilotmega"}
                if c.kind == "serial":
                    kwargs["baud"] = c.baud
                if c.kind == "tcp":
                    kwargs["retries"] = 0  # one try; pymavlink otherwise prints and sleeps between them
                result["conn"] = mavutil.mavlink_connection(c.device, **kwargs)
            except BaseException as exc:  # noqa: BLE001 - every failure is the user's link, said in one line
                result["error"] = exc

        if c.kind in ("udpin", "udpout", "udpbcast"):
            connect()  # binding or making a socket never blocks
        else:  # a TCP connect or a serial open can block: under the deadline, on a thread
            opener = threading.Thread(target=connect, name="mavlink-connect", daemon=True)
            opener.start()
            opener.join(max(deadline - time.monotonic(), 0.1))
            if opener.is_alive():
                raise BadInput(f"no vehicle answered at {self.uri} within {self.connect_timeout_s:g} s (the connection did not open)")
        if "error" not in result and hasattr(result["conn"], "handle_eof"):
            # pymavlink's TCP link prints "EOF on TCP socket" and reads empty forever when the peer closes:
            # make it an error the receive thread reports, once.
            def peer_closed() -> None:
                raise ConnectionError("the peer closed the connection")

            result["conn"].handle_eof = peer_closed
            result["conn"].handle_disconnect = peer_closed
        if "error" in result:
            exc = result["error"]
            what = {"udpin": "cannot listen on", "tcpin": "cannot listen on", "serial": "cannot open"}.get(c.kind, "cannot reach")
            target = c.device if c.kind == "serial" else f"{c.host}:{c.port}"
            reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else _first_line(exc)
            raise BadInput(f"{self.uri}: {what} {target}: {reason}")
        return result["conn"]

    def _identify(self) -> None:
        hb = self._hb
        assert hb is not None
        name = AUTOPILOTS.get(hb.autopilot)
        if name is None:
            raise BadInput(f"the vehicle at {self.uri} runs autopilot {hb.autopilot} (MAV_AUTOPILOT); cfdeploy flies PX4 and ArduPilot")
        if hb.vehicle_type not in MULTIROTOR_TYPES:
            raise BadInput(
                f"the {name} vehicle at {self.uri} is MAV_TYPE {hb.vehicle_type}, not a multirotor: an altitude thrust policy needs one"
            )
        self.profile = PROFILES[name]
        self._first_hb = hb

    def _request_version(self) -> None:
        self._command(MAV_CMD_REQUEST_MESSAGE, MSG_ID["AUTOPILOT_VERSION"], retries=1)
        self._wait(lambda: bool(self._version), time.monotonic() + REPLY_TIMEOUT_S)  # older firmware may not answer

    def _read_parameters(self) -> None:
        profile = self.profile
        for name in (*profile.required_params, *profile.optional_params):
            value = self._read_param(name)
            if value is not None:
                self.parameters[name] = value
            elif name in profile.required_params:
                raise BadInput(
                    f"{self._label()} did not answer for parameter {name} within {RETRIES * REPLY_TIMEOUT_S:g} s: "
                    f"is it {'ArduPilot Copter 4.0 or later' if profile.name == ARDUPILOT else 'PX4 1.13 or later'}?"
                )

    def _check_hover(self) -> None:
        name = self.profile.hover_param
        hover = self.parameters[name]
        if not (math.isfinite(hover) and abs(hover - self.calibration.hover_throttle) <= self.hover_tolerance):
            raise BadInput(
                f"--calibration {self.calibration.name}: its hover throttle {self.calibration.hover_throttle:.3f} and the autopilot's "
                f"{name} = {hover:.3f} differ by more than {self.hover_tolerance:g}: fly with a calibration of this vehicle"
            )

    def _request_streams(self) -> None:
        fast_us = 1e6 / self.rate_hz
        wanted = {"LOCAL_POSITION_NED": fast_us, "GLOBAL_POSITION_INT": fast_us, "SYS_STATUS": 200_000.0,
                  "ATTITUDE": 100_000.0, "EXTENDED_SYS_STATE": 200_000.0}
        for name, interval_us in wanted.items():
            result = self._command(MAV_CMD_SET_MESSAGE_INTERVAL, MSG_ID[name], interval_us)
            self.message_intervals[name] = {"interval_us": interval_us, "result": MAV_RESULT.get(result, "no answer") if result is not None else "no answer"}

    def _wait_for_altitude(self, deadline: float) -> None:
        """The trap: an armable vehicle with no altitude. Nothing has been changed on it yet."""
        until = max(deadline, time.monotonic() + 0.5)
        if self._wait(lambda: self._sample is not None and self._vbat_cell_v is not None, until) or self._sample is not None:
            return
        if self._socket_error:
            raise BadInput(f"{self.uri}: {self._socket_error}")
        hint = ""
        if self.profile.name == ARDUPILOT:
            hint = " (ArduPilot sends none until its EKF origin is set: wait for the EKF, or set the origin from a ground station)"
        if self._global is not None:
            hint += f"; its GLOBAL_POSITION_INT says relative_alt {self._global[1]:g} m, which is not an estimate to fly on"
        raise BadInput(
            f"{self._label()} is up but sent no altitude within {self.connect_timeout_s:g} s: no LOCAL_POSITION_NED{hint}; "
            "refusing to take off without a fresh altitude"
        )

    def _set_up_thrust_control(self) -> None:
        profile = self.profile
        timeout = self.parameters[profile.timeout_param]
        if not timeout <= SETPOINT_TIMEOUT_S:
            self._set_verified(profile.timeout_param, SETPOINT_TIMEOUT_S,
                               "its own failsafe would keep the last throttle that long after the host stops")
        if profile.name == ARDUPILOT:
            old = int(self.parameters["GUID_OPTIONS"])
            self._set_verified("GUID_OPTIONS", float(old | GUID_OPTIONS_RAW_THRUST),
                               "without bit 3 its SET_ATTITUDE_TARGET thrust is a climb rate, not a throttle")
            self._set_mode(profile.control_mode)
        # PX4 switches to OFFBOARD in arm(), after a second of setpoints.

    def _set_verified(self, name: str, value: float, why: str) -> None:
        """PARAM_SET, then read it back; BadInput if it did not take. Put back by ``_undo_setup``."""
        old = self.parameters[name]
        if value == old:
            self.parameter_changes[name] = {"was": old, "set": value, "changed": False}
            return
        self.parameter_changes[name] = {"was": old, "set": value, "changed": True, "verified": False}
        self._set_param(name, value, self._params[name][1])
        readback = self._read_param(name, fresh=True)
        if readback is None or abs(readback - value) > 1e-4 * max(1.0, abs(value)):
            said = "nothing" if readback is None else f"{readback:g}"
            raise BadInput(f"{self._label()} did not take {name} = {value:g} (it reads back {said}): {why}; refusing to fly")
        self.parameters[name] = readback
        self.parameter_changes[name]["verified"] = True
        self._event(f"{name} {old:g} -> {value:g}, read back")

    def _set_mode(self, mode: str) -> None:
        t0 = self.clock.now()
        param2, param3 = self.profile.mode_args(mode)
        result = self._command(MAV_CMD_DO_SET_MODE, MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, param2, param3)
        if result != MAV_RESULT_ACCEPTED:
            said = MAV_RESULT.get(result, "no answer") if result is not None else "no answer"
            raise BadInput(f"{self._label()} refused mode {mode}: {said}{self._recent_statustext(t0)}")
        with self._cond:
            self._control_mode = self.profile.custom_mode(mode)
            self._mode_confirmed = self._hb is not None and self._hb.custom_mode == self._control_mode
        self._mode_changed_by_us = True
        self._event(f"mode {mode}")

    # -- requests ---------------------------------------------------------------------------------
    def _command(self, command: int, *params: float, retries: int = RETRIES) -> int | None:
        """COMMAND_LONG to the autopilot; its final COMMAND_ACK result, or None when none came."""
        target = self._target
        if target is None:
            return None
        padded = [float(p) for p in params] + [0.0] * (7 - len(params))
        for attempt in range(retries):
            with self._cond:
                self._acks.pop(command, None)
            if not self._send("command_long_send", target[0], target[1], command, attempt, *padded):
                return None

            def answered() -> bool:
                ack = self._acks.get(command)
                return ack is not None and ack[0] != MAV_RESULT_IN_PROGRESS

            if self._wait(answered, time.monotonic() + REPLY_TIMEOUT_S):
                return self._acks[command][0]
        return None

    def _read_param(self, name: str, fresh: bool = False) -> float | None:
        target = self._target
        if target is None:
            return None
        for _ in range(RETRIES):
            asked = self.clock.now()
            if not fresh:
                with self._cond:
                    if name in self._params:
                        return self._params[name][0]
            self._send("param_request_read_send", target[0], target[1], name.encode(), -1)
            if self._wait(lambda asked=asked: name in self._params and self._params[name][2] >= asked,
                          time.monotonic() + REPLY_TIMEOUT_S):
                return self._params[name][0]
        return None

    def _set_param(self, name: str, value: float, param_type: int) -> float | None:
        target = self._target
        for _ in range(RETRIES):
            asked = self.clock.now()
            self._send("param_set_send", target[0], target[1], name.encode(), value, param_type)
            if self._wait(lambda asked=asked: name in self._params and self._params[name][2] >= asked,
                          time.monotonic() + REPLY_TIMEOUT_S):
                return self._params[name][0]
        return None

    def _request_heartbeat(self) -> None:
        target = self._target
        if target is not None:  # ACK not awaited: the HEARTBEAT itself is the answer
            self._send("command_long_send", target[0], target[1], MAV_CMD_REQUEST_MESSAGE, 0, MSG_ID["HEARTBEAT"], 0, 0, 0, 0, 0, 0)

    def _wait_armed(self, armed: bool, until_monotonic: float, since_s: float) -> bool:
        return self._wait(lambda: self._hb is not None and self._hb.t_s >= since_s and self._hb.armed == armed, until_monotonic)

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
                    self._set_lost(f"the link failed: {_first_line(exc)}", socket_error=True)
                return
            now = self.clock.now()
            if msg is not None:
                try:
                    self._dispatch(msg, now, handlers)
                except Exception:  # a malformed message must not end the thread
                    self._bad_data += 1
            self._periodic(now)

    def _dispatch(self, msg: Any, now: float, handlers: dict[str, Callable[[Any, float], None]]) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            self._bad_data += 1
            return
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if kind == "HEARTBEAT":
            self._on_heartbeat(msg, src, now)
            return
        target = self._target
        if target is None or src[0] != target[0]:
            return  # another system on the link
        self._last_rx_t = now
        if kind == "STATUSTEXT":
            self._statustext.append((now, int(msg.severity), str(msg.text).rstrip("\x00").strip()))
            return
        if src[1] != target[1]:
            return
        handler = handlers.get(kind)
        if handler is not None:
            handler(msg, now)

    def _on_heartbeat(self, msg: Any, src: tuple[int, int], now: float) -> None:
        if msg.type == MAV_TYPE_GCS or msg.autopilot == MAV_AUTOPILOT_INVALID:
            return  # ground stations, gimbals, companions
        with self._cond:
            if self._target is None:
                self._target = src
            if src != self._target:
                return
            previous = self._hb
            self._last_rx_t = now
            hb = Heartbeat(now, int(msg.autopilot), int(msg.type), int(msg.base_mode), int(msg.custom_mode), int(msg.system_status))
            self._hb = hb
            autopilot = AUTOPILOTS.get(hb.autopilot)
            if previous is not None and previous.armed != hb.armed:
                self.events.append({"t_s": now, "text": "the autopilot reports armed" if hb.armed else "the autopilot reports disarmed"})
            if previous is not None and previous.custom_mode != hb.custom_mode:
                self.events.append({"t_s": now, "text": f"the autopilot reports mode {mode_name(autopilot, hb.custom_mode)}"})
            control = self._control_mode
            if control is not None:
                if hb.custom_mode == control:
                    self._mode_confirmed = True
                elif self._mode_confirmed and self._left_mode is None:
                    self._left_mode = (
                        f"the autopilot left {mode_name(autopilot, control)} for {mode_name(autopilot, hb.custom_mode)} "
                        "(a failsafe or the pilot took over)"
                    )
                    self._lost_reason = self._lost_reason or self._left_mode
            if (self._armed_by_us and previous is not None and previous.armed and not hb.armed
                    and not self._disarm_requested and not self._handed_over and self._left_mode is None):
                self._left_mode = "the autopilot disarmed on its own"
                self._lost_reason = self._lost_reason or self._left_mode
            self._cond.notify_all()

    def _on_local_position(self, msg: Any, now: float) -> None:
        vehicle_ms = int(msg.time_boot_ms)
        with self._cond:
            previous = self._sample
            if previous is not None and vehicle_ms <= previous.vehicle_ms:
                self._repeats += 1  # a repeat or out of order: not fresh
                return
            if previous is None:
                self._first_vehicle_ms = vehicle_ms
            else:
                self._vehicle_span_ms += vehicle_ms - previous.vehicle_ms
            self._received += 1
            # NED: z and vz are down-positive; the loop works up-positive.
            self._sample = AltitudeSample(0 if previous is None else previous.seq + 1, now, vehicle_ms, -float(msg.z), -float(msg.vz))
            self._cond.notify_all()

    def _on_global_position(self, msg: Any, now: float) -> None:
        self._global = (now, msg.relative_alt / 1000.0)
        self._global_count += 1

    def _on_sys_status(self, msg: Any, now: float) -> None:
        if msg.voltage_battery != UINT16_MAX and msg.voltage_battery > 0:
            with self._cond:
                self._vbat_cell_v = msg.voltage_battery / 1000.0 / self.calibration.battery_cells
                self._cond.notify_all()

    def _on_attitude(self, msg: Any, now: float) -> None:
        self._yaw_rad = float(msg.yaw)

    def _on_extended_state(self, msg: Any, now: float) -> None:
        self._landed_state = int(msg.landed_state)

    def _on_ack(self, msg: Any, now: float) -> None:
        with self._cond:
            self._acks[int(msg.command)] = (int(msg.result), now)
            self._cond.notify_all()

    def _on_param(self, msg: Any, now: float) -> None:
        name = str(msg.param_id).rstrip("\x00")
        value, param_type = float(msg.param_value), int(msg.param_type)
        bytewise = self._version.get("capabilities", 0) & MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE or self.autopilot == PX4
        if bytewise and param_type != MAV_PARAM_TYPE_REAL32:
            value = float(struct.unpack("<i", struct.pack("<f", value))[0])  # PX4 sends the integer's bytes in the float
        with self._cond:
            self._params[name] = (value, param_type, now)
            self._cond.notify_all()

    def _on_version(self, msg: Any, now: float) -> None:
        v = int(msg.flight_sw_version)
        custom = bytes(msg.flight_custom_version).rstrip(b"\0")
        with self._cond:
            self._version = {
                "flight_sw_version": f"{(v >> 24) & 0xFF}.{(v >> 16) & 0xFF}.{(v >> 8) & 0xFF}"
                                     + ("" if (v & 0xFF) == 255 else f"-{VERSION_TYPE.get(v & 0xFF, v & 0xFF)}"),
                "flight_custom_version": custom.decode("ascii", "replace") if custom.isascii() else custom.hex(),
                "capabilities": int(msg.capabilities),
            }
            self._cond.notify_all()

    def _on_timesync(self, msg: Any, now: float) -> None:
        if msg.tc1 != 0:  # an answer to one of ours (tc1 = 0 is the autopilot asking us)
            sent = self._timesync_sent.pop(int(msg.ts1), None)
            if sent is not None:
                self._rtt_ms.append((now - sent) * 1e3)

    def _periodic(self, now: float) -> None:
        if now >= self._next_heartbeat:
            self._next_heartbeat = now + HEARTBEAT_PERIOD_S
            self._send("heartbeat_send", MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID, 0, 0, 4)  # MAV_STATE_ACTIVE
        target = self._target
        if target is not None and now >= self._next_timesync:
            self._next_timesync = now + TIMESYNC_PERIOD_S
            stamp = time.monotonic_ns()
            self._timesync_sent = {k: v for k, v in self._timesync_sent.items() if now - v < 5.0}
            self._timesync_sent[stamp] = now
            self._send("timesync_send", 0, stamp)
        if self._prestream and not self._handed_over and now >= self._next_prestream:
            self._next_prestream = now + PRESTREAM_PERIOD_S
            self._send_setpoint(0.0, now)

    # -- what the loop uses --------------------------------------------------------------------------
    def read(self, now: float) -> Measurement | None:
        sample = self._sample
        if sample is None:
            return None
        signals = {"y": sample.z_m, "z": sample.z_m, "vz": sample.vz_m_s}
        if self._vbat_cell_v is not None:
            signals["vbat"] = self._vbat_cell_v  # per cell: the safety limits are a LiPo cell's
        return Measurement(sample.t_s, signals)

    def arm(self, now: float) -> None:
        """Switch PX4 to OFFBOARD (after a second of setpoints) and arm; BadInput when the autopilot refuses."""
        profile = self.profile
        if profile.name == PX4:
            waited = self.clock.now() - (self._prestream_t0 or 0.0)
            if waited < PX4_PRESTREAM_S:
                time.sleep(PX4_PRESTREAM_S - waited)
            self._set_mode(profile.control_mode)
        yaw = self._yaw_rad if self._yaw_rad is not None else 0.0
        self._q = (math.cos(yaw / 2.0), 0.0, 0.0, math.sin(yaw / 2.0))  # level, at the heading it has now
        t0 = self.clock.now()
        result = self._command(MAV_CMD_COMPONENT_ARM_DISARM, 1.0, 0.0)
        if result != MAV_RESULT_ACCEPTED:
            said = MAV_RESULT.get(result, "no answer") if result is not None else "no answer"
            raise BadInput(f"{self._label()} refused to arm: {said}{self._recent_statustext(t0 - 0.5)}")
        self._armed_by_us = True
        self._request_heartbeat()
        if not self._wait_armed(True, time.monotonic() + CONFIRM_TIMEOUT_S, t0):
            raise BadInput(f"{self._label()} accepted the arm command but its HEARTBEAT never said armed")
        with self._cond:
            left = self._left_mode
        if left is not None:
            raise BadInput(f"{self._label()}: {left} while arming")
        self._event(f"armed in {profile.control_mode}; heading {math.degrees(yaw):.1f} deg held level")

    def _send_setpoint(self, throttle: float, now: float) -> None:
        target = self._target
        if target is None:
            return
        if self._send("set_attitude_target_send", int(now * 1000.0) & 0xFFFFFFFF, target[0], target[1],
                      TYPE_MASK_ATTITUDE_THRUST, self._q, 0.0, 0.0, 0.0, float(throttle)):
            self.setpoints_sent += 1

    def thrust_cmd(self, thrust_n: float) -> float:
        """Total thrust (N) as normalised throttle, within [0, 1]."""
        return self.calibration.throttle(thrust_n)

    def apply(self, u: float, now: float) -> None:
        """Send total thrust ``u`` (N) as one SET_ATTITUDE_TARGET (throttle through the calibration)."""
        throttle = self.thrust_cmd(u)
        self.last_cmd = throttle
        self._prestream = False  # the loop streams from now on; if it stops, the autopilot's timeout acts
        if self._handed_over or self.conn is None:
            return
        if throttle > 0.0:
            self._thrust_sent = True
        self._send_setpoint(throttle, now)

    def disarm(self, now: float) -> None:
        """The machine says the vehicle is on the floor: ask to disarm (``safe_stop`` makes sure)."""
        self._disarm_requested = True
        target = self._target
        if target is not None and self._armed_by_us and not self._handed_over:
            self._send("command_long_send", target[0], target[1], MAV_CMD_COMPONENT_ARM_DISARM, 0, 0.0, 0, 0, 0, 0, 0, 0)

    def emergency_stop(self) -> None:
        """Never a motor cut in the air: on the ground disarm, in the air hand over to the autopilot's LAND."""
        if self._handed_over:
            return
        self._handed_over = True
        self._prestream = False
        with self._cond:
            left = self._left_mode
            self._control_mode = None  # mode changes from here on are the autopilot's
        if left is not None or not self._armed_by_us:
            if left is not None:
                self._event(f"emergency stop: nothing sent, {left}")
            return
        target = self._target
        if not self._thrust_sent:
            self._send("command_long_send", target[0], target[1], MAV_CMD_COMPONENT_ARM_DISARM, 0, 0.0, 0, 0, 0, 0, 0, 0)
            self._event("emergency stop on the ground: disarm asked")
            return
        param2, param3 = self.profile.mode_args(self.profile.land_mode)
        self._send("command_long_send", target[0], target[1], MAV_CMD_DO_SET_MODE, 0, MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                   param2, param3, 0, 0, 0, 0)
        self._event(
            f"emergency stop in the air: setpoints stopped, {self.profile.land_mode} asked (if it does not arrive: "
            f"{self.profile.setpoint_loss})"
        )

    # -- leaving ----------------------------------------------------------------------------------
    def _link_lives(self) -> bool:
        """No socket error and something heard from the vehicle lately (a mute link still gets one try)."""
        last = self._last_rx_t
        return self._socket_error is None and last is not None and self.clock.now() - last <= LINK_SILENT_S

    def safe_stop(self) -> None:
        """Leave the vehicle safe (idempotent): disarmed on the ground, landing in the air, or to its own failsafe."""
        if self._stopped:
            return
        self._stopped = True
        self._prestream = False
        if self.conn is None or self.profile is None:
            return
        hb = self._hb
        armed = hb is not None and hb.armed
        if not armed and not self._armed_by_us:
            self._undo_setup()
            return
        if not self._link_lives():
            self._event(f"no link at the end: the autopilot's own failsafe acts ({self.profile.setpoint_loss})")
            return
        if self._left_mode is not None:
            if armed:
                self._event(f"left to the autopilot: {self._left_mode}")
            else:
                self._undo_setup()
            return
        if self._disarm_requested or not self._thrust_sent:  # on the ground: the machine landed it, or it never lifted
            if not self._disarm_on_ground():
                self._request_land("the autopilot did not disarm on the floor")
        elif armed:  # it may be in the air and the machine did not land it: an exception, or an emergency stop
            self._request_land("the flight ended in the air")
        if self._hb is not None and not self._hb.armed:
            self._undo_setup()

    def _disarm_on_ground(self) -> bool:
        """Zero throttle and disarm, again every 0.25 s, until the HEARTBEAT says disarmed (ArduPilot refuses
        a disarm until its land detector agrees, about 1 s after touchdown)."""
        target = self._target
        t0 = self.clock.now()
        deadline = time.monotonic() + DISARM_TIMEOUT_S
        next_ask = 0.0
        while time.monotonic() < deadline:
            now = self.clock.now()
            if not self._handed_over:
                self._send_setpoint(0.0, now)
            if time.monotonic() >= next_ask:
                next_ask = time.monotonic() + DISARM_RETRY_S
                self._send("command_long_send", target[0], target[1], MAV_CMD_COMPONENT_ARM_DISARM, 0, 0.0, 0, 0, 0, 0, 0, 0)
                self._request_heartbeat()
            if self._wait_armed(False, time.monotonic() + PRESTREAM_PERIOD_S, t0):
                self._event(f"disarmed on the ground after {self.clock.now() - t0:.2f} s")
                return True
            if self._socket_error is not None:
                return False
        return False

    def _request_land(self, why: str) -> None:
        t0 = self.clock.now()
        with self._cond:
            self._control_mode = None
        self._handed_over = True
        param2, param3 = self.profile.mode_args(self.profile.land_mode)
        result = self._command(MAV_CMD_DO_SET_MODE, MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, param2, param3, retries=2)
        if result is None:
            self._event(f"{why}: {self.profile.land_mode} asked, no answer: nothing reaches the autopilot, "
                        f"its own failsafe acts ({self.profile.setpoint_loss})")
            return
        said = MAV_RESULT.get(result, str(result))
        self._event(f"{why}: {self.profile.land_mode} asked ({said}{self._recent_statustext(t0)}); the autopilot lands and disarms")

    def _undo_setup(self) -> None:
        """On the ground and disarmed: the parameters it changed and the mode back as they were (best effort)."""
        if self.conn is None or self._target is None or not self._link_lives():
            return
        hb = self._hb
        if hb is not None and hb.armed:
            return
        for name, change in self.parameter_changes.items():
            if change.get("changed") and "restored" not in change:
                readback = self._set_param(name, float(change["was"]), self._params[name][1])
                change["restored"] = readback is not None and abs(readback - change["was"]) <= 1e-4 * max(1.0, abs(change["was"]))
                self._event(f"{name} back to {change['was']:g}" if change["restored"] else f"{name} could not be put back")
        first = self._first_hb
        if self._mode_changed_by_us and first is not None:  # (the 1 Hz HEARTBEAT may not show our change yet)
            with self._cond:
                self._control_mode = None
            previous = mode_name(self.autopilot, first.custom_mode)
            if self.autopilot == ARDUPILOT:
                args = (float(first.custom_mode), 0.0)
            else:
                args = (float((first.custom_mode >> 16) & 0xFF), float((first.custom_mode >> 24) & 0xFF))
            result = self._command(MAV_CMD_DO_SET_MODE, MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, *args, retries=1)
            self._event(f"mode back to {previous} ({MAV_RESULT.get(result, 'no answer') if result is not None else 'no answer'})")
        self._mode_changed_by_us = False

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

    # -- figures -------------------------------------------------------------------------------------
    def link_figures(self) -> dict[str, Any]:
        """Altitude samples received and lost (from the gaps in time_boot_ms), MAVLink sequence gaps, round trip."""
        with self._cond:
            received, span = self._received, self._vehicle_span_ms
        period_ms = 1000.0 / self.rate_hz
        expected = span / period_ms + 1 if received else 0
        rtt = sorted(self._rtt_ms)
        conn = self.conn
        return {
            "telemetry_received": received,
            "telemetry_expected": round(expected) if received else 0,
            "telemetry_loss": (max(0.0, 1.0 - received / expected) if expected else None),
            "telemetry_repeats_ignored": self._repeats,
            "round_trip_ms": (float(rtt[len(rtt) // 2]) if rtt else None),
            "round_trip_note": "TIMESYNC request to answer, host side, once a second; median over the flight",
            "setpoints_sent": self.setpoints_sent,
            "link_lost_reason": self._lost_reason,
            "mavlink_bad_data": self._bad_data,
            "mavlink_packets_received": getattr(conn, "mav_count", None) if conn is not None else self._final_counts[0],
            "mavlink_sequence_lost": getattr(conn, "mav_loss", None) if conn is not None else self._final_counts[1],
            "global_position_int_received": self._global_count,
            "landed_state_last_reported": LANDED_STATE.get(self._landed_state) if self._landed_state is not None else None,
            "armed_at_end": self._hb.armed if self._hb is not None else None,
            "autopilot_events": list(self.events),
            "statustext": [{"t_s": t, "severity": s, "text": text} for t, s, text in list(self._statustext)],
        }

    def describe(self) -> dict[str, Any]:
        from importlib.metadata import PackageNotFoundError, version

        try:
            pymavlink_version = version("pymavlink")
        except PackageNotFoundError:
            pymavlink_version = "unknown"
        profile = self.profile
        hb = self._first_hb
        return {
            "name": self.name,
            "uri": self.uri,
            "connection": self.connection.describe(),
            "pymavlink": pymavlink_version,
            "mavlink": "2.0",
            "autopilot": self.autopilot,
            "autopilot_version": self._version.get("flight_sw_version", "unknown"),
            "autopilot_custom_version": self._version.get("flight_custom_version", "unknown"),
            "vehicle_type": MULTIROTOR_TYPES.get(hb.vehicle_type) if hb is not None else None,
            "system_id": self._target[0] if self._target else None,
            "component_id": self._target[1] if self._target else None,
            "mode_at_connect": mode_name(self.autopilot, hb.custom_mode) if hb is not None else None,
            "control": {
                "mode": profile.control_mode if profile else None,
                "message": "SET_ATTITUDE_TARGET",
                "type_mask": TYPE_MASK_ATTITUDE_THRUST,
                "attitude": "level unit quaternion at the heading when armed",
                "thrust": "normalised throttle 0..1" + (" (GUID_OPTIONS bit 3)" if profile and profile.name == ARDUPILOT else ""),
                "setpoint_loss": profile.setpoint_loss if profile else None,
            },
            "parameters": dict(self.parameters),
            "parameter_changes": {k: dict(v) for k, v in self.parameter_changes.items()},
            "message_intervals": self.message_intervals,
            "altitude_source": "LOCAL_POSITION_NED z and vz (down-positive, negated), a sample only when its time_boot_ms is new",
            "battery": f"SYS_STATUS voltage_battery / {self.calibration.battery_cells} cells",
            "watchdog_s": self.watchdog_s,
            "hover_tolerance": self.hover_tolerance,
        }
