"""The flight-backend protocol: what the flight loop and ``fly()`` use of a real vehicle's link.

One loop serves every backend (docs/architecture.md): ``cfdeploy.session.flight`` is typed
against ``FlightBackend`` only, and a backend reads the measurement and
applies the command, nothing more. Two implement it:

- ``cfdeploy.vehicles.crazyflie.CrazyflieBackend``: cflib, ``radio://`` and
  ``udp://`` (the virtual Crazyflie); thrust in firmware command units, the
  emergency-stop keepalive.
- ``cfdeploy.vehicles.mavlink.MavlinkBackend``: pymavlink,
  ``mavlink:<pymavlink connection string>``; PX4 or ArduPilot, thrust as
  normalised throttle.

``vehicle_kind`` picks one by the URI's scheme; ``check_vehicle_uri`` checks a
URI of either kind without importing or opening anything.
"""

from __future__ import annotations

from typing import Any, Protocol

from cfdeploy.runtime.backend import Measurement
from cfdeploy.runtime.errors import BadInput

CRAZYFLIE = "crazyflie"
MAVLINK = "mavlink"
_PYMAVLINK_PREFIXES = ("udpin:", "udpout:", "udpbcast:", "tcp:", "tcpin:", "serial:")


class TelemetrySample(Protocol):
    """The newest sample the loop is paced by: a sequence number and its arrival on the loop's clock."""

    seq: int
    t_s: float


class FlightBackend(Protocol):
    """Exactly what ``cfdeploy.session.flight`` calls. ``apply`` takes TOTAL thrust in newtons."""

    name: str
    last_cmd: float  # the last command in the backend's own unit, as sent (log.csv's "cmd")

    @property
    def sample(self) -> TelemetrySample | None: ...

    @property
    def lost_reason(self) -> str | None:
        """Why the link counts as lost (None while it does not)."""

    def open(self) -> None:
        """Connect under the backend's own timeout; BadInput in one line when nothing usable answers."""

    def wait_for_sample(self, after_seq: int, until_s: float) -> bool:
        """Block until a sample newer than ``after_seq`` arrives (True) or the loop's clock passes ``until_s``."""

    def read(self, now: float) -> Measurement | None:
        """The newest sample as signals y, z, vz (and vbat where known), stamped with its arrival."""

    def link_alive(self, now: float) -> bool: ...

    def arm(self, now: float) -> None:
        """Called once preflight passed, right before the first tick."""

    def apply(self, thrust_n: float, now: float) -> None:
        """Send total thrust (N); never blocks on the link."""

    def disarm(self, now: float) -> None:
        """The safety machine reached DISARMED: the vehicle is on the floor (or never left it)."""

    def emergency_stop(self) -> None:
        """The safety machine's EMERGENCY_STOP: what it means is the backend's (docs/flying.md, docs/mavlink.md)."""

    def safe_stop(self) -> None:
        """Leave the vehicle safe, by any path; callable more than once."""

    def close(self) -> None: ...

    def link_figures(self) -> dict[str, Any]: ...

    def describe(self) -> dict[str, Any]: ...


def vehicle_kind(uri: str) -> str:
    """``"mavlink"`` for ``mavlink:...``, else ``"crazyflie"`` (radio://, udp://, or a mistake its check names)."""
    return MAVLINK if str(uri).strip().startswith("mavlink:") else CRAZYFLIE


def check_vehicle_uri(uri: str) -> str:
    """``uri`` if it is a vehicle URI of either kind, else BadInput naming the problem. Opens nothing."""
    if vehicle_kind(uri) == MAVLINK:
        from cfdeploy.vehicles.mavlink import check_connection_string

        return check_connection_string(uri)
    from cfdeploy.vehicles.crazyflie import check_uri

    try:
        return check_uri(uri)
    except BadInput as exc:
        text = str(uri).strip()
        if text.startswith(_PYMAVLINK_PREFIXES) and "://" not in text:
            raise BadInput(f"--uri {text!r}: a MAVLink connection starts with mavlink: (mavlink:{text})") from None
        if "not a Crazyflie URI" in str(exc):
            raise BadInput(f"{exc}, or mavlink:CONNECTION for a MAVLink vehicle (e.g. mavlink:udpin:127.0.0.1:14550)") from None
        raise
