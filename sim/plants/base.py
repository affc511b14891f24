"""The plant interface every model and every perturbation wrapper implements.

A plant is a continuous-time system driven by a piecewise-constant input: the
caller holds the input ``u`` for ``duration_s`` seconds and the plant integrates
itself over that interval with its own method and its own step, whatever the
control period is. Signals are given in the units of the controller's
interface (``PlantSpec.units``); conversions to internal units, if any, live
inside the model.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np
from scipy.linalg import expm


@dataclass(frozen=True)
class PlantSpec:
    """The facts about a plant that the tool around it needs.

    Attributes
    ----------
    name : registry name ("crazyflie", "nmp", "tms", "auv").
    title : one line for humans.
    states : ordered names of the state signals, in interface units.
    output : name of the measured output signal ("y" if it is not a state).
    input_name, input_unit : the actuator's name and physical unit.
    units : unit of every signal (states, "y", and the input name).
    u_bounds : the actuator range the controllers are allowed to command.
    period_s : the benchmark's control period.
    episode_s : the benchmark's episode length for a step test.
    step_reference : size of the benchmark step (from rest).
    reference_range : references the plant can physically follow.
    Q, R : the cost weights over the augmented state [x_p, integral of e] and
        the input. These are the one source of truth for the LQI design and
        the training reward.
    divergence_bound : an output error beyond which the loop is declared
        unstable (in output units).
    """

    name: str
    title: str
    states: tuple[str, ...]
    output: str
    input_name: str
    input_unit: str
    units: dict[str, str]
    u_bounds: tuple[float, float]
    period_s: float
    episode_s: float
    step_reference: float
    reference_range: tuple[float, float]
    Q: tuple[float, ...]
    R: float
    divergence_bound: float
    multistep_levels: tuple[float, ...] = (0.5, 1.0, 0.5)
    multistep_hold_s: float = 10.0
    step_duration_s: float | None = None

    @property
    def output_unit(self) -> str:
        return self.units[self.output]

    @property
    def Q_matrix(self) -> np.ndarray:
        return np.diag(np.asarray(self.Q, dtype=float))


@dataclass(frozen=True)
class LinearModel:
    """x' = A x + B u + E d, with the interface signals as rows of ``C``.

    ``signals`` maps each signal name (every state, and "y") to its row of the
    output matrix, so a controller's observation can be written in terms of
    the state.
    """

    A: np.ndarray
    B: np.ndarray
    E: np.ndarray
    signals: dict[str, np.ndarray]

    @property
    def C(self) -> np.ndarray:
        return self.signals["y"].reshape(1, -1)


class Plant:
    """Base class: state, time, and the interface the loop and wrappers use.

    Subclasses implement ``_derivative`` (nonlinear, integrated with RK4 in
    substeps of ``step_s``) or provide a ``LinearModel`` (integrated exactly
    by zero-order hold through the matrix exponential).
    """

    spec: PlantSpec

    def __init__(self, params: Any, step_s: float = 0.005):
        self.params = params
        self.step_s = float(step_s)
        self.t = 0.0
        self.x = np.zeros(len(self.spec.states))

    # -- what a wrapper or the loop calls --------------------------------------
    def reset(self, x0: np.ndarray | None = None) -> None:
        self.t = 0.0
        self.x = np.zeros(len(self.spec.states)) if x0 is None else np.array(x0, dtype=float)

    def advance(self, u: float, duration_s: float, d: float = 0.0) -> None:
        """Hold input ``u`` (and plant disturbance ``d``) for ``duration_s``."""
        raise NotImplementedError

    @property
    def output(self) -> float:
        """The true output (no measurement noise)."""
        return float(self.signals_true()[self.spec.output])

    def signals_true(self) -> dict[str, float]:
        """Every state by name, and "y", in interface units."""
        values = dict(zip(self.spec.states, self.x.tolist()))
        values.setdefault("y", values.get(self.spec.output, 0.0))
        return values

    def signals(self) -> dict[str, float]:
        """What a sensor reads now (wrappers add noise and disturbances)."""
        return self.signals_true()

    def linearize(self) -> LinearModel:
        raise NotImplementedError

    def parameters(self) -> dict[str, float]:
        return dataclasses.asdict(self.params)

    def with_parameters(self, **values: float) -> "Plant":
        """A new plant of the same kind with some parameters replaced."""
        unknown = set(values) - set(self.parameters())
        if unknown:
            raise KeyError(
                f"plant {self.spec.name!r} has no parameter {sorted(unknown)[0]!r}; "
                f"it has {', '.join(sorted(self.parameters()))}"
            )
        return type(self)(dataclasses.replace(self.params, **values), step_s=self.step_s)

    def describe(self) -> dict[str, Any]:
        return {"name": self.spec.name, "parameters": self.parameters(), "step_s": self.step_s}

    @property
    def unwrapped(self) -> "Plant":
        return self


class LinearPlant(Plant):
    """A linear time-invariant plant, integrated exactly (zero-order hold).

    The transition matrices are computed once per interval length, so the
    result is exact for any control period and any split of an interval.
    The state is kept as a Python list: for two to four states, plain float
    arithmetic is several times faster than numpy's per-call overhead.
    """

    def __init__(self, params: Any, step_s: float = 0.005):
        self._xs = [0.0] * len(self.spec.states)
        super().__init__(params, step_s)
        self.model = self.linearize()
        self._zoh_cache: dict[float, Callable[[list, float, float], list]] = {}
        self._last: tuple[float, Callable[[list, float, float], list]] | None = None
        self._y_row = self.model.signals["y"].tolist()
        self._names = self.spec.states
        self._y_index = self.spec.states.index(self.spec.output) if self.spec.output in self.spec.states else None

    @property
    def x(self) -> np.ndarray:  # type: ignore[override]
        return np.array(self._xs)

    @x.setter
    def x(self, value: np.ndarray) -> None:
        self._xs = [float(v) for v in np.asarray(value, dtype=float).ravel()]

    def _zoh(self, h: float) -> Callable[[list, float, float], list]:
        """The exact one-interval update x(t + h) = Phi x + Gam u + GamD d, as a function."""
        if self._last is not None and self._last[0] == h:
            return self._last[1]
        key = round(h, 12)
        update = self._zoh_cache.get(key)
        if update is None:
            A, B, E = self.model.A, self.model.B, self.model.E
            n = A.shape[0]
            M = np.zeros((n + 2, n + 2))
            M[:n, :n] = A
            M[:n, n] = B.ravel()
            M[:n, n + 1] = E.ravel()
            F = expm(M * h)
            update = _straight_line_update(F[:n, :n], F[:n, n], F[:n, n + 1])
            if len(self._zoh_cache) < 256:
                self._zoh_cache[key] = update
        self._last = (h, update)
        return update

    def advance(self, u: float, duration_s: float, d: float = 0.0) -> None:
        if duration_s <= 0.0:
            return
        self._xs = self._zoh(duration_s)(self._xs, u, d)
        self.t += duration_s

    @property
    def output(self) -> float:
        if self._y_index is not None:
            return self._xs[self._y_index]
        return sum([c * xi for c, xi in zip(self._y_row, self._xs)])

    def signals_true(self) -> dict[str, float]:
        values = dict(zip(self._names, self._xs))
        if "y" not in values:
            values["y"] = values[self.spec.output] if self.spec.output != "y" else self.output
        return values


class NonlinearPlant(Plant):
    """A nonlinear plant integrated with classic RK4 in substeps of ``step_s``."""

    def _derivative(self, x: np.ndarray, u: float, d: float) -> np.ndarray:
        raise NotImplementedError

    def advance(self, u: float, duration_s: float, d: float = 0.0) -> None:
        if duration_s <= 0.0:
            return
        n = max(1, int(np.ceil(duration_s / self.step_s - 1e-9)))
        h = duration_s / n
        f = self._derivative
        x = self.x
        for _ in range(n):
            k1 = f(x, u, d)
            k2 = f(x + 0.5 * h * k1, u, d)
            k3 = f(x + 0.5 * h * k2, u, d)
            k4 = f(x + h * k3, u, d)
            x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        self.x = x
        self.t += duration_s


def _straight_line_update(Phi: np.ndarray, Gam: np.ndarray, GamD: np.ndarray) -> Callable[[list, float, float], list]:
    """x -> Phi x + Gam u + GamD d written out as float arithmetic (no loops, no numpy calls).

    A few states updated through numpy cost microseconds of call overhead per
    tick; this is what lets a simulated run go over a thousand times real time.
    """
    n = len(Gam)
    terms = []
    for i in range(n):
        parts = [f"{float(Phi[i, j])!r} * x[{j}]" for j in range(n)]
        parts += [f"{float(Gam[i])!r} * u", f"{float(GamD[i])!r} * d"]
        terms.append(" + ".join(parts))
    source = "def update(x, u, d):\n    return [" + ", ".join(terms) + "]\n"
    namespace: dict[str, Any] = {}
    exec(compile(source, "<zoh update>", "exec"), namespace)  # noqa: S102 - our own numbers, no input
    return namespace["update"]


def signal_rows(names: tuple[str, ...], y_row: np.ndarray | None = None, output: str | None = None) -> dict[str, np.ndarray]:
    """Rows of the output matrix for plants whose signals are their states."""
    n = len(names)
    rows = {name: np.eye(n)[i] for i, name in enumerate(names)}
    rows["y"] = np.asarray(y_row, dtype=float) if y_row is not None else rows[output]
    return rows


__all__ = ["LinearModel", "LinearPlant", "NonlinearPlant", "Plant", "PlantSpec", "signal_rows"]
