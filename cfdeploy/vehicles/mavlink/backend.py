"""The MAVLink backend: a PX4 or ArduPilot multirotor, through pymavlink, as a flight backend.

It owns the link and nothing else, like the cflib backend: the flight loop
(``cfdeploy.session.flight_loop``) owns time and the safety machine owns every decision.
``--uri mavlink:<pymavlink connection string>`` selects it (``udpin:HOST:PORT``,
``udpout:HOST:PORT``, ``tcp:HOST:PORT``, ``tcpin:HOST:PORT``, or a serial device
``/dev/ttyACM0[,BAUD]``); the string is checked before anything is opened
(``cfdeploy.vehicles.mavlink.uri``). The connection is opened by
``cfdeploy.vehicles.mavlink.connection``; the link's receive thread and what
it keeps are ``cfdeploy.vehicles.mavlink.link``; how ``safe_stop`` leaves the
vehicle is ``cfdeploy.vehicles.mavlink.leaving``; what differs between the
autopilots is ``cfdeploy.vehicles.mavlink.autopilots``.

What it does, in order (docs/mavlink.md has the why of each step):

- ``open``: the connection under its own deadline (``connect_timeout_s``); a
  receive thread that stamps every message on the loop's clock; our own GCS
  HEARTBEAT at 5 Hz; the vehicle's HEARTBEAT, which says the autopilot (PX4 or
  ArduPilot; anything else is refused) and the frame (a multirotor, or refused);
  AUTOPILOT_VERSION; the parameters it needs (ArduPilot: GUID_OPTIONS,
  MOT_THST_HOVER, GUID_TIMEOUT...; PX4: MPC_THR_HOVER, COM_OF_LOSS_T...), the
  autopilot's hover throttle checked against the calibration's;
  LOCAL_POSITION_NED and GLOBAL_POSITION_INT at the loop rate, SYS_STATUS,
  ATTITUDE and EXTENDED_SYS_STATE slower, with MAV_CMD_SET_MESSAGE_INTERVAL.
  Then it waits for a fresh altitude, saying what it waits for: the loop never
  closes on one that has not arrived, and a vehicle that sends none within the
  connect timeout (ArduPilot sends no LOCAL_POSITION_NED before its EKF origin
  is set, about 40 s after boot in SITL, and zeros in GLOBAL_POSITION_INT) is
  refused with one line, before anything is changed on it. Only then is it set
  up for thrust control, each parameter verified by reading it back (refused in
  one line if one does not take): its setpoint timeout (GUID_TIMEOUT, PX4's
  COM_OF_LOSS_T) down to 0.5 s for the flight, since until it runs out the
  autopilot keeps the last throttle of a host that died; its own link-loss
  failsafe on, landing within 5 s of losing our heartbeat (FS_GCS_ENABLE 5 and
  FS_GCS_TIMEOUT, PX4's NAV_DLL_ACT 3 and COM_DL_LOSS_T); ArduPilot gets GUID_OPTIONS bit 3 (raw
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
  COM_OF_LOSS_T: PX4's offboard-loss action), then its link-loss failsafe.
- ``link_alive`` (in every ``read``'s telemetry): no socket error, the autopilot still in our mode (a mode the
  pilot or a failsafe picked ends our control), and the newest altitude at most
  ``watchdog_s`` old. Each LOCAL_POSITION_NED is a sample only if its
  time_boot_ms is newer than the last one's (a repeat is not fresh).
  ``lost_reason`` says why, and what the autopilot's own failsafes do now.
- ``emergency_stop`` (the machine's motors-off failsafe) never cuts the motors
  of a MAVLink vehicle in the air: on the ground it disarms; in the air it hands
  the vehicle to the autopilot (mode LAND, its own landing on its own
  estimate); with no link nothing arrives, and the autopilot's setpoint timeout
  and link-loss failsafe act. After the pilot or a failsafe took the vehicle,
  it sends nothing.
- ``disarm`` (the machine's DISARMED, on the floor) and ``safe_stop`` (every
  exit): disarm only on the ground, retrying while the autopilot's land detector
  settles; possibly airborne (an exception in the loop), LAND; no link, leave
  it to the autopilot's failsafe. On the ground and disarmed, the parameters it
  changed and the mode are put back as they were (retried: a lossy link);
  whatever was not put back is an event (``parameter_restore_failed``,
  ``mode_restore_failed``), whatever the path out.

Sends come from the loop's thread (setpoints) and the receive thread
(heartbeat, time sync, pre-stream) under one lock; nothing the loop calls
waits on the link, except ``arm`` and ``safe_stop``, outside the ticks. What
it did and what it saw the autopilot do are ``events`` (``Event``; the kinds
are ``cfdeploy.vehicles.mavlink.events``).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from typing import Any

from cfdeploy.runtime.errors import BadInput
from cfdeploy.runtime.events import Event
from cfdeploy.runtime.telemetry import Telemetry
from cfdeploy.vehicles.mavlink import description
from cfdeploy.vehicles.mavlink import events as kinds
from cfdeploy.vehicles.mavlink.autopilots import AUTOPILOTS, PX4, AutopilotProfile, mode_name
from cfdeploy.vehicles.mavlink.calibration import MavlinkCalibration
from cfdeploy.vehicles.mavlink.connection import open_connection
from cfdeploy.vehicles.mavlink.leaving import leave_safe
from cfdeploy.vehicles.mavlink.link import Heartbeat, Link
from cfdeploy.vehicles.mavlink.protocol import TYPE_MASK_ATTITUDE_THRUST, mavlink, result_name
from cfdeploy.vehicles.mavlink.setup import ModeWatch, VehicleSetup
from cfdeploy.vehicles.mavlink.uri import parse_connection

PRESTREAM_PERIOD_S = 0.05  # 20 Hz: PX4 wants more than 2 Hz
PX4_PRESTREAM_S = 1.1  # PX4 switches to OFFBOARD only after a second of setpoints
CONFIRM_TIMEOUT_S = 2.0  # for a HEARTBEAT to confirm armed / disarmed
# |the autopilot's hover throttle / the calibration's - 1| allowed: the take-off finds the hover the vehicle has
# (docs/safety.md, "The take-off"), as far off as the study's own Crazyflie is from its default calibration (35 %);
# further, the calibration is of another vehicle (its mass and maximum thrust too).
HOVER_TOLERANCE = 0.4


@dataclass
class Control:
    """What the backend has done with the vehicle since arming: what ``emergency_stop`` and ``safe_stop`` go by."""

    armed_by_us: bool = False
    thrust_sent: bool = False  # a positive throttle since arming: the vehicle may be in the air
    disarm_requested: bool = False  # the machine said: on the floor, disarm
    handed_over: bool = False  # emergency stop: no more setpoints, the autopilot decides
    attitude: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)  # the setpoints' quaternion (w, x, y, z)


@dataclass
class Prestream:
    """Zero-thrust setpoints from the receive thread, from set-up until the loop's first ``apply``."""

    on: bool = False
    t0: float | None = None  # when it started, on the loop's clock
    next_s: float = 0.0


