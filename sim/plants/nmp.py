"""The non-minimum-phase CSTR of the study (process control).

    G(s) = (-1.135 s + 3.199) / (s^2 + 4.719 s + 5.47)

Realised in controllable canonical form, x = [x1, x2] with x1' = x2,
x2' = -a0 x1 - a1 x2 + u and y = b0 x1 + b1 x2. The right-half-plane zero
(s = 2.818) makes the step response start the wrong way.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim.plants.base import LinearModel, LinearPlant, PlantSpec, signal_rows

SPEC = PlantSpec(
    name="nmp",
    title="Non-minimum-phase CSTR, G(s) = (-1.135 s + 3.199) / (s^2 + 4.719 s + 5.47)",
    states=("x1", "x2"),
    output="y",
    input_name="u",
    input_unit="-",
    units={"x1": "-", "x2": "-", "y": "-", "u": "-"},
    u_bounds=(-3.0, 3.0),
    period_s=0.1,
    episode_s=25.0,
    step_reference=1.0,
    reference_range=(-2.0, 2.0),
    Q=(0.0, 0.0, 1.0),
    R=1.0,
    divergence_bound=100.0,
)


@dataclass(frozen=True)
class NmpParams:
    b1: float = -1.135
    b0: float = 3.199
    a1: float = 4.719
    a0: float = 5.47
    gain: float = 1.0  # actuator gain in series with G(s)


class Nmp(LinearPlant):
    spec = SPEC

    def __init__(self, params: NmpParams | None = None, step_s: float = 0.005):
        super().__init__(params or NmpParams(), step_s)

    def linearize(self) -> LinearModel:
        p = self.params
        A = np.array([[0.0, 1.0], [-p.a0, -p.a1]])
        E = np.array([0.0, 1.0])
        rows = signal_rows(SPEC.states, y_row=np.array([p.b0, p.b1]))
        return LinearModel(A=A, B=E * p.gain, E=E, signals=rows)
