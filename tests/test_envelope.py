"""The dead-man envelope: the bound on what a dying host's last command can do, checked against the realistic plant.

``cfdeploy.safety.envelope`` bounds the worst case in closed form; here the
realistic Crazyflie plant (thrust lag, drag, ground effect, the floor, the
battery) flies each allowed command from the state it was allowed in, held
until the firmware would cut, then cut, and must stay under the bound.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from cfdeploy.runtime.profiles import Profile
from cfdeploy.safety import (
    Phase,
    SafetyLimits,
    SafetyMachine,
    Telemetry,
    crazyflie_dead_man_envelope,
    crazyflie_thrust_calibration,
)
from sim.plants.crazyflie_calibration import default_calibration
from sim.plants.crazyflie_realistic import CrazyflieRealistic

VEHICLE = default_calibration()
THRUST = crazyflie_thrust_calibration(VEHICLE)
LIMITS = SafetyLimits()
ENVELOPE = crazyflie_dead_man_envelope(VEHICLE, keepalive=True, round_trip_s=0.03)
TOP = ENVELOPE.top_m(LIMITS.ceiling_z_m, LIMITS.max_impact_m_s)


def last_setpoint(z_m: float, vz_m_s: float, rotor_n: float, thrust_n: float, hold_s: float, delay_s: float) -> tuple[float, float]:
    """The realistic plant from (z, vz, rotor thrust): the old thrust while the command travels, the command held
    until the firmware cuts, then motors off until it is back on the floor. Its highest point and its speed there."""
    plant = CrazyflieRealistic(VEHICLE, step_s=0.001)
    plant.x = np.array([z_m, vz_m_s, rotor_n])
    top, impact = z_m, 0.0
    for cmd, duration in ((rotor_n / VEHICLE.newtons_per_cmd, delay_s), (thrust_n / VEHICLE.newtons_per_cmd, hold_s), (0.0, 6.0)):
        for _ in range(int(round(duration / 0.005))):
            vz_before = float(plant.x[1])
            plant.advance(cmd, 0.005)
            top = max(top, plant.output)
            if plant.output == 0.0 and vz_before < 0.0:
                impact = max(impact, -vz_before)
                if cmd == 0.0:
                    return top, impact
    return top, impact


STATES = [(0.0, 0.0), (0.02, 0.0), (0.5, 0.0), (0.5, 0.8), (0.58, 0.3), (1.0, 1.0), (1.8, 0.2),  # on the floor, climbing
          (1.0, -0.5), (0.7, -1.7), (0.3, -1.0), (0.1, -0.5), (0.05, -0.3)]  # descending, diving: braking must be allowed


@pytest.mark.parametrize("z_m,vz_m_s", STATES)
@pytest.mark.parametrize("rotor", ["hover", "full", "idle"])
def test_the_realistic_plant_never_passes_the_bound_of_the_command_the_envelope_allows(z_m, vz_m_s, rotor):
    rotor_n = {"hover": THRUST.hover_thrust_n, "full": THRUST.max_thrust_n, "idle": 0.05}[rotor]
    allowed = ENVELOPE.max_thrust_n(z_m, vz_m_s, rotor_n, TOP, 0.0, THRUST.max_thrust_n)
    if allowed is None:
        pytest.skip("outside the envelope already")  # (1.0 m/s at 1.8 m with full thrust on the rotors)
    bound = ENVELOPE.apex_m(z_m, vz_m_s, rotor_n, allowed)
    assert bound <= TOP + 1e-9
    top, impact = last_setpoint(z_m, vz_m_s, rotor_n, allowed, ENVELOPE.hold_s, ENVELOPE.delay_s)
    assert top <= bound + 1e-6, (top, bound)
    assert impact <= max(LIMITS.max_impact_m_s, math.sqrt(max(vz_m_s, 0.0) ** 2 + 2 * 9.81 * z_m) if vz_m_s < 0 else 0.0)
    # The bound is not loose to the point of uselessness: a tenth more thrust than allowed would pass the top.
    if allowed < THRUST.max_thrust_n:
        assert ENVELOPE.apex_m(z_m, vz_m_s, rotor_n, allowed * 1.1) > TOP


def test_the_bound_holds_from_random_states_and_rotor_thrusts():
    rng = np.random.default_rng(1)
    checked = 0
    for _ in range(150):
        z = float(rng.choice([rng.uniform(0.0, 0.15), rng.uniform(0.0, 1.95)]))  # half of them in the ground cushion
        vz, rotor_n = float(rng.uniform(-2.5, 1.5)), float(rng.uniform(0.0, THRUST.max_thrust_n))
        allowed = ENVELOPE.max_thrust_n(z, vz, rotor_n, TOP, 0.0, THRUST.max_thrust_n)
        if allowed is None:
            continue
        top, _ = last_setpoint(z, vz, rotor_n, allowed, ENVELOPE.hold_s, ENVELOPE.delay_s)
        assert top <= ENVELOPE.apex_m(z, vz, rotor_n, allowed) + 1e-6 and top <= TOP, (z, vz, rotor_n, allowed, top)
        checked += 1
    assert checked > 140


def test_full_thrust_from_a_hover_at_half_a_metre_is_what_the_issue_saw_and_the_envelope_forbids_it():
    top, impact = last_setpoint(0.58, 0.3, THRUST.hover_thrust_n, THRUST.max_thrust_n, 1.0, ENVELOPE.delay_s)
    assert top > LIMITS.ceiling_z_m and impact > LIMITS.max_impact_m_s  # the issue: 0.58 -> 2.77 m, 6.7 m/s
    assert ENVELOPE.apex_m(0.58, 0.3, THRUST.hover_thrust_n, THRUST.max_thrust_n) >= top  # the bound is a bound
    allowed = ENVELOPE.max_thrust_n(0.58, 0.3, THRUST.hover_thrust_n, TOP, 0.0, THRUST.max_thrust_n)
    assert THRUST.hover_thrust_n < allowed < THRUST.max_thrust_n  # it still climbs, just not that hard


def test_the_largest_allowed_command_is_found_and_more_is_over_the_top():
    for z, vz in ((0.3, 0.0), (0.9, 0.4), (1.5, 0.0)):
        allowed = ENVELOPE.max_thrust_n(z, vz, THRUST.hover_thrust_n, TOP, 0.0, THRUST.max_thrust_n)
        assert ENVELOPE.apex_m(z, vz, THRUST.hover_thrust_n, allowed) <= TOP
        assert ENVELOPE.apex_m(z, vz, THRUST.hover_thrust_n, allowed + 1e-5) > TOP - 1e-6


def test_without_the_keepalive_the_firmware_holds_twice_as_long_and_the_envelope_is_tighter():
    unkept = crazyflie_dead_man_envelope(VEHICLE, keepalive=False, round_trip_s=0.03)
    assert unkept.hold_s == 2 * ENVELOPE.hold_s == 2.0
    kept_n = ENVELOPE.max_thrust_n(0.5, 0.0, THRUST.hover_thrust_n, TOP, 0.0, THRUST.max_thrust_n)
    unkept_n = unkept.max_thrust_n(0.5, 0.0, THRUST.hover_thrust_n, TOP, 0.0, THRUST.max_thrust_n)
    assert THRUST.hover_thrust_n < unkept_n < kept_n


def test_the_machine_holds_a_bang_bang_climb_to_the_envelope_and_says_the_integral_must_hold():
    # (the take-off's ramp starts at the hover, so the lift-off the test makes up finds the calibration's)
    limits = replace(LIMITS, liftoff_thrust_start=1.0)
    machine = SafetyMachine(Profile("test", (0.0,), (1.0,), 5.0), THRUST, limits, envelope=ENVELOPE)
    t = 10.0
    card = type("Card", (), {"plant": "crazyflie"})()
    assert machine.preflight(t, Telemetry(t, 0.0, 0.0, 3.9, 1e-5, link_alive=True), card=card).ok
    held = []
    for _ in range(300):  # the vehicle sits at 0.5 m while the policy asks for full thrust: the envelope holds it
        t += 0.01
        asked = THRUST.max_thrust_n if machine.reference_m(t) is not None else math.nan
        # on the floor until its thrust ramps up, seen rising at 0.5 m, then sitting there
        z, vz = (0.0, 0.0) if machine.phase is Phase.ARMED else (0.5, 0.1) if machine.phase is Phase.LIFTOFF else (0.5, 0.0)
        command = machine.step(t, Telemetry(t - 0.002, z, vz, 3.9, link_alive=True), thrust_n=asked)
        if "dead_man_envelope" in command.limited and command.source == "policy":
            held.append(command)
    assert machine.phase in (Phase.TAKEOFF, Phase.FLYING) and len(held) > 100
    rotor = THRUST.hover_thrust_n  # the envelope's own bound from hover, and the machine's in the steady state
    steady = ENVELOPE.max_thrust_n(0.5, 0.0, rotor, TOP, 0.0, THRUST.max_thrust_n)
    assert held[-1].thrust_n <= steady + 1e-3 and held[-1].thrust_n > THRUST.hover_thrust_n
    # The reference is above the vehicle and the thrust was cut: an integrating policy must not integrate.
    assert all(c.windup for c in held if c.reference_m > 0.5)
    assert machine.summary()["limits"]["dead_man_envelope"]["ticks"] == len(held)


def test_a_vehicle_without_an_envelope_is_never_limited_by_it():
    machine = SafetyMachine(Profile("test", (0.0,), (0.5,), 5.0), THRUST, LIMITS)
    assert machine.envelope is None