class MavlinkBackend:
    """A MAVLink multirotor through pymavlink. ``apply(thrust_n, now)`` takes TOTAL thrust in newtons.

    Parameters
    ----------
    uri : mavlink:<pymavlink connection string> (checked before anything is opened).
    calibration : the vehicle's thrust calibration (``MavlinkCalibration``).
    clock : the loop's clock (``now()`` in seconds); every message is stamped on it.
    connect_timeout_s : the HEARTBEAT and the first fresh altitude must come within this.
    rate_hz : the loop's rate: LOCAL_POSITION_NED and GLOBAL_POSITION_INT are asked for at it.
    watchdog_s : ``link_alive`` turns False when the newest altitude is older than this.
    hover_tolerance : refuse when the autopilot's hover throttle and the calibration's differ by more than this share of the calibration's.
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
        self.link = Link(clock, self.watchdog_s, calibration.battery_cells, on_heartbeat=self._on_heartbeat,
                         on_tick=self._on_tick)
        self.watch = ModeWatch()
        self.setup = VehicleSetup(self.link, self.uri, calibration, self.watch, self.record_event,
                                  connect_timeout_s=self.connect_timeout_s, hover_tolerance=self.hover_tolerance)
        self.control = Control()
        self.prestream = Prestream()
        self.events: list[Event] = []
        self.last_cmd = 0.0
        self.setpoints_sent = 0
        self._opened = False
        self._stopped = False
        self._closed = False

    # -- what the loop waits on (the link's) ---------------------------------------------------------
    @property
    def sample(self) -> Any:
        return self.link.sample

    @property
    def lost_reason(self) -> str | None:
        """Why the link counts as lost, and what the autopilot's own failsafes do now (None while it does not)."""
        link = self.link
        reason = link.lost_reason
        if reason is not None and self.watch.left is not None:
            return reason  # the pilot or a failsafe has the vehicle
        if reason is None:
            sample = link.sample
            if sample is None or self.clock.now() - sample.t_s <= self.watchdog_s:
                return None
            reason = f"no altitude for {(self.clock.now() - sample.t_s) * 1e3:.0f} ms"
        return f"{reason}; the setpoints stop, and the autopilot's own failsafes act: {self.setup.failsafes()}"

    def wait_for_sample(self, after_seq: int, until_s: float) -> bool:
        return self.link.wait_for_sample(after_seq, until_s)

    def link_alive(self, now: float) -> bool:
        return self.link.link_alive(now)

    def own_failsafe(self, timeout_s: float = 0.5) -> str | None:
        """None: this backend cannot tell (its ``lost_reason`` names what the autopilot's own failsafes do)."""
        return None

    # -- small helpers -------------------------------------------------------------------------
    @property
    def profile(self) -> AutopilotProfile | None:
        """PX4's or ArduPilot's, once the vehicle's HEARTBEAT said which."""
        return self.setup.profile

    @property
    def autopilot(self) -> str | None:
        return self.profile.name if self.profile is not None else None

    def record_event(self, kind: str, reason: str, action: str) -> None:
        self.events.append(Event(self.clock.now(), kind, reason, action))

    # -- connecting ------------------------------------------------------------------------------
    def open(self) -> None:
        deadline = time.monotonic() + self.connect_timeout_s
        link = self.link
        try:
            link.start(open_connection(self.connection, deadline, self.connect_timeout_s))
            setup = self.setup
            setup.wait_for_heartbeat(deadline)
            setup.identify()
            setup.request_version()
            setup.read_parameters()
            setup.check_hover()
            setup.request_streams(self.rate_hz)
            setup.wait_for_altitude(deadline)
            setup.set_up_thrust_control()
            self.prestream.t0 = self.clock.now()
            self.prestream.on = True
            self._opened = True
        except BaseException:
            self.setup.restore()
            self.close()
            raise

    # -- what the receive thread calls ---------------------------------------------------------------
    def _on_heartbeat(self, previous: Heartbeat | None, hb: Heartbeat, now: float) -> str | None:
        """Each HEARTBEAT of the vehicle, under the link's lock: what the autopilot did, and whether our control
        ended (the reason the link now counts as lost, or None)."""
        autopilot = AUTOPILOTS.get(hb.autopilot)
        if previous is not None and previous.armed != hb.armed:
            kind, said = (kinds.AUTOPILOT_ARMED, "armed") if hb.armed else (kinds.AUTOPILOT_DISARMED, "disarmed")
            self.events.append(Event(now, kind, f"the autopilot reports {said}", "none"))
        if previous is not None and previous.custom_mode != hb.custom_mode:
            self.events.append(Event(now, kinds.AUTOPILOT_MODE, f"the autopilot reports mode {mode_name(autopilot, hb.custom_mode)}",
                                     "none"))
        watch, control, lost = self.watch, self.control, None
        if watch.control_mode is not None:
            if hb.custom_mode == watch.control_mode:
                watch.confirmed = True
            elif watch.confirmed and watch.left is None:
                watch.left = lost = (
                    f"the autopilot left {mode_name(autopilot, watch.control_mode)} for {mode_name(autopilot, hb.custom_mode)} "
                    "(a failsafe or the pilot took over)"
                )
        if (control.armed_by_us and previous is not None and previous.armed and not hb.armed
                and not control.disarm_requested and not control.handed_over and watch.left is None):
            watch.left = lost = "the autopilot disarmed on its own"
        return lost

    def _on_tick(self, now: float) -> None:
        prestream = self.prestream
        if prestream.on and not self.control.handed_over and now >= prestream.next_s:
            prestream.next_s = now + PRESTREAM_PERIOD_S
            self.send_setpoint(0.0, now)

    # -- what the loop uses --------------------------------------------------------------------------
    def read(self, now: float) -> Telemetry | None:
        """The newest altitude, the battery per cell where SYS_STATUS gave it (the safety limits are a LiPo cell's),
        and the link's state at ``now``: alive, and else why not. The uplink's age and the round trip it cannot tell."""
        sample = self.link.sample
        if sample is None:
            return None
        alive = self.link.link_alive(now)
        return replace(sample, vbat_v=self.link.report.vbat_cell_v).with_link(alive, None if alive else self.lost_reason)

    def arm(self, now: float) -> None:
        """Switch PX4 to OFFBOARD (after a second of setpoints) and arm; BadInput when the autopilot refuses."""
        profile, link = self.profile, self.link
        if profile.name == PX4:
            waited = self.clock.now() - (self.prestream.t0 or 0.0)
            if waited < PX4_PRESTREAM_S:
                time.sleep(PX4_PRESTREAM_S - waited)
            self.setup.set_mode(profile.control_mode)
        yaw = link.report.yaw_rad if link.report.yaw_rad is not None else 0.0
        self.control.attitude = (math.cos(yaw / 2.0), 0.0, 0.0, math.sin(yaw / 2.0))  # level, at the heading it has now
        t0 = self.clock.now()
        result = link.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, 0.0)
        if result != mavlink.MAV_RESULT_ACCEPTED:
            raise BadInput(f"{self.setup.label()} refused to arm: {result_name(result)}{link.recent_statustext(t0 - 0.5)}")
        self.control.armed_by_us = True
        link.request_heartbeat()
        if not link.wait_armed(True, time.monotonic() + CONFIRM_TIMEOUT_S, t0):
            raise BadInput(f"{self.setup.label()} accepted the arm command but its HEARTBEAT never said armed")
        with link.cond:
            left = self.watch.left
        if left is not None:
            raise BadInput(f"{self.setup.label()}: {left} while arming")
        self.record_event(kinds.ARMED, f"armed in {profile.control_mode}; heading {math.degrees(yaw):.1f} deg held level", "arm")

    def send_setpoint(self, throttle: float, now: float) -> None:
        target = self.link.target
        if target is None:
            return
        if self.link.send("set_attitude_target_send", int(now * 1000.0) & 0xFFFFFFFF, target[0], target[1],
                          TYPE_MASK_ATTITUDE_THRUST, self.control.attitude, 0.0, 0.0, 0.0, float(throttle)):
            self.setpoints_sent += 1

    def thrust_cmd(self, thrust_n: float) -> float:
        """Total thrust (N) as normalised throttle, within [0, 1]."""
        return self.calibration.throttle(thrust_n)

    def apply(self, u: float, now: float) -> None:
        """Send total thrust ``u`` (N) as one SET_ATTITUDE_TARGET (throttle through the calibration)."""
        throttle = self.thrust_cmd(u)
        self.last_cmd = throttle
        self.prestream.on = False  # the loop streams from now on; if it stops, the autopilot's timeout acts
        if self.control.handed_over or self.link.conn is None:
            return
        if throttle > 0.0:
            self.control.thrust_sent = True
        self.send_setpoint(throttle, now)

    def ask_disarm(self) -> None:
        """MAV_CMD_COMPONENT_ARM_DISARM 0, its ACK not awaited. Never forced (21196): that cuts the motors in the air."""
        self.link.send_command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0.0)

    def _ask_land(self) -> None:
        """The profile's landing mode, its ACK not awaited."""
        self.link.send_command(mavlink.MAV_CMD_DO_SET_MODE, *self.profile.mode_params(self.profile.land_mode))

    def disarm(self, now: float) -> None:
        """The machine says the vehicle is on the floor: ask to disarm (``safe_stop`` makes sure)."""
        control = self.control
        control.disarm_requested = True
        if self.link.target is not None and control.armed_by_us and not control.handed_over:
            self.ask_disarm()

    def emergency_stop(self) -> None:
        """Never a motor cut in the air: on the ground disarm, in the air hand over to the autopilot's LAND."""
        control = self.control
        if control.handed_over:
            return
        control.handed_over = True
        self.prestream.on = False
        with self.link.cond:
            left = self.watch.left
            self.watch.control_mode = None  # mode changes from here on are the autopilot's
        if left is not None or not control.armed_by_us:
            if left is not None:
                self.record_event(kinds.EMERGENCY_STOP, f"emergency stop: nothing sent, {left}", "none")
            return
        if not control.thrust_sent:
            self.ask_disarm()
            self.record_event(kinds.EMERGENCY_STOP, "emergency stop on the ground: disarm asked", "disarm")
            return
        self._ask_land()
        self.record_event(
            kinds.EMERGENCY_STOP,
            f"emergency stop in the air: setpoints stopped, {self.profile.land_mode} asked (if it does not arrive, "
            "its own failsafes act)",
            "land",
        )

    # -- leaving ----------------------------------------------------------------------------------
    def safe_stop(self) -> None:
        """Leave the vehicle safe (idempotent): disarmed on the ground, landing in the air, or to its own failsafe;
        then what was changed on it put back where it can be, and what cannot be recorded."""
        if self._stopped:
            return
        self._stopped = True
        self.prestream.on = False
        if self.link.conn is None or self.profile is None:
            return
        try:
            leave_safe(self)
        finally:
            self.setup.restore()

    def close(self) -> None:
        """Stop the receive thread and close the connection. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self.link.close()

    # -- what the run directory records (description) -------------------------------------------------
    def not_restored(self) -> list[str]:
        """What this flight changed on the autopilot and could not put back (a parameter, the mode), in words."""
        return [e.reason for e in self.events if e.kind in kinds.NOT_RESTORED_KINDS]

    def link_figures(self) -> dict[str, Any]:
        """metrics.json's link figures: altitude samples received and lost, MAVLink sequence gaps, round trip, events."""
        return description.link_figures(self)

    def describe(self) -> dict[str, Any]:
        """manifest.json's backend section: the autopilot, the control, the parameters read and changed."""
        return description.backend_description(self)
