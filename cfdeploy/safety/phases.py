"""The vocabulary of the safety layer: the phases of a flight and the actions a row of the table takes.

Both the table (``table.py``: which condition takes which action) and the
machine (``machine.py``: what each phase sends) speak in these.
"""

from __future__ import annotations

from enum import Enum


class Phase(str, Enum):
    PREFLIGHT = "preflight"
    ARMED = "armed"
    TAKEOFF = "takeoff"
    FLYING = "flying"
    LANDING = "landing"
    LANDED = "landed"
    DISARMED = "disarmed"
    FAILSAFE_LANDING = "failsafe_landing"
    EMERGENCY_STOP = "emergency_stop"
    HOLD = "hold"  # no telemetry, the uplink works: hold where the vehicle was (dead-reckoned), wait for it to return
    BLIND_DESCENT = "blind_descent"  # no telemetry for longer: sink at the landing's rate on the dead-reckoned altitude
    # (last, so that the codes of the phases before it in log.csv stay what they were)
    LIFTOFF = "liftoff"  # on the floor: the thrust ramps up until the vehicle lifts off; what it took is this flight's hover


class Action(str, Enum):
    """What a row of the table does; the value is the Event's ``action``."""

    REFUSE = "refuse"  # preflight: do not start; the caller exits with code 2
    ARM = "arm"
    LIFT_OFF = "lift_off"  # from the floor: ramp the thrust until the vehicle lifts off (the hover is found)
    TAKE_OFF = "take_off"  # lifted off: ramp the reference from the measured z to the first reference, the policy in control
    NO_FLIGHT = "no_flight"  # never lifted off: motors off on the floor, and the flight did not happen
    FLY_PROFILE = "fly_profile"
    LAND = "land"  # the normal, controlled landing
    MOTORS_OFF = "motors_off"  # on the floor: thrust 0
    DISARM = "disarm"
    FAILSAFE_LAND = "failsafe_landing"  # the controlled landing, after a fault: the link still works
    EMERGENCY_STOP = "emergency_stop"  # motors off now and the vehicle's emergency stop: the link does not
    CLAMP = "clamp"
    RATE_LIMIT = "rate_limit"
    HOLD = "hold"  # a telemetry gap while the uplink works: the hold thrust (hover, corrected by the dead-reckoned vz)
    RESUME = "resume"  # telemetry back during a hold: the phase held (TAKEOFF or FLYING) again, the policy in control
    DESCEND_BLIND = "descend_blind"  # the gap outlasts the hold (or comes in a landing): sink blind, cut on the estimate


SEEN = (Phase.LIFTOFF, Phase.TAKEOFF, Phase.FLYING, Phase.LANDING, Phase.FAILSAFE_LANDING)  # airborne (or lifting), with telemetry
BLIND = (Phase.HOLD, Phase.BLIND_DESCENT)  # airborne, without telemetry: flown on the dead-reckoned state
AIRBORNE = (*SEEN, *BLIND)
POLICY_PHASES = (Phase.TAKEOFF, Phase.FLYING)
FLOWN = (Phase.LIFTOFF, *POLICY_PHASES)  # flown with telemetry, not landing: the geofence, battery and overrun rows watch
LANDING_PHASES = (Phase.LANDING, Phase.FAILSAFE_LANDING)
TERMINAL = (Phase.DISARMED, Phase.EMERGENCY_STOP)

# log.csv's "phase" column: a flight's every row, and the realistic dry run's (its take-off, then its profile)
PHASE_CODES = {phase.value: i for i, phase in enumerate(Phase)}
# the take-off's rows (LIFTOFF's, then TAKEOFF's): step 1 of a flight, and of the realistic dry run, is measured from
# the altitude at the first of them (the floor)
TAKEOFF_CODES = (PHASE_CODES[Phase.LIFTOFF.value], PHASE_CODES[Phase.TAKEOFF.value])
