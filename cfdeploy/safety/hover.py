"""This flight's hover: the thrust that holds this vehicle up today, measured from its own lift-off and climb.

A calibration's hover is a guess about today's vehicle: a battery, a deck, a
prop, wear move it by tens of percent (the study's own Crazyflie hovers about
35 % over the default calibration). The take-off measures it instead, from
the vertical dynamics the telemetry shows while the vehicle is off the floor::

    a = g (T (1 + ge(z)) - D vz) / H - g       so, over a stretch of flight,
    H = g (integral of T (1 + ge(z)) dt - D dz) / (dvz + g dt)

with T the rotor thrust (the commands sent, through the rotors' first-order
lag and the command's delay, on the state's clock: each sample dated back by
the estimator's delay), ge the calibration's ground effect and D its drag,
in the calibration's newtons. Only the change of vz over the stretch enters,
so the estimate's noise (10 mm/s) weighs 1 % against g over 0.1 s of flight,
0.1 % over a second. The floor holds a vehicle whose thrust is under its
weight at a = 0, so only samples off the floor count.

``HoverSearch`` keeps the commands and samples of one take-off and answers
two questions: the estimate over the samples since a time (``estimate``), and
the highest rotor thrust the vehicle sat on the floor with (``floor_bound_n``:
its weight is at least that, whatever the ground effect, since ground effect
only adds lift). It is pure: the machine feeds it and decides what to do with
its answers (``flight_hover.py``, docs/safety.md "The take-off").
"""

from __future__ import annotations

import math
from bisect import bisect_right
from collections.abc import Callable
from dataclasses import dataclass, field

from cfdeploy.safety.limits import G0_M_S2

MAX_SAMPLE_GAP_S = 0.1  # samples further apart do not make one stretch


@dataclass
class HoverSearch:
    """The commands sent and the samples seen during one take-off, and the hover they imply (N, the calibration's).

    lag_s : the rotors' first-order lag; shift_s : how much older a sample's state is than its arrival, plus how long
    a command takes to act (the estimator's delay and the command's); ground_effect : ge(z), the calibration's
    extra thrust fraction at height z over the floor; drag_n_per_mps : the calibration's linear drag.
    """

    lag_s: float = 0.0
    shift_s: float = 0.0
    ground_effect: Callable[[float], float] = lambda z: 0.0
    drag_n_per_mps: float = 0.0
    gravity_mps2: float = G0_M_S2
    # the commands: their times, and the rotor thrust and its cumulative impulse at each
    _t: list[float] = field(default_factory=list)
    _command: list[float] = field(default_factory=list)
    _rotor: list[float] = field(default_factory=list)
    _impulse: list[float] = field(default_factory=list)
    # the samples, dated on the commands' clock: (t, z over the floor, vz)
    samples: list[tuple[float, float, float]] = field(default_factory=list)
    floor_bound_n: float = 0.0  # the most rotor thrust the vehicle has sat on the floor with

    @property
    def last_sent_s(self) -> float | None:
        """When the newest command was sent (None before the first)."""
        return self._t[-1] if self._t else None

    def sent(self, t_s: float, thrust_n: float) -> None:
        """The thrust commanded at ``t_s`` (held until the next)."""
        if self._t and t_s <= self._t[-1]:
            self._command[-1] = thrust_n
            return
        rotor, impulse = (self._rotor_at(t_s) if self._t else (0.0, 0.0))
        self._t.append(t_s)
        self._command.append(thrust_n)
        self._rotor.append(rotor)
        self._impulse.append(impulse)

    def _rotor_at(self, t_s: float) -> tuple[float, float]:
        """The rotor thrust at ``t_s`` and the impulse it has given since the first command (N, N s)."""
        i = bisect_right(self._t, t_s) - 1
        if i < 0:
            return 0.0, 0.0
        dt, c, r0 = t_s - self._t[i], self._command[i], self._rotor[i]
        if self.lag_s <= 0.0:
            return c, self._impulse[i] + c * dt
        decay = math.exp(-dt / self.lag_s)
        return c + (r0 - c) * decay, self._impulse[i] + c * dt + (r0 - c) * self.lag_s * (1.0 - decay)

    def rotor_n(self, sample_t_s: float) -> float:
        """The rotor thrust that acted on the state a sample arriving at ``sample_t_s`` shows."""
        return self._rotor_at(sample_t_s - self.shift_s)[0]

    def observe(self, sample_t_s: float, height_m: float, vz_m_s: float, on_floor: bool) -> None:
        """A sample (arrived at ``sample_t_s``; ``height_m`` over the floor). On the floor, it raises ``floor_bound_n``."""
        t = sample_t_s - self.shift_s
        if on_floor:
            self.floor_bound_n = max(self.floor_bound_n, self._rotor_at(t)[0])
            return
        if self.samples and t <= self.samples[-1][0]:
            return
        self.samples.append((t, height_m, vz_m_s))

    def forget_before(self, t_s: float) -> None:
        """Drop what is older than ``t_s`` (arrival clock): a long flight's search keeps only its recent window."""
        t = t_s - self.shift_s
        cut = bisect_right([s[0] for s in self.samples], t)
        del self.samples[:cut]
        i = bisect_right(self._t, t - self.lag_s * 10.0) - 1  # keep the command the oldest sample's rotor thrust needs
        if i > 0:
            for lst in (self._t, self._command, self._rotor, self._impulse):
                del lst[:i]

    def estimate(self, since_s: float = -math.inf, min_height_m: float = -math.inf, min_span_s: float = 0.0) -> float | None:
        """The hover over the off-floor samples dated from ``since_s`` (arrival clock), at least ``min_height_m`` over the
        floor, if they span ``min_span_s``; None where they do not (or where the stretch says nothing: a free fall)."""
        g = self.gravity_mps2
        chosen = [s for s in self.samples if s[0] >= since_s - self.shift_s and s[1] >= min_height_m]
        for i in range(len(chosen) - 1, 0, -1):
            if chosen[i][0] - chosen[i - 1][0] > MAX_SAMPLE_GAP_S:
                chosen = chosen[i:]  # the last stretch without a gap: over one, the ground effect is not known
                break
        if len(chosen) < 2 or chosen[-1][0] - chosen[0][0] < max(min_span_s, 1e-9):
            return None
        lift = sum((self._rotor_at(t1)[1] - self._rotor_at(t0)[1]) * (1.0 + self.ground_effect(0.5 * (z0 + z1)))
                   for (t0, z0, _), (t1, z1, _) in zip(chosen, chosen[1:]))
        (ta, za, va), (tb, zb, vb) = chosen[0], chosen[-1]
        denominator = (vb - va) + g * (tb - ta)
        if denominator <= 0.1 * g * (tb - ta):
            return None  # falling nearly freely: the thrust is too small to say what holds the vehicle up
        return g * (lift - self.drag_n_per_mps * (zb - za)) / denominator


def envelope_hover_n(found_n: float, calibration_hover_n: float, floor_bound_n: float, max_error: float) -> float:
    """The hover the dead-man envelope counts with: the one found, but never more than the larger of the calibration's
    and ``1 + max_error`` times the thrust the vehicle sat on the floor with (a lower bound on its weight whatever the
    ground effect): an estimate wrong high cannot make the envelope take the vehicle for weaker than it can be."""
    return min(found_n, max(calibration_hover_n, floor_bound_n * (1.0 + max_error)))
