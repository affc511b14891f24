"""Detection: the code that decides whether each row of the table holds.

Three kinds, by when they are decided (``table.py`` binds each row to one):

- preflight checks, ``(PreflightInputs) -> reason or None``: a reason refuses the start;
- tick conditions, ``(FlightState, TickInputs) -> reason or None``: a reason takes the row;
- command limits, ``(FlightState, TickInputs, thrust_n) -> (thrust_n, acted)``: the thrust after the limit.

Each function is named after the kind of the row it decides. They decide
only: which phase change follows, and which row wins when several hold, is
the table's and the machine's. The reasons carry the measured value and the
limit; they are what the events and the user read. The take-off's rows
(ARMED -> LIFTOFF -> TAKEOFF -> FLYING) are decided in ``takeoff_conditions.py``.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Callable

from cfdeploy.safety.dead_reckoning import DeadReckoning
from cfdeploy.safety.envelope import DeadManEnvelope
from cfdeploy.safety.inputs import PreflightInputs, ReferenceProfile, TickInputs, age_s
from cfdeploy.safety.limits import SafetyLimits, ThrustCalibration
from cfdeploy.safety.phases import BLIND, FLOWN, LANDING_PHASES, Phase
from cfdeploy.safety.takeoff import LiftoffState

PreflightCheck = Callable[[PreflightInputs], "str | None"]
TickCondition = Callable[["FlightState", TickInputs], "str | None"]
CommandLimit = Callable[["FlightState", TickInputs, float], "tuple[float, bool]"]


@dataclass
class FlightState:
    """What the tick conditions and the command limits read besides the tick: one flight's memory.

    The phase clocks are set by the machine when it takes a row; the
    trackers by ``track_battery``, ``track_overruns`` and ``track_rotor_thrust``
    every tick, before the rows are decided; the last command by the machine
    after each tick. ``envelope``: the vehicle's dead-man envelope, or None
    (a vehicle it does not model: the limit never acts).
    """

    profile: ReferenceProfile
    calibration: ThrustCalibration | None
    limits: SafetyLimits
    envelope: DeadManEnvelope | None = None
    # the phase clocks
    armed_t_s: float | None = None
    liftoff: LiftoffState | None = None  # the thrust ramp from the floor, and what it found
    takeoff: tuple[float, float, float, float] | None = None  # t0, z0, r1, duration
    fly_t_s: float | None = None
    landing_deadline_s: float = math.inf
    # the trackers
    low_battery_since_s: float | None = None
    off_track_since_s: float | None = None  # since when FLYING's tracking error has been over max_tracking_error_m
    touchdown_since_s: float | None = None  # since when the touchdown condition has held (a landing phase)
    overrun_history: deque[tuple[float, int]] = field(default_factory=deque)  # (t_s, the loop's overrun count then)
    overruns_before_window: int = 0
    # the last command (the rate limit's), and the rotor thrust it is bringing (the envelope's)
    last_t_s: float | None = None
    last_thrust_n: float = 0.0
    rotor_thrust_n: float = 0.0
    # a telemetry gap: the dead-reckoned state, the newest sample before the gap, and the hold or descent under way
    reckoning: DeadReckoning | None = None
    gap_sample_t_s: float | None = None  # the newest sample's time when the gap was taken (a newer one ends it)
    hold: tuple[float, Phase, float] | None = None  # when the hold began, the phase it holds, the altitude it holds
    blind: tuple[float, float] | None = None  # when the blind descent began, and the dead-reckoned altitude then
    reckoning_error_m: float | None = None  # the sample that ended a gap minus the reckoning's altitude then


# -- the trackers --------------------------------------------------------------------------------


def track_battery(s: FlightState, phase: Phase, k: TickInputs) -> None:
    """Low battery must hold in every sample for low_battery_hold_s; a missing sample neither starts nor resets it."""
    if phase not in FLOWN:
        s.low_battery_since_s = None
        return
    vbat = None if k.telemetry is None else k.telemetry.vbat_v
    if vbat is None or not math.isfinite(vbat):
        return
    if vbat < s.limits.min_battery_v:
        if s.low_battery_since_s is None:
            s.low_battery_since_s = k.telemetry.t_s
    else:
        s.low_battery_since_s = None


def track_overruns(s: FlightState, k: TickInputs) -> None:
    """Keep the overrun count as it was ``overrun_window_s`` ago, so the condition counts the last window only."""
    history = s.overrun_history
    history.append((k.t_s, k.overruns))
    while history and history[0][0] < k.t_s - s.limits.overrun_window_s:
        s.overruns_before_window = history.popleft()[1]


def track_touchdown(s: FlightState, phase: Phase, k: TickInputs) -> None:
    """Since when the vehicle has looked landed (z low, and |vz| low or the landing past its time): it must hold."""
    lim = s.limits
    looks_landed = phase in LANDING_PHASES and k.z < lim.touchdown_z_m and (
        abs(k.vz) < lim.touchdown_vz_m_s or k.t_s >= s.landing_deadline_s)
    if not looks_landed:
        s.touchdown_since_s = None
    elif s.touchdown_since_s is None:
        s.touchdown_since_s = k.t_s


def track_tracking(s: FlightState, phase: Phase, k: TickInputs) -> None:
    """Since when FLYING's tracking error |r - z| has been over max_tracking_error_m (reset under it)."""
    if phase is not Phase.FLYING or s.fly_t_s is None or not math.isfinite(k.z):
        s.off_track_since_s = None
        return
    error = abs(float(s.profile.reference(k.t_s - s.fly_t_s)) - k.z)
    if error <= s.limits.max_tracking_error_m:
        s.off_track_since_s = None
    elif s.off_track_since_s is None:
        s.off_track_since_s = k.t_s


