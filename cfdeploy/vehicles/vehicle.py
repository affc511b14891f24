"""The flight-backend protocol: what the flight loop and ``fly()`` use of a real vehicle's link.

One loop serves every backend (docs/architecture.md): the flight (``cfdeploy.session.flight``
and its loop, ``cfdeploy.session.flight_loop``) is typed against ``FlightBackend`` only, and
a backend reads the telemetry (one ``Telemetry`` per read: the newest sample and the
link's state) and applies the command, nothing more. Two implement it:

- ``cfdeploy.vehicles.crazyflie.CrazyflieBackend``: cflib, ``radio://`` and
  ``udp://`` (the virtual Crazyflie); thrust in firmware command units, the
  emergency-stop keepalive.
- ``cfdeploy.vehicles.mavlink.MavlinkBackend``: pymavlink,
  ``mavlink:<pymavlink connection string>``; PX4 or ArduPilot, thrust as
  normalised throttle.

Each kind of vehicle also supplies a ``VehicleKind`` (its calibration, thrust
law, URI check and backend), so the flight itself has no switch on the kind.
``vehicle_for_uri`` picks one by the URI's scheme; ``check_vehicle_uri``
checks a URI of any kind without opening anything.
"""

from __future__ import annotations

import importlib
from abc import ABC, abstractmethod
from pathlib import Path
from typing import Any, Protocol

from cfdeploy.runtime.card import ModelCard
from cfdeploy.runtime.telemetry import Telemetry
from cfdeploy.safety import DeadManEnvelope, ThrustCalibration

CRAZYFLIE = "crazyflie"
MAVLINK = "mavlink"


class FlightBackend(Protocol):
    """Exactly what the flight calls. ``apply`` takes TOTAL thrust in newtons."""

    name: str
    last_cmd: float  # the last command in the backend's own unit, as sent (log.csv's "cmd")

    @property
    def sample(self) -> Telemetry | None:
        """The newest sample as it arrived (the link's state unset: ``read`` adds it), which the loop is paced by."""

    def open(self) -> None:
        """Connect under the backend's own timeout; BadInput in one line when nothing usable answers."""

    def wait_for_sample(self, after_seq: int, until_s: float) -> bool:
        """Block until a sample newer than ``after_seq`` arrives (True) or the loop's clock passes ``until_s``."""

    def read(self, now: float) -> Telemetry | None:
        """The newest sample, stamped with its arrival, with the link's state at ``now`` (None: no sample yet)."""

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

    def own_failsafe(self, timeout_s: float = 0.5) -> str | None:
        """What the vehicle's own failsafe did while the host could not see it, in words, or None (it did nothing,
        or the backend cannot tell)."""

    def not_restored(self) -> list[str]:
        """What the flight changed on the vehicle and could not put back, in words (empty when all was put back)."""

    def link_figures(self) -> dict[str, Any]: ...

    def describe(self) -> dict[str, Any]: ...


class VehicleKind(ABC):
    """What a kind of vehicle supplies to a flight: everything ``cfdeploy.session.flight`` must not switch on.

    One instance per kind, ``VEHICLE`` in the kind's package (see
    ``KINDS``). Adding a kind of vehicle is one new package with a
    ``FlightBackend`` and a ``VehicleKind``, and one line in ``KINDS``.
    """

    name: str  # the manifest's backend name, e.g. "crazyflie"
    command_unit: str  # log.csv's "cmd": the unit the backend sends thrust in
    vbat_unit: str  # log.csv's "vbat"
    default_calibration: Path
    default_connect_timeout_s: float = 5.0  # how long `cfdeploy fly` waits for the vehicle unless told (--connect-timeout)
    # How long after the first throttle the vehicle's own firmware may hold it on the floor whatever is sent (motor
    # spool-up, a land detector): the take-off's thrust ramp waits this long (SafetyLimits.liftoff_spool_s).
    liftoff_spool_s: float = 0.0

    def check_uri(self, uri: str) -> str:
        """``uri`` if this kind can fly it, else BadInput naming the problem. Opens nothing."""
        return uri

    def check_controller(self, card: ModelCard, model_name: str) -> None:
        """BadInput where this kind cannot fly the controller (e.g. a control period its telemetry cannot pace)."""

    @abstractmethod
    def load_calibration(self, path: Path) -> Any:
        """The vehicle's calibration from its JSON file; ValueError naming the bad field."""

    @abstractmethod
    def thrust_calibration(self, vehicle: Any) -> ThrustCalibration:
        """Hover and maximum thrust (N) and the backend's unit, for the safety machine."""

    def dead_man_envelope(self, vehicle: Any, config: Any, limits: Any, rate_hz: float) -> DeadManEnvelope | None:
        """What this kind's firmware does with the last setpoint once the host is gone, for the safety machine's
        dead-man envelope (``cfdeploy.safety.envelope``); None where it is not modelled (the limit never acts)."""
        return None

    def locked_at_connect(self, backend: Any) -> str | None:
        """Why the vehicle, just connected, cannot fly until it is rebooted (its firmware says it is locked), or None."""
        return None

    def locks_after_flight(self, backend: Any, config: Any) -> bool:
        """Whether the flight just flown leaves the vehicle locked until a reboot (a Crazyflie's keepalive watchdog)."""
        return False

    def reboot(self, uri: str, why: str, now_s: float | None = None) -> dict[str, Any]:
        """Reboot the vehicle without touching it; a record of what was done (``done``: whether it answered)."""
        return {"why": why, "done": False, "error": f"a {self.name} vehicle cannot be rebooted by the tool"}

    def thrust_scale(self, vehicle: Any, trained_mass_kg: float) -> float:
        """Newtons of this vehicle per newton of the policy's action (1: the vehicle it was trained for)."""
        return 1.0

    @abstractmethod
    def manifest_sections(self, vehicle: Any, calibration_path: Path, thrust_scale: float, trained_mass_kg: float) -> dict[str, Any]:
        """The manifest's "calibration" and "thrust_law": what turned the policy's action into commands."""

    @abstractmethod
    def backend(self, uri: str, vehicle: Any, clock: Any, config: Any, limits: Any, rate_hz: float) -> FlightBackend:
        """The backend for this flight, not yet opened (``config`` is the ``FlightConfig``)."""


# The kinds of vehicle, by name: the package that holds each kind's VEHICLE (imported only when a flight needs it).
KINDS = {CRAZYFLIE: "cfdeploy.vehicles.crazyflie", MAVLINK: "cfdeploy.vehicles.mavlink.kind"}


def vehicle_kind(uri: str) -> str:
    """``"mavlink"`` for ``mavlink:...``, else ``"crazyflie"`` (radio://, udp://, or a mistake its check names)."""
    return MAVLINK if str(uri).strip().startswith("mavlink:") else CRAZYFLIE


def vehicle_for_uri(uri: str) -> VehicleKind:
    """The kind of vehicle a URI names (its scheme picks it)."""
    return importlib.import_module(KINDS[vehicle_kind(uri)]).VEHICLE


def check_vehicle_uri(uri: str) -> str:
    """``uri`` if it is a vehicle URI of either kind, else BadInput naming the problem. Opens nothing."""
    return vehicle_for_uri(uri).check_uri(uri)
