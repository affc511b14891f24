"""The landing under a slow link: the realistic plant behind a delayed link, flown by the safety machine (no network).

The failsafe landing must bound its descent whatever the link does: here the
link delays every sample on its way up and every command on its way down by
up to 75 ms (five times the round trip preflight accepts), the landing
starts from a dive, a hover or a climb, and the vehicle's true speed at every
contact with the floor must stay under ``max_touchdown_m_s``, the cut after
touchdown included. ``tests/test_host_faults.py`` flies the same through
cflib against the virtual Crazyflie.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np
import pytest
from ideal_vehicle import through_liftoff

from cfdeploy.runtime.profiles import Profile
from cfdeploy.safety import (
    LandingController,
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
CARD = type("Card", (), {"plant": "crazyflie", "period_s": 0.01})()
DT = 0.01


def land_over_a_slow_link(one_way_s: float, z0: float, vz0: float, seed: int = 0) -> tuple[list[tuple[float, str]], list[str]]:
    """Hover at 0.5 m under a PD policy, put the vehicle at (z0, vz0), Ctrl-C: the machine lands it over a link that
    delays each way by ``one_way_s``. Every floor contact's true speed with the phase it came in, and the events."""
    plant = CrazyflieRealistic(VEHICLE, step_s=0.001, seed=seed)
    envelope = crazyflie_dead_man_envelope(VEHICLE, round_trip_s=LIMITS.max_round_trip_periods * DT)
    machine = SafetyMachine(Profile("hold", (0.0,), (0.5,), 100.0), THRUST, LIMITS, envelope=envelope)
    assert machine.preflight(0.0, Telemetry(0.0, 0.0, 0.0, 4.0, 1e-5, link_alive=True, round_trip_s=0.002), card=CARD).ok
    up: deque[tuple[float, float, float]] = deque()  # (arrival, z, vz) of each sample
    down: deque[tuple[float, float]] = deque()  # (arrival, thrust) of each command
    seen, thrust_n, contacts, stops = (0.0, 0.0), 0.0, [], 0
    for k in range(int(20.0 / DT)):
        t = k * DT
        while down and down[0][0] <= t:
            thrust_n = down.popleft()[1]
        for _ in range(10):
            z_before, vz_before = float(plant.x[0]), float(plant.x[1])
            plant.advance(thrust_n / VEHICLE.newtons_per_cmd, DT / 10)
            if plant.output == 0.0 and z_before > 0.0:
                contacts.append((-vz_before, machine.phase.value))
        if machine.phase is Phase.FLYING and stops == 0 and t > 3.0:
            plant.x = np.array([z0, vz0, plant.x[2]])
            stops = 1
        estimate = plant.signals()
        up.append((t + one_way_s, estimate["z"], estimate["vz"]))
        while up and up[0][0] <= t:
            seen = up.popleft()[1:]
        telemetry = Telemetry(t, seen[0], seen[1], 4.0, link_alive=True, round_trip_s=2 * one_way_s)
        r = machine.reference_m(t)
        policy = THRUST.hover_thrust_n + 0.029 * (4.0 * (r - seen[0]) - 4.0 * seen[1]) if r is not None else math.nan
        command = machine.step(t, telemetry, thrust_n=policy, stop_requests=stops)
        down.append((t + one_way_s, 0.0 if command.motors_off else command.thrust_n))
        if command.done and t > 3.0 and not down:
            if float(plant.x[0]) == 0.0:
                break
    return contacts, [e.kind for e in machine.events]


@pytest.mark.parametrize("one_way_ms", [0, 25, 50, 75])
@pytest.mark.parametrize("z0,vz0", [(0.75, -1.5), (0.3, -0.8), (0.15, -0.5), (0.5, 0.0), (1.0, 0.5)])
def test_the_landing_touches_down_gently_whatever_the_link_delays(one_way_ms, z0, vz0):
    contacts, events = land_over_a_slow_link(one_way_ms / 1000.0, z0, vz0)
    assert events[-3:] == ["stop_requested", "touchdown", "disarm"], events
    assert contacts, "it never reached the floor"
    worst = max(speed for speed, _ in contacts)
    assert worst <= LIMITS.max_touchdown_m_s, contacts


def test_a_bounce_seen_late_at_its_lowest_is_not_a_touchdown():
    machine = SafetyMachine(Profile("hold", (0.0,), (0.5,), 0.1), THRUST, LIMITS)
    assert machine.preflight(0.0, Telemetry(0.0, 0.0, 0.0, 4.0, 1e-5, link_alive=True), card=CARD).ok
    t, z, command = 0.0, 0.0, None
    while machine.phase is not Phase.LANDING:
        t += DT
        z, vz = through_liftoff(z, command, THRUST.hover_thrust_n, DT)
        z = machine.reference_m(t) or z
        command = machine.step(t, Telemetry(t, z, vz, 4.0, link_alive=True), thrust_n=THRUST.hover_thrust_n)
    # Down into the cushion and back up: under the touchdown height, slow, for less than the hold.
    bounce = [(0.012, -0.04), (0.01, 0.0), (0.012, 0.04), (0.03, 0.3), (0.06, 0.3)]
    for z, vz in bounce:
        t += DT
        assert machine.step(t, Telemetry(t, z, vz, 4.0, link_alive=True)).phase is Phase.LANDING
    for _ in range(int(LIMITS.touchdown_hold_s / DT) + 1):  # then down for good
        t += DT
        command = machine.step(t, Telemetry(t, 0.0, 0.0, 4.0, link_alive=True))
    assert command.phase is Phase.LANDED and "for 0.1" in command.events[0].reason


def test_the_descent_bound_brakes_a_dive_and_leaves_the_nominal_descent_alone():
    landing = LandingController(THRUST.hover_thrust_n, LIMITS.landing_rate_m_s, LIMITS.landing_omega_rad_s,
                                LIMITS.max_touchdown_m_s, LIMITS.landing_brake_m_s2, LIMITS.flare_z_m)
    assert landing.descent_bound_m_s(0.0) == pytest.approx(LIMITS.max_touchdown_m_s)
    assert landing.descent_bound_m_s(0.1) > LIMITS.landing_rate_m_s  # a descent at its rate is never braked
    landing.start(0.0, 1.0)
    slow = landing.thrust_n(0.0, 1.0, -LIMITS.landing_rate_m_s)
    dive = landing.thrust_n(0.0, 0.3, -1.5)
    assert dive > THRUST.max_thrust_n > slow  # the dive asks for all there is


def test_in_the_flare_the_landing_thrust_only_goes_down():
    landing = LandingController(THRUST.hover_thrust_n, LIMITS.landing_rate_m_s, LIMITS.landing_omega_rad_s,
                                LIMITS.max_touchdown_m_s, LIMITS.landing_brake_m_s2, LIMITS.flare_z_m)
    landing.start(0.0, 0.2)
    thrusts = [landing.thrust_n(0.5 + 0.01 * i, z, vz) for i, (z, vz) in
               enumerate([(0.05, -0.3), (0.03, -0.5), (0.02, -0.8), (0.01, -0.2), (0.03, 0.3)])]
    assert all(b <= a for a, b in zip(thrusts, thrusts[1:])), thrusts  # a late brake would throw it back up
    assert landing.thrust_n(0.6, 0.2, -0.3) > thrusts[-1]  # thrown out of the cushion (over twice the flare): the PD again
