"""A virtual MAVLink multirotor: speaks MAVLink 2 over UDP as ArduPilot Copter does (or, optionally, PX4).

It flies the realistic altitude plant (``sim.plants.crazyflie_realistic``,
parametrised by a calibration: by default ``quad250_plant.json``, a 450 g
quadrotor) in real time, and answers as the autopilot does, so the code that
flies a real vehicle through pymavlink flies this one unchanged::

    with VirtualMavlinkVehicle(port=0, duration_s=30) as vehicle:     # port 0: any free port
        ... cfdeploy fly --uri vehicle.uri                            # mavlink:udpout:127.0.0.1:PORT

    python -m sim.devices.mavlink --port 14555 --gcs-port 14550 --no-origin --duration 60

It binds 127.0.0.1:PORT and answers whoever talks to it (``mavlink:udpout:...``);
with ``gcs`` it also streams to that address until someone does, as SITL and a
telemetry bridge stream to 14550 (``mavlink:udpin:127.0.0.1:14550``).

What it does, as ArduPilot Copter 4.5 does (``autopilot="ardupilot"``, the default):

- HEARTBEAT at 1 Hz (type quadrotor, autopilot ArduPilot, the armed flag and
  custom_mode), and on request (MAV_CMD_REQUEST_MESSAGE).
- Modes STABILIZE (boot; no RC, so zero throttle), ALT_HOLD, GUIDED_NOGPS, LAND
  through MAV_CMD_DO_SET_MODE or SET_MODE, and GUIDED once the origin is set
  (it holds altitude); others are refused.
- Arming with MAV_CMD_COMPONENT_ARM_DISARM: armable without any altitude; a
  disarm is refused until the land detector says landed (about 1 s of rest on the
  floor at low throttle) unless forced (21196). Disarms itself on landing in
  LAND, after DISARM_DELAY on the floor otherwise.
- SET_ATTITUDE_TARGET in GUIDED_NOGPS: with GUID_OPTIONS bit 3 (8) the thrust
  is raw throttle 0..1; without it, a climb rate ((thrust - 0.5) x 2 x
  WPNAV_SPEED_UP or _DN). After GUID_TIMEOUT (3 s) without one: level, climb
  rate 0 (altitude hold on its own estimate).
- No LOCAL_POSITION_NED until its EKF origin is set (``origin_at_s``: None is
  never), and zeros in GLOBAL_POSITION_INT before that; both at the interval
  asked with MAV_CMD_SET_MESSAGE_INTERVAL (ACK'd), as are SYS_STATUS (battery:
  cells x the plant's per-cell voltage), ATTITUDE and EXTENDED_SYS_STATE.
- Parameters: PARAM_REQUEST_READ / _LIST, PARAM_SET answered with PARAM_VALUE
  (the stored value; a read-only one keeps its value and says so in a
  STATUSTEXT). MOT_THST_HOVER is the plant's hover throttle.
- COMMAND_ACK for every COMMAND_LONG, TIMESYNC answers, AUTOPILOT_VERSION
  (4.5.7, custom version "virtual"), STATUSTEXT for what it refuses.
- GCS failsafe where FS_GCS_ENABLE is set: no GCS HEARTBEAT for FS_GCS_TIMEOUT
  while armed: LAND.

With ``autopilot="px4"``: PX4's custom_mode encoding (main << 16 | sub << 24),
OFFBOARD accepted only after a second of setpoints above 2 Hz, thrust always
normalised, COM_OF_LOSS_T (1 s) without a setpoint: its COM_OBL_RC_ACT (1:
ALTCTL, 4: AUTO.LAND), MPC_THR_HOVER, disarm COM_DISARM_LAND after landing,
integer parameters encoded bytewise.

Link faults and the UDP server are those of every virtual vehicle
(``sim.devices.udp``; ``LinkFaults``): loss each datagram each way from
``loss_from_s``, latency and jitter (order kept), mute at a time (socket open,
nothing in or out), die at a time (socket closed). It binds 127.0.0.1 only,
stops by itself after ``duration_s``, and never imports ``cfdeploy``.
"""

from __future__ import annotations

