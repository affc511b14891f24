"""Perturbations as wrappers that compose around any plant (as Gymnasium wrappers do).

Each wrapper is itself a ``Plant``: it changes what goes in (``advance``) or
what comes out (``signals`` / ``output``) and delegates the rest. Where a
perturbation switches on inside a control interval (a step at t = 15 s when
the loop runs at 0.3 s, say) the interval is split there, so results do not
depend on the control period.

The physical chain, from the controller to the sensor:

    u -> InputGain -> InputDelay -> ActuatorLimits -> InputDynamics
      -> StepDisturbance(input|plant) -> plant -> StepDisturbance(output)
      -> MeasurementNoise -> measurement

``compose`` builds that chain in this order from a list of wrappers, so the
order the user names them in does not matter.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any

import numpy as np
from scipy.linalg import expm

from sim.plants.base import LinearModel, Plant


class PlantWrapper(Plant):
    """Delegates everything to the wrapped plant."""

    order = 0  # position in the physical chain: lower is closer to the sensor

    def __init__(self, plant: Plant):
        self.plant = plant

    @property
    def spec(self):  # type: ignore[override]
        return self.plant.spec

    @property
    def t(self) -> float:  # type: ignore[override]
        return self.plant.t

    @property
    def x(self) -> np.ndarray:  # type: ignore[override]
        return self.plant.x

    @property
    def step_s(self) -> float:  # type: ignore[override]
        return self.plant.step_s

    @property
    def params(self):  # type: ignore[override]
        return self.plant.params

    @property
    def unwrapped(self) -> Plant:
        return self.plant.unwrapped

    def reset(self, x0: np.ndarray | None = None) -> None:
        self.plant.reset(x0)

    def advance(self, u: float, duration_s: float, d: float = 0.0) -> None:
        self.plant.advance(u, duration_s, d)

    @property
    def output(self) -> float:
        return self.plant.output

    def signals_true(self) -> dict[str, float]:
        return self.plant.signals_true()

    def signals(self) -> dict[str, float]:
        return self.plant.signals()

    def linearize(self) -> LinearModel:
        return self.plant.linearize()

    def parameters(self) -> dict[str, float]:
        return self.plant.parameters()

    def describe(self) -> dict[str, Any]:
        inner = self.plant.describe()
        chain = inner.pop("perturbations", [])
        return {**inner, "perturbations": [self.describe_self(), *chain]}

    def describe_self(self) -> dict[str, Any]:
        raise NotImplementedError


def _split_at(t: float, duration_s: float, t_switch: float) -> float | None:
    """The length of the first part when ``t_switch`` lies strictly inside (t, t + duration]."""
    first = t_switch - t
    if 0.0 < first < duration_s:
        return first
    return None


class StepDisturbance(PlantWrapper):
    """A step of ``size`` from ``t_on_s`` on, entering at the plant input, the
    plant's own disturbance channel (e.g. the force on body 2 of the
    two-mass-spring) or the output."""

    ENTRIES = ("input", "plant", "output")

    def __init__(self, plant: Plant, size: float, t_on_s: float = 0.0, entry: str = "input"):
        super().__init__(plant)
        if entry not in self.ENTRIES:
            raise ValueError(f"disturbance entry must be one of {', '.join(self.ENTRIES)}, not {entry!r}")
        if not (math.isfinite(size) and math.isfinite(t_on_s)):
            raise ValueError(f"a step disturbance needs a finite size and start time, not size {size}, t_on_s {t_on_s}")
        self.size = float(size)
        self.t_on_s = float(t_on_s)
        self.entry = entry
        self.order = 4 if entry == "output" else 10

    def _active(self, t: float) -> bool:
        return t >= self.t_on_s - 1e-12

    def advance(self, u: float, duration_s: float, d: float = 0.0) -> None:
        if self.entry == "output":
            self.plant.advance(u, duration_s, d)
            return
        first = _split_at(self.plant.t, duration_s, self.t_on_s)
        if first is not None:
            self.advance(u, first, d)
            self.advance(u, duration_s - first, d)
            return
        extra = self.size if self._active(self.plant.t) else 0.0
        if self.entry == "input":
            self.plant.advance(u + extra, duration_s, d)
        else:
            self.plant.advance(u, duration_s, d + extra)

    def _shift(self, values: dict[str, float]) -> dict[str, float]:
        if self.entry == "output" and self._active(self.plant.t):
            values = dict(values)
            values["y"] += self.size
            if self.spec.output != "y":
                values[self.spec.output] += self.size
        return values

    @property
    def output(self) -> float:
        return self.plant.output + (self.size if self.entry == "output" and self._active(self.plant.t) else 0.0)

    def signals_true(self) -> dict[str, float]:
        return self._shift(self.plant.signals_true())

    def signals(self) -> dict[str, float]:
        return self._shift(self.plant.signals())

    def describe_self(self) -> dict[str, Any]:
        return {"kind": "step_disturbance", "size": self.size, "t_on_s": self.t_on_s, "entry": self.entry}


class MeasurementNoise(PlantWrapper):
    """White Gaussian noise of ``sigma`` on the measured output from ``t_on_s`` on.

    One draw per measurement, from its own seeded generator, so a run is
    reproducible from its seed. The true output is untouched.
    """

    order = 0

    def __init__(self, plant: Plant, sigma: float, t_on_s: float = 0.0, seed: int = 0):
        super().__init__(plant)
        if not (sigma >= 0.0 and math.isfinite(sigma)):
            raise ValueError(f"noise sigma must be a finite number >= 0, not {sigma}")
        if not math.isfinite(t_on_s):
            raise ValueError(f"noise start time must be finite, not {t_on_s}")
        self.sigma = float(sigma)
        self.t_on_s = float(t_on_s)
        self.seed = int(seed)
        self._rng = np.random.default_rng(self.seed)

    def reset(self, x0: np.ndarray | None = None) -> None:
        super().reset(x0)
        self._rng = np.random.default_rng(self.seed)

    def signals(self) -> dict[str, float]:
        values = self.plant.signals()
        if self.sigma > 0.0 and self.plant.t >= self.t_on_s - 1e-12:
            noise = self.sigma * float(self._rng.standard_normal())
            values = dict(values)
            values["y"] += noise
            if self.spec.output != "y":
                values[self.spec.output] += noise
        return values

    def describe_self(self) -> dict[str, Any]:
        return {"kind": "measurement_noise", "sigma": self.sigma, "t_on_s": self.t_on_s, "seed": self.seed}


class InputDelay(PlantWrapper):
    """A pure time delay on the control input (exact, for any delay and period).

    Before the first delayed command arrives the plant sees 0, its trim input.
    """

    order = 6

    def __init__(self, plant: Plant, delay_s: float):
        super().__init__(plant)
        if not delay_s >= 0.0 or not math.isfinite(delay_s):
            raise ValueError(f"input delay must be a finite number >= 0 s, not {delay_s}")
        self.delay_s = float(delay_s)
        self._queue: deque[tuple[float, float]] = deque()
        self._current = 0.0

    def reset(self, x0: np.ndarray | None = None) -> None:
        super().reset(x0)
        self._queue.clear()
        self._current = 0.0

    def advance(self, u: float, duration_s: float, d: float = 0.0) -> None:
        t = self.plant.t
        end = t + duration_s
        self._queue.append((t + self.delay_s, float(u)))
        queue = self._queue
        while True:
            if queue and queue[0][0] <= t + 1e-12:
                self._current = queue.popleft()[1]
                continue
            t_next = queue[0][0] if queue else math.inf
            stop = min(t_next, end)
            if stop - t > 0.0:
                self.plant.advance(self._current, stop - t, d)
            t = stop
            if stop >= end - 1e-12:
                break
        # Commands due exactly at the end of the interval take effect now.
        while queue and queue[0][0] <= end + 1e-12:
            self._current = queue.popleft()[1]

    def describe_self(self) -> dict[str, Any]:
        return {"kind": "input_delay", "delay_s": self.delay_s}


class ActuatorLimits(PlantWrapper):
    """Amplitude saturation ``|u| <= amplitude`` and rate limit ``|du/dt| <= rate_per_s``.

    The rate-limited actuator ramps towards the (saturated) command; the ramp
    is fed to the plant in substeps, each at its mean value.
    """

    order = 7

    def __init__(self, plant: Plant, amplitude: float | None = None, rate_per_s: float | None = None, substep_s: float = 0.001):
        super().__init__(plant)
        for label, value in (("saturation amplitude", amplitude), ("rate limit", rate_per_s)):
            if value is not None and not (value > 0.0 and math.isfinite(value)):
                raise ValueError(f"{label} must be a finite number > 0, not {value}")
        self.amplitude = amplitude
        self.rate_per_s = rate_per_s
        self.substep_s = float(substep_s)
        self.position = 0.0

    def reset(self, x0: np.ndarray | None = None) -> None:
        super().reset(x0)
        self.position = 0.0

    def advance(self, u: float, duration_s: float, d: float = 0.0) -> None:
        target = float(u)
        if self.amplitude is not None:
            target = min(max(target, -self.amplitude), self.amplitude)
        if self.rate_per_s is None or abs(target - self.position) <= 1e-15:
            self.position = target
            self.plant.advance(target, duration_s, d)
            return
        remaining = duration_s
        while remaining > 1e-15:
            gap = target - self.position
            if abs(gap) <= 1e-15:
                self.plant.advance(target, remaining, d)
                break
            h = min(self.substep_s, remaining)
            step = math.copysign(min(abs(gap), self.rate_per_s * h), gap)
            reach_s = abs(step) / self.rate_per_s
            if reach_s < h:  # reaches the target inside this substep
                self.plant.advance(self.position + 0.5 * step, reach_s, d)
                self.position = target
                remaining -= reach_s
                continue
            self.plant.advance(self.position + 0.5 * step, h, d)
            self.position += step
            remaining -= h

    def describe_self(self) -> dict[str, Any]:
        return {"kind": "actuator_limits", "amplitude": self.amplitude, "rate_per_s": self.rate_per_s}


class InputDynamics(PlantWrapper):
    """Unmodelled actuator dynamics ``Gu(s) = num(s) / den(s)`` in series with the input.

    The default is Rohrs' example, 225 / (s^2 + 12 s + 225) (unit DC gain,
    15 rad/s, damping 0.4). Integrated exactly by zero-order hold in substeps;
    each substep feeds the plant the actuator's mean output over it.
    """

    order = 8
    ROHRS = ((225.0,), (1.0, 12.0, 225.0))

    def __init__(self, plant: Plant, num: tuple[float, ...] = ROHRS[0], den: tuple[float, ...] = ROHRS[1], substep_s: float = 0.001):
        super().__init__(plant)
        self.num = tuple(float(v) for v in num)
        self.den = tuple(float(v) for v in den)
        if len(self.den) < 2 or self.den[0] == 0.0 or len(self.num) > len(self.den) - 1:
            raise ValueError("input dynamics must be a strictly proper transfer function")
        self.substep_s = float(substep_s)
        a = np.array(self.den[1:]) / self.den[0]
        b = np.zeros(len(a))
        b[len(a) - len(self.num):] = np.array(self.num) / self.den[0]
        n = len(a)
        A = np.zeros((n, n))
        A[:-1, 1:] = np.eye(n - 1)
        A[-1, :] = -a[::-1]
        self._A = A
        self._B = np.zeros(n)
        self._B[-1] = 1.0
        self._C = b[::-1]
        self._state = np.zeros(n)
        self._zoh: dict[float, tuple[np.ndarray, np.ndarray]] = {}

    def reset(self, x0: np.ndarray | None = None) -> None:
        super().reset(x0)
        self._state = np.zeros(len(self._state))

    def _matrices(self, h: float) -> tuple[np.ndarray, np.ndarray]:
        key = round(h, 12)
        if key not in self._zoh:
            n = len(self._state)
            M = np.zeros((n + 1, n + 1))
            M[:n, :n] = self._A
            M[:n, n] = self._B
            F = expm(M * h)
            matrices = (F[:n, :n].copy(), F[:n, n].copy())
            if len(self._zoh) >= 256:
                return matrices
            self._zoh[key] = matrices
        return self._zoh[key]

    def advance(self, u: float, duration_s: float, d: float = 0.0) -> None:
        if duration_s <= 0.0:
            return
        n = max(1, int(math.ceil(duration_s / self.substep_s - 1e-9)))
        h = duration_s / n
        Phi, Gam = self._matrices(h)
        C = self._C
        s = self._state
        y0 = float(C @ s)
        for _ in range(n):
            s = Phi @ s + Gam * u
            y1 = float(C @ s)
            self.plant.advance(0.5 * (y0 + y1), h, d)
            y0 = y1
        self._state = s

    def describe_self(self) -> dict[str, Any]:
        return {"kind": "input_dynamics", "num": list(self.num), "den": list(self.den)}


class InputGain(PlantWrapper):
    """A gain in series with the plant input (what a gain-margin test inserts)."""

    order = 5

    def __init__(self, plant: Plant, gain: float):
        super().__init__(plant)
        if not math.isfinite(gain):
            raise ValueError(f"input gain must be finite, not {gain}")
        self.gain = float(gain)

    def advance(self, u: float, duration_s: float, d: float = 0.0) -> None:
        self.plant.advance(self.gain * u, duration_s, d)

    def describe_self(self) -> dict[str, Any]:
        return {"kind": "input_gain", "gain": self.gain}


def compose(plant: Plant, wrappers: list[tuple[type[PlantWrapper], dict[str, Any]]]) -> Plant:
    """Wrap ``plant`` in the physical order of the chain above, whatever the list order.

    ``wrappers`` holds (class, keyword arguments) pairs.
    """

    def order_of(item: tuple[type[PlantWrapper], dict[str, Any]]) -> int:
        cls, kwargs = item
        if cls is StepDisturbance:
            return 4 if kwargs.get("entry", "input") == "output" else 10
        return cls.order

    for cls, kwargs in sorted(wrappers, key=order_of, reverse=True):
        plant = cls(plant, **kwargs)
    return plant


__all__ = [
    "ActuatorLimits",
    "InputDelay",
    "InputDynamics",
    "InputGain",
    "MeasurementNoise",
    "PlantWrapper",
    "StepDisturbance",
    "compose",
]
