"""A realistic Crazyflie's calibration: the per-vehicle parameters of ``sim.plants.crazyflie_realistic``, and its file.

``CrazyflieCalibration`` holds every parameter of the realistic plant (all
SI units) with the figures derived from them (the thrust map's slope, the
hover command, the thrust gain left as the battery sags); what
``cfdeploy calibrate`` fits adds which fields it fitted, from which logs, and
their standard deviations. A calibration is one flat JSON object per vehicle
(``sim/plants/calibrations/``: ``cf21plus_default.json`` holds the defaults
of docs/crazyflie.md), read by ``load_calibration`` (one line naming the bad
field) and written by ``save_calibration``. The vehicles (``cfdeploy.vehicles``),
the identification and the safety layer read it without the plant.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sim.plants.calibration import checked_fields, read_calibration_json

CMD_FULL = 65535  # the thrust command's full scale (uint16)
CALIBRATIONS_DIR = Path(__file__).resolve().parent / "calibrations"
DEFAULT_CALIBRATION = CALIBRATIONS_DIR / "cf21plus_default.json"
DRIFT_SEGMENTS = 5  # the discharge curve's segments: thrust_drift_per_s, thrust_drift_2_per_s .. thrust_drift_5_per_s
DRIFT_FIELDS = ("thrust_drift_per_s", "thrust_drift_2_per_s", "thrust_drift_3_per_s", "thrust_drift_4_per_s",
                "thrust_drift_5_per_s")


@dataclass(frozen=True)
class CrazyflieCalibration:
    """The per-vehicle parameters of the realistic plant (all SI units).

    Every numeric field without a default is required in a calibration file
    (the model's later terms and the fit's record default to "absent", so
    older files load as they did); ``load_calibration`` names the field that is
    missing, unknown or not a number.
    """

    name: str
    mass_kg: float  # take-off mass
    gravity_mps2: float
    motor_count: int
    motor_thrust_full_n: float  # one motor's thrust at cmd 65535 (battery compensated)
    thrust_tau_s: float  # first-order lag of the rotor thrust
    drag_n_per_mps: float  # linear vertical drag
    ground_effect_floor: float  # g(0): extra thrust fraction at z = 0
    ground_effect_height_m: float  # z_h: height where g falls to half of g(0)
    ground_effect_exponent: float  # n: how fast g falls with height
    estimate_noise_z_m: float  # sigma of the estimated z
    estimate_noise_vz_mps: float  # sigma of the estimated vz
    estimate_delay_s: float  # age of the estimate when it is read
    vbat_full_v: float  # rest voltage of a full battery
    vbat_drop_full_v: float  # internal-resistance drop at full thrust
    vbat_discharge_v_per_s: float  # fall of the rest voltage per second at full thrust
    vbat_compensation_v: float  # reference voltage of the firmware's battery compensation
    vbat_empty_v: float  # the rest voltage never falls below this
    vbat_sag_v: float = 0.0  # extra drop at full thrust (an aged battery; fault injection)
    # The model's terms beyond the firmware's map; their defaults leave a file without them as it was.
    thrust_exponent: float = 1.0  # p of the thrust map, thrust = full (cmd / 65535)^p; 1 = the firmware's linear map
    command_delay_s: float = 0.0  # pure delay between a command and the motors acting on it
    thrust_drift_per_s: float = 0.0  # fraction of the thrust gain lost per second of hover-load drawn (battery sag)
    # The discharge curve: with a knot spacing K > 0 (hover-seconds), the loss rate is thrust_drift_per_s over [0, K),
    # thrust_drift_2_per_s over [K, 2K), and so on, thrust_drift_5_per_s from 4K on.
    thrust_drift_knot_s: float = 0.0  # 0: the linear drift alone
    thrust_drift_2_per_s: float = 0.0
    thrust_drift_3_per_s: float = 0.0
    thrust_drift_4_per_s: float = 0.0
    thrust_drift_5_per_s: float = 0.0
    thrust_drift_until_s: float = 0.0  # past this load (hover-seconds) the gain is held; 0: the last rate goes on
    vbat_compensation_lag_s: float = 0.0  # time constant of the voltage the firmware's compensation reads; 0 = instant
    notes: str = ""
    # What an identification (cfdeploy calibrate) adds: which fields it fitted, from which logs, and one
    # standard deviation of each fitted value (0 = not known: not fitted, or fitted without a bootstrap).
    fitted: str = ""  # comma-separated names of the fitted values (hover_cmd: the thrust gain, through the mass)
    fitted_from: str = ""  # the logs fitted to (file names and sha256)
    hover_cmd_sd: float = 0.0  # of hover_cmd(), the command that hovers at the start of the log
    thrust_exponent_sd: float = 0.0
    thrust_drift_per_s_sd: float = 0.0
    thrust_drift_2_per_s_sd: float = 0.0
    thrust_drift_3_per_s_sd: float = 0.0
    thrust_drift_4_per_s_sd: float = 0.0
    thrust_drift_5_per_s_sd: float = 0.0
    vbat_compensation_lag_s_sd: float = 0.0
    thrust_tau_s_sd: float = 0.0
    command_delay_s_sd: float = 0.0
    effective_lag_s_sd: float = 0.0  # of effective_lag_s(): tau + command and estimate delays
    ground_effect_floor_sd: float = 0.0

    # -- derived figures ---------------------------------------------------------
    @property
    def thrust_full_n(self) -> float:
        """Total thrust at cmd 65535 (N)."""
        return self.motor_count * self.motor_thrust_full_n

    @property
    def newtons_per_cmd(self) -> float:
        """Thrust per command unit (N), the slope of the firmware's map.

        For a map that is not linear (``thrust_exponent`` != 1), the secant
        through hover: the slope a linear thrust law (command = total thrust /
        newtons_per_cmd, the flight's) needs to command hover exactly.
        """
        if self.thrust_exponent == 1.0:
            return self.thrust_full_n / CMD_FULL
        return self.weight_n / self.hover_cmd()

    @property
    def weight_n(self) -> float:
        return self.mass_kg * self.gravity_mps2

    def hover_cmd(self) -> float:
        """The command that holds the vehicle out of ground effect (full battery, no sag, no drift yet)."""
        if self.thrust_exponent == 1.0:
            return self.weight_n / self.newtons_per_cmd
        return CMD_FULL * (self.weight_n / self.thrust_full_n) ** (1.0 / self.thrust_exponent)

    def drift_rates(self) -> tuple[float, ...]:
        """The drift's loss rates per hover-second over the discharge curve's segments (all equal: linear)."""
        if self.thrust_drift_knot_s > 0.0:
            return (self.thrust_drift_per_s, self.thrust_drift_2_per_s, self.thrust_drift_3_per_s, self.thrust_drift_4_per_s,
                    self.thrust_drift_5_per_s)
        return (self.thrust_drift_per_s,) * DRIFT_SEGMENTS

    @property
    def drifting(self) -> bool:
        """Whether the thrust gain drifts with the load drawn at all (a linear drift, or a discharge curve)."""
        return self.thrust_drift_per_s != 0.0 or self.thrust_drift_knot_s > 0.0

    def thrust_gain(self, drawn_s: float) -> float:
        """G(E): the thrust gain left after ``drawn_s`` hover-seconds of load (1 at the start, never below 0).

        Past ``thrust_drift_until_s`` (where it is > 0) the gain is held at its value there.
        """
        if self.thrust_drift_until_s > 0.0:
            drawn_s = min(drawn_s, self.thrust_drift_until_s)
        knot = self.thrust_drift_knot_s
        if knot <= 0.0:
            lost = self.thrust_drift_per_s * drawn_s
        else:
            lost = 0.0
            for i, rate in enumerate(self.drift_rates()):
                span = drawn_s - i * knot if i == DRIFT_SEGMENTS - 1 else min(drawn_s - i * knot, knot)
                if span <= 0.0:
                    break
                lost += rate * span
        return max(0.0, 1.0 - lost)

    def effective_lag_s(self) -> float:
        """The total lag between a command and the estimate's response: thrust lag plus command and estimate delays (s)."""
        return self.thrust_tau_s + self.command_delay_s + self.estimate_delay_s

    def numbers(self) -> dict[str, float]:
        """The numeric parameters by name (what ``Plant.parameters`` reports; the fit's uncertainties are not parameters)."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
                if f.name not in _TEXT_FIELDS and f.name not in UNCERTAINTY_FIELDS}

    def uncertainty(self) -> dict[str, float]:
        """One standard deviation of each fitted value, by the value's name (empty when nothing was fitted)."""
        return {name[:-3]: getattr(self, name) for name in UNCERTAINTY_FIELDS if getattr(self, name) > 0.0}


_TEXT_FIELDS = ("name", "notes", "fitted", "fitted_from")
UNCERTAINTY_FIELDS = ("hover_cmd_sd", "thrust_exponent_sd", "thrust_drift_per_s_sd", "thrust_drift_2_per_s_sd",
                      "thrust_drift_3_per_s_sd", "thrust_drift_4_per_s_sd", "thrust_drift_5_per_s_sd", "thrust_tau_s_sd", "command_delay_s_sd",
                      "effective_lag_s_sd", "ground_effect_floor_sd", "vbat_compensation_lag_s_sd")
_POSITIVE = (
    "mass_kg", "gravity_mps2", "motor_count", "motor_thrust_full_n", "thrust_tau_s",
    "ground_effect_height_m", "ground_effect_exponent", "vbat_full_v", "vbat_compensation_v", "thrust_exponent",
)
_NON_NEGATIVE = (
    "drag_n_per_mps", "ground_effect_floor", "estimate_noise_z_m", "estimate_noise_vz_mps",
    "estimate_delay_s", "vbat_drop_full_v", "vbat_discharge_v_per_s", "vbat_empty_v", "vbat_sag_v",
    "command_delay_s", "thrust_drift_knot_s", "thrust_drift_until_s", "vbat_compensation_lag_s", *UNCERTAINTY_FIELDS,
)


def calibration_from_dict(values: dict[str, Any], source: str = "calibration") -> CrazyflieCalibration:
    """A checked calibration from a plain dict (the JSON file's content).

    Raises ``ValueError`` with one line naming the bad field.
    """
    checked = checked_fields(values, CrazyflieCalibration, source, text=_TEXT_FIELDS, positive=_POSITIVE,
                             non_negative=_NON_NEGATIVE, whole=("motor_count",))
    return CrazyflieCalibration(**checked)


def load_calibration(path: str | Path = DEFAULT_CALIBRATION) -> CrazyflieCalibration:
    """Read a vehicle calibration from a JSON file (default: the Crazyflie 2.1+ defaults)."""
    path = Path(path)
    return calibration_from_dict(read_calibration_json(path), source=str(path))


def save_calibration(calibration: CrazyflieCalibration, path: str | Path) -> Path:
    """Write a calibration as JSON (the format ``load_calibration`` reads)."""
    path = Path(path)
    path.write_text(json.dumps(dataclasses.asdict(calibration), indent=2) + "\n")
    return path


def default_calibration() -> CrazyflieCalibration:
    return load_calibration(DEFAULT_CALIBRATION)
