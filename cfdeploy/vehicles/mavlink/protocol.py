"""The MAVLink numbers the backend uses, and their names, as pymavlink has them (common.xml).

``mavlink`` is pymavlink's generated module (``mavutil.mavlink``): every
MAV_CMD_*, MAV_MODE_FLAG_*, MAV_RESULT_*, MAV_AUTOPILOT_*, MAV_TYPE_* and
MAVLINK_MSG_ID_* comes from it, and the names printed for a number come from
its ``enums`` tables. Only what MAVLink leaves to an autopilot is spelled out
here or beside its use (ArduPilot's GUID_OPTIONS bits, for one).

Importing this module imports pymavlink; checking a URI (``uri``) does not.
"""

from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")  # pymavlink picks its wire protocol from this when imported

from pymavlink import mavutil  # (after MAVLINK20)

mavlink = mavutil.mavlink

GCS_SYSTEM_ID = 255  # what ground stations use; ArduPilot's SYSID_MYGCS default
GCS_COMPONENT_ID = mavlink.MAV_COMP_ID_MISSIONPLANNER
UINT16_MAX = 65535  # SYS_STATUS voltage_battery when the autopilot does not know it
# SET_ATTITUDE_TARGET's type_mask: ignore the body rates (7), fly the quaternion and the thrust.
TYPE_MASK_ATTITUDE_THRUST = (mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
                             | mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
                             | mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE)


def _names(enum: str, prefix: str, *, lower: bool = False) -> dict[int, str]:
    """number -> name of one of pymavlink's enums, the prefix taken off (and the ENUM_END marker left out)."""
    names = {}
    for number, entry in mavlink.enums[enum].items():
        name = entry.name.removeprefix(prefix)
        if name != "ENUM_END":
            names[number] = name.lower() if lower else name
    return names


RESULT_NAMES = _names("MAV_RESULT", "MAV_RESULT_")  # ACCEPTED, TEMPORARILY_REJECTED, DENIED, ...
RESULT_NAMES.setdefault(6, "CANCELLED")  # MAV_RESULT_CANCELLED, which pymavlink's table leaves out
LANDED_STATES = _names("MAV_LANDED_STATE", "MAV_LANDED_STATE_", lower=True)  # undefined, on_ground, in_air, ...
VERSION_TYPES = _names("FIRMWARE_VERSION_TYPE", "FIRMWARE_VERSION_TYPE_", lower=True)  # dev, alpha, beta, rc, official
_MAV_TYPES = _names("MAV_TYPE", "MAV_TYPE_", lower=True)
MULTIROTOR_TYPES = {
    number: _MAV_TYPES[number]
    for number in (mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_TYPE_COAXIAL, mavlink.MAV_TYPE_HEXAROTOR, mavlink.MAV_TYPE_OCTOROTOR,
                   mavlink.MAV_TYPE_TRICOPTER, mavlink.MAV_TYPE_DODECAROTOR, mavlink.MAV_TYPE_DECAROTOR)
}


def result_name(result: int | None) -> str:
    """A COMMAND_ACK's result in words; "no answer" when none came (None) or the number is not MAV_RESULT's."""
    return RESULT_NAMES.get(result, "no answer") if result is not None else "no answer"
