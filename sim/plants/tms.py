"""The two-mass-spring of the ACC 1992 robust control benchmark (Wie and Bernstein).

    x = [x1, x2, x1dot, x2dot]
    m1 x1'' = -k x1 + k x2 + u        (actuator on body 1)
    m2 x2'' =  k x1 - k x2 + d        (disturbance force on body 2)
    y = x2                            (sensor on body 2: non-collocated)

Undamped: it is integrated exactly (zero-order hold through the matrix
exponential), so its energy is conserved to rounding, unlike forward Euler.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim.plants.base import LinearModel, LinearPlant, PlantSpec, signal_rows

SPEC = PlantSpec(
    name="tms",
    title="Two-mass-spring, ACC 1992 benchmark (non-collocated, undamped)",
    states=("x1", "x2", "x1dot", "x2dot"),
    output="x2",
    input_name="u",
    input_unit="-",
    units={"x1": "-", "x2": "-", "x1dot": "-", "x2dot": "-", "y": "-", "u": "-"},
    u_bounds=(-1.0, 1.0),
    period_s=0.1,
    episode_s=25.0,
    step_reference=1.0,
    reference_range=(-2.0, 2.0),
    # The study's weights, identified from its LQI row (python -m cfdeploy.study.study_weights --plant tms; docs/study.md).
    Q=(0.1111, 0.05179, 7.172, 2.629, 7.091),
    R=1.0,
    divergence_bound=100.0,
)


@dataclass(frozen=True)
class TmsParams:
    m1: float = 1.0
    m2: float = 1.0
    k: float = 1.0  # the benchmark's nominal spring; uncertain in [0.5, 2.0]
    gain: float = 1.0


class Tms(LinearPlant):
    spec = SPEC

    def __init__(self, params: TmsParams | None = None, step_s: float = 0.005):
        super().__init__(params or TmsParams(), step_s)

    def linearize(self) -> LinearModel:
        p = self.params
        A = np.array(
            [
                [0.0, 0.0, 1.0, 0.0],
                [0.0, 0.0, 0.0, 1.0],
                [-p.k / p.m1, p.k / p.m1, 0.0, 0.0],
                [p.k / p.m2, -p.k / p.m2, 0.0, 0.0],
            ]
        )
        B = np.array([0.0, 0.0, p.gain / p.m1, 0.0])
        E = np.array([0.0, 0.0, 0.0, 1.0 / p.m2])
        return LinearModel(A=A, B=B, E=E, signals=signal_rows(SPEC.states, output="x2"))

    def energy(self) -> float:
        """Kinetic plus spring energy (conserved with no input)."""
        p = self.params
        x1, x2, v1, v2 = self.x
        return 0.5 * p.m1 * v1**2 + 0.5 * p.m2 * v2**2 + 0.5 * p.k * (x1 - x2) ** 2