import argparse
import math
import struct
import sys
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from sim.plants.crazyflie_realistic import CALIBRATIONS_DIR, CMD_FULL, CrazyflieCalibration, CrazyflieRealistic, load_calibration
from sim.devices.udp import HOST, TICK_S, LinkFaults, VirtualDevice, link_faults_from_args  # noqa: F401 - TICK_S stays importable from here

DEFAULT_PORT = 14555
DEFAULT_GCS_PORT = 14550
DEFAULT_CALIBRATION = CALIBRATIONS_DIR / "quad250_plant.json"
SYSTEM_ID, COMPONENT_ID = 1, 1
MIN_INTERVAL_S = 0.0025  # 400 Hz: the fastest ArduPilot's main loop streams
IDLE_THROTTLE = 0.05  # what armed motors make at idle (MOT_SPIN_ARM), as a fraction of full thrust
LAND_DETECTOR_TRIGGER_S = 1.0  # ArduPilot's LAND_DETECTOR_TRIGGER_SEC
FORCE_DISARM = 21196
ARDUPILOT_VERSION = (4, 5, 7)
PX4_VERSION = (1, 15, 0)
ORIGIN = (47.397742, 8.545594, 488.0)  # lat, lon (deg), alt (m, AMSL) of the EKF origin once set

ARDUPILOT_MODES = {"STABILIZE": 0, "ALT_HOLD": 2, "GUIDED": 4, "LAND": 9, "GUIDED_NOGPS": 20}
PX4_MODES = {"MANUAL": (1, 0), "ALTCTL": (2, 0), "POSCTL": (3, 0), "AUTO.LOITER": (4, 3), "AUTO.LAND": (4, 6), "OFFBOARD": (6, 0)}
REAL32, INT8, INT16, INT32 = (mavlink2.MAV_PARAM_TYPE_REAL32, mavlink2.MAV_PARAM_TYPE_INT8, mavlink2.MAV_PARAM_TYPE_INT16,
                              mavlink2.MAV_PARAM_TYPE_INT32)
ACCEPTED, DENIED, UNSUPPORTED, FAILED, TEMP_REJECTED = (mavlink2.MAV_RESULT_ACCEPTED, mavlink2.MAV_RESULT_DENIED,
                                                        mavlink2.MAV_RESULT_UNSUPPORTED, mavlink2.MAV_RESULT_FAILED,
                                                        mavlink2.MAV_RESULT_TEMPORARILY_REJECTED)

# The streams that MAV_CMD_SET_MESSAGE_INTERVAL can set, with their default periods (s; None: off).
STREAMS = {
    mavlink2.MAVLINK_MSG_ID_SYS_STATUS: 0.5,
    mavlink2.MAVLINK_MSG_ID_ATTITUDE: 0.25,
    mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 0.25,
    mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 0.25,
    mavlink2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
}


def _params(autopilot: str, hover_throttle: float) -> dict[str, list]:
    """name -> [value, MAV_PARAM_TYPE] of what the virtual autopilot models."""
    if autopilot == "px4":
        return {
            "MPC_THR_HOVER": [round(hover_throttle, 4), REAL32], "COM_OF_LOSS_T": [1.0, REAL32],
            "COM_OBL_RC_ACT": [1, INT32],  # 1: Altitude mode, 4: Land
            "COM_DISARM_LAND": [2.0, REAL32], "MPC_LAND_SPEED": [0.7, REAL32], "MAV_SYS_ID": [SYSTEM_ID, INT32],
        }
    return {
        "GUID_OPTIONS": [0, INT32], "GUID_TIMEOUT": [3.0, REAL32], "MOT_THST_HOVER": [round(hover_throttle, 4), REAL32],
        "DISARM_DELAY": [10, INT8], "FS_GCS_ENABLE": [0, INT8], "FS_GCS_TIMEOUT": [5.0, REAL32],
        "WPNAV_SPEED_UP": [250.0, REAL32], "WPNAV_SPEED_DN": [150.0, REAL32], "LAND_SPEED": [50, INT16],
        "SYSID_THISMAV": [SYSTEM_ID, INT16], "SYSID_MYGCS": [255, INT16],
    }


