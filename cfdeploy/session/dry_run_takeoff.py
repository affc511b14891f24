"""The realistic dry run's take-off, flown by the flight's own safety machine: so that the dry run predicts the flight.

``cfdeploy sim --vehicle realistic`` flies, before its profile, what
``cfdeploy fly`` flies before its own: the safety machine's ARMED (the unlock
setpoints), LIFTOFF (its thrust ramp until the vehicle lifts off) and TAKEOFF
(the policy on the reference ramp, about the hover the lift-off and the climb
measured, until the vehicle is at the first level), with the machine's clamp,
rate limit and dead-man envelope on every command, on the vehicle's
calibration. ``MachineTakeoff`` is the loop's ``LeadIn`` that does it: it
hands the machine each tick's estimate and the policy's action, and the plant
the machine's thrust. The profile begins where the flight's FLYING begins.

A take-off that does not end at the first level (no lift-off, a failsafe, the
first level never reached) ends the run with the machine's event.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from cfdeploy.runtime.backend import Measurement
from cfdeploy.runtime.events import Event
from cfdeploy.runtime.loop import LeadDecision
from cfdeploy.runtime.telemetry import Telemetry
from cfdeploy.safety import Phase, SafetyLimits, SafetyMachine, crazyflie_dead_man_envelope, crazyflie_thrust_calibration
from cfdeploy.safety.phases import PHASE_CODES
from sim.plants.crazyflie_calibration import CrazyflieCalibration

MAX_TAKEOFF_S = 30.0  # longer than any take-off the machine lets run (its own timeouts end one in well under this)


@dataclass(frozen=True)
class _FirstLevel:
    """What the machine needs of a profile in the take-off: its first level; it never ends there."""

    level_m: float
    duration_s: float = math.inf

    def reference(self, t: float) -> float:
        return self.level_m


class MachineTakeoff:
    """The flight's take-off as a ``LeadIn``: the safety machine decides each tick, the policy flies its TAKEOFF.

    vehicle : the realistic vehicle's calibration; level_m : the profile's first level; rate_hz : the loop's rate.
    The plant takes the thrust's deviation from the vehicle's weight (``RealisticVehicle``'s input).
    """

    profile_phase = PHASE_CODES[Phase.FLYING.value]

    def __init__(self, vehicle: CrazyflieCalibration, level_m: float, rate_hz: float, limits: SafetyLimits | None = None):
        self.limits = limits or SafetyLimits()
        # The Crazyflie's, as cfdeploy fly has them (its vehicle kind): the keepalive on, the link at its bound.
        self.thrust = crazyflie_thrust_calibration(vehicle)
        self.weight_n = float(vehicle.weight_n)
        envelope = crazyflie_dead_man_envelope(vehicle, keepalive=True, round_trip_s=self.limits.max_round_trip_periods / rate_hz)
        self.machine = SafetyMachine(_FirstLevel(level_m), self.thrust, self.limits, envelope=envelope)
        self.max_ticks = int(MAX_TAKEOFF_S * rate_hz)
        self._armed = False

    def reference(self, t_s: float) -> float | None:
        return self.machine.reference_m(t_s)

    def decide(self, t_s: float, measurement: Measurement, u: float) -> LeadDecision:
        telemetry = Telemetry.from_measurement(measurement)  # the plant's, over a link that never fails
        machine = self.machine
        if not self._armed:
            self._armed = True
            verdict = machine.preflight(t_s, telemetry, card=_CARD)
            if not verdict.ok:
                return LeadDecision(0.0, math.nan, PHASE_CODES[Phase.PREFLIGHT.value], False, False,
                                    Event(t_s, "takeoff_refused", verdict.message()))
        thrust_n = machine.hover_thrust_n + machine.hover_ratio * u  # as a flight asks (its thrust_scale is 1 here)
        command = machine.step(t_s, telemetry, thrust_n=thrust_n)
        plant_u = (0.0 if command.motors_off else command.thrust_n) - self.weight_n
        failed = next((Event(e.t_s, e.kind, e.reason) for e in command.events if machine.failsafe), None)
        reference = command.reference_m if command.reference_m is not None else math.nan
        return LeadDecision(plant_u, reference, PHASE_CODES[command.phase.value], command.windup,
                            command.phase is Phase.FLYING, failed)

    def describe(self) -> dict[str, Any]:
        """For the manifest: how the take-off was flown, and what it found."""
        lim = self.limits
        return {
            "flown_by": "the flight's safety machine (ARMED, LIFTOFF, TAKEOFF: cfdeploy.session.dry_run_takeoff)",
            "to_m": self.machine.profile.reference(0.0), "rate_m_s": lim.takeoff_rate_m_s,
            "liftoff_thrust_start": lim.liftoff_thrust_start, "liftoff_thrust_rate": lim.liftoff_thrust_rate,
            "liftoff_z_m": lim.liftoff_z_m, "takeoff_reach_m": lim.takeoff_reach_m,
            "events": [e.to_dict() for e in self.machine.events],
            "hover": self.machine.hover_record(),
        }


class _Card:
    plant = "crazyflie"


_CARD = _Card()
