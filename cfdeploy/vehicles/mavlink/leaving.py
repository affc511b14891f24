"""How a MAVLink flight leaves the vehicle, whatever the path out: disarmed on the ground, LAND in the air, or to its failsafe.

``leave_safe`` is ``MavlinkBackend.safe_stop``'s (docs/mavlink.md): on the
ground (the machine landed it, or it never lifted) it disarms, retrying
while the autopilot's land detector settles, and asks LAND if it will not;
possibly in the air (an exception in the loop, an emergency stop) it asks
the autopilot's landing mode; with no link, or the vehicle already taken by
the pilot or a failsafe, it sends nothing and records why. Putting back what
set-up changed is ``setup.py``'s, after this.
"""

from __future__ import annotations

import time
from typing import Any

from cfdeploy.vehicles.mavlink import events as kinds
from cfdeploy.vehicles.mavlink.protocol import RESULT_NAMES, mavlink

DISARM_TIMEOUT_S = 3.0  # the autopilot's land detector takes about 1 s to agree it is down
DISARM_RETRY_S = 0.25
DISARM_POLL_S = 0.05  # a zero-throttle setpoint this often while it waits (the pre-stream's 20 Hz)

# The backend is passed in (a MavlinkBackend): this module acts through it and is imported by it, never the other way.
MavlinkBackend = Any


def leave_safe(backend: MavlinkBackend) -> None:
    """Disarm on the ground, LAND in the air, or nothing (no link, or the vehicle is no longer ours), recorded."""
    link, control, watch = backend.link, backend.control, backend.watch
    hb = link.heartbeat
    armed = hb is not None and hb.armed
    if not armed and not control.armed_by_us:
        return
    if not link.lives():
        backend.record_event(kinds.LINK_LOST, f"no link at the end: the autopilot's own failsafes act ({backend.setup.failsafes()})",
                             "none")
        return
    if watch.left is not None:
        if armed:
            backend.record_event(kinds.LEFT_TO_AUTOPILOT, f"left to the autopilot: {watch.left}", "none")
        return
    if control.disarm_requested or not control.thrust_sent:  # on the ground: the machine landed it, or it never lifted
        if not disarm_on_ground(backend):
            request_land(backend, kinds.DISARM_FAILED, "the autopilot did not disarm on the floor")
    elif armed:  # it may be in the air and the machine did not land it: an exception, or an emergency stop
        request_land(backend, kinds.ENDED_IN_AIR, "the flight ended in the air")


def disarm_on_ground(backend: MavlinkBackend) -> bool:
    """Zero throttle and disarm, again every 0.25 s, until the HEARTBEAT says disarmed (ArduPilot refuses
    a disarm until its land detector agrees, about 1 s after touchdown)."""
    link, clock = backend.link, backend.clock
    t0 = clock.now()
    deadline = time.monotonic() + DISARM_TIMEOUT_S
    next_ask = 0.0
    while time.monotonic() < deadline:
        now = clock.now()
        if not backend.control.handed_over:
            backend.send_setpoint(0.0, now)
        if time.monotonic() >= next_ask:
            next_ask = time.monotonic() + DISARM_RETRY_S
            backend.ask_disarm()
            link.request_heartbeat()
        if link.wait_armed(False, time.monotonic() + DISARM_POLL_S, t0):
            backend.record_event(kinds.DISARMED, f"disarmed on the ground after {clock.now() - t0:.2f} s", "disarm")
            return True
        if link.socket_error is not None:
            return False
    return False


def request_land(backend: MavlinkBackend, kind: str, why: str) -> None:
    """Hand the vehicle to the autopilot's landing mode (our control ends), and record ``why`` as ``kind``."""
    link = backend.link
    t0 = backend.clock.now()
    with link.cond:
        backend.watch.control_mode = None
    backend.control.handed_over = True
    profile = backend.profile
    result = link.command(mavlink.MAV_CMD_DO_SET_MODE, *profile.mode_params(profile.land_mode), retries=2)
    if result is None:
        backend.record_event(kind, f"{why}: {profile.land_mode} asked, no answer: nothing reaches the autopilot, "
                                   "its own failsafes act", "land")
        return
    said = RESULT_NAMES.get(result, str(result))
    backend.record_event(kind, f"{why}: {profile.land_mode} asked ({said}{link.recent_statustext(t0)}); "
                               "the autopilot lands and disarms", "land")