def track_rotor_thrust(s: FlightState, k: TickInputs) -> None:
    """The rotor thrust now, by the envelope's lag, under the command held since the last tick."""
    if s.envelope is not None and s.last_t_s is not None:
        s.rotor_thrust_n = s.envelope.rotor_after_n(s.rotor_thrust_n, s.last_thrust_n, k.t_s - s.last_t_s)


def track_dead_reckoning(s: FlightState, phase: Phase, k: TickInputs) -> None:
    """The dead-reckoned state now: reset by each new sample (dated back by the estimator's delay), carried on under
    the thrust sent since. Kept in every airborne phase, so a gap starts from the state just before it; a sample that
    ends a gap first says how far off the reckoning was (``reckoning_error_m``)."""
    if s.calibration is None:
        return
    if s.reckoning is None:
        s.reckoning = DeadReckoning(s.calibration.hover_thrust_n, s.envelope)
    r, tel = s.reckoning, k.telemetry
    if (tel is not None and tel.t_s != r.sample_t_s and math.isfinite(tel.z_m) and math.isfinite(tel.vz_m_s)
            and k.age_s <= s.limits.stale_telemetry_s):
        sampled_s = min(tel.t_s - s.calibration.state_delay_s, k.t_s)
        if phase in BLIND and r.t_s is not None:
            r.advance(max(sampled_s, r.t_s), s.last_thrust_n)
            s.reckoning_error_m = tel.z_m - r.z_m  # (the sample is a tick old at most: a few mm at a hold's speeds)
        r.observe(sampled_s, tel.z_m, tel.vz_m_s, s.rotor_thrust_n)
        r.sample_t_s = tel.t_s
    r.ground_effect_margin_m = s.limits.blind_error_m if phase is Phase.BLIND_DESCENT else 0.0  # (as last tick's command)
    r.advance(k.t_s, s.last_thrust_n)


# -- preflight checks ------------------------------------------------------------------------------


def preflight_link(p: PreflightInputs) -> str | None:
    return None if p.link_alive else "the link is not up"


def preflight_telemetry(p: PreflightInputs) -> str | None:
    if p.telemetry is None:
        return "no telemetry received yet"
    age = age_s(p.t_s, p.telemetry)
    if not age <= p.limits.stale_telemetry_s:
        return f"the newest telemetry is {age * 1e3:.0f} ms old (limit {p.limits.stale_telemetry_s * 1e3:.0f} ms)"
    return None


def preflight_battery(p: PreflightInputs) -> str | None:
    vbat = None if p.telemetry is None else p.telemetry.vbat_v
    if vbat is None or not math.isfinite(vbat):
        return "no battery voltage in the telemetry"
    if vbat < p.limits.min_preflight_battery_v:
        return f"battery {vbat:.2f} V is under {p.limits.min_preflight_battery_v:g} V: charge or swap it"
    return None