# -- the autopilot, without I/O ----------------------------------------------------------------------
class Autopilot:
    """The modes, arming, setpoints, failsafes and vertical controller of ArduPilot Copter (or PX4).

    Every method takes the time ``now_s`` on the vehicle's clock. ``update``
    runs the controller and the detectors from the vehicle's own estimate and
    sets ``throttle`` (0..1, what the motors get).
    """

    def __init__(self, kind: str, hover_throttle: float, *, params: dict[str, float] | None = None,
                 readonly: tuple[str, ...] = (), origin_at_s: float | None = 0.0, prearm_failure: str | None = None) -> None:
        if kind not in ("ardupilot", "px4"):
            raise ValueError(f"autopilot must be 'ardupilot' or 'px4', not {kind!r}")
        self.kind = kind
        self.params = _params(kind, hover_throttle)
        for name, value in (params or {}).items():
            if name not in self.params:
                raise ValueError(f"the virtual {kind} has no parameter {name!r}; it has {', '.join(self.params)}")
            self.params[name][0] = value
        self.readonly = tuple(readonly)
        self.origin_at_s = origin_at_s
        self.origin_set = False
        self.prearm_failure = prearm_failure
        self.mode = "STABILIZE" if kind == "ardupilot" else "ALTCTL"
        self.armed = False
        self.ever_armed = False
        self.land_complete = True
        self.throttle = 0.0
        self.demand = 0.0
        self.setpoint_t: float | None = None
        self.setpoint_thrust = 0.0
        self.setpoint_count = 0
        self.stream_since: float | None = None  # start of an unbroken setpoint stream (PX4's offboard check)
        self.timed_out = False
        self.z_target: float | None = None
        self.integrator = 0.0
        self.contact_since: float | None = None
        self.idle_since: float | None = None
        self.gcs_heartbeat_t: float | None = None
        self.last_update_t: float | None = None
        self.events: list[tuple[float, str]] = [(0.0, "boot")]
        self.failsafes: list[tuple[float, str]] = []
        self.statustext: deque[tuple[int, str]] = deque()

    # -- what the link shows -------------------------------------------------------------------
    def param(self, name: str) -> float:
        return float(self.params[name][0])

    @property
    def custom_mode(self) -> int:
        if self.kind == "ardupilot":
            return ARDUPILOT_MODES[self.mode]
        main, sub = PX4_MODES[self.mode]
        return (main << 16) | (sub << 24)

    @property
    def base_mode(self) -> int:
        bits = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink2.MAV_MODE_FLAG_STABILIZE_ENABLED
        if self.mode in ("GUIDED", "GUIDED_NOGPS", "OFFBOARD") or self.mode.startswith("AUTO"):
            bits |= mavlink2.MAV_MODE_FLAG_GUIDED_ENABLED
        if self.armed:
            bits |= mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
        return bits

    def _say(self, now_s: float, text: str, severity: int = mavlink2.MAV_SEVERITY_INFO) -> None:
        self.events.append((now_s, text))
        self.statustext.append((severity, text))

    def mode_name(self, custom_mode: int, sub_mode: int = 0) -> str | None:
        if self.kind == "ardupilot":
            return next((name for name, number in ARDUPILOT_MODES.items() if number == custom_mode), None)
        return next((name for name, pair in PX4_MODES.items() if pair == (custom_mode, sub_mode)), None)

    # -- commands ---------------------------------------------------------------------------------
    def set_mode(self, now_s: float, mode: str | None) -> int:
        if mode is None:
            self._say(now_s, "Flight mode change failed", mavlink2.MAV_SEVERITY_WARNING)
            return FAILED
        if mode == "GUIDED" and not self.origin_set:
            self._say(now_s, "Flight mode change failed: GUIDED requires position", mavlink2.MAV_SEVERITY_WARNING)
            return FAILED
        if mode == "OFFBOARD" and not self._offboard_ready(now_s):
            self._say(now_s, "Switching to Offboard is currently not available", mavlink2.MAV_SEVERITY_CRITICAL)
            return TEMP_REJECTED
        self._enter(now_s, mode, "commanded")
        return ACCEPTED

    def _enter(self, now_s: float, mode: str, why: str) -> None:
        if mode != self.mode:
            self.events.append((now_s, f"mode {self.mode} -> {mode} ({why})"))
        self.mode = mode
        self.timed_out = False
        self.z_target = None
        if mode in ("GUIDED_NOGPS",):
            self.setpoint_t = None  # a new guided session: nothing to follow yet

    def arm(self, now_s: float, on: bool, force: bool) -> int:
        if on:
            if self.armed:
                return ACCEPTED
            if self.prearm_failure:
                self._say(now_s, f"PreArm: {self.prearm_failure}", mavlink2.MAV_SEVERITY_CRITICAL)
                return FAILED
            if self.mode in ("LAND", "AUTO.LAND"):
                self._say(now_s, "Arm: Mode not armable", mavlink2.MAV_SEVERITY_CRITICAL)
                return FAILED
            if self.mode == "OFFBOARD" and not self._offboard_ready(now_s):
                self._say(now_s, "Arming denied: offboard signal lost", mavlink2.MAV_SEVERITY_CRITICAL)
                return DENIED
            self.armed = self.ever_armed = True
            self.integrator = 0.0
            self.events.append((now_s, f"armed in {self.mode}"))
            return ACCEPTED
        if not self.armed:
            return ACCEPTED
        if not self.land_complete and not force:
            self._say(now_s, "Disarm: not landed" if self.kind == "ardupilot" else "Disarming denied: not landed",
                      mavlink2.MAV_SEVERITY_WARNING)
            return FAILED if self.kind == "ardupilot" else DENIED
        self._disarm(now_s, "forced" if force and not self.land_complete else "commanded")
        return ACCEPTED

    def _disarm(self, now_s: float, why: str) -> None:
        self.armed = False
        self.throttle = self.demand = 0.0
        self.events.append((now_s, f"disarmed ({why})"))

    def attitude_target(self, now_s: float, type_mask: int, thrust: float) -> None:
        self.setpoint_count += 1
        if self.setpoint_t is None or now_s - self.setpoint_t > 0.5:
            self.stream_since = now_s
        self.setpoint_t = now_s
        if not type_mask & 64:  # bit 6: ignore the thrust
            self.setpoint_thrust = min(max(float(thrust), 0.0), 1.0) if math.isfinite(thrust) else 0.0
        if self.timed_out:
            self.timed_out = False
            self.events.append((now_s, "setpoints again"))

    def gcs_heartbeat(self, now_s: float) -> None:
        self.gcs_heartbeat_t = now_s

    def _offboard_ready(self, now_s: float) -> bool:
        """PX4: setpoints above 2 Hz, unbroken, for the last second."""
        return (self.stream_since is not None and self.setpoint_t is not None and now_s - self.setpoint_t < 0.5
                and now_s - self.stream_since >= 1.0)

    # -- the control loop -------------------------------------------------------------------------
    def update(self, now_s: float, z_est: float, vz_est: float, in_contact: bool) -> None:
        """One autopilot cycle: origin, failsafes, the mode's demand, the motors, the land detector."""
        dt = 0.0 if self.last_update_t is None else max(now_s - self.last_update_t, 0.0)
        self.last_update_t = now_s
        if not self.origin_set and self.origin_at_s is not None and now_s >= self.origin_at_s:
            self.origin_set = True
            self._say(now_s, "EKF3 IMU0 origin set")
        if not self.armed:
            self.throttle = self.demand = 0.0
            self._detect_landing(now_s, in_contact)
            return
        self._failsafes(now_s, z_est)
        demand = self._demand(now_s, dt, z_est, vz_est)
        self.demand = demand
        self.throttle = max(demand, IDLE_THROTTLE)
        self._detect_landing(now_s, in_contact)
        self._auto_disarm(now_s)

    def _failsafes(self, now_s: float, z_est: float) -> None:
        if self.kind == "ardupilot":
            if self.mode == "GUIDED_NOGPS" and self.setpoint_t is not None and not self.timed_out:
                if now_s - self.setpoint_t > self.param("GUID_TIMEOUT"):
                    self.timed_out = True
                    self.z_target = None
                    self.failsafes.append((now_s, "guided_timeout"))
                    self._say(now_s, f"GUID_TIMEOUT: no attitude target for {self.param('GUID_TIMEOUT'):g} s: level, climb rate 0")
            if (self.param("FS_GCS_ENABLE") > 0 and self.gcs_heartbeat_t is not None and self.mode != "LAND"
                    and now_s - self.gcs_heartbeat_t > self.param("FS_GCS_TIMEOUT")):
                self.failsafes.append((now_s, "gcs"))
                self._say(now_s, "GCS Failsafe On: LAND", mavlink2.MAV_SEVERITY_CRITICAL)
                self._enter(now_s, "LAND", "GCS failsafe")
        elif self.mode == "OFFBOARD" and self.setpoint_t is not None and now_s - self.setpoint_t > self.param("COM_OF_LOSS_T"):
            action = int(self.param("COM_OBL_RC_ACT"))
            target = "AUTO.LAND" if action == 4 else "ALTCTL"
            self.failsafes.append((now_s, "offboard_loss"))
            self._say(now_s, f"Failsafe activated: offboard signal lost, {target}", mavlink2.MAV_SEVERITY_CRITICAL)
            self._enter(now_s, target, "offboard lost")

    def _demand(self, now_s: float, dt: float, z: float, vz: float) -> float:
        mode = self.mode
        if mode == "GUIDED_NOGPS":
            if self.setpoint_t is None or self.timed_out:
                return self._climb(0.0, dt, z, vz)
            if int(self.param("GUID_OPTIONS")) & 8:
                return self.setpoint_thrust  # raw throttle
            thrust = self.setpoint_thrust  # without bit 3: a climb rate, ArduPilot's guided-angle mapping
            speed = self.param("WPNAV_SPEED_UP") if thrust >= 0.5 else self.param("WPNAV_SPEED_DN")
            return self._climb((thrust - 0.5) * 2.0 * speed / 100.0, dt, z, vz)
        if mode == "OFFBOARD":
            return self.setpoint_thrust
        if mode in ("ALT_HOLD", "ALTCTL", "POSCTL", "AUTO.LOITER", "GUIDED"):
            return self._climb(0.0, dt, z, vz)
        if mode in ("LAND", "AUTO.LAND"):
            speed = self.param("LAND_SPEED") / 100.0 if self.kind == "ardupilot" else self.param("MPC_LAND_SPEED")
            return self._climb(-speed, dt, z, vz)
        return 0.0  # STABILIZE, MANUAL: the pilot's stick, which no one holds

    def _climb(self, climb_mps: float, dt: float, z: float, vz: float) -> float:
        """The vertical position and velocity controller (ArduPilot's PSC, reduced): a climb-rate target."""
        if self.land_complete and climb_mps <= 0.0:
            self.z_target, self.integrator = z, 0.0
            return 0.0  # landed and not asked to climb: stay down at idle
        if self.z_target is None:
            self.z_target = z
        self.z_target += climb_mps * dt
        self.z_target = max(self.z_target, z - 0.5)  # a leash, so a long descent does not wind up
        v_target = min(max(climb_mps + 1.0 * (self.z_target - z), -2.5), 2.5)
        error = v_target - vz
        self.integrator = min(max(self.integrator + 0.5 * error * dt, -0.3), 0.3)
        hover = self.param("MOT_THST_HOVER") if self.kind == "ardupilot" else self.param("MPC_THR_HOVER")
        return min(max(hover * (1.0 + 4.0 * error / 9.81) + self.integrator, 0.0), 1.0)

    def _detect_landing(self, now_s: float, in_contact: bool) -> None:
        """Landed: resting on the floor at low throttle for LAND_DETECTOR_TRIGGER_S; in the air as soon as it lifts."""
        hover = self.param("MOT_THST_HOVER") if self.kind == "ardupilot" else self.param("MPC_THR_HOVER")
        if not in_contact:
            self.contact_since = None
            if self.land_complete:
                self.land_complete = False
                self.events.append((now_s, "in the air"))
            return
        if self.demand >= hover:  # at or above hover it is taking off, not landed
            self.contact_since = None
            return
        if self.contact_since is None:
            self.contact_since = now_s
        if not self.land_complete and now_s - self.contact_since >= LAND_DETECTOR_TRIGGER_S:
            self.land_complete = True
            self.events.append((now_s, "landed"))

    def _auto_disarm(self, now_s: float) -> None:
        if not self.land_complete:
            self.idle_since = None
            return
        if self.mode in ("LAND", "AUTO.LAND"):
            self._say(now_s, "Landed: disarming")
            self._disarm(now_s, "landed in " + self.mode)
            return
        delay = self.param("DISARM_DELAY") if self.kind == "ardupilot" else self.param("COM_DISARM_LAND")
        if self.demand > IDLE_THROTTLE + 1e-9:
            self.idle_since = None
            return
        if self.idle_since is None:
            self.idle_since = now_s
        if delay > 0 and now_s - self.idle_since >= delay:
            self._disarm(now_s, "auto-disarm on the floor")

    # -- parameters ---------------------------------------------------------------------------------
    def set_param(self, now_s: float, name: str, value: float) -> bool:
        """False when the parameter is read-only (it keeps its value)."""
        if name in self.readonly:
            self._say(now_s, f"Param write denied ({name})", mavlink2.MAV_SEVERITY_WARNING)
            return False
        kind = self.params[name][1]
        self.params[name][0] = float(value) if kind == REAL32 else int(round(value))
        self.events.append((now_s, f"{name} = {self.params[name][0]}"))
        return True


