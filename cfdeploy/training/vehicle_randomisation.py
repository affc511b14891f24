"""The realistic Crazyflie a controller is trained on: its calibration, drawn anew each episode over its uncertainty.

``cfdeploy train --plant crazyflie --vehicle realistic [--calibration cal.json]``
trains on ``sim.plants.realistic_vehicle.RealisticVehicle``, the vehicle that
``cfdeploy sim --vehicle realistic`` dry-runs a flight on, with the interface
of the reduced model (thrust deviation from hover, in newtons). What a
controller meets in flight is not the calibration itself but a vehicle near
it, so every episode draws one: the fields below are drawn uniformly over a
range around the calibration's value, the others are held.

The flight's thrust law stays the calibration's (its hover thrust and newtons
per command unit), as it does in ``cfdeploy fly``: a vehicle whose motors
are 5 % weaker than calibrated then hovers 5 % above the calibrated hover
command, and the controller's integral has to find it, as it does in flight.

Where the calibration file carries uncertainties (the ``<field>_sd`` fields
``cfdeploy calibrate`` writes, or an ``"uncertainty"`` object of
``{field: sigma}``, in the field's own unit), a field that has one
is drawn over value +- ``SIGMA_SPAN`` sigma; every other field listed in
``DEFAULT_SPREADS`` is drawn over its default spread; any further field with
an uncertainty (one ``cfdeploy calibrate`` identifies) is drawn the same way.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sim.plants.crazyflie_calibration import DEFAULT_CALIBRATION, CrazyflieCalibration, calibration_from_dict, load_calibration
from sim.plants.realistic_vehicle import RealisticVehicle

VEHICLES = ("reduced", "realistic")  # what cfdeploy train --vehicle takes
UNCERTAINTY_KEYS = ("uncertainty", "uncertainties")  # where a calibration file may keep {field: sigma}
SIGMA_SPAN = 2.0  # a field with an uncertainty is drawn over value +- 2 sigma (uniform)


@dataclass(frozen=True)
class Spread:
    """How one calibration field is drawn per episode.

    ``kind`` is "relative" (value x U(low, high)), "absolute" (U(low, high)
    in the field's unit, whatever the calibration says) or "sigma"
    (value + U(-low, high), from the calibration's own uncertainty).
    """

    kind: str
    low: float
    high: float
    reason: str

    def draw(self, value: float, rng: np.random.Generator) -> float:
        if self.kind == "relative":
            return value * float(rng.uniform(self.low, self.high))
        if self.kind == "absolute":
            return float(rng.uniform(self.low, self.high))
        # Never below a tenth of the value: a draw of -2 sigma must not reach zero (or below it).
        return max(value + float(rng.uniform(-self.low, self.high)), 0.1 * value)

    def describe(self) -> dict[str, Any]:
        return {"kind": self.kind, "low": self.low, "high": self.high, "reason": self.reason}


# The default spreads: where a calibration states no uncertainty of its own. One place, each with its reason.
DEFAULT_SPREADS: dict[str, Spread] = {
    # The hover command (thrust gain over weight): a flight log pins it to ~1 %, but a battery, a propeller
    # set or a payload moves it by several per cent between flights.
    "motor_thrust_full_n": Spread("relative", 0.95, 1.05, "hover command +-5 %: battery, propellers, payload"),
    # The effective lag is identifiable to ~20 % from a log, not how it splits between rotor lag and delay.
    "thrust_tau_s": Spread("absolute", 0.06, 0.12, "thrust lag 0.06..0.12 s: the effective lag is known to ~20 %"),
    "estimate_delay_s": Spread("absolute", 0.015, 0.040, "estimate delay 15..40 ms: not separable from the lag"),
    # An aged or cold battery sags further under load than the calibration's.
    "vbat_sag_v": Spread("absolute", 0.0, 0.3, "battery sag 0..0.3 V at full thrust: an aged battery"),
    # The estimator's noise depends on the deck, the surface under it and the firmware's tuning.
    "estimate_noise_z_m": Spread("relative", 0.5, 2.0, "estimate noise x0.5..2: deck, floor, estimator tuning"),
    "estimate_noise_vz_mps": Spread("relative", 0.5, 2.0, "estimate noise x0.5..2: deck, floor, estimator tuning"),
}


def read_calibration(path: str | Path | None) -> tuple[CrazyflieCalibration, dict[str, float], str]:
    """The calibration at ``path`` (None: the default), its uncertainties by field, and the file it came from.

    Raises ``ValueError`` with one line where the file is unreadable or not a
    calibration (the loader's own message), or its uncertainty is not an
    object of finite non-negative numbers naming calibration fields.
    """
    path = Path(path) if path is not None else DEFAULT_CALIBRATION
    try:
        calibration = load_calibration(path)
        values: Any = json.loads(path.read_text())
    except ValueError as exc:
        values = _raw_json(path, exc)
        key = next((k for k in UNCERTAINTY_KEYS if isinstance(values, dict) and k in values), None)
        if key is None:
            raise
        # A loader that does not know the uncertainty field: the rest is the calibration.
        calibration = calibration_from_dict({k: v for k, v in values.items() if k != key}, source=str(path))
    uncertainty = _uncertainty(values, calibration, str(path))
    source = str(path)
    if path == DEFAULT_CALIBRATION:  # the shipped default, as the repository names it (not this machine's path)
        source = DEFAULT_CALIBRATION.relative_to(DEFAULT_CALIBRATION.parents[3]).as_posix()
    return calibration, uncertainty, source


def _raw_json(path: Path, error: ValueError) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError, UnicodeDecodeError):
        raise error from None


def _fitted_uncertainty(calibration: CrazyflieCalibration) -> dict[str, float]:
    """The uncertainties ``cfdeploy calibrate`` writes (its ``<field>_sd`` fields), as {field: sigma}.

    The hover command's is carried to the thrust gain it sets: with thrust as
    (cmd / 65535)^p, a hover command off by d cmd is a gain off by p d cmd / cmd.
    """
    numbers = calibration.numbers()
    uncertainty = {name: float(getattr(calibration, f"{name}_sd")) for name in numbers
                   if float(getattr(calibration, f"{name}_sd", 0.0) or 0.0) > 0.0}
    hover_sd = float(getattr(calibration, "hover_cmd_sd", 0.0) or 0.0)
    if hover_sd > 0.0 and "motor_thrust_full_n" in numbers:
        exponent = float(getattr(calibration, "thrust_exponent", 1.0))
        uncertainty["motor_thrust_full_n"] = numbers["motor_thrust_full_n"] * exponent * hover_sd / calibration.hover_cmd()
    return uncertainty


def _uncertainty(values: Any, calibration: CrazyflieCalibration, source: str) -> dict[str, float]:
    key = next((k for k in UNCERTAINTY_KEYS if isinstance(values, dict) and k in values), None)
    if key is None:
        return _fitted_uncertainty(calibration)
    raw = values[key]
    if not isinstance(raw, dict):
        raise ValueError(f"{source}: {key!r} must be an object of {{field: sigma}}, not {type(raw).__name__}")
    numbers = calibration.numbers()
    uncertainty: dict[str, float] = {}
    for name, sigma in raw.items():
        if name not in numbers:
            continue  # an uncertainty of something this calibration does not hold (e.g. a derived figure)
        if isinstance(sigma, bool) or not isinstance(sigma, (int, float)) or not np.isfinite(sigma) or sigma < 0:
            raise ValueError(f"{source}: the uncertainty of {name!r} must be a finite number >= 0, not {sigma!r}")
        uncertainty[name] = float(sigma)
    return uncertainty


class VehicleRandomisation:
    """Draws the realistic vehicle of each training episode from a calibration and its uncertainty.

    Parameters
    ----------
    calibration : the vehicle's calibration (what the thrust law is built on).
    uncertainty : ``{field: sigma}`` from the calibration file; a field with
        one is drawn over value +- ``SIGMA_SPAN`` sigma.
    source : the file the calibration came from (recorded on the card).
    randomise : False: every episode flies the calibration itself.
    """

    def __init__(self, calibration: CrazyflieCalibration, uncertainty: dict[str, float] | None = None,
                 source: str = "", randomise: bool = True):
        self.calibration = calibration
        self.uncertainty = dict(uncertainty or {})
        self.source = source
        self.spreads: dict[str, Spread] = {}
        if randomise:
            self.spreads = dict(DEFAULT_SPREADS)
            for name, sigma in self.uncertainty.items():
                self.spreads[name] = Spread("sigma", SIGMA_SPAN * sigma, SIGMA_SPAN * sigma,
                                            f"the calibration's uncertainty: +-{SIGMA_SPAN:g} sigma, sigma = {sigma:g}")

    @classmethod
    def from_file(cls, path: str | Path | None, randomise: bool = True) -> "VehicleRandomisation":
        calibration, uncertainty, source = read_calibration(path)
        return cls(calibration, uncertainty, source, randomise)

    def draw(self, rng: np.random.Generator) -> CrazyflieCalibration:
        """One episode's vehicle: the calibration with each randomised field drawn anew."""
        if not self.spreads:
            return self.calibration
        values = dataclasses.asdict(self.calibration)
        for name, spread in self.spreads.items():
            if name in values and isinstance(values[name], float):  # whole numbers (motor_count) are held
                values[name] = spread.draw(float(values[name]), rng)
        return calibration_from_dict(values, source=self.calibration.name)

    def vehicle(self, rng: np.random.Generator, seed: int) -> tuple[RealisticVehicle, dict[str, float]]:
        """One episode's vehicle, driven through the calibration's thrust law; and the values drawn."""
        drawn = self.draw(rng)
        vehicle = RealisticVehicle(drawn, seed=seed)
        # The flight's thrust law is built on the calibration, not on the vehicle it happens to fly.
        vehicle.hover_thrust_n = float(self.calibration.weight_n)
        vehicle.newtons_per_cmd = float(self.calibration.newtons_per_cmd)
        return vehicle, {name: getattr(drawn, name) for name in self.spreads if hasattr(drawn, name)}

    def describe(self) -> dict[str, Any]:
        """What the card records: the vehicle, the calibration trained on, and the randomisation."""
        return {
            "model": "realistic",
            "calibration": self.calibration.name,
            "calibration_file": self.source,
            "calibration_values": self.calibration.numbers(),
            "uncertainty": self.uncertainty,
            "randomisation": {name: spread.describe() for name, spread in self.spreads.items()},
            "thrust_law": "cmd = round((hover + u) / newtons_per_cmd) of the calibration, clipped to [0, 60000]; below 1000 is 0",
        }


class VehicleMixture:
    """Draws each episode's vehicle from one of several calibrations (each with its own uncertainty and thrust law).

    ``cfdeploy train --vehicle realistic --calibration a.json --calibration
    b.json``: a controller meant to fly vehicles as far apart as two
    calibrations (the shipped default and one fitted to a real log) trains on
    both; every episode picks one, uniformly, and draws its vehicle about it,
    flown through that calibration's thrust law, as ``cfdeploy fly
    --calibration`` would. ``calibration`` is the one of the present episode.
    """

    def __init__(self, parts: list[VehicleRandomisation]):
        if not parts:
            raise ValueError("a mixture needs at least one calibration")
        self.parts = parts
        self.calibration = parts[0].calibration

    @classmethod
    def from_files(cls, paths: list[str | Path | None], randomise: bool = True) -> "VehicleMixture":
        return cls([VehicleRandomisation.from_file(p, randomise) for p in paths])

    def vehicle(self, rng: np.random.Generator, seed: int) -> tuple[RealisticVehicle, dict[str, float]]:
        index = int(rng.integers(len(self.parts)))
        part = self.parts[index]
        self.calibration = part.calibration
        vehicle, drawn = part.vehicle(rng, seed)
        return vehicle, {"calibration": float(index), **drawn}

    def describe(self) -> dict[str, Any]:
        return {"model": "realistic", "mixture": "each episode one of these calibrations, uniformly, then its own draw",
                "calibrations": [part.describe() for part in self.parts]}
