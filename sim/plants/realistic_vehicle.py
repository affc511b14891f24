"""The realistic Crazyflie as the simulation's plant, driven the way a flight drives it.

``cfdeploy sim --vehicle realistic`` (the dry run of ``cfdeploy fly``) and
the bench's realistic tests run the controller against
``sim.plants.crazyflie_realistic`` (thrust map, thrust lag, drag, ground
effect, the floor, a delayed and noisy state estimate, battery sag) through
the flight's thrust law, so its command is what a real Crazyflie would get.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import replace
from typing import Any

from sim.devices.crazyflie.firmware import MAX_THRUST, MIN_THRUST  # the firmware's: below 1000 is 0, above 60000 is 60000
from sim.perturbations import PlantWrapper
from sim.plants import PLANTS
from sim.plants.base import LinearModel, PlantSpec
from sim.plants.crazyflie_calibration import CrazyflieCalibration, default_calibration
from sim.plants.crazyflie_realistic import CrazyflieRealistic

VEHICLES = ("reduced", "realistic")  # what cfdeploy sim --vehicle takes (the Crazyflie)
# The realistic vehicle's RK4 substep: 2.5 ms is 1/32 of its thrust lag, divides the control period and the
# default estimate delay (25 ms) exactly, and runs 2.5 times as fast as its 1 ms default (the virtual Crazyflie's).
REALISTIC_STEP_S = 0.0025


class RealisticVehicle(PlantWrapper):
    """The realistic Crazyflie (``sim.plants.crazyflie_realistic``) driven the way a flight drives it.

    The controller commands the thrust deviation from hover in newtons, as on
    the reduced model; the flight's thrust law turns it into the firmware's
    command: total = hover thrust (the vehicle's weight) + deviation, command
    = total / newtons per unit, rounded and clipped to [0, 60000], and the
    firmware sets a command below 1000 to 0.
    """

    def __init__(self, calibration: CrazyflieCalibration | None = None, seed: int = 0, step_s: float = REALISTIC_STEP_S):
        vehicle = CrazyflieRealistic(calibration or default_calibration(), step_s=step_s, seed=seed)
        super().__init__(vehicle)
        cal = vehicle.params
        self.hover_thrust_n = float(cal.weight_n)
        self.newtons_per_cmd = float(cal.newtons_per_cmd)
        reduced = PLANTS["crazyflie"].spec
        self._spec = replace(reduced, name="crazyflie_realistic", title=vehicle.spec.title, states=vehicle.spec.states,
                             units={**vehicle.spec.units, "thrust": "N"})

    @property
    def spec(self) -> PlantSpec:  # type: ignore[override]
        return self._spec

    def command(self, deviation_n: float) -> float:
        """The firmware command for a thrust deviation from hover (N)."""
        total = self.hover_thrust_n + deviation_n
        if not math.isfinite(total) or total <= 0.0:
            return 0.0
        cmd = min(round(total / self.newtons_per_cmd), MAX_THRUST)
        return 0.0 if cmd < MIN_THRUST else float(cmd)

    def advance(self, u: float, duration_s: float, d: float = 0.0) -> None:
        self.plant.advance(self.command(u), duration_s, d)

    def linearize(self) -> LinearModel:
        """The vehicle's linearisation about hover, with the input in newtons of deviation."""
        model = self.plant.linearize()
        return dataclasses.replace(model, B=model.B / self.newtons_per_cmd)

    def describe_self(self) -> dict[str, Any]:
        return {"kind": "flight_thrust_law", "hover_thrust_n": self.hover_thrust_n, "newtons_per_cmd": self.newtons_per_cmd,
                "law": "cmd = round((hover + u) / newtons_per_cmd), clipped to [0, 60000]; below 1000 is 0"}


def noise_free(calibration: CrazyflieCalibration) -> CrazyflieCalibration:
    """The same vehicle with a perfect state estimate (still delayed): what the margin tests run on."""
    return dataclasses.replace(calibration, estimate_noise_z_m=0.0, estimate_noise_vz_mps=0.0)


