"""What the safety layer is handed: the vehicle's telemetry, the profile, the model card, and one decision's inputs.

The telemetry (``cfdeploy.runtime.telemetry.Telemetry``: the sample and the
link's state), a ``ReferenceProfile`` and a ``HasPlant`` are what a caller
passes in; ``PreflightInputs`` and ``TickInputs`` bundle what one preflight or
one tick sees, as the conditions (``conditions.py``) read it: the link's state
as the telemetry says it, and nothing heard where there is none yet.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

from cfdeploy.runtime.telemetry import Telemetry
from cfdeploy.safety.limits import SafetyLimits, ThrustCalibration


class ReferenceProfile(Protocol):
    """What the machine needs of a profile (``cfdeploy.runtime.profiles.Profile`` is one)."""

    duration_s: float

    def reference(self, t: float) -> float: ...


class HasPlant(Protocol):
    plant: str


def age_s(t_s: float, telemetry: Telemetry | None) -> float:
    """How old the newest sample is at ``t_s`` (inf when there is none)."""
    return math.inf if telemetry is None else t_s - telemetry.t_s


@dataclass(frozen=True)
class PreflightInputs:
    """What one preflight decision sees (the arguments of ``preflight_refusals``)."""

    t_s: float
    telemetry: Telemetry | None
    card: HasPlant | None
    calibration: ThrustCalibration | None
    limits: SafetyLimits
    plant: str

    @property
    def link_alive(self) -> bool:
        return self.telemetry is not None and self.telemetry.link_alive

    @property
    def round_trip_s(self) -> float | None:
        """The link's measured round trip (None: the backend cannot measure it)."""
        return None if self.telemetry is None else self.telemetry.round_trip_s


@dataclass(frozen=True)
class TickInputs:
    """What one tick of ``SafetyMachine.step`` was handed."""

    t_s: float
    telemetry: Telemetry | None
    thrust_n: float
    overruns: int
    new_stop: bool
    stop_source: str
    policy_asked: bool  # the phase was the policy's when the caller asked reference_m()

    @property
    def link_alive(self) -> bool:
        return self.telemetry is not None and self.telemetry.link_alive

    @property
    def link_lost_reason(self) -> str | None:
        return None if self.telemetry is None else self.telemetry.lost_reason

    @property
    def round_trip_s(self) -> float | None:
        """The link's latest measured round trip (None: not measured)."""
        return None if self.telemetry is None else self.telemetry.round_trip_s

    @property
    def uplink_age_s(self) -> float | None:
        """How long since the vehicle last answered anything (None: the backend cannot tell)."""
        return None if self.telemetry is None else self.telemetry.uplink_age_s

    @property
    def age_s(self) -> float:
        return age_s(self.t_s, self.telemetry)

    @property
    def z(self) -> float:
        return math.nan if self.telemetry is None else float(self.telemetry.z_m)

    @property
    def vz(self) -> float:
        return math.nan if self.telemetry is None else float(self.telemetry.vz_m_s)
