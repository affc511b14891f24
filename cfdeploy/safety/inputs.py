"""What the safety layer is handed: the vehicle's telemetry, the profile, the model card, and one decision's inputs.

``Telemetry``, ``ReferenceProfile`` and ``HasPlant`` are what a caller
passes in; ``PreflightInputs`` and ``TickInputs`` bundle what one preflight or one
tick sees, as the conditions (``conditions.py``) read it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

from cfdeploy.runtime.backend import Measurement
from cfdeploy.safety.limits import SafetyLimits, ThrustCalibration


@dataclass(frozen=True)
class Telemetry:
    """The newest sample from the vehicle, stamped on the loop's clock."""

    t_s: float  # when it was sampled (received), on the clock passed to step()
    z_m: float
    vz_m_s: float
    vbat_v: float | None = None
    var_z_m2: float | None = None  # the estimator's variance on z, where the vehicle reports it

    @classmethod
    def from_measurement(cls, measurement: Measurement) -> "Telemetry":
        """Signals "z" (or "y"), "vz", and where present "vbat" and "var_z"."""
        s = measurement.signals
        z = s.get("z", s.get("y", math.nan))
        return cls(measurement.t_s, float(z), float(s.get("vz", math.nan)), s.get("vbat"), s.get("var_z"))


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
    link_alive: bool
    card: HasPlant | None
    calibration: ThrustCalibration | None
    limits: SafetyLimits
    plant: str
    round_trip_s: float | None = None  # the link's measured round trip (None: the backend cannot measure it)


@dataclass(frozen=True)
class TickInputs:
    """What one tick of ``SafetyMachine.step`` was handed."""

    t_s: float
    telemetry: Telemetry | None
    link_alive: bool
    thrust_n: float
    overruns: int
    new_stop: bool
    stop_source: str
    policy_asked: bool  # the phase was the policy's when the caller asked reference_m()
    link_lost_reason: str | None = None
    round_trip_s: float | None = None  # the link's latest measured round trip (None: not measured)
    uplink_age_s: float | None = None  # how long since the vehicle last answered anything (None: the backend cannot tell)

    @property
    def age_s(self) -> float:
        return age_s(self.t_s, self.telemetry)

    @property
    def z(self) -> float:
        return math.nan if self.telemetry is None else float(self.telemetry.z_m)

    @property
    def vz(self) -> float:
        return math.nan if self.telemetry is None else float(self.telemetry.vz_m_s)
