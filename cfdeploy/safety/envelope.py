"""The dead-man envelope: each thrust command limited so that, were it the last the vehicle ever got, it stays inside the geofence.

No host-side code runs after a SIGKILL, a kernel panic or a pulled cable, so
the bound must hold before: every command the machine sends is one the
vehicle could be left with. A Crazyflie's firmware keeps the last setpoint's
thrust until a watchdog cuts the motors (with the emergency-stop keepalive
fed, within 1 s; without it, after 2 s: docs/crazyflie.md), and the vehicle
then falls. The envelope limits each command so that in that worst case the
vehicle's highest point stays under ``SafetyLimits.ceiling_z_m`` and its
speed when it reaches the floor, the free fall from that point, under
``SafetyLimits.max_impact_m_s``.

The worst case is bounded, not simulated: from the state the host knows (the
estimate's z and vz, the rotor thrust it has been commanding), the true
thrust's impulse never exceeds that of a piecewise-constant thrust, so the
true velocity and height never exceed the bound's at any instant:

1. while the state ages (``delay_s``: the estimate's own delay and the
   link's round trip, plus the telemetry's age on the host) and the command
   travels, the rotor thrust the vehicle already has (the larger of the last
   command and its first-order lag's estimate);
2. for one lag time constant, the larger of that and the new command (a
   first-order lag from the old thrust never gives more impulse than this);
3. for the hold (``hold_s``), the new command: one lag time constant of it is
   the first step's, and the rotors' tail after the cut, T e^(-t/tau), gives
   no more impulse than T held for one more tau;
4. then no thrust: a free coast to the apex and a free fall to the floor.

The thrust map is the calibration's (a sagging battery only gives less);
drag is left out of the climb (it only shortens it) and of the fall (it only
slows it), but it pushes a descending vehicle up, at most drag x the way
down in impulse, which is given as a climb speed where the climb begins; ground
effect is bounded twice, and the lower apex wins: the thrust times
1 + g(lowest height reached) (g only falls with height), and, near the floor,
its work on the way up, T times the integral of g above the lowest height
the vehicle can reach (with the least rotor thrust it may have until the
command has arrived and one lag has passed), given to it as a climb speed
where the bound's own climb begins (so it is at least as fast at every
height above). Where less thrust could reach the floor, whose contact takes
the fall's speed for nothing, the bound also climbs from rest on the floor
at the earliest contact with the rest of the schedule, and the higher wins.
The bound grows with the command, so the largest command that keeps it is
found by bisection, in some 16 evaluations of closed-form parabolas.

What it cannot do: a vehicle already falling faster than ``max_impact_m_s``
at its height falls as it does whatever the command (thrust only slows a
fall), and a vehicle already outside the envelope (a gust, a model error)
gets no more than the hover thrust, which adds no climb of its own; the
geofence and ceiling rows act on such a state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

_BISECTIONS = 16  # 0.44 N / 2^16: a Crazyflie's one command unit (7 uN)


@dataclass(frozen=True)
class DeadManEnvelope:
    """What the vehicle does with its last setpoint once the host is gone, as the envelope bounds it (SI units).

    hold_s : the firmware keeps the last setpoint's thrust this long after it arrives, then cuts the motors.
    lag_s : the rotor thrust's first-order lag (its time constant).
    delay_s : how old the state is when a command based on it reaches the vehicle, besides the
        telemetry's age on the host: the estimate's own delay and the link's round trip.
    ground_effect_* : the calibration's g(z) = floor / (1 + (z / height)^exponent) (floor 0: none).
    drag_n_per_mps : the calibration's linear drag: it slows a climb (left out there, the worst case) but
        pushes a descending vehicle up, which the bound counts.
    """

    mass_kg: float
    gravity_mps2: float
    hold_s: float
    lag_s: float
    delay_s: float
    ground_effect_floor: float = 0.0
    ground_effect_height_m: float = 1.0
    ground_effect_exponent: float = 2.0
    drag_n_per_mps: float = 0.0
    round_trip_s: float = 0.0  # the part of delay_s that is the link's round trip (a slower link measured adds to it)
    name: str = ""

    def top_m(self, ceiling_z_m: float, max_impact_m_s: float) -> float:
        """The highest point allowed: under the ceiling, and low enough that the free fall from it meets the impact bound."""
        return min(ceiling_z_m, max_impact_m_s**2 / (2.0 * self.gravity_mps2))

    def impact_m_s(self, apex_m: float) -> float:
        """The speed at the floor after a free fall from ``apex_m`` (no drag: the worst case)."""
        return math.sqrt(2.0 * self.gravity_mps2 * max(apex_m, 0.0))

    def ground_effect_work_m2_s2(self, z_low_m: float, thrust_n: float) -> float:
        """The most work ground effect does per kilogram on the way up from ``z_low_m``: thrust x the integral of g above it."""
        floor, height, n = self.ground_effect_floor, self.ground_effect_height_m, self.ground_effect_exponent
        if floor <= 0.0 or thrust_n <= 0.0:
            return 0.0
        whole = floor * height * (math.pi / n) / math.sin(math.pi / n) if n > 1.0 else math.inf  # the integral from 0
        z = max(z_low_m, 0.0)
        tail = floor * height * (height / z) ** (n - 1.0) / (n - 1.0) if z > 0.0 and n > 1.0 else math.inf  # g < floor (h/z)^n
        return thrust_n * min(whole, tail) / self.mass_kg

    def apex_m(self, z_m: float, vz_m_s: float, rotor_n: float, thrust_n: float, age_s: float = 0.0,
               rotor_low_n: float | None = None) -> float:
        """The worst-case highest point if ``thrust_n`` were the last command (the module's four steps).

        z_m, vz_m_s : the estimate the command is based on; rotor_n : the most rotor thrust the vehicle
        may have (N), and rotor_low_n the least (default: rotor_n); age_s : the telemetry's age on the
        host, on top of ``delay_s``.
        """
        z, v = max(z_m, 0.0), vz_m_s
        schedule = self._schedule(rotor_n, thrust_n, age_s)
        top, _, low_s = self._fly(z, v, schedule)
        # The lowest the vehicle can get (for ground effect): the least rotor thrust until the command has arrived
        # and one lag has passed (a first-order lag from it never gives less).
        least = min(rotor_n if rotor_low_n is None else rotor_low_n, thrust_n)
        _, low, low_first_s = self._fly(z, v, ((least, schedule[0][1] + schedule[1][1]), schedule[2]))
        floor_top = 0.0
        if low <= 0.0:
            # Less thrust can reach the floor, where the contact takes the fall's speed for nothing, and climb from
            # there for longer: the vehicle at rest on the floor at the earliest contact, with the rest of the
            # schedule and the cushion's work (the floor's integral of g) as a climb speed.
            rest = _after(schedule, low_first_s)
            floor_top, _, _ = self._fly(0.0, 0.0, rest, 0.0, self.ground_effect_work_m2_s2(0.0, max(rotor_n, thrust_n)))
        # Drag pushes a descending vehicle up: at most drag x the way down, as a climb speed where the climb begins.
        descent_m = max(z + max(v, 0.0) ** 2 / (2.0 * self.gravity_mps2) - low, 0.0)
        drag_m_s = self.drag_n_per_mps * descent_m / self.mass_kg
        gain = self.ground_effect(low)
        if gain <= 0.0:
            if drag_m_s > 0.0:
                top, _, _ = self._fly(z, v, schedule, low_s, 0.0, drag_m_s)
            return max(top, floor_top)
        # Two bounds on ground effect, the lower wins. High up: g never exceeds g(the lowest height), so the thrust
        # times 1 + g(lowest) dominates at every instant. Near the floor: its work on the way up from the lowest
        # point, at most T x the integral of g above it, given as a climb speed where the bound's own climb begins,
        # leaves the vehicle at least as fast at every height (under constant thrust v^2 grows by the same amount
        # at every height).
        scaled, _, _ = self._fly(z, v, tuple((force * (1.0 + gain), duration) for force, duration in schedule), low_s, 0.0, drag_m_s)
        kicked, _, _ = self._fly(z, v, schedule, low_s, self.ground_effect_work_m2_s2(low, max(rotor_n, thrust_n)), drag_m_s)
        return max(min(scaled, kicked), floor_top)

    def ground_effect(self, z_m: float) -> float:
        """The extra thrust fraction g(z) at ``z_m``."""
        floor = self.ground_effect_floor
        return floor / (1.0 + (max(z_m, 0.0) / self.ground_effect_height_m) ** self.ground_effect_exponent) if floor > 0.0 else 0.0

    def _schedule(self, rotor_n: float, thrust_n: float, age_s: float) -> tuple[tuple[float, float], ...]:
        """The bound's piecewise-constant thrust, (N, s) each: the old thrust, one lag of the larger, the hold."""
        return ((rotor_n, self.delay_s + max(age_s, 0.0)), (max(rotor_n, thrust_n), self.lag_s), (thrust_n, self.hold_s))

    def _fly(self, z: float, v: float, schedule: tuple[tuple[float, float], ...], kick_s: float | None = None,
             work_m2_s2: float = 0.0, speed_m_s: float = 0.0) -> tuple[float, float, float]:
        """The highest point, the lowest and when it is first reached, of ``schedule`` from (z, v) and a free coast
        after, without ground effect or drag; at ``kick_s`` the vehicle gets ``work_m2_s2`` more kinetic energy per
        kg, upward, and ``speed_m_s`` more climb speed."""
        g, m = self.gravity_mps2, self.mass_kg
        top, low, low_s, t = z, z, 0.0, 0.0
        for force_n, duration_s in schedule:
            a = force_n / m - g
            pieces: tuple[float | None, ...] = (duration_s,)
            if kick_s is not None and t <= kick_s < t + duration_s:
                pieces = (kick_s - t, None, t + duration_s - kick_s)
            for piece in pieces:
                if piece is None:
                    v, kick_s = math.sqrt(max(v, 0.0) ** 2 + 2.0 * work_m2_s2) + speed_m_s, None
                    continue
                z, v, seg_top, seg_low, seg_low_s = _parabola(z, v, a, piece)
                top = max(top, seg_top)
                if seg_low < low:
                    low, low_s = seg_low, t + seg_low_s
                t += piece
        if kick_s is not None:  # the lowest point is where the schedule ends
            v = math.sqrt(max(v, 0.0) ** 2 + 2.0 * work_m2_s2) + speed_m_s
        if v > 0.0:
            top = max(top, z + v * v / (2.0 * g))
        return top, low, low_s

    def max_thrust_n(self, z_m: float, vz_m_s: float, rotor_n: float, top_m: float, lo_n: float, hi_n: float,
                     age_s: float = 0.0, rotor_low_n: float | None = None) -> float | None:
        """The largest thrust in [lo_n, hi_n] whose worst-case apex is under ``top_m``; None when not even ``lo_n``'s is."""
        def apex(thrust_n: float) -> float:
            return self.apex_m(z_m, vz_m_s, rotor_n, thrust_n, age_s, rotor_low_n)

        if apex(hi_n) <= top_m:
            return hi_n
        if apex(lo_n) > top_m:
            return None
        for _ in range(_BISECTIONS):
            mid = 0.5 * (lo_n + hi_n)
            if apex(mid) <= top_m:
                lo_n = mid
            else:
                hi_n = mid
        return lo_n

    def rotor_after_n(self, rotor_n: float, command_n: float, dt_s: float) -> float:
        """The rotor thrust ``dt_s`` after it was ``rotor_n``, under ``command_n`` (the first-order lag)."""
        if dt_s <= 0.0:
            return rotor_n
        return command_n + (rotor_n - command_n) * math.exp(-dt_s / self.lag_s)

    def describe(self) -> dict[str, Any]:
        return {"name": self.name, "mass_kg": self.mass_kg, "hold_s": self.hold_s, "lag_s": self.lag_s, "delay_s": self.delay_s,
                "ground_effect_floor": self.ground_effect_floor}


@dataclass(frozen=True)
class WorstCase:
    """One state's worst case under the envelope: the most thrust it allows, and where that and full thrust would end."""

    z_m: float
    vz_m_s: float
    hold_s: float
    allowed_n: float  # the most thrust the envelope sends from this state (the rotors at hover thrust)
    apex_m: float  # the worst-case apex of that thrust, held until the cut
    impact_m_s: float  # the free fall from it
    full_apex_m: float  # the same for full thrust, as sent without the envelope
    full_impact_m_s: float


def worst_case(envelope: DeadManEnvelope, z_m: float, vz_m_s: float, hover_n: float, max_n: float, ceiling_z_m: float,
               max_impact_m_s: float) -> WorstCase:
    """The envelope from a state with the rotors at hover thrust: what it allows, and what full thrust would have done."""
    top = envelope.top_m(ceiling_z_m, max_impact_m_s)
    allowed = envelope.max_thrust_n(z_m, vz_m_s, hover_n, top, 0.0, max_n)
    allowed = min(max_n, hover_n) if allowed is None else allowed
    apex = envelope.apex_m(z_m, vz_m_s, hover_n, allowed)
    full = envelope.apex_m(z_m, vz_m_s, hover_n, max_n)
    return WorstCase(z_m, vz_m_s, envelope.hold_s, allowed, apex, envelope.impact_m_s(apex), full, envelope.impact_m_s(full))


def _parabola(z: float, v: float, a: float, duration_s: float) -> tuple[float, float, float, float, float]:
    """Constant acceleration ``a`` for ``duration_s`` above a floor at 0 (an inelastic contact):
    (z, v at the end, the highest point, the lowest, when the lowest is first reached)."""
    if duration_s <= 0.0:
        return z, v, z, z, 0.0
    if z <= 0.0 and v <= 0.0 and a <= 0.0:
        return 0.0, 0.0, 0.0, 0.0, 0.0  # resting on the floor
    t = duration_s
    z1, v1 = z + v * t + 0.5 * a * t * t, v + a * t
    top = max(z, z1)
    low, low_s = (z, 0.0) if z <= z1 else (z1, t)
    turn = -v / a if a != 0.0 else -1.0
    if 0.0 < turn < t:
        z_turn = z + v * turn + 0.5 * a * turn * turn
        top = max(top, z_turn)
        if z_turn < low:
            low, low_s = z_turn, turn
    if low >= 0.0:
        return z1, v1, top, low, low_s
    contact = _first_contact_s(z, v, a)  # it reaches the floor within the segment: rests there, or lifts off again
    top = max(z, z + v * turn + 0.5 * a * turn * turn) if 0.0 < turn < contact else z
    rest = t - contact
    if a <= 0.0:
        return 0.0, 0.0, top, 0.0, contact
    return 0.5 * a * rest * rest, a * rest, max(top, 0.5 * a * rest * rest), 0.0, contact


def _after(schedule: tuple[tuple[float, float], ...], t_s: float) -> tuple[tuple[float, float], ...]:
    """What is left of a piecewise-constant schedule ((N, s), ...) ``t_s`` after it begins."""
    out = []
    for force_n, duration_s in schedule:
        if t_s >= duration_s:
            t_s -= duration_s
            continue
        out.append((force_n, duration_s - t_s))
        t_s = 0.0
    return tuple(out)


def _first_contact_s(z: float, v: float, a: float) -> float:
    """The first time z + v t + a t^2 / 2 reaches 0 (it does: the caller saw it go below)."""
    if z <= 0.0:
        return 0.0
    if a == 0.0:
        return -z / v
    disc = max(v * v - 2.0 * a * z, 0.0)
    roots = sorted(r for r in ((-v - math.sqrt(disc)) / a, (-v + math.sqrt(disc)) / a) if r >= 0.0)
    return roots[0]


def crazyflie_dead_man_envelope(vehicle: Any, *, keepalive: bool = True, round_trip_s: float = 0.0) -> DeadManEnvelope:
    """The envelope of a Crazyflie, from its calibration (``sim.plants.crazyflie_calibration.CrazyflieCalibration``).

    keepalive : the host feeds the emergency-stop watchdog (the firmware cuts 1 s after the last
        keepalive, which goes with or before the last setpoint); without it, the commander's 2 s.
    round_trip_s : the slowest link round trip the flight allows (the state's way up and the command's way down).
    """
    from sim.devices.crazyflie.firmware import ESTOP_WATCHDOG_S, SHUTDOWN_S

    return DeadManEnvelope(
        mass_kg=float(vehicle.mass_kg), gravity_mps2=float(vehicle.gravity_mps2),
        hold_s=ESTOP_WATCHDOG_S if keepalive else SHUTDOWN_S, lag_s=float(vehicle.thrust_tau_s),
        delay_s=float(vehicle.estimate_delay_s) + float(round_trip_s),
        ground_effect_floor=float(vehicle.ground_effect_floor), ground_effect_height_m=float(vehicle.ground_effect_height_m),
        ground_effect_exponent=float(vehicle.ground_effect_exponent), drag_n_per_mps=float(vehicle.drag_n_per_mps),
        round_trip_s=float(round_trip_s), name=str(vehicle.name),
    )
