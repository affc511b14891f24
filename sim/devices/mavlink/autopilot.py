"""The virtual autopilot, without I/O: ArduPilot Copter's (or PX4's) modes, arming, setpoints, parameters,
failsafes and vertical controller, on the vehicle's clock.

Modes go by the names each autopilot gives them (ArduPilot's GUIDED_NOGPS,
PX4's AUTO.LAND); their numbers are pymavlink's (``mavutil.mode_mapping_acm``
for ArduCopter, ``mavutil.px4_map`` for PX4, whose custom_mode is
main << 16 | sub << 24). What it models, and how, is in the package's
docstring (``sim.devices.mavlink``); the UDP device that puts it on the wire
is ``sim.devices.mavlink.vehicle``. This module never imports ``cfdeploy``.
"""

from __future__ import annotations

import math
from collections import deque

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

SYSTEM_ID, COMPONENT_ID = 1, 1
IDLE_THROTTLE = 0.05  # what armed motors make at idle (MOT_SPIN_ARM), as a fraction of full thrust
LAND_DETECTOR_TRIGGER_S = 1.0  # ArduPilot's LAND_DETECTOR_TRIGGER_SEC
GUID_OPTIONS_RAW_THRUST = 8  # ArduPilot's GUID_OPTIONS bit 3: SET_ATTITUDE_TARGET thrust is raw throttle
LAND_WITH_DELAY_S = 4.0  # ArduPilot's LAND_WITH_DELAY_MS: a failsafe's LAND holds altitude this long before descending
# PX4's NAV_DLL_ACT: what the data link loss failsafe does (2, Return, needs a home position: an altitude plant has none).
PX4_DLL_ACTIONS = {1: "AUTO.LOITER", 2: "AUTO.LAND", 3: "AUTO.LAND", 5: "terminate", 6: "disarm"}

# The modes it flies (any other is refused), by name, with pymavlink's numbers.
_ARDUCOPTER_MODE_NUMBERS = {name: number for number, name in mavutil.mode_mapping_acm.items()}
ARDUPILOT_MODES = {name: _ARDUCOPTER_MODE_NUMBERS[name] for name in ("STABILIZE", "ALT_HOLD", "GUIDED", "LAND", "GUIDED_NOGPS")}
PX4_MODES = {  # name -> (main mode, sub mode); px4_map's names leave out PX4's "AUTO."
    name: tuple(mavutil.px4_map[name.removeprefix("AUTO.")][1:])
    for name in ("MANUAL", "ALTCTL", "POSCTL", "AUTO.LOITER", "AUTO.LAND", "OFFBOARD")
}
REAL32, INT8, INT16, INT32 = (mavlink2.MAV_PARAM_TYPE_REAL32, mavlink2.MAV_PARAM_TYPE_INT8, mavlink2.MAV_PARAM_TYPE_INT16,
                              mavlink2.MAV_PARAM_TYPE_INT32)
ACCEPTED, DENIED, UNSUPPORTED, FAILED, TEMP_REJECTED = (mavlink2.MAV_RESULT_ACCEPTED, mavlink2.MAV_RESULT_DENIED,
                                                        mavlink2.MAV_RESULT_UNSUPPORTED, mavlink2.MAV_RESULT_FAILED,
                                                        mavlink2.MAV_RESULT_TEMPORARILY_REJECTED)


def px4_custom_mode(main: int, sub: int) -> int:
    """PX4's HEARTBEAT custom_mode for (main mode, sub mode)."""
    return (main << 16) | (sub << 24)


def px4_main_sub(custom_mode: int) -> tuple[int, int]:
    """PX4's custom_mode as (main mode, sub mode)."""
    return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF


