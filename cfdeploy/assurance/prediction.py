"""The monitor's prediction: where the recovery controller, taking over, would take the vehicle.

The model is the plant the policy was trained on, in the policy's own units
(``LinearModel``: for the Crazyflie m z'' = dT; a flight scales the policy's
thrust to its vehicle, so the vehicle answers in these units too), with a
first-order lag on the input (a vehicle's rotors, its command and estimate
delays: the calibration's effective lag) and a constant input bias anywhere
in ``[-bias, +bias]`` (what the calibration does not know: its hover, a
battery's sag). The recovery controller is linear (an LQI: its gain over its
observation), clipped to its action's bounds.

``Predictor.worst`` runs the model forward over ``horizon_s`` in steps of
``step_s`` from the state now, first under the policy's proposed command for
one control period (the hand-over comes a tick later), then under the
recovery, once with each extreme bias. The clipped loop is not linear in the
bias, but a larger bias in one direction only pushes the vehicle further that
way, so the two extremes bound the interval of every bias between (the tests
check the claim against a sweep). What comes back is the smallest margin to
the envelope over the horizon (m; negative: the recovery would leave it) and
where it is smallest. It runs in pure Python on a handful of floats: a tick's
prediction costs tens of microseconds (benchmarks/assurance.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg

from cfdeploy.runtime.card import ObservationSpec
from cfdeploy.runtime.errors import BadInput
from sim.plants.base import LinearModel


@dataclass(frozen=True)
class Envelope:
    """Where the vehicle must stay: the output between ``low`` and ``high``, the speed ``|vz|`` under ``max_speed``
    (None: not bounded; the rate of the output's first state derivative where the model has one)."""

    low: float
    high: float
    max_speed: float | None = None
    floor: float = -math.inf  # where the vehicle rests: the model stops it there, and resting there is inside

    def margin(self, y: float, speed: float) -> float:
        """How far inside (m; negative: outside) the output ``y`` at ``speed`` is."""
        m = min(y - self.low, self.high - y)
        if self.max_speed is not None:
            m = min(m, self.max_speed - abs(speed))
        return m


class Predictor:
    """The recovery's closed loop on the model (see the module's docstring), precomputed for a tick's prediction.

    model : the plant's linear model (policy units).
    gain, observations : the recovery's linear gain over its observation, and that observation (signals of the
        model, the error, the integral of the error, the reference).
    low, high : the recovery's action bounds.
    lag_s : the input's first-order lag (0: none); delay_s: its dead time (the command's and the estimate's delays:
        the recovery's commands act that much later, the policy's last until then).
    max_rate_per_s : how fast the command may move (the safety layer's thrust-rate limit, in the policy's units).
    bias : the input bias bound (policy units).
    period_s : the control period (the policy's next command is held that long).
    """

    def __init__(self, model: LinearModel, gain: np.ndarray, observations: tuple[ObservationSpec, ...], low: float,
                 high: float, lag_s: float, bias: float, period_s: float, horizon_s: float = 1.5, step_s: float = 0.02,
                 delay_s: float = 0.0, max_rate_per_s: float = math.inf):
        n = model.A.shape[0]
        self.n, self.low, self.high, self.bias = n, float(low), float(high), float(bias)
        self.lag_s, self.period_s = float(lag_s), float(period_s)
        self.delay_steps = max(0, int(round(delay_s / step_s)))  # the recovery's commands act this many steps late
        self.max_rate_per_s = float(max_rate_per_s)
        self.last_worst = self.worst_state = (math.nan, math.nan)  # where the last run (and worst) came closest: (y, speed)
        self.steps = max(1, int(round(horizon_s / step_s)))
        self.step_s = horizon_s / self.steps
        self.observations = observations
        # The recovery's command as g_x . x + g_e e + g_i ie + g_r r, from its observation's rows.
        g_x, g_e, g_i, g_r = np.zeros(n), 0.0, 0.0, 0.0
        self.integral_clip: float | None = None
        for g, spec in zip(np.asarray(gain, dtype=float), observations):
            if spec.kind == "signal":
                if spec.signal not in model.signals:
                    raise BadInput(f"the recovery controller observes {spec.signal!r}, which the monitor's model of the plant "
                                   f"has not (it has {', '.join(sorted(model.signals))})")
                g_x = g_x + g * model.signals[spec.signal]
            elif spec.kind == "error":
                g_e += g
            elif spec.kind == "integral_error":
                g_i += g
                self.integral_clip = spec.clip
            else:
                g_r += g
        if g_i == 0.0:
            raise BadInput("the recovery controller has no integral of the error in its observation: the hand-over cannot be "
                           "bumpless (its first command cannot be set to the policy's last)")
        self.g_x, self.g_e, self.g_i, self.g_r = g_x.tolist(), g_e, g_i, g_r
        self.c = model.signals["y"].tolist()
        speed_row = model.signals.get("vz")
        self.speed = speed_row.tolist() if speed_row is not None else None
        # One step of the plant and its input: x+ = Ad x + Bd v (v: the rotors' input, held), exact for a held v.
        self.Ad_s, self.Bd_s = _discretise(model.A, model.B.ravel(), self.step_s)
        self.Ad_p, self.Bd_p = _discretise(model.A, model.B.ravel(), self.period_s)
        self.lag_s_step = 1.0 - math.exp(-self.step_s / self.lag_s) if self.lag_s > 0.0 else 1.0
        self.lag_p_step = 1.0 - math.exp(-self.period_s / self.lag_s) if self.lag_s > 0.0 else 1.0

    def _floor_states(self) -> tuple[int, int] | None:
        """(the output's state, its speed's state) where the output is a state and the speed its rate (the floor
        stops them); None otherwise."""
        if self.speed is None:
            return None
        z, v = _unit(self.c), _unit(self.speed)
        return (z, v) if z is not None and v is not None else None

    def command(self, x: list[float], r: float, integral: float) -> float:
        """The recovery's (clipped) command at state ``x`` with reference ``r`` and its integral."""
        y = sum(c * xi for c, xi in zip(self.c, x))
        u = sum(g * xi for g, xi in zip(self.g_x, x)) + self.g_e * (r - y) + self.g_i * integral + self.g_r * r
        return min(max(u, self.low), self.high)

    def bumpless_integral(self, x: list[float], r: float, u: float) -> float:
        """The integral that makes the recovery's first command ``u`` (within its bounds and its integral's clip)."""
        y = sum(c * xi for c, xi in zip(self.c, x))
        rest = sum(g * xi for g, xi in zip(self.g_x, x)) + self.g_e * (r - y) + self.g_r * r
        target = min(max(u, self.low), self.high) if math.isfinite(u) else rest  # (a non-finite u: the integral 0)
        integral = (target - rest) / self.g_i
        clip = self.integral_clip
        return min(max(integral, -clip), clip) if clip is not None else integral

    def worst(self, x: list[float], rotor: float, r: float, u_next: float, envelope: Envelope,
              cap: float = math.inf) -> tuple[float, float]:
        """The smallest envelope margin over the horizon (m) of the two extreme biases, after ``u_next`` for a period
        (NaN: the recovery now), and when (s from now). ``rotor``: the input the rotors have now (the lag's state);
        ``cap``: the most the recovery's command can get now (a flight's dead-man envelope), held over the horizon."""
        worst_margin, worst_t, self.worst_state = math.inf, 0.0, (math.nan, math.nan)
        for bias in (-self.bias, self.bias):
            margin, t = self._run(list(x), rotor, r, u_next, bias, envelope, cap)
            if margin < worst_margin:
                worst_margin, worst_t, self.worst_state = margin, t, self.last_worst
        return worst_margin, worst_t

    def _run(self, x: list[float], rotor: float, r: float, u_next: float, bias: float, envelope: Envelope,
             cap: float = math.inf) -> tuple[float, float]:
        if self.n == 2 and self._floor_states() == (0, 1) and self.delay_steps <= 1:
            return self._run_z_vz(x, rotor, r, u_next, bias, envelope, cap)
        return self._run_n(x, rotor, r, u_next, bias, envelope, cap)

    def _run_z_vz(self, x: list[float], rotor: float, r: float, u_next: float, bias: float, envelope: Envelope,
                  cap: float) -> tuple[float, float]:
        """``_run_n`` written out for the states (z, vz) with z the output and vz its speed (the Crazyflie's) and a
        dead time of at most one step: the same steps, a fifteenth of the time (it runs twice a tick)."""
        t = 0.0
        if math.isfinite(u_next):
            rotor += (u_next - rotor) * self.lag_p_step
            x = _step(self.Ad_p, self.Bd_p, x, rotor + bias, 2)
            t = self.period_s
            u_first = u_next
        else:
            u_first = rotor
        integral = self.bumpless_integral(x, r, u_first)
        clip = self.integral_clip if self.integral_clip is not None else math.inf
        (a00, a01), (a10, a11) = self.Ad_s
        b0, b1 = self.Bd_s
        gz, gv = self.g_x
        gz -= self.g_e  # (the error r - z folded in)
        gi, k0 = self.g_i, (self.g_e + self.g_r) * r
        lo, hi, h, lag = self.low, max(min(self.high, cap), self.low), self.step_s, self.lag_s_step
        e_lo, e_hi = envelope.low, envelope.high
        v_max = envelope.max_speed if envelope.max_speed is not None else math.inf
        floor = envelope.floor
        z, vz = x
        worst_margin, worst_k, worst_z, worst_v = math.inf, 0, math.nan, math.nan
        du_max = self.max_rate_per_s * h
        applied = acting = u_first
        delayed = self.delay_steps == 1
        for k in range(1, self.steps + 1):
            u = gz * z + gv * vz + gi * integral + k0
            if u < lo:
                u = lo
            elif u > hi:
                u = hi
            if u > applied + du_max:
                u = applied + du_max
            elif u < applied - du_max:
                u = applied - du_max
            if delayed:
                acting, applied = applied, u
            else:
                acting = applied = u
            rotor += (acting - rotor) * lag
            v = rotor + bias
            z, vz = a00 * z + a01 * vz + b0 * v, a10 * z + a11 * vz + b1 * v
            if z < floor:  # on the floor: it holds the vehicle up
                z = floor
                if vz < 0.0:
                    vz = 0.0
            integral += (r - z) * h
            if integral < -clip:
                integral = -clip
            elif integral > clip:
                integral = clip
            m = z - e_lo
            if e_hi - z < m:
                m = e_hi - z
            if vz >= 0.0:
                if v_max - vz < m:
                    m = v_max - vz
            elif v_max + vz < m:
                m = v_max + vz
            if m < worst_margin:
                worst_margin, worst_k, worst_z, worst_v = m, k, z, vz
        self.last_worst = (worst_z, worst_v)
        return worst_margin, t + worst_k * h

    def _run_n(self, x: list[float], rotor: float, r: float, u_next: float, bias: float, envelope: Envelope,
               cap: float) -> tuple[float, float]:
        n, c = self.n, self.c
        t = 0.0
        if math.isfinite(u_next):  # the policy's command first, for one period
            rotor += (u_next - rotor) * self.lag_p_step
            x = _step(self.Ad_p, self.Bd_p, x, rotor + bias, n)
            t = self.period_s
            u_first = u_next
        else:
            u_first = rotor
        integral = self.bumpless_integral(x, r, u_first)
        clip = self.integral_clip
        h, lag = self.step_s, self.lag_s_step
        Ad, Bd, speed = self.Ad_s, self.Bd_s, self.speed
        worst_margin, worst_t, worst_yv = math.inf, t, (math.nan, math.nan)
        du_max = self.max_rate_per_s * h
        applied = u_first
        queue = [applied] * self.delay_steps
        on_floor = self._floor_states()
        for _ in range(self.steps):
            u = min(max(min(self.command(x, r, integral), max(cap, self.low)), applied - du_max), applied + du_max)
            applied = u
            if queue:
                queue.append(applied)
                u = queue.pop(0)
            rotor += (u - rotor) * lag
            x = _step(Ad, Bd, x, rotor + bias, n)
            if on_floor is not None and x[on_floor[0]] < envelope.floor:  # on the floor: it holds the vehicle up
                x[on_floor[0]] = envelope.floor
                x[on_floor[1]] = max(x[on_floor[1]], 0.0)
            t += h
            y = sum(ci * xi for ci, xi in zip(c, x))
            integral += (r - y) * h
            if clip is not None:
                integral = min(max(integral, -clip), clip)
            v = sum(si * xi for si, xi in zip(speed, x)) if speed is not None else 0.0
            margin = envelope.margin(y, v)
            if margin < worst_margin:
                worst_margin, worst_t, worst_yv = margin, t, (y, v)
        self.last_worst = worst_yv
        return worst_margin, worst_t


def _unit(row: list[float]) -> int | None:
    """The state a row of the output matrix reads alone (a unit row), or None."""
    ones = [i for i, v in enumerate(row) if v != 0.0]
    return ones[0] if len(ones) == 1 and row[ones[0]] == 1.0 else None


def _discretise(A: np.ndarray, B: np.ndarray, dt: float) -> tuple[list[list[float]], list[float]]:
    """Ad = e^(A dt), Bd = int_0^dt e^(A s) ds B (a held input), as nested lists."""
    n = A.shape[0]
    M = np.zeros((n + 1, n + 1))
    M[:n, :n], M[:n, n] = A * dt, B * dt
    E = scipy.linalg.expm(M)
    return E[:n, :n].tolist(), E[:n, n].tolist()


def _step(Ad: list[list[float]], Bd: list[float], x: list[float], v: float, n: int) -> list[float]:
    return [sum(Ad[i][j] * x[j] for j in range(n)) + Bd[i] * v for i in range(n)]
