"""Setting a MAVLink vehicle up for thrust control, and putting it back: ``MavlinkBackend.open``'s steps.

In order, once the vehicle's HEARTBEAT is in (docs/mavlink.md, "Connecting,
and the trap it refuses"): ``identify`` (PX4 or ArduPilot, and a multirotor),
``request_version``, ``read_parameters`` (the hover throttle checked against
the calibration's by ``check_hover``), ``request_streams``,
``wait_for_altitude`` (the trap: an armable vehicle that sends no altitude is
refused before anything is changed on it), then ``set_up_thrust_control``:
the setpoint timeout down to 0.5 s and, on ArduPilot, GUID_OPTIONS bit 3 and
GUIDED_NOGPS, each parameter read back. ``restore`` puts the parameters and
the mode back once the vehicle is disarmed on the ground.
"""

from __future__ import annotations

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

    def label(self) -> str:
        """The vehicle in words, for a line: "ArduPilot 4.5.7 at mavlink:...". """
        version = self.link.version.get("flight_sw_version")
        name = self.profile.name if self.profile is not None else None
        return f"{name or 'the vehicle'}{' ' + version if version else ''} at {self.uri}"

    # -- the steps, in order --------------------------------------------------------------------------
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
        if not (math.isfinite(hover) and abs(hover - self.calibration.hover_throttle) <= self.hover_tolerance):
            raise BadInput(
                f"--calibration {self.calibration.name}: its hover throttle {self.calibration.hover_throttle:.3f} and the autopilot's "
                f"{name} = {hover:.3f} differ by more than {self.hover_tolerance:g}: fly with a calibration of this vehicle"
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
        if link.wait(lambda: link.sample is not None and link.report.vbat_cell_v is not None, until) or link.sample is not None:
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
        """On the ground and disarmed: the parameters it changed and the mode back as they were (best effort)."""
        link = self.link
        if link.conn is None or link.target is None or not link.lives():
            return
        hb = link.heartbeat
        if hb is not None and hb.armed:
            return
        for name, change in self.parameter_changes.items():
            if change.get("changed") and "restored" not in change:
                readback = link.set_param(name, float(change["was"]))
                change["restored"] = readback is not None and abs(readback - change["was"]) <= 1e-4 * max(1.0, abs(change["was"]))
                if change["restored"]:
                    self.record(kinds.PARAMETER_RESTORED, f"{name} back to {change['was']:g}", "set_param")
                else:
                    self.record(kinds.PARAMETER_RESTORE_FAILED, f"{name} could not be put back", "set_param")
        first = self.at_connect
        if self.mode_changed and first is not None:  # (the 1 Hz HEARTBEAT may not show our change yet)
            with link.cond:
                self.watch.control_mode = None
            previous = mode_name(self.profile.name, first.custom_mode)
            result = link.command(mavlink.MAV_CMD_DO_SET_MODE, *self.profile.set_mode_params(first.custom_mode), retries=1)
            kind = kinds.MODE_RESTORED if result == mavlink.MAV_RESULT_ACCEPTED else kinds.MODE_RESTORE_FAILED
            self.record(kind, f"mode back to {previous} ({result_name(result)})", "set_mode")
        self.mode_changed = False