def preflight_estimator(p: PreflightInputs) -> str | None:
    if p.telemetry is None:
        return "no state estimate received yet"
    limits = p.limits
    z, vz, var = p.telemetry.z_m, p.telemetry.vz_m_s, p.telemetry.var_z_m2
    if not (math.isfinite(z) and math.isfinite(vz)):
        return f"the state estimate is not finite (z = {z!r}, vz = {vz!r})"
    if not limits.min_rest_z_m <= z <= limits.max_rest_z_m:
        return f"estimated z = {z:.3f} m at rest, outside [{limits.min_rest_z_m:g}, {limits.max_rest_z_m:g}] m"
    if abs(vz) > limits.max_rest_abs_vz_m_s:
        return f"estimated |vz| = {abs(vz):.3f} m/s at rest, over {limits.max_rest_abs_vz_m_s:g} m/s"
    if var is not None and not var <= limits.max_var_z_m2:
        return f"the estimator's z variance {var:.3g} m^2 is over {limits.max_var_z_m2:g} m^2 (not converged)"
    return None


def preflight_round_trip(p: PreflightInputs) -> str | None:
    period_s = getattr(p.card, "period_s", None)
    if p.round_trip_s is None or period_s is None:
        return None  # a backend that cannot measure it, or no card to give the period (preflight_card refuses that)
    bound_s = p.limits.max_round_trip_periods * period_s
    if not p.round_trip_s <= bound_s:
        return (f"the link's round trip is {p.round_trip_s * 1e3:.0f} ms, over {bound_s * 1e3:.0f} ms "
                f"({p.limits.max_round_trip_periods:g} control periods of {period_s * 1e3:g} ms): too slow to fly")
    return None


def preflight_card(p: PreflightInputs) -> str | None:
    if p.card is None:
        return "no model card"
    if getattr(p.card, "plant", None) != p.plant:
        return f"the model card was made for plant {getattr(p.card, 'plant', None)!r}, not {p.plant!r}"
    return None


def preflight_calibration(p: PreflightInputs) -> str | None:
    calibration = p.calibration
    if calibration is None:
        return "no vehicle calibration (hover thrust, newtons per unit)"
    problems = calibration.problems()
    return f"vehicle calibration {calibration.name or '(unnamed)'}: {'; '.join(problems)}" if problems else None


# -- tick conditions -------------------------------------------------------------------------------


def host_stalled(s: FlightState, k: TickInputs) -> str | None:
    gap = k.t_s - s.last_t_s if s.last_t_s is not None else 0.0
    if gap > s.limits.max_host_stall_s:
        return (f"the host did not run for {gap:.2f} s (its process was stopped or starved; limit {s.limits.max_host_stall_s:g} s): "
                "the vehicle was on its own")
    return None


def link_lost(s: FlightState, k: TickInputs) -> str | None:
    if k.link_alive:
        return None
    if k.link_lost_reason:
        return f"the link is lost: {k.link_lost_reason}"
    return "the link is lost: motors off (the firmware would keep the last thrust for 2 s)"


def stale_telemetry(s: FlightState, k: TickInputs) -> str | None:
    if k.telemetry is None:
        return "no telemetry received"
    age = k.age_s
    if not age <= s.limits.stale_telemetry_s:
        return f"the newest telemetry is {age * 1e3:.0f} ms old (limit {s.limits.stale_telemetry_s * 1e3:.0f} ms)"
    return None


def _uplink_heard(s: FlightState, k: TickInputs) -> bool:
    return k.uplink_age_s is not None and k.uplink_age_s <= s.limits.max_uplink_silence_s


def telemetry_gap(s: FlightState, k: TickInputs) -> str | None:
    if k.telemetry is None or k.age_s <= s.limits.stale_telemetry_s or not _uplink_heard(s, k):
        return None
    r = s.reckoning
    where = f"; dead-reckoned z = {r.z_m:.3f} m, vz = {r.vz_m_s:+.3f} m/s" if r is not None else ""
    return (f"the newest telemetry is {k.age_s * 1e3:.0f} ms old (limit {s.limits.stale_telemetry_s * 1e3:.0f} ms), but the "
            f"vehicle answered {k.uplink_age_s * 1e3:.0f} ms ago: the uplink works{where}")


def link_silent(s: FlightState, k: TickInputs) -> str | None:
    if _uplink_heard(s, k):
        return None
    heard = "the backend cannot tell" if k.uplink_age_s is None else f"nothing for {k.uplink_age_s * 1e3:.0f} ms"
    return (f"no telemetry for {k.age_s * 1e3:.0f} ms and the vehicle silent too ({heard}, limit "
            f"{s.limits.max_uplink_silence_s * 1e3:.0f} ms): the link is gone, nothing sent arrives; the vehicle's own "
            "watchdog and the dead-man envelope bound what it does")


