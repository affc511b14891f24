"""The realistic Crazyflie as the safety tests fly it, and a safety machine armed on the floor.

Its calibration (the plant's physics), its thrust law as a flight flies it,
the flight's default limits, its dead-man envelope and the height that
envelope holds it under: the figures a flight of the default vehicle uses,
taken here once so that the envelope's own tests, the landing's and the
host's faults check the same bound.
"""

from __future__ import annotations

from cfdeploy.safety import (
    DeadManEnvelope,
    SafetyLimits,
    SafetyMachine,
    Telemetry,
    crazyflie_dead_man_envelope,
    crazyflie_thrust_calibration,
)
from sim.plants.crazyflie_calibration import default_calibration

VEHICLE = default_calibration()  # the realistic Crazyflie's calibration: the plant's physics
THRUST = crazyflie_thrust_calibration(VEHICLE)  # its hover and full thrust in N, and the command per N
LIMITS = SafetyLimits()  # a flight's defaults
CARD = type("Card", (), {"plant": "crazyflie", "period_s": 0.01})()  # what preflight reads of a model card


def dead_man_envelope(*, keepalive: bool = True, round_trip_s: float = 0.0) -> DeadManEnvelope:
    """The realistic Crazyflie's dead-man envelope (``crazyflie_dead_man_envelope``'s options)."""
    return crazyflie_dead_man_envelope(VEHICLE, keepalive=keepalive, round_trip_s=round_trip_s)


def envelope_top_m(envelope: DeadManEnvelope) -> float:
    """The highest ``envelope`` lets a dying host's last command take the vehicle, under the default ceiling and impact speed."""
    return envelope.top_m(LIMITS.ceiling_z_m, LIMITS.max_impact_m_s)


def arm(machine: SafetyMachine, t_s: float = 0.0, vbat_v: float = 3.9, round_trip_s: float | None = None) -> None:
    """Preflight at ``t_s`` on the floor, at rest, the estimator converged and the link alive: the machine must arm."""
    telemetry = Telemetry(t_s, 0.0, 0.0, vbat_v, 1e-5, link_alive=True, round_trip_s=round_trip_s)
    assert machine.preflight(t_s, telemetry, card=CARD).ok
