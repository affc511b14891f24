"""A PX4 or ArduPilot multirotor, through pymavlink, as a flight backend (docs/mavlink.md).

One module per concern:

- ``uri``: the ``mavlink:`` connection string, checked without importing pymavlink.
- ``calibration``: ``MavlinkCalibration`` (total thrust to normalised throttle) and its loader.
- ``protocol``: the MAVLink numbers and names, from pymavlink.
- ``autopilots``: what differs between PX4 and ArduPilot (profiles, modes by name and number).
- ``connection``: the pymavlink connection, opened under its own deadline.
- ``link``: the receive thread and what it keeps (HEARTBEATs, altitude samples, ACKs, parameters), and the
  requests that wait for their answer.
- ``setup``: setting the vehicle up for thrust control before the loop (its own link-loss failsafe on), and
  putting it back.
- ``events``: the kinds of event the backend records of what it and the autopilot did.
- ``backend``: ``MavlinkBackend``: open, arm, apply, disarm, emergency_stop, safe_stop, close.
- ``leaving``: how ``safe_stop`` leaves the vehicle: disarmed on the ground, LAND in the air, or to its failsafe.
- ``description``: what the backend puts in the run directory (the manifest's backend section, the link figures).
- ``kind``: the MAVLink vehicle as a kind of vehicle (``VehicleKind``), and its connect timeout.

The URI check and the calibration are imported with the package; ``MavlinkBackend`` and the
autopilot tables (which import pymavlink) on first use, so that checking a URI imports nothing more.
"""

from __future__ import annotations

import importlib
from typing import Any

from cfdeploy.vehicles.mavlink.calibration import DEFAULT_CALIBRATION, MavlinkCalibration, load_mavlink_calibration, mavlink_calibration_from_dict
from cfdeploy.vehicles.mavlink.uri import EXPECTED, SCHEME, Connection, check_connection_string, is_mavlink_uri, parse_connection

_ON_FIRST_USE = {
    "MavlinkBackend": "backend",
    "ARDUPILOT": "autopilots",
    "PX4": "autopilots",
    "PROFILES": "autopilots",
    "AutopilotProfile": "autopilots",
    "mode_name": "autopilots",
}

__all__ = [
    "ARDUPILOT", "DEFAULT_CALIBRATION", "EXPECTED", "PROFILES", "PX4", "SCHEME", "AutopilotProfile", "Connection",
    "MavlinkBackend", "MavlinkCalibration", "check_connection_string", "is_mavlink_uri", "load_mavlink_calibration",
    "mavlink_calibration_from_dict", "mode_name", "parse_connection",
]


def __getattr__(name: str) -> Any:
    module = _ON_FIRST_USE.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{module}"), name)