# -- the vehicle on the wire --------------------------------------------------------------------------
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
    """

    _noun = "virtual vehicle"
    _thread_prefix = "virtual-mavlink"
    _address_format = "udp {host}:{port}"
    _recv_bytes = 4096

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
    ) -> None:
        super().__init__(port, faults=faults, duration_s=duration_s)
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
            result = ap.set_mode(now, ap.mode_name(int(msg.custom_mode)) if self.kind == "ardupilot"
                                 else ap.mode_name((msg.custom_mode >> 16) & 0xFF, (msg.custom_mode >> 24) & 0xFF))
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


# -- the command line ---------------------------------------------------------------------------------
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


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m sim.devices.mavlink",
                                     description="A virtual ArduPilot Copter (or PX4) multirotor on MAVLink 2 over UDP, 127.0.0.1.")
    parser.add_argument("--port", type=int, default=DEFAULT_PORT, help="UDP port it binds (0: any free one); fly it with mavlink:udpout")
    parser.add_argument("--gcs-port", type=int, default=DEFAULT_GCS_PORT, help="UDP port it streams to (fly it with mavlink:udpin)")
    parser.add_argument("--autopilot", choices=("ardupilot", "px4"), default="ardupilot")
    parser.add_argument("--origin-at", type=float, default=0.0, help="its EKF origin is set at this time (s)")
    parser.add_argument("--no-origin", action="store_true", help="never set the EKF origin (no altitude, ever)")
    parser.add_argument("--duration", type=float, default=60.0)
    parser.add_argument("--loss", type=float, default=0.0)
    parser.add_argument("--loss-from", type=float, default=0.0)
    parser.add_argument("--latency-ms", type=float, default=0.0)
    parser.add_argument("--jitter-ms", type=float, default=0.0)
    parser.add_argument("--mute-at", type=float, default=None)
    parser.add_argument("--die-at", type=float, default=None)
    parser.add_argument("--calibration", type=Path, default=None, help="the plant's calibration JSON")
    parser.add_argument("--seed", type=int, default=0)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        calibration = load_calibration(args.calibration) if args.calibration else None
        faults = link_faults_from_args(args)
        vehicle = VirtualMavlinkVehicle(args.port, gcs=(HOST, args.gcs_port), autopilot=args.autopilot, calibration=calibration,
                                        origin_at_s=None if args.no_origin else args.origin_at, faults=faults,
                                        duration_s=args.duration, seed=args.seed)
        vehicle.start()
    except (ValueError, OSError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(f"virtual {args.autopilot} vehicle: fly it with --uri {vehicle.gcs_uri} or {vehicle.uri} "
          f"for {args.duration:g} s (Ctrl-C stops it)", flush=True)
    print(serve_in_foreground(vehicle), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
