"""The in-process backend: a software plant (with its perturbations) advanced to the loop's clock."""

from __future__ import annotations

import platform
from typing import Any

import numpy as np
import scipy

from cfdeploy.runtime.backend import Backend, Measurement
from sim.plants.base import Plant


class PlantBackend(Backend):
    """Holds the last command and integrates the plant up to each time the loop reads or writes.

    Because the plant is advanced to the clock's time, the same backend runs
    under the simulated clock (as fast as possible) and the real-time clock.
    """

    name = "plant"

    def __init__(self, plant: Plant):
        self.plant = plant
        self._u = 0.0
        self._t = 0.0

    def open(self) -> None:
        self.plant.reset()
        self._u = 0.0
        self._t = 0.0

    def _advance_to(self, now: float) -> None:
        if now > self._t:
            self.plant.advance(self._u, now - self._t)
            self._t = now

    def read(self, now: float) -> Measurement:
        self._advance_to(now)
        return Measurement(now, self.plant.signals())

    def apply(self, u: float, now: float) -> None:
        self._advance_to(now)
        self._u = u

    def truth(self) -> float:
        return self.plant.output

    def safe_stop(self) -> None:
        self._u = 0.0

    def describe(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "plant": self.plant.describe(),
            "versions": {"python": platform.python_version(), "numpy": np.__version__, "scipy": scipy.__version__},
        }
