"""The safety machine through a telemetry gap, pure (no network): hold, resume, descend blind, or cut.

The machine is driven tick by tick (``test_safety.Flight``); where the claim is
physical (the hold keeps the vehicle where it was, the blind descent touches
down gently and cuts on the floor), the vehicle is a double integrator here
(m = 0.029 kg, thrust minus weight, a floor at z = 0) that flies the machine's
commands while the machine sees none of it.
"""

from __future__ import annotations

import math

import pytest
from test_safety import CAL, DT, HOVER_N, LIMITS, MASS_KG, Flight

from cfdeploy.safety import Phase, Telemetry

G = 9.81


class Blind:
    """A double integrator flying the machine's commands through a gap: the machine is handed the sample from before."""

    def __init__(self, f: Flight, z: float, vz: float = 0.0):
        self.f, self.z, self.vz = f, z, vz

    def fly(self, ticks: int, uplink_age_s: float = 0.002):
        commands = []
        for _ in range(ticks):
            command = self.f.tick(uplink_age_s=uplink_age_s)
            commands.append(command)
            thrust = 0.0 if command.motors_off else command.thrust_n
            accel = thrust / MASS_KG - G
            self.vz += accel * DT
            self.z += self.vz * DT
            if self.z <= 0.0:
                self.z, self.vz = 0.0, max(self.vz, 0.0) if thrust > HOVER_N else 0.0
            if command.done or command.phase is Phase.LANDED:
                break
        return commands


def flying_then_gap(vz: float = 0.0, uplink_age_s: float | None = 0.002) -> Flight:
    f = Flight().to(Phase.FLYING)
    f.vz = vz
    f.tick()  # one sample with that vz
    f.gap(uplink_age_s)
    return f


def test_a_gap_with_the_uplink_answering_is_held_not_cut():
    f = flying_then_gap()
    commands = [f.tick() for _ in range(12)]
    kinds = [e.kind for c in commands for e in c.events]
    assert kinds == ["telemetry_gap"]
    held = next(c for c in commands if c.events)
    assert held.phase is Phase.HOLD and not held.motors_off and not held.emergency_stop
    assert held.source == "dead_reckoning" and held.thrust_n == pytest.approx(HOVER_N, rel=0.05)
    assert LIMITS.stale_telemetry_s < held.t_s - f.frozen.t_s <= LIMITS.stale_telemetry_s + 2 * DT
    assert not f.m.failsafe


@pytest.mark.parametrize("uplink_age_s", [None, 0.2])
def test_a_gap_with_the_vehicle_silent_too_or_unknown_is_still_an_emergency_stop_at_100_ms(uplink_age_s):
    f = flying_then_gap(uplink_age_s=uplink_age_s)
    for _ in range(15):
        command = f.tick()
        if command.events:
            break
    assert [e.kind for e in command.events] == ["stale_telemetry"]
    assert command.emergency_stop and command.thrust_n == 0.0
    assert f.t - f.frozen.t_s <= LIMITS.stale_telemetry_s + DT + 1e-9


def test_the_hold_corrects_the_last_known_vertical_speed():
    f = flying_then_gap(vz=-0.3)  # sinking when the telemetry stopped: the hold brakes it
    command = f.until("telemetry_gap")
    assert command.requested_thrust_n > HOVER_N + 0.005
    vehicle = Blind(f, f.z, -0.3)  # the truth, which the machine does not see
    vehicle.fly(30)
    assert f.m.phase is Phase.HOLD and abs(vehicle.vz) < 0.05  # held: the sink stopped on dead reckoning alone


def test_a_hold_that_loses_the_vehicle_is_cut():
    f = flying_then_gap()
    f.until("telemetry_gap")
    f.uplink_age_s = LIMITS.max_uplink_silence_s + 0.01
    command = f.tick()
    assert [e.kind for e in command.events] == ["link_silent"] and command.emergency_stop
    assert "the link is gone" in command.events[0].reason and "dead-man envelope" in command.events[0].reason