def telemetry_back(s: FlightState, k: TickInputs) -> str | None:
    tel = k.telemetry
    if tel is None or s.gap_sample_t_s is None or tel.t_s <= s.gap_sample_t_s or k.age_s > s.limits.stale_telemetry_s:
        return None
    if not (math.isfinite(tel.z_m) and math.isfinite(tel.vz_m_s)):
        return None
    error = s.reckoning_error_m
    off = f" (dead reckoning was {error:+.3f} m off)" if error is not None else ""
    return f"telemetry back after {tel.t_s - s.gap_sample_t_s:.2f} s without: z = {tel.z_m:.3f} m, vz = {tel.vz_m_s:+.3f} m/s{off}"


def gap_too_long(s: FlightState, k: TickInputs) -> str | None:
    if s.hold is None or k.t_s - s.hold[0] < s.limits.gap_hold_s - 1e-9:
        return None
    r = s.reckoning
    return (f"held {k.t_s - s.hold[0]:.2f} s without telemetry (limit {s.limits.gap_hold_s:g} s): descending blind at "
            f"{s.limits.landing_rate_m_s:g} m/s from the dead-reckoned z = {r.z_m:.3f} m")


def blind_touchdown(s: FlightState, k: TickInputs) -> str | None:
    r, lim = s.reckoning, s.limits
    under_m = lim.blind_error_m + lim.blind_overshoot_m
    if r is None or r.z_m > -under_m:
        return None
    return (f"the dead-reckoned altitude is {r.z_m:.3f} m, {under_m:g} m under the floor: on the floor "
            f"whatever the estimate's error (up to {lim.blind_error_m:g} m), motors off")


def estimate_not_finite(s: FlightState, k: TickInputs) -> str | None:
    if math.isfinite(k.z) and math.isfinite(k.vz):
        return None
    return f"the state estimate is not finite (z = {k.z!r}, vz = {k.vz!r}): nothing to land on"


def geofence_floor(s: FlightState, k: TickInputs) -> str | None:
    if k.z < s.limits.min_z_m:
        return f"estimated z = {k.z:.3f} m is under the floor limit {s.limits.min_z_m:g} m: the estimator is wrong"
    return None


def ceiling(s: FlightState, k: TickInputs) -> str | None:
    if k.z > s.limits.ceiling_z_m:
        return f"z = {k.z:.3f} m is over the ceiling {s.limits.ceiling_z_m:g} m"
    return None


def stop_requested(s: FlightState, k: TickInputs) -> str | None:
    return f"{k.stop_source} received" if k.new_stop else None


def non_finite_action(s: FlightState, k: TickInputs) -> str | None:
    return None if math.isfinite(k.thrust_n) else f"the controller returned thrust {k.thrust_n!r}"


def geofence_z(s: FlightState, k: TickInputs) -> str | None:
    return f"z = {k.z:.3f} m is over the geofence {s.limits.max_z_m:g} m" if k.z > s.limits.max_z_m else None


def geofence_vz(s: FlightState, k: TickInputs) -> str | None:
    if abs(k.vz) > s.limits.max_abs_vz_m_s:
        return f"|vz| = {abs(k.vz):.3f} m/s is over the limit {s.limits.max_abs_vz_m_s:g} m/s"
    return None


def low_battery(s: FlightState, k: TickInputs) -> str | None:
    since = s.low_battery_since_s
    if since is None or k.telemetry is None:
        return None
    held = k.telemetry.t_s - since
    if held >= s.limits.low_battery_hold_s - 1e-9:
        return f"battery {k.telemetry.vbat_v:.2f} V under {s.limits.min_battery_v:g} V for {held:.2f} s"
    return None


def overruns(s: FlightState, k: TickInputs) -> str | None:
    recent = k.overruns - s.overruns_before_window
    if recent > s.limits.max_overruns:
        return (f"{recent} loop overruns within {s.limits.overrun_window_s:g} s exceed the limit {s.limits.max_overruns} "
                f"({k.overruns} in the flight)")
    return None