def _params(autopilot: str, hover_throttle: float) -> dict[str, list]:
    """name -> [value, MAV_PARAM_TYPE] of what the virtual autopilot models."""
    if autopilot == "px4":
        return {
            "MPC_THR_HOVER": [round(hover_throttle, 4), REAL32], "COM_OF_LOSS_T": [1.0, REAL32],
            "COM_OBL_RC_ACT": [1, INT32],  # 1: Altitude mode, 4: Land
            "COM_DISARM_LAND": [2.0, REAL32], "MPC_LAND_SPEED": [0.7, REAL32], "MAV_SYS_ID": [SYSTEM_ID, INT32],
            "NAV_DLL_ACT": [0, INT32], "COM_DL_LOSS_T": [10, INT32],  # 0: no data link loss failsafe (PX4's default)
        }
    return {
        "GUID_OPTIONS": [0, INT32], "GUID_TIMEOUT": [3.0, REAL32], "MOT_THST_HOVER": [round(hover_throttle, 4), REAL32],
        "DISARM_DELAY": [10, INT8], "FS_GCS_ENABLE": [0, INT8], "FS_GCS_TIMEOUT": [5.0, REAL32],
        "WPNAV_SPEED_UP": [250.0, REAL32], "WPNAV_SPEED_DN": [150.0, REAL32], "LAND_SPEED": [50, INT16],
        "MOT_SPOOL_TIME": [0.5, REAL32], "TKOFF_SLEW_TIME": [2.0, REAL32], "TKOFF_THR_MAX": [0.9, REAL32],
        "SYSID_THISMAV": [SYSTEM_ID, INT16], "SYSID_MYGCS": [255, INT16],
    }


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
        self.gcs_lost = False  # the link-loss failsafe has acted (it clears when the GCS heartbeat is back)
        self.land_pause_until = 0.0  # a failsafe's LAND holds altitude until then
        self.spool_s = 0.0  # ArduPilot's take-off: how long the motors have spooled up from ground idle
        self.takeoff_throttle = 0.0  # and the throttle it slews up while the land detector still says landed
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
        return px4_custom_mode(*PX4_MODES[self.mode])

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
        """The mode MAV_CMD_DO_SET_MODE's param2 (and PX4's param3: the sub mode) name; None if it is not one it flies."""
        if self.kind == "ardupilot":
            return next((name for name, number in ARDUPILOT_MODES.items() if number == custom_mode), None)
        return next((name for name, pair in PX4_MODES.items() if pair == (custom_mode, sub_mode)), None)

    def mode_of(self, custom_mode: int) -> str | None:
        """The mode a SET_MODE's custom_mode names (PX4's: main << 16 | sub << 24); None if it is not one it flies."""
        if self.kind == "ardupilot":
            return self.mode_name(custom_mode)
        return self.mode_name(*px4_main_sub(custom_mode))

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
        self.land_pause_until = 0.0  # (only a failsafe's LAND holds first)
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
            self.integrator = self.spool_s = self.takeoff_throttle = 0.0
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
        if not type_mask & mavlink2.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE:  # bit 6: ignore the thrust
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
        if self.armed:
            self._failsafes(now_s, z_est)
        if not self.armed:  # (a failsafe may have disarmed it)
            self.throttle = self.demand = 0.0
            self._detect_landing(now_s, in_contact)
            return
        demand = self._demand(now_s, dt, z_est, vz_est)
        self.demand = demand
        self.throttle = max(self._take_off(dt, demand), IDLE_THROTTLE)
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
            self._gcs_failsafe(now_s)
            return
        if self.mode == "OFFBOARD" and self.setpoint_t is not None and now_s - self.setpoint_t > self.param("COM_OF_LOSS_T"):
            action = int(self.param("COM_OBL_RC_ACT"))
            target = "AUTO.LAND" if action == 4 else "ALTCTL"
            self.failsafes.append((now_s, "offboard_loss"))
            self._say(now_s, f"Failsafe activated: offboard signal lost, {target}", mavlink2.MAV_SEVERITY_CRITICAL)
            self._enter(now_s, target, "offboard lost")
        self._data_link_failsafe(now_s)

    def _link_lost(self, now_s: float, enable: str, timeout: str) -> bool:
        """The ground station's heartbeat, once heard, missing for longer than ``timeout`` while ``enable`` is set;
        True once per loss (it clears when the heartbeat is back)."""
        if self.param(enable) == 0 or self.gcs_heartbeat_t is None:
            return False
        lost = now_s - self.gcs_heartbeat_t > self.param(timeout)
        if not lost and self.gcs_lost:
            self.gcs_lost = False
            self._say(now_s, "GCS Failsafe Cleared" if self.kind == "ardupilot" else "Data link regained")
        if not lost or self.gcs_lost:
            return False
        self.gcs_lost = True
        return True

    def _gcs_failsafe(self, now_s: float) -> None:
        """ArduCopter's GCS failsafe (failsafe_gcs_on_event): disarm if landed, carry on if already landing, else LAND
        after a 4 s hold (every FS_GCS_ENABLE value but 5 tries RTL, SmartRTL or Brake first; each needs a position)."""
        if not self._link_lost(now_s, "FS_GCS_ENABLE", "FS_GCS_TIMEOUT"):
            return
        self.failsafes.append((now_s, "gcs"))
        if self.land_complete:
            self._say(now_s, "GCS Failsafe - Disarming", mavlink2.MAV_SEVERITY_WARNING)
            self._disarm(now_s, "GCS failsafe")
            return
        self._say(now_s, "GCS Failsafe", mavlink2.MAV_SEVERITY_WARNING)
        if self.mode != "LAND":  # (already landing: it lands on)
            self._enter(now_s, "LAND", "GCS failsafe")
            self.land_pause_until = now_s + LAND_WITH_DELAY_S

    def _data_link_failsafe(self, now_s: float) -> None:
        """PX4's data link loss failsafe: NAV_DLL_ACT after COM_DL_LOSS_T without the ground station's heartbeat."""
        if not self._link_lost(now_s, "NAV_DLL_ACT", "COM_DL_LOSS_T"):
            return
        action = PX4_DLL_ACTIONS.get(int(self.param("NAV_DLL_ACT")), "AUTO.LAND")
        self.failsafes.append((now_s, "data_link_loss"))
        self._say(now_s, f"Failsafe activated: no connection to ground control station, {action}", mavlink2.MAV_SEVERITY_CRITICAL)
        if action in ("terminate", "disarm") or self.land_complete:
            self._disarm(now_s, "data link loss")  # terminate and disarm cut the motors, in the air too
        elif self.mode != action:
            self._enter(now_s, action, "data link lost")

    def _demand(self, now_s: float, dt: float, z: float, vz: float) -> float:
        mode = self.mode
        if mode == "GUIDED_NOGPS":
            if self.setpoint_t is None or self.timed_out:
                return self._climb(0.0, dt, z, vz)
            if int(self.param("GUID_OPTIONS")) & GUID_OPTIONS_RAW_THRUST:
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
            return self._climb(0.0 if now_s < self.land_pause_until else -speed, dt, z, vz)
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

    def _take_off(self, dt: float, demand: float) -> float:
        """The motors' output for ``demand`` while the land detector says landed: ArduPilot's take-off.

        The motors spool up from ground idle over MOT_SPOOL_TIME (output idle meanwhile), then the
        throttle slews up at 1 / TKOFF_SLEW_TIME per second, at most TKOFF_THR_MAX, until the vehicle
        lifts (the land detector then says in the air) and the demand goes through as it is: for a second
        or two after the throttle rises the altitude does not move. Once in the air (and on PX4) the demand
        is the output. Nothing asked (idle or less) puts it back to ground idle.
        """
        if self.kind != "ardupilot" or not self.land_complete:
            return demand
        if demand <= IDLE_THROTTLE:
            self.spool_s, self.takeoff_throttle = 0.0, 0.0
            return demand
        if self.spool_s < self.param("MOT_SPOOL_TIME"):
            self.spool_s += dt
            return 0.0
        slew_s = max(self.param("TKOFF_SLEW_TIME"), 1e-3)
        self.takeoff_throttle = min(max(self.takeoff_throttle, IDLE_THROTTLE) + dt / slew_s, self.param("TKOFF_THR_MAX"))
        return min(demand, self.takeoff_throttle)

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
            self.takeoff_throttle = self.throttle  # a take-off from here slews up from what the motors make now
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
