"""What a MAVLink flight records of its backend in the run directory (docs/mavlink.md, "The run directory").

``backend_description`` is manifest.json's ``backend`` section: the autopilot, its version, the frame and
ids, the mode at connect, the control (mode, message, type mask, thrust, what its own failsafes do), every
parameter read and changed (was, set, verified, restored) and the message intervals asked. ``link_figures``
is metrics.json's ``link`` part from the backend: the altitude samples received and expected (from the gaps
in time_boot_ms), MAVLink sequence gaps, the TIMESYNC round trip, the setpoints sent, and what the backend did
and saw (``autopilot_events``) and the autopilot said (STATUSTEXT).
"""

from __future__ import annotations

from typing import Any

from cfdeploy.vehicles.mavlink.autopilots import ARDUPILOT, mode_name
from cfdeploy.vehicles.mavlink.events import written
from cfdeploy.vehicles.mavlink.protocol import LANDED_STATES, MULTIROTOR_TYPES, TYPE_MASK_ATTITUDE_THRUST

# The backend is passed in (a MavlinkBackend): this module reads it and is imported by it, never the other way.
MavlinkBackend = Any


def link_figures(backend: MavlinkBackend) -> dict[str, Any]:
    """Altitude samples received and lost (from the gaps in time_boot_ms), MAVLink sequence gaps, round trip."""
    link = backend.link
    with link.cond:
        received, span = link.altitude.received, link.altitude.span_ms
    period_ms = 1000.0 / backend.rate_hz
    expected = span / period_ms + 1 if received else 0
    rtt = sorted(link.rtt_ms)
    packets, sequence_lost = link.packet_counts()
    landed, hb = link.report.landed_state, link.heartbeat
    return {
        "telemetry_received": received,
        "telemetry_expected": round(expected) if received else 0,
        "telemetry_loss": (max(0.0, 1.0 - received / expected) if expected else None),
        "telemetry_repeats_ignored": link.altitude.repeats,
        "round_trip_ms": (float(rtt[len(rtt) // 2]) if rtt else None),
        "round_trip_note": "TIMESYNC request to answer, host side, once a second; median over the flight",
        "setpoints_sent": backend.setpoints_sent,
        "link_lost_reason": link.lost_reason,
        "mavlink_bad_data": link.bad_data,
        "mavlink_packets_received": packets,
        "mavlink_sequence_lost": sequence_lost,
        "global_position_int_received": link.report.global_count,
        "landed_state_last_reported": LANDED_STATES.get(landed) if landed is not None else None,
        "armed_at_end": hb.armed if hb is not None else None,
        "autopilot_events": [written(event) for event in list(backend.events)],
        "statustext": [{"t_s": t, "severity": s, "text": text} for t, s, text in list(link.statustext)],
    }


def backend_description(backend: MavlinkBackend) -> dict[str, Any]:
    """The manifest's backend section: what was flown, how, and what was read and changed on the vehicle."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        pymavlink_version = version("pymavlink")
    except PackageNotFoundError:
        pymavlink_version = "unknown"
    profile, link, setup = backend.profile, backend.link, backend.setup
    hb = setup.at_connect
    return {
        "name": backend.name,
        "uri": backend.uri,
        "connection": backend.connection.describe(),
        "pymavlink": pymavlink_version,
        "mavlink": "2.0",
        "autopilot": backend.autopilot,
        "autopilot_version": link.version.get("flight_sw_version", "unknown"),
        "autopilot_custom_version": link.version.get("flight_custom_version", "unknown"),
        "vehicle_type": MULTIROTOR_TYPES.get(hb.vehicle_type) if hb is not None else None,
        "system_id": link.target[0] if link.target else None,
        "component_id": link.target[1] if link.target else None,
        "mode_at_connect": mode_name(backend.autopilot, hb.custom_mode) if hb is not None else None,
        "control": {
            "mode": profile.control_mode if profile else None,
            "message": "SET_ATTITUDE_TARGET",
            "type_mask": TYPE_MASK_ATTITUDE_THRUST,
            "attitude": "level unit quaternion at the heading when armed",
            "thrust": "normalised throttle 0..1" + (" (GUID_OPTIONS bit 3)" if profile and profile.name == ARDUPILOT else ""),
            "setpoint_loss": profile.setpoint_loss if profile else None,
            "link_loss": setup.failsafes() if profile else None,
        },
        "parameters": dict(setup.parameters),
        "parameter_changes": {k: dict(v) for k, v in setup.parameter_changes.items()},
        "message_intervals": setup.message_intervals,
        "altitude_source": "LOCAL_POSITION_NED z and vz (down-positive, negated), a sample only when its time_boot_ms is new",
        "battery": f"SYS_STATUS voltage_battery / {backend.calibration.battery_cells} cells",
        "watchdog_s": backend.watchdog_s,
        "hover_tolerance": backend.hover_tolerance,
    }
