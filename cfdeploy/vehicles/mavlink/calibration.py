"""A MAVLink vehicle's thrust calibration: what maps the policy's total thrust (N) to normalised throttle.

The JSON file (``--calibration``; default ``quad250_mavlink.json``, the virtual
vehicle's) and its fields are in docs/mavlink.md, "Thrust".
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cfdeploy.safety import G0_M_S2, ThrustCalibration
from sim.plants.calibration import checked_fields, read_calibration_json
from sim.plants.crazyflie_calibration import CALIBRATIONS_DIR

DEFAULT_CALIBRATION = CALIBRATIONS_DIR / "quad250_mavlink.json"


@dataclass(frozen=True)
class MavlinkCalibration:
    """A MAVLink vehicle's thrust calibration (SI units; throttle normalised 0..1).

    The policy's total thrust (N) becomes throttle through three measured
    points: (0 N, 0), (the weight, ``hover_throttle``) and (``max_thrust_n``, 1),
    linear between them. With hover_throttle = weight / max_thrust_n it is the
    straight line thrust / max_thrust_n; otherwise the hover point, where the
    policy flies, is exact.
    """

    name: str
    mass_kg: float  # take-off mass
    hover_throttle: float  # the normalised throttle that hovers it out of ground effect
    max_thrust_n: float  # total thrust at throttle 1
    battery_cells: int  # series cells: the battery is checked per cell (the safety limits are a LiPo cell's)
    notes: str = ""

    @property
    def weight_n(self) -> float:
        return self.mass_kg * G0_M_S2

    def throttle(self, thrust_n: float) -> float:
        """Total thrust ``thrust_n`` (N) as normalised throttle, within [0, 1]."""
        if not math.isfinite(thrust_n) or thrust_n <= 0.0:
            return 0.0
        weight, hover = self.weight_n, self.hover_throttle
        if thrust_n <= weight:
            return hover * thrust_n / weight
        return min(hover + (1.0 - hover) * (thrust_n - weight) / (self.max_thrust_n - weight), 1.0)

    def thrust_calibration(self) -> ThrustCalibration:
        """What the safety machine needs: hover is the weight; ``newtons_per_unit`` is N per throttle 1.0 at hover."""
        return ThrustCalibration(
            hover_thrust_n=self.weight_n, max_thrust_n=self.max_thrust_n, newtons_per_unit=self.weight_n / self.hover_throttle,
            name=self.name,
        )

    def numbers(self) -> dict[str, float]:
        return {"mass_kg": self.mass_kg, "hover_throttle": self.hover_throttle, "max_thrust_n": self.max_thrust_n,
                "battery_cells": self.battery_cells, "weight_n": self.weight_n}


_CALIBRATION_TEXT = ("name", "notes")


def mavlink_calibration_from_dict(values: Any, source: str = "calibration") -> MavlinkCalibration:
    """A checked calibration from the JSON file's content; ValueError in one line naming the bad field."""
    numbers = [f.name for f in dataclasses.fields(MavlinkCalibration) if f.name not in _CALIBRATION_TEXT]
    checked = checked_fields(values, MavlinkCalibration, source, text=_CALIBRATION_TEXT, positive=numbers,
                             whole=("battery_cells",), kind=" for a MAVLink vehicle")
    if not checked["hover_throttle"] < 1.0:
        raise ValueError(f"{source}: field 'hover_throttle' is normalised throttle, between 0 and 1, not {checked['hover_throttle']!r}")
    calibration = MavlinkCalibration(**checked)
    if not calibration.max_thrust_n > calibration.weight_n:
        raise ValueError(
            f"{source}: max_thrust_n {calibration.max_thrust_n:g} N does not lift the vehicle's weight "
            f"{calibration.weight_n:.3g} N ({calibration.mass_kg:g} kg)"
        )
    return calibration


def load_mavlink_calibration(path: str | Path = DEFAULT_CALIBRATION) -> MavlinkCalibration:
    path = Path(path)
    return mavlink_calibration_from_dict(read_calibration_json(path), source=str(path))
