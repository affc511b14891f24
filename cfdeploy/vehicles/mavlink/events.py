"""What the backend did to the autopilot and saw it do, as ``Event(t_s, kind, reason, action)``.

They go into metrics.json's ``link.autopilot_events`` (``written``). ``kind``
is one of the names below; ``reason`` says it in words (the parameter, the
mode, the autopilot's answer); ``action`` is what the backend sent for it
(``set_param``, ``set_mode``, ``arm``, ``disarm``, ``land``) or ``none``.
"""

from __future__ import annotations

from typing import Any

from cfdeploy.runtime.events import Event

# Set-up, arming and putting things back: the backend's own doing.
PARAMETER_SET = "parameter_set"  # a parameter changed for the flight, read back
MODE_SET = "mode_set"  # the autopilot accepted the mode thrust control runs in
ARMED = "armed"  # armed, confirmed by the autopilot's HEARTBEAT
DISARMED = "disarmed"  # disarmed on the ground, confirmed by the autopilot's HEARTBEAT
PARAMETER_RESTORED = "parameter_restored"
PARAMETER_RESTORE_FAILED = "parameter_restore_failed"  # not put back (no answer, no link, still armed): it keeps the flight's value
MODE_RESTORED = "mode_restored"
MODE_RESTORE_FAILED = "mode_restore_failed"  # not put back: it stays in the flight's mode (or where its failsafe put it)
# What the autopilot's HEARTBEAT says it did (action: none).
AUTOPILOT_ARMED = "autopilot_armed"
AUTOPILOT_DISARMED = "autopilot_disarmed"
AUTOPILOT_MODE = "autopilot_mode"
# What was left to the autopilot, and why.
EMERGENCY_STOP = "emergency_stop"  # the safety machine's EMERGENCY_STOP: disarm on the ground, LAND in the air, or nothing
LINK_LOST = "link_lost"  # no link at the end: the autopilot's own failsafe acts
LEFT_TO_AUTOPILOT = "left_to_autopilot"  # the pilot or a failsafe took the vehicle, or it disarmed on its own
ENDED_IN_AIR = "ended_in_air"  # the flight ended possibly airborne (an exception in the loop): LAND asked
DISARM_FAILED = "disarm_failed"  # the autopilot did not disarm on the floor: LAND asked

HANDOVER_KINDS = frozenset({EMERGENCY_STOP, LINK_LOST, LEFT_TO_AUTOPILOT, ENDED_IN_AIR, DISARM_FAILED})
# What the flight changed on the vehicle and could not put back: said on stderr, and the exit code is not 0.
NOT_RESTORED_KINDS = frozenset({PARAMETER_RESTORE_FAILED, MODE_RESTORE_FAILED})


def written(event: Event) -> dict[str, Any]:
    """One event as metrics.json has it (``Event.to_dict()``)."""
    return event.to_dict()
