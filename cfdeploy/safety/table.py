"""Policy: the table of every fault -> action (and normal) transition, each row bound to the condition that decides it.

PX4's failsafe framework is the model: which condition triggers what is
written down here, once, as data; the conditions themselves are in
``conditions.py`` and, for the take-off's rows, ``takeoff_conditions.py``
(detection) and how the table is evaluated (one phase
change per tick, first row in table order wins, the command limits after)
in ``machine.py`` (mechanism). docs/safety.md renders the table
(``docs.py``) and tests/safety/test_safety.py runs every row from every phase it
leaves.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from cfdeploy.safety import conditions as detect
from cfdeploy.safety import takeoff_conditions as detect_takeoff
from cfdeploy.safety.conditions import CommandLimit, PreflightCheck, TickCondition
from cfdeploy.safety.phases import AIRBORNE, BLIND, FLOWN, LANDING_PHASES, POLICY_PHASES, SEEN, Action, Phase

# When a row is decided: by preflight(), by step() before the command is formed
# (phase changes, one per tick, first row in table order wins), or on the command.
PREFLIGHT, TICK, COMMAND = "preflight", "tick", "command"


@dataclass(frozen=True)
class Transition:
    """One written-down fault -> action (or normal) transition.

    ``condition`` is in words; ``{field}`` placeholders are SafetyLimits fields,
    filled in when rendered. ``check`` is the code that decides it, of the
    kind ``when`` says (conditions.py, takeoff_conditions.py); None only for the ARM row, which holds
    when no refusal does. ``target`` None: the phase does not change (a limit
    on the command). ``failsafe``: taking it makes the process exit 1.
    """

    kind: str
    when: str
    sources: tuple[Phase, ...]
    condition: str
    check: PreflightCheck | TickCondition | CommandLimit | None
    action: Action
    target: Phase | None
    failsafe: bool = False


P = Phase
_EMERGENCY_FROM = (P.ARMED, *AIRBORNE)
_SEEN_FROM = (P.ARMED, *SEEN)  # where the machine reads the telemetry (HOLD and BLIND_DESCENT fly without it)
_GAP = ("no telemetry for {stale_telemetry_s:g} s, but the vehicle answered within {max_uplink_silence_s:g} s (the uplink "
        "works: a backend that can tell)")

#: The table. Order is priority: within a tick, the first row that holds for the phase wins.
#: Each row: kind, when, from which phases, the condition in words; then its check, action, target, failsafe.
TRANSITIONS: tuple[Transition, ...] = (
    # preflight: every check runs, each refusal names its reason
    Transition("preflight_link", PREFLIGHT, (P.PREFLIGHT,), "the link is not up",
               detect.preflight_link, Action.REFUSE, P.PREFLIGHT),
    Transition("preflight_round_trip", PREFLIGHT, (P.PREFLIGHT,),
               "the link's measured round trip over {max_round_trip_periods:g} control periods (where the backend measures it)",
               detect.preflight_round_trip, Action.REFUSE, P.PREFLIGHT),
    Transition("preflight_telemetry", PREFLIGHT, (P.PREFLIGHT,),
               "no telemetry yet, or the newest sample is older than {stale_telemetry_s:g} s",
               detect.preflight_telemetry, Action.REFUSE, P.PREFLIGHT),
    Transition("preflight_battery", PREFLIGHT, (P.PREFLIGHT,),
               "vbat missing, or under {min_preflight_battery_v:g} V (unloaded)",
               detect.preflight_battery, Action.REFUSE, P.PREFLIGHT),
    Transition("preflight_estimator", PREFLIGHT, (P.PREFLIGHT,),
               "z not finite or outside [{min_rest_z_m:g}, {max_rest_z_m:g}] m, |vz| over {max_rest_abs_vz_m_s:g} m/s, "
               "or var_z over {max_var_z_m2:g} m^2 (where reported)",
               detect.preflight_estimator, Action.REFUSE, P.PREFLIGHT),
    Transition("preflight_card", PREFLIGHT, (P.PREFLIGHT,),
               "no model card, or one made for another plant than the vehicle's",
               detect.preflight_card, Action.REFUSE, P.PREFLIGHT),
    Transition("preflight_calibration", PREFLIGHT, (P.PREFLIGHT,),
               "no vehicle calibration, or hover_thrust_n, max_thrust_n, newtons_per_unit not given (positive, "
               "min < hover < max)",
               detect.preflight_calibration, Action.REFUSE, P.PREFLIGHT),
    Transition("armed", PREFLIGHT, (P.PREFLIGHT,), "every preflight check passes",
               None, Action.ARM, P.ARMED),
    # emergency stop: the host was gone, the link is gone, or nothing a landing needs can be trusted
    Transition("host_stalled", TICK, _EMERGENCY_FROM,
               "the host's own clock jumped over {max_host_stall_s:g} s between two ticks (the process was stopped or starved)",
               detect.host_stalled, Action.EMERGENCY_STOP, P.EMERGENCY_STOP, True),
    Transition("link_lost", TICK, _EMERGENCY_FROM, "the backend reports the link lost",
               detect.link_lost, Action.EMERGENCY_STOP, P.EMERGENCY_STOP, True),
    # a telemetry gap while the uplink works (before stale_telemetry, which then takes only a link silent both ways)
    Transition("telemetry_gap", TICK, POLICY_PHASES, _GAP, detect.telemetry_gap, Action.HOLD, P.HOLD),
    Transition("telemetry_gap", TICK, (P.LIFTOFF, *LANDING_PHASES), _GAP, detect.telemetry_gap, Action.DESCEND_BLIND, P.BLIND_DESCENT,
               True),
    Transition("link_silent", TICK, BLIND, "nothing heard from the vehicle for {max_uplink_silence_s:g} s either (the link is gone)",
               detect.link_silent, Action.EMERGENCY_STOP, P.EMERGENCY_STOP, True),
    Transition("stale_telemetry", TICK, _SEEN_FROM, "no telemetry, or the newest sample older than {stale_telemetry_s:g} s",
               detect.stale_telemetry, Action.EMERGENCY_STOP, P.EMERGENCY_STOP, True),
    Transition("estimate_not_finite", TICK, _SEEN_FROM, "z or vz not finite",
               detect.estimate_not_finite, Action.EMERGENCY_STOP, P.EMERGENCY_STOP, True),
    Transition("geofence_floor", TICK, FLOWN, "z under {min_z_m:g} m (an estimate below the floor)",
               detect.geofence_floor, Action.EMERGENCY_STOP, P.EMERGENCY_STOP, True),
    Transition("ceiling", TICK, SEEN, "z over {ceiling_z_m:g} m (the landing did not stop the climb)",
               detect.ceiling, Action.EMERGENCY_STOP, P.EMERGENCY_STOP, True),
    Transition("stop_requested", TICK, (P.FAILSAFE_LANDING, P.BLIND_DESCENT),
               "Ctrl-C or SIGTERM again during a failsafe landing or a blind descent (the operator's kill)",
               detect.stop_requested, Action.EMERGENCY_STOP, P.EMERGENCY_STOP, True),
    # failsafe landing: the link lives, so land under control
    Transition("non_finite_action", TICK, POLICY_PHASES, "the controller's thrust is not finite (replaced by the landing's)",
               detect.non_finite_action, Action.FAILSAFE_LAND, P.FAILSAFE_LANDING, True),
    Transition("geofence_z", TICK, FLOWN, "z over {max_z_m:g} m",
               detect.geofence_z, Action.FAILSAFE_LAND, P.FAILSAFE_LANDING, True),
    Transition("geofence_vz", TICK, FLOWN, "|vz| over {max_abs_vz_m_s:g} m/s",
               detect.geofence_vz, Action.FAILSAFE_LAND, P.FAILSAFE_LANDING, True),
    Transition("low_battery", TICK, FLOWN, "vbat under {min_battery_v:g} V in every sample for {low_battery_hold_s:g} s",
               detect.low_battery, Action.FAILSAFE_LAND, P.FAILSAFE_LANDING, True),
    Transition("overruns", TICK, FLOWN, "more than {max_overruns} loop overruns within {overrun_window_s} s",
               detect.overruns, Action.FAILSAFE_LAND, P.FAILSAFE_LANDING, True),
    Transition("stop_requested", TICK, (P.LIFTOFF, P.TAKEOFF, P.FLYING, P.LANDING), "Ctrl-C or SIGTERM",
               detect.stop_requested, Action.FAILSAFE_LAND, P.FAILSAFE_LANDING, True),
    Transition("stop_requested", TICK, (P.PREFLIGHT, P.ARMED), "Ctrl-C or SIGTERM before takeoff",
               detect.stop_requested, Action.DISARM, P.DISARMED, True),
    # through a telemetry gap: hold, then descend blind; a landing under control once the telemetry is back
    Transition("stop_requested", TICK, (P.HOLD,), "Ctrl-C or SIGTERM during a hold (no telemetry to land on)",
               detect.stop_requested, Action.DESCEND_BLIND, P.BLIND_DESCENT, True),
    Transition("telemetry_back", TICK, (P.HOLD,), "a sample newer than the gap, within {stale_telemetry_s:g} s",
               detect.telemetry_back, Action.RESUME, P.FLYING),
    Transition("telemetry_back", TICK, (P.BLIND_DESCENT,), "a sample newer than the gap, within {stale_telemetry_s:g} s",
               detect.telemetry_back, Action.FAILSAFE_LAND, P.FAILSAFE_LANDING, True),
    Transition("gap_too_long", TICK, (P.HOLD,), "held for {gap_hold_s:g} s without telemetry",
               detect.gap_too_long, Action.DESCEND_BLIND, P.BLIND_DESCENT, True),
    Transition("blind_touchdown", TICK, (P.BLIND_DESCENT,),
               "the dead-reckoned altitude {blind_error_m:g} + {blind_overshoot_m:g} m under the floor (sinking at {landing_rate_m_s:g} m/s)",
               detect.blind_touchdown, Action.MOTORS_OFF, P.LANDED),
    # the normal path
    Transition("spool_up", TICK, (P.ARMED,), "zero thrust (the unlock setpoint) sent for {arm_s:g} s",
               detect_takeoff.spool_up, Action.LIFT_OFF, P.LIFTOFF),
    Transition("liftoff", TICK, (P.LIFTOFF,),
               "z over the floor by {liftoff_z_m:g} m and vz over {liftoff_vz_m_s:g} m/s for {liftoff_hold_s:g} s (the thrust "
               "ramping from {liftoff_thrust_start:g} hovers at {liftoff_thrust_rate:g} hovers/s): this flight's hover is found",
               detect_takeoff.liftoff, Action.TAKE_OFF, P.TAKEOFF),
    Transition("no_liftoff", TICK, (P.LIFTOFF,),
               "no lift-off with the ramp at the calibration's max_thrust_n for {liftoff_timeout_s:g} s",
               detect_takeoff.no_liftoff, Action.NO_FLIGHT, P.LANDED, True),
    Transition("takeoff_done", TICK, (P.TAKEOFF,),
               "the reference ramp (from the lift-off's z at {takeoff_rate_m_s:g} m/s) reached the profile's first reference, "
               "and z is within {takeoff_reach_m:g} m of it",
               detect_takeoff.takeoff_done, Action.FLY_PROFILE, P.FLYING),
    Transition("takeoff_not_reached", TICK, (P.TAKEOFF,),
               "z not within {takeoff_reach_m:g} m of the first reference {takeoff_reach_timeout_s:g} s after the ramp reached it",
               detect_takeoff.takeoff_not_reached, Action.FAILSAFE_LAND, P.FAILSAFE_LANDING, True),
    Transition("not_following", TICK, (P.FLYING,),
               "|r - z| over {max_tracking_error_m:g} m for {max_tracking_error_s:g} s (the vehicle does not follow the profile)",
               detect.not_following, Action.FAILSAFE_LAND, P.FAILSAFE_LANDING, True),
    Transition("profile_done", TICK, (P.FLYING,), "the profile's duration has elapsed",
               detect.profile_done, Action.LAND, P.LANDING),
    Transition("touchdown", TICK, LANDING_PHASES,
               "z under {touchdown_z_m:g} m and |vz| under {touchdown_vz_m_s:g} m/s (after the expected descent + "
               "{landing_timeout_margin_s:g} s: z under {touchdown_z_m:g} m alone), held for {touchdown_hold_s:g} s",
               detect.touchdown, Action.MOTORS_OFF, P.LANDED),
    Transition("disarm", TICK, (P.LANDED,), "one tick of motors off on the floor",
               detect.disarm, Action.DISARM, P.DISARMED),
    # limits on the command, every tick that makes thrust (policy or landing)
    Transition("thrust_clamp", COMMAND, AIRBORNE, "the thrust outside [min_thrust_n, max_thrust_n] of the calibration",
               detect.thrust_clamp, Action.CLAMP, None),
    Transition("thrust_rate_limit", COMMAND, AIRBORNE, "the thrust changes faster than {max_thrust_rate_n_s:g} N/s",
               detect.thrust_rate_limit, Action.RATE_LIMIT, None),
    # last, so that no other limit raises a command over it
    Transition("dead_man_envelope", COMMAND, AIRBORNE,
               "the thrust, were it the last setpoint (held until the firmware cuts, then cut), would take the vehicle over "
               "{ceiling_z_m:g} m or to the floor faster than {max_impact_m_s:g} m/s (a vehicle with an envelope)",
               detect.dead_man_envelope, Action.CLAMP, None),
)


def resume_targets(row: Transition) -> tuple[Phase, ...]:
    """Where a row can take the machine: a RESUME row back to the phase held, any other to its target."""
    if row.action is Action.RESUME:
        return POLICY_PHASES
    return () if row.target is None else (row.target,)


def row_for(kind: str, phase: Phase) -> Transition:
    """The row that ``kind`` takes from ``phase`` (KeyError if none)."""
    for row in TRANSITIONS:
        if row.kind == kind and phase in row.sources:
            return row
    raise KeyError((kind, phase))


def _check_table() -> None:
    """Fails on import: a row without its one check, a check without a row, or two rows for one (kind, phase).

    Every row but the ARM one carries a check written in conditions.py (or
    takeoff_conditions.py) for its ``when``; the rows of one kind share one check, and no check serves two
    kinds; every check written there is bound to a row.
    """
    written: dict[str, tuple[Callable[..., object], ...]] = {
        PREFLIGHT: detect.PREFLIGHT_CHECKS, TICK: detect.TICK_CONDITIONS + detect_takeoff.TICK_CONDITIONS,
        COMMAND: detect.COMMAND_LIMITS,
    }
    check_of: dict[str, Callable[..., object] | None] = {}
    kind_of: dict[Callable[..., object], str] = {}
    seen = set()
    for row in TRANSITIONS:
        if row.action is Action.ARM:
            if row.check is not None:
                raise RuntimeError(f"safety table: the ARM row {row.kind!r} holds when no refusal does; it takes no check")
        elif row.check not in written[row.when]:
            raise RuntimeError(f"safety table: {row.when} row {row.kind!r} has no {row.when} check from conditions.py or takeoff_conditions.py")
        if check_of.setdefault(row.kind, row.check) is not row.check:
            raise RuntimeError(f"safety table: the rows of {row.kind!r} carry different checks")
        if row.check is not None and kind_of.setdefault(row.check, row.kind) != row.kind:
            raise RuntimeError(f"safety table: one check for {kind_of[row.check]!r} and {row.kind!r}")
        for phase in row.sources:
            if (row.kind, phase) in seen:
                raise RuntimeError(f"safety table: two rows for {row.kind!r} from {phase.value}")
            seen.add((row.kind, phase))
    unbound = [check.__name__ for checks in written.values() for check in checks if check not in kind_of]
    if unbound:
        raise RuntimeError(f"safety table: checks without rows: {sorted(unbound)}")


_check_table()
