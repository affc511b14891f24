"""Setting a MAVLink vehicle up for thrust control, and putting it back: ``MavlinkBackend.open``'s steps.

In order (docs/mavlink.md, "Connecting, and the trap it refuses"):
``wait_for_heartbeat``, ``identify`` (PX4 or ArduPilot, and a multirotor),
``request_version``, ``read_parameters`` (the hover throttle checked against
the calibration's by ``check_hover``), ``request_streams``,
``wait_for_altitude`` (an ArduPilot sends none until its EKF origin is set,
which takes SITL about 40 s after boot: it waits, saying so, up to the connect
timeout; an armable vehicle that sends no altitude by then is refused before
anything is changed on it), then ``set_up_thrust_control``: the setpoint
timeout down to 0.5 s, the autopilot's own link-loss failsafe on (it lands
within 5 s of losing our heartbeat) and, on ArduPilot, GUID_OPTIONS bit 3 and
GUIDED_NOGPS, each parameter read back. ``restore`` puts the parameters and
the mode back once the vehicle is disarmed on the ground, each retried for up
to 5 s (a lossy link); whatever it could not put back is recorded, with why.

What it waits for is logged (``logging``, logger ``cfdeploy.vehicles.mavlink``,
level INFO, once a second): ``cfdeploy fly`` shows it on its progress line.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from cfdeploy.runtime.errors import BadInput
from cfdeploy.vehicles.mavlink import events as kinds
from cfdeploy.vehicles.mavlink.autopilots import ARDUPILOT, AUTOPILOTS, PROFILES, PX4, AutopilotProfile, mode_name
from cfdeploy.vehicles.mavlink.calibration import MavlinkCalibration
from cfdeploy.vehicles.mavlink.link import REPLY_TIMEOUT_S, RETRIES, Heartbeat, Link
from cfdeploy.vehicles.mavlink.protocol import MULTIROTOR_TYPES, mavlink, result_name

GUID_OPTIONS_RAW_THRUST = 8  # ArduPilot's GUID_OPTIONS bit 3: SET_ATTITUDE_TARGET thrust is raw throttle
# The autopilot's setpoint timeout for the flight (GUID_TIMEOUT, COM_OF_LOSS_T; put back after): until it runs out the
# autopilot keeps the last throttle, so a host that dies mid-climb climbs on for that long (3 s by ArduPilot's default).
# 0.5 s is 50 missed setpoints at 100 Hz, never jitter; the keepalive's role on a Crazyflie.
SETPOINT_TIMEOUT_S = 0.5
# The autopilot's link-loss failsafe for the flight (FS_GCS_TIMEOUT, COM_DL_LOSS_T; put back after): how long it holds
# altitude without our heartbeat before it lands. At most 5 s: ArduPilot's default, and the least PX4 takes. Our
# heartbeat goes out at 5 Hz (the link's), so even at 30 % loss 25 missed in a row never happen by chance.
LINK_LOSS_TIMEOUT_S = 5.0
RESTORE_RETRIES = 20  # putting a parameter or the mode back: 20 x 0.5 s, for a lossy link (at 30 % loss each way
# a request and its answer both arrive half the time: 20 tries all fail once in a million, 10 once in a thousand)
STATUS_PERIOD_S = 1.0  # how often a wait says what it waits for

log = logging.getLogger("cfdeploy.vehicles.mavlink")


@dataclass
class ModeWatch:
    """The mode thrust control runs in and whether the autopilot left it; under the link's lock (the receive
    thread watches every HEARTBEAT)."""

    control_mode: int | None = None  # custom_mode we fly in, once the autopilot accepted it
    confirmed: bool = False  # a HEARTBEAT showed it
    left: str | None = None  # why our control ended: a mode the pilot or a failsafe picked, or a disarm of its own


class VehicleSetup:
    """What ``open`` read and changed on the vehicle: for the manifest, and to put it back after.

    Parameters
    ----------
    link : the link to the vehicle (its HEARTBEAT already in).
    uri : the checked ``mavlink:`` URI, for the lines that refuse.
    calibration : the vehicle's thrust calibration (its hover throttle is checked against the autopilot's).
    watch : the mode watch the receive thread keeps (set here when the control mode is entered).
    record : ``record(kind, reason, action)`` notes an event (``cfdeploy.vehicles.mavlink.events``).
    connect_timeout_s, hover_tolerance : as ``MavlinkBackend`` takes them.
    """

    def __init__(self, link: Link, uri: str, calibration: MavlinkCalibration, watch: ModeWatch,
                 record: Callable[[str, str, str], None], *, connect_timeout_s: float, hover_tolerance: float) -> None:
        self.link = link
        self.uri = uri
        self.calibration = calibration
        self.watch = watch
        self.record = record
        self.connect_timeout_s = connect_timeout_s
        self.hover_tolerance = hover_tolerance
        self.profile: AutopilotProfile | None = None
        self.parameters: dict[str, float] = {}
        self.parameter_changes: dict[str, dict[str, Any]] = {}
        self.message_intervals: dict[str, dict[str, Any]] = {}
        self.at_connect: Heartbeat | None = None  # the vehicle's HEARTBEAT when it was identified: the mode to put back
        self.mode_changed = False  # the mode was changed for the flight (and is put back)
        self.mode_restore: str | None = None  # how putting the mode back ended, once tried: "restored" or why not

    def label(self) -> str:
        """The vehicle in words, for a line: "ArduPilot 4.5.7 at mavlink:...". """
        version = self.link.version.get("flight_sw_version")
        name = self.profile.name if self.profile is not None else None
        return f"{name or 'the vehicle'}{' ' + version if version else ''} at {self.uri}"

    def failsafes(self) -> str:
        """What the autopilot's own failsafes do once nothing reaches it, in words, with this flight's values."""
        return self.profile.failsafes(self.parameters) if self.profile is not None else "its own failsafes act"

    def _wait_saying(self, done: Callable[[], bool], deadline: float, what: Callable[[], str]) -> bool:
        """Wait for ``done`` until ``deadline`` (monotonic), saying ``what()`` it waits for once a second; ``done()``."""
        link = self.link
        while not link.wait(done, min(deadline, time.monotonic() + STATUS_PERIOD_S)):
            if time.monotonic() >= deadline or link.socket_error:
                return done()
            waited = self.connect_timeout_s - (deadline - time.monotonic())
            log.info("waiting %.0f of %g s for %s", waited, self.connect_timeout_s, what())
        return True

    # -- the steps, in order --------------------------------------------------------------------------
    def wait_for_heartbeat(self, deadline: float) -> None:
        link = self.link
        if not self._wait_saying(lambda: link.heartbeat is not None, deadline, lambda: f"a HEARTBEAT at {self.uri}"):
            why = f": {link.socket_error}" if link.socket_error else f" within {self.connect_timeout_s:g} s (no HEARTBEAT from an autopilot)"
            raise BadInput(f"no vehicle answered at {self.uri}{why}")

    def identify(self) -> None:
        hb = self.link.heartbeat
        assert hb is not None
        name = AUTOPILOTS.get(hb.autopilot)
        if name is None:
            raise BadInput(f"the vehicle at {self.uri} runs autopilot {hb.autopilot} (MAV_AUTOPILOT); cfdeploy flies PX4 and ArduPilot")
        if hb.vehicle_type not in MULTIROTOR_TYPES:
            raise BadInput(
                f"the {name} vehicle at {self.uri} is MAV_TYPE {hb.vehicle_type}, not a multirotor: an altitude thrust policy needs one"
            )
        self.profile = PROFILES[name]
        self.link.ints_bytewise = name == PX4
        self.at_connect = hb

    def request_version(self) -> None:
        self.link.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, retries=1)
        self.link.wait(lambda: bool(self.link.version), time.monotonic() + REPLY_TIMEOUT_S)  # older firmware may not answer

    def read_parameters(self) -> None:
        profile = self.profile
        for name in (*profile.required_params, *profile.optional_params):
            value = self.link.read_param(name)
            if value is not None:
                self.parameters[name] = value
            elif name in profile.required_params:
                raise BadInput(
                    f"{self.label()} did not answer for parameter {name} within {RETRIES * REPLY_TIMEOUT_S:g} s: "
                    f"is it {'ArduPilot Copter 4.0 or later' if profile.name == ARDUPILOT else 'PX4 1.13 or later'}?"
                )

    def check_hover(self) -> None:
        name = self.profile.hover_param
        hover = self.parameters[name]
        expected = self.calibration.hover_throttle
        if not (math.isfinite(hover) and abs(hover / expected - 1.0) <= self.hover_tolerance):
            raise BadInput(
                f"--calibration {self.calibration.name}: its hover throttle {expected:.3f} and the autopilot's "
                f"{name} = {hover:.3f} differ by more than {100 * self.hover_tolerance:g} %: fly with a calibration of this vehicle"
            )

    def request_streams(self, rate_hz: float) -> None:
        fast_us = 1e6 / rate_hz
        wanted = {
            "LOCAL_POSITION_NED": (mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, fast_us),
            "GLOBAL_POSITION_INT": (mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, fast_us),
            "SYS_STATUS": (mavlink.MAVLINK_MSG_ID_SYS_STATUS, 200_000.0),
            "ATTITUDE": (mavlink.MAVLINK_MSG_ID_ATTITUDE, 100_000.0),
            "EXTENDED_SYS_STATE": (mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 200_000.0),
        }
        for name, (msg_id, interval_us) in wanted.items():
            result = self.link.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, interval_us)
            self.message_intervals[name] = {"interval_us": interval_us, "result": result_name(result)}

    def wait_for_altitude(self, deadline: float) -> None:
        """The trap: an armable vehicle with no altitude. Nothing has been changed on it yet."""
        link = self.link
        until = max(deadline, time.monotonic() + 0.5)

        def what() -> str:
            name = self.profile.name
            if link.sample is not None:
                return f"{name}'s battery voltage (SYS_STATUS)"
            return f"{name}'s {'EKF origin' if name == ARDUPILOT else 'altitude'} (no LOCAL_POSITION_NED yet)"

        if self._wait_saying(lambda: link.sample is not None and link.report.vbat_cell_v is not None, until, what) or link.sample is not None:
            return
        if link.socket_error:
            raise BadInput(f"{self.uri}: {link.socket_error}")
        hint = ""
        if self.profile.name == ARDUPILOT:
            hint = " (ArduPilot sends none until its EKF origin is set: wait for the EKF, or set the origin from a ground station)"
        if link.report.global_alt is not None:
            hint += f"; its GLOBAL_POSITION_INT says relative_alt {link.report.global_alt[1]:g} m, which is not an estimate to fly on"
        raise BadInput(
            f"{self.label()} is up but sent no altitude within {self.connect_timeout_s:g} s: no LOCAL_POSITION_NED{hint}; "
            "refusing to take off without a fresh altitude"
        )

    def set_up_thrust_control(self) -> None:
        profile = self.profile
        timeout = self.parameters[profile.timeout_param]
        if not timeout <= SETPOINT_TIMEOUT_S:
            self.set_verified(profile.timeout_param, SETPOINT_TIMEOUT_S,
                              "its own failsafe would keep the last throttle that long after the host stops")
        if self.parameters[profile.link_loss_param] != profile.link_loss_land:
            self.set_verified(profile.link_loss_param, float(profile.link_loss_land),
                              "without its link-loss failsafe a vehicle that loses the link hovers until its battery is flat")
        if not self.parameters[profile.link_loss_timeout_param] <= LINK_LOSS_TIMEOUT_S:
            self.set_verified(profile.link_loss_timeout_param, LINK_LOSS_TIMEOUT_S,
                              "its link-loss failsafe would leave a vehicle that lost the link hovering that long")
        if profile.name == ARDUPILOT:
            old = int(self.parameters["GUID_OPTIONS"])
            self.set_verified("GUID_OPTIONS", float(old | GUID_OPTIONS_RAW_THRUST),
                              "without bit 3 its SET_ATTITUDE_TARGET thrust is a climb rate, not a throttle")
            self.set_mode(profile.control_mode)
        # PX4 switches to OFFBOARD in arm(), after a second of setpoints.

    def set_verified(self, name: str, value: float, why: str) -> None:
        """PARAM_SET, then read it back; BadInput if it did not take. Put back by ``restore``."""
        old = self.parameters[name]
        if value == old:
            self.parameter_changes[name] = {"was": old, "set": value, "changed": False}
            return
        self.parameter_changes[name] = {"was": old, "set": value, "changed": True, "verified": False}
        self.link.set_param(name, value)
        readback = self.link.read_param(name, fresh=True)
        if readback is None or abs(readback - value) > 1e-4 * max(1.0, abs(value)):
            said = "nothing" if readback is None else f"{readback:g}"
            raise BadInput(f"{self.label()} did not take {name} = {value:g} (it reads back {said}): {why}; refusing to fly")
        self.parameters[name] = readback
        self.parameter_changes[name]["verified"] = True
        self.record(kinds.PARAMETER_SET, f"{name} {old:g} -> {value:g}, read back", "set_param")

    def set_mode(self, mode: str) -> None:
        """The mode thrust control runs in, from here on watched; BadInput when the autopilot refuses."""
        link = self.link
        t0 = link.clock.now()
        result = link.command(mavlink.MAV_CMD_DO_SET_MODE, *self.profile.mode_params(mode))
        if result != mavlink.MAV_RESULT_ACCEPTED:
            raise BadInput(f"{self.label()} refused mode {mode}: {result_name(result)}{link.recent_statustext(t0)}")
        with link.cond:
            self.watch.control_mode = self.profile.custom_mode(mode)
            hb = link.heartbeat
            self.watch.confirmed = hb is not None and hb.custom_mode == self.watch.control_mode
        self.mode_changed = True
        self.record(kinds.MODE_SET, f"mode {mode}", "set_mode")

    # -- putting it back ------------------------------------------------------------------------------
    def restore(self) -> None:
        """The parameters it changed and the mode back as they were, once the vehicle is disarmed on the ground
        (each retried for up to 10 s); what it cannot put back is recorded once, with why. Idempotent."""
        link = self.link
        for name, change in self.parameter_changes.items():
            if not change.get("changed") or "restored" in change:
                continue
            why, was = self._why_not_now(), change["was"]
            readback = None if why else link.set_param(name, float(was), retries=RESTORE_RETRIES)
            change["restored"] = readback is not None and abs(readback - was) <= 1e-4 * max(1.0, abs(was))
            if change["restored"]:
                self.record(kinds.PARAMETER_RESTORED, f"{name} back to {was:g}", "set_param")
            else:
                said = why or ("no answer" if readback is None else f"it reads back {readback:g}")
                self.record(kinds.PARAMETER_RESTORE_FAILED, f"{name} stays {change['set']:g}, not put back to {was:g} ({said})",
                            "set_param")
        first = self.at_connect
        if self.mode_changed and first is not None and self.mode_restore is None:
            self._restore_mode(first.custom_mode, self._why_not_now())

    def _why_not_now(self) -> str | None:
        """Why nothing can be put back now (None: it can be tried)."""
        link = self.link
        if link.conn is None or link.target is None or not link.lives():
            return "no link"
        if link.heartbeat is not None and link.heartbeat.armed:
            return "still armed: left to its autopilot"
        return None

    def _restore_mode(self, custom_mode: int, why: str | None) -> None:
        link, profile = self.link, self.profile
        with link.cond:
            self.watch.control_mode = None
        previous = mode_name(profile.name, custom_mode)
        result = None
        if why is None:
            t0 = link.clock.now()
            result = link.command(mavlink.MAV_CMD_DO_SET_MODE, *profile.set_mode_params(custom_mode), retries=RESTORE_RETRIES)
            if result != mavlink.MAV_RESULT_ACCEPTED:  # (an ACK lost on the way back: its HEARTBEAT says whether it took)
                link.request_heartbeat()
                fresh = link.wait(lambda: link.heartbeat is not None and link.heartbeat.t_s > t0, time.monotonic() + 2 * REPLY_TIMEOUT_S)
                if fresh and link.heartbeat.custom_mode == custom_mode:
                    result = mavlink.MAV_RESULT_ACCEPTED
        if result == mavlink.MAV_RESULT_ACCEPTED:
            self.mode_restore = "restored"
            self.record(kinds.MODE_RESTORED, f"mode back to {previous} ({result_name(result)})", "set_mode")
            return
        hb = link.heartbeat
        now = mode_name(profile.name, hb.custom_mode) if hb is not None else "unknown"
        self.mode_restore = why or (f"no answer to {RESTORE_RETRIES} tries" if result is None else f"it answers {result_name(result)}")
        self.record(kinds.MODE_RESTORE_FAILED, f"mode {now}, not put back to {previous} ({self.mode_restore})", "set_mode")