def not_following(s: FlightState, k: TickInputs) -> str | None:
    since = s.off_track_since_s
    if since is None or k.t_s - since < s.limits.max_tracking_error_s - 1e-9:
        return None
    r = float(s.profile.reference(k.t_s - s.fly_t_s))
    return (f"the vehicle has not followed the profile for {k.t_s - since:.1f} s: z = {k.z:.3f} m against the reference "
            f"{r:g} m (limit {s.limits.max_tracking_error_m:g} m for {s.limits.max_tracking_error_s:g} s)")


def profile_done(s: FlightState, k: TickInputs) -> str | None:
    if k.t_s - s.fly_t_s >= s.profile.duration_s - 1e-9:
        return f"the profile ended after {s.profile.duration_s:g} s"
    return None


def touchdown(s: FlightState, k: TickInputs) -> str | None:
    lim = s.limits
    since = s.touchdown_since_s
    if since is None or k.t_s - since < lim.touchdown_hold_s - 1e-9:
        return None
    held = f" for {k.t_s - since:.2f} s"
    if abs(k.vz) < lim.touchdown_vz_m_s:
        return f"on the floor (z = {k.z:.3f} m, vz = {k.vz:.3f} m/s){held}"
    return f"on the floor (z = {k.z:.3f} m) past the landing timeout, |vz| = {abs(k.vz):.3f} m/s{held}"


def disarm(s: FlightState, k: TickInputs) -> str | None:
    return "motors off on the floor"


# -- command limits --------------------------------------------------------------------------------


def thrust_clamp(s: FlightState, k: TickInputs, thrust_n: float) -> tuple[float, bool]:
    lo, hi = s.calibration.min_thrust_n, s.calibration.max_thrust_n
    clamped = min(max(thrust_n, lo), hi)
    return clamped, clamped != thrust_n


def thrust_rate_limit(s: FlightState, k: TickInputs, thrust_n: float) -> tuple[float, bool]:
    dt = 0.0 if s.last_t_s is None else max(k.t_s - s.last_t_s, 0.0)
    max_step = s.limits.max_thrust_rate_n_s * dt
    delta = thrust_n - s.last_thrust_n
    if abs(delta) <= max_step + 1e-12:
        return thrust_n, False
    return s.last_thrust_n + math.copysign(max_step, delta), True


def dead_man_envelope(s: FlightState, k: TickInputs, thrust_n: float) -> tuple[float, bool]:
    """At most the thrust that, held until the firmware cuts and then cut, keeps the vehicle under the envelope's top."""
    envelope = s.envelope
    if envelope is None or not (math.isfinite(k.z) and math.isfinite(k.vz)):
        return thrust_n, False
    lim, cal = s.limits, s.calibration
    # The rotors head from their lagged thrust to the last command: between the two.
    rotor_low, rotor_high = sorted((s.rotor_thrust_n, s.last_thrust_n))
    # The envelope counts the link as its bound (max_round_trip_periods); a link measured slower adds the difference.
    slower_s = max((k.round_trip_s or 0.0) - envelope.round_trip_s, 0.0)
    bound = envelope.max_thrust_n(k.z, k.vz, rotor_high, envelope.top_m(lim.ceiling_z_m, lim.max_impact_m_s), cal.min_thrust_n,
                                  thrust_n, age_s=k.age_s + slower_s, rotor_low_n=rotor_low)
    if bound is None:  # outside the envelope already: no more than the thrust that adds no climb of its own
        bound = min(thrust_n, cal.hover_thrust_n)
    return bound, bound < thrust_n


#: Every condition written above, by when it is decided (the take-off's: takeoff_conditions.TICK_CONDITIONS).
#: table.py checks on import that each is bound to a row of that kind and that every row is bound to one of
#: these: none is left over.
PREFLIGHT_CHECKS: tuple[PreflightCheck, ...] = (
    preflight_link, preflight_round_trip, preflight_telemetry, preflight_battery, preflight_estimator, preflight_card,
    preflight_calibration,
)
TICK_CONDITIONS: tuple[TickCondition, ...] = (
    host_stalled, link_lost, telemetry_gap, link_silent, stale_telemetry, estimate_not_finite, geofence_floor, ceiling,
    stop_requested, non_finite_action, geofence_z, geofence_vz, low_battery, overruns, telemetry_back, gap_too_long,
    blind_touchdown, not_following, profile_done, touchdown, disarm,
)
COMMAND_LIMITS: tuple[CommandLimit, ...] = (thrust_clamp, thrust_rate_limit, dead_man_envelope)
