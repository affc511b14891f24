"""Detection for the take-off's rows: ARMED -> LIFTOFF -> TAKEOFF -> FLYING (docs/safety.md, "The take-off").

The tick conditions of ``spool_up``, ``liftoff``, ``no_liftoff``,
``takeoff_done`` and ``takeoff_not_reached``, of the kind ``conditions.py``
describes, and ``track_liftoff``, which feeds the take-off's hover search
(``hover.py``) its samples and keeps since when the lift-off has held. The
ramps they read are ``takeoff.py``'s; the rest of the table's conditions are
``conditions.py``'s.
"""

from __future__ import annotations

import math

from cfdeploy.safety.conditions import FlightState, TickCondition
from cfdeploy.safety.inputs import TickInputs
from cfdeploy.safety.phases import Phase
from cfdeploy.safety.takeoff import takeoff_over

# A take-off's sample this close over the floor, and not rising faster (two sigma of the estimate's noise), is of a
# vehicle resting on it: its weight is more than the rotor thrust then (ground effect only adds lift). A vehicle whose
# thrust just passed its weight is still this slow for about 0.1 s of the ramp: the bound is a few percent generous.
ON_FLOOR_M, RESTING_VZ_M_S = 0.01, 0.02
CUSHION_M = 0.1  # under this over the floor a vehicle may float on its ground cushion (+4 % thrust at 10 cm) without flying


def track_liftoff(s: FlightState, phase: Phase, k: TickInputs) -> None:
    """The take-off's samples for the hover search (a new one each tick it has one), and since when the lift-off
    conditions have held (LIFTOFF: z over the floor by liftoff_z_m and vz over liftoff_vz_m_s)."""
    lo, tel = s.liftoff, k.telemetry
    if lo is None or tel is None or phase not in (Phase.LIFTOFF, Phase.TAKEOFF, Phase.FLYING):
        return
    if phase is Phase.FLYING and not s.limits.hover_track_s > 0:
        return
    if not (math.isfinite(tel.z_m) and math.isfinite(tel.vz_m_s)) or k.age_s > s.limits.stale_telemetry_s:
        return
    height = lo.height_m(tel.z_m)
    # (while an autopilot spools up, what it gives the motors is not what was sent: no bound from then)
    resting = phase is Phase.LIFTOFF and height < ON_FLOOR_M and tel.vz_m_s < RESTING_VZ_M_S and not lo.spooling(tel.t_s)
    lo.search.observe(tel.t_s, height, tel.vz_m_s, on_floor=resting)
    if phase is Phase.LIFTOFF:
        rising = height > s.limits.liftoff_z_m and tel.vz_m_s > s.limits.liftoff_vz_m_s
        lo.rising_since_s = (lo.rising_since_s if lo.rising_since_s is not None else tel.t_s) if rising else None


# -- tick conditions -------------------------------------------------------------------------------


def spool_up(s: FlightState, k: TickInputs) -> str | None:
    if s.armed_t_s is not None and k.t_s - s.armed_t_s >= s.limits.arm_s - 1e-9:
        return f"unlocked (zero thrust for {k.t_s - s.armed_t_s:.2f} s); the thrust ramps up from the floor at z = {k.z:.3f} m"
    return None


def _thrust_words(s: FlightState, thrust_n: float) -> str:
    return f"{thrust_n:.3f} N ({s.calibration.units(thrust_n):.0f} units)"


def liftoff(s: FlightState, k: TickInputs) -> str | None:
    lo = s.liftoff
    if lo.rising_since_s is None or k.telemetry.t_s - lo.rising_since_s < s.limits.liftoff_hold_s - 1e-9:
        return None
    return (f"lifted off at thrust {_thrust_words(s, lo.ramp_n(k.t_s))} ({k.t_s - lo.t0_s:.2f} s into the ramp; the "
            f"calibration's hover is {_thrust_words(s, lo.calibration_hover_n)}): z = {k.z:.3f} m, vz = {k.vz:+.3f} m/s")


def no_liftoff(s: FlightState, k: TickInputs) -> str | None:
    lo = s.liftoff
    if k.t_s - lo.at_limit_s < s.limits.liftoff_timeout_s - 1e-9:
        return None
    return (f"the vehicle did not lift off at thrust {_thrust_words(s, lo.limit_n)} held {k.t_s - lo.at_limit_s:.1f} s "
            f"(the calibration's hover is {_thrust_words(s, lo.calibration_hover_n)}): motors off, no flight; check the "
            "battery and calibrate (cfdeploy calibrate)")


def takeoff_done(s: FlightState, k: TickInputs) -> str | None:
    t0, _, r1, duration = s.takeoff
    if not takeoff_over(k.t_s - t0, duration) or not abs(k.z - r1) <= s.limits.takeoff_reach_m:
        return None
    return f"reached the first reference {r1:g} m (z = {k.z:.3f} m, {k.t_s - t0:.2f} s after the lift-off)"


def takeoff_not_reached(s: FlightState, k: TickInputs) -> str | None:
    t0, _, r1, duration = s.takeoff
    late = k.t_s - t0 - duration
    if late < s.limits.takeoff_reach_timeout_s - 1e-9:
        return None
    lo = s.liftoff
    if lo is not None and lo.height_m(k.z) < CUSHION_M:
        return (f"the vehicle did not lift off past its ground cushion (z = {k.z:.3f} m {late:.1f} s after the take-off's ramp "
                f"reached {r1:g} m, thrust {_thrust_words(s, s.last_thrust_n)}; the calibration's hover is "
                f"{_thrust_words(s, lo.calibration_hover_n)}): check the battery and calibrate (cfdeploy calibrate)")
    return (f"the vehicle is at z = {k.z:.3f} m {late:.1f} s after the take-off's ramp reached {r1:g} m (limit "
            f"{s.limits.takeoff_reach_m:g} m within {s.limits.takeoff_reach_timeout_s:g} s): the policy does not fly this vehicle")

#: Every condition written above; table.py binds each to its row (with conditions.py's).
TICK_CONDITIONS: tuple[TickCondition, ...] = (spool_up, liftoff, no_liftoff, takeoff_done, takeoff_not_reached)
