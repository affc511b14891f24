"""What a simulated run is: the options it was asked for (``SimConfig``) and what they resolved to (``SimRun``).

``cfdeploy.session.simulate.prepare`` turns the one into the other;
``execute`` and the closed loops (``cfdeploy.session.closed_loop``) run it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from cfdeploy.runtime.controller import Controller
from cfdeploy.runtime.profiles import Profile
from cfdeploy.safety.takeoff import Takeoff
from sim.plants.base import Plant, PlantSpec
from sim.plants.crazyflie_calibration import CrazyflieCalibration
from sim.scenarios import Perturbation, Scenario


@dataclass
class PerturbationOptions:
    """Perturbations asked for on the command line; each replaces the scenario's of its kind."""

    disturbance: float | None = None
    disturbance_time_s: float | None = None
    disturbance_entry: str = "input"
    noise_sigma: float | None = None
    noise_time_s: float | None = None
    delay_s: float | None = None
    saturation: float | None = None
    rate_limit: float | None = None
    unmodelled: bool = False
    scale: dict[str, float] = field(default_factory=dict)


@dataclass
class SimConfig:
    plant: str | None = None  # None: crazyflie, or the plant of the --policy model's card
    controller: str | None = None  # None: lqi, unless a policy is given
    policy: str | None = None  # an ONNX model: a path, or a bare name in trained_models/<plant>/
    scenario: str = "nominal"
    profile: str | None = None  # None: the plant's benchmark test (multistep for the Crazyflie, step otherwise)
    duration_s: float | None = None
    rate_hz: float | None = None
    realtime: bool = False
    seed: int = 0
    perturb: PerturbationOptions = field(default_factory=PerturbationOptions)
    Q: list[float] | None = None
    R: float | None = None
    out: Path | None = None
    runs_root: Path = Path("runs")
    margins: bool = True
    plan: bool = True  # a TD-MPC2 model: run its planner (False: the policy prior alone)
    planner_action: str = "mean"  # which of the plan's actions is applied: mean or elite (cfdeploy.controllers.planner)
    vehicle: str = "reduced"  # the Crazyflie: the paper's reduced model, or "realistic" (the dry run of a flight)
    calibration: Path | None = None  # the realistic vehicle's calibration JSON (default: the Crazyflie 2.1+'s)
    recovery: str | None = None  # run-time assurance: the recovery controller (lqi or a file), None: none
    latch: bool = False  # the recovery, once in control, keeps it


@dataclass
class SimRun:
    config: SimConfig
    spec: PlantSpec
    scenario: Scenario
    profile: Profile
    perturbations: list[Perturbation]
    plant: Plant
    controller: Controller
    rate_hz: float
    controller_label: str = "lqi"
    vehicle_calibration: CrazyflieCalibration | None = None  # set where the plant is the realistic vehicle
    floor_z_m: float | None = None  # the realistic vehicle's floor, where it rests at the run's start (its take-off's start)
    recovery: Controller | None = None  # run-time assurance's recovery controller (cfdeploy.assurance), None: none

    def takeoff(self, profile: Profile | None = None) -> Takeoff | None:
        """The flight's take-off this run flies before ``profile`` (default: its own), or None.

        The realistic vehicle (the dry run of a flight) flies it where the
        profile's first level is above the floor, as the flight's safety
        machine flies it (``cfdeploy.session.dry_run_takeoff``, with the
        flight's default ``SafetyLimits``): the thrust ramp until it lifts off,
        then the reference ramp to that level. The reduced model and the other
        plants fly none: their step 1 is a step from rest at t = 0, the study's.
        """
        if self.vehicle_calibration is None or self.floor_z_m is None:
            return None
        level = float((profile or self.profile).reference(0.0))
        return Takeoff(self.floor_z_m, level) if level > self.floor_z_m else None

    @property
    def title(self) -> str:
        """plant / controller / scenario / profile, as the table, the plot and the run directory's name say it."""
        plant = f"{self.spec.name} (realistic: {self.vehicle_calibration.name})" if self.vehicle_calibration is not None else self.spec.name
        return f"{plant} / {self.controller_label} / {self.scenario.name} / {self.profile.name}"