def test_telemetry_back_during_a_hold_resumes_the_policy_and_the_flight_exits_zero():
    f = flying_then_gap()
    f.until("telemetry_gap")
    for _ in range(20):
        assert f.tick().phase is Phase.HOLD  # 0.2 s more, under gap_hold_s
    f.back()
    resumed = f.tick()
    assert [(e.kind, e.action) for e in resumed.events] == [("telemetry_back", "resume")]
    assert resumed.phase is Phase.FLYING and resumed.source == "dead_reckoning"  # the policy was not asked this tick
    assert math.isfinite(resumed.thrust_n) and resumed.thrust_n > 0.0  # never a zero-thrust tick in the air
    assert f.tick(thrust_n=HOVER_N + 0.01).source == "policy"
    f.until("profile_done")
    f.until("touchdown", max_ticks=2000, z_m=0.01, vz_m_s=0.0)
    f.until("disarm")
    assert f.m.exit_code == 0 and not f.m.failsafe_events()


def test_a_gap_in_the_takeoff_resumes_the_takeoff():
    f = Flight().to(Phase.TAKEOFF)
    f.tick()
    f.gap()
    f.until("telemetry_gap")
    f.back()
    command = f.tick()
    assert command.phase is Phase.TAKEOFF and f.m.reference_m(f.t) is not None


def test_a_gap_past_the_hold_descends_blind_and_cuts_only_on_the_floor():
    f = flying_then_gap()
    vehicle = Blind(f, f.z)
    commands = vehicle.fly(3000)
    kinds = [e.kind for c in commands for e in c.events]
    assert kinds == ["telemetry_gap", "gap_too_long", "blind_touchdown"], kinds
    blind = [c for c in commands if c.phase is Phase.BLIND_DESCENT]
    hold_ticks = sum(c.phase is Phase.HOLD for c in commands)
    assert hold_ticks * DT == pytest.approx(LIMITS.gap_hold_s, abs=2 * DT)
    assert all(c.source == "dead_reckoning" and 0.0 < c.thrust_n < CAL.max_thrust_n for c in blind)
    assert commands[-1].phase is Phase.LANDED and commands[-1].motors_off
    assert vehicle.z == 0.0  # cut on the floor: the estimate and the truth agree on a vehicle the model describes
    assert f.m.failsafe and f.m.exit_code == 1


def test_the_blind_descent_sinks_at_the_landing_rate_and_touches_down_gently():
    f = flying_then_gap()
    vehicle = Blind(f, f.z)
    speeds, contact = [], None
    for _ in range(3000):
        [command] = vehicle.fly(1)
        if command.phase is Phase.BLIND_DESCENT:
            speeds.append(-vehicle.vz)
        if contact is None and vehicle.z == 0.0:
            contact = speeds[-2] if len(speeds) > 1 else None
        if command.phase is Phase.LANDED:
            break
    steady = speeds[len(speeds) // 3: 2 * len(speeds) // 3]
    assert max(steady) == pytest.approx(LIMITS.landing_rate_m_s, abs=0.03)
    assert contact is not None and contact < LIMITS.max_touchdown_m_s


def test_telemetry_back_during_the_blind_descent_lands_under_control():
    f = flying_then_gap()
    f.until("gap_too_long")
    for _ in range(10):
        f.tick()
    f.back()
    command = f.tick()
    assert [(e.kind, e.action) for e in command.events] == [("telemetry_back", "failsafe_landing")]
    assert command.phase is Phase.FAILSAFE_LANDING and command.source == "landing"


def test_a_gap_in_a_landing_descends_blind_at_once():
    f = Flight().to(Phase.LANDING)
    f.tick()
    f.gap()
    command = f.until("telemetry_gap")
    assert command.phase is Phase.BLIND_DESCENT and command.events[0].action == "descend_blind"
    assert f.m.failsafe


def test_the_telemetry_sample_after_a_gap_says_how_far_the_reckoning_was():
    f = flying_then_gap()
    f.until("telemetry_gap")
    f.tick()
    f.frozen = Telemetry(f.t - 0.004, f.z + 0.02, 0.0, 3.9)  # fresh, 2 cm higher than where it was held
    command = f.tick()
    reason = command.events[0].reason
    off_m = float(reason.split("dead reckoning was ")[1].split(" m off")[0])
    assert off_m == pytest.approx(0.02, abs=0.005), reason
