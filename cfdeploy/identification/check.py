"""How well a calibration predicts a log: ``cfdeploy calibrate --check``, and the two naive predictors beside it.

The method, exactly, so that figures are comparable between calibrations,
logs and vehicles:

1. From lift-off (the first row whose altitude estimate is 5 cm above its
   floor reading, ``cfdeploy.identification.logs``) to the log's end, cut
   consecutive, non-overlapping windows of H seconds: window j starts at the
   first row at or after ``t_liftoff + j H`` and ends at the first row at or
   after ``t_liftoff + (j + 1) H``; a window whose end lies past the log's last
   row is left out.
2. Restart the model at each window's start from the logged z and vz, drive it
   by the logged commands on the log's own time stamps
   (``cfdeploy.identification.model.AltitudeModel``), and take the altitude
   error at the window's end row: predicted minus logged.
3. The figure is the root mean square of those errors over the windows
   (``rmse_m``), for H = 0.5, 1 and 2 s.

The same figure is given for the default calibration and for two naive
predictors, because a model that cannot beat them is not worth having:
**z held** (the altitude stays at the window's start value) and **constant
vz** (the altitude moves on at the logged vz of the window's start).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from cfdeploy.identification.logs import FlightLog
from cfdeploy.identification.model import AltitudeModel, IntegrationGrid
from sim.plants.crazyflie_calibration import CrazyflieCalibration, default_calibration

HORIZONS_S = (1.0, 0.5, 2.0)  # the order --json prints them in: the headline first


def check_windows(log: FlightLog, horizon_s: float, from_s: float | None = None,
                  until_s: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(start rows, end rows) of the consecutive windows of ``horizon_s`` from lift-off (or from ``from_s``, if later).

    ``until_s`` keeps only the windows that end by then (a fit's figures on the part of the log it used).
    """
    t = log.t_s
    begin = log.liftoff_s if from_s is None else max(log.liftoff_s, float(from_s))
    bounds = begin + horizon_s * np.arange(int(max(t[-1] - begin, 0.0) / horizon_s) + 2)
    rows = np.searchsorted(t, bounds - 1e-9)  # the first row at or after each boundary
    starts, ends = rows[:-1], rows[1:]
    keep = ends < len(t)
    starts, ends = starts[keep], ends[keep]
    if until_s is not None:
        starts, ends = starts[t[ends] <= until_s], ends[t[ends] <= until_s]
    return starts, ends


def _rmse(errors: np.ndarray) -> float | None:
    return float(np.sqrt(np.mean(errors**2))) if len(errors) else None


def window_errors(log: FlightLog, calibration: CrazyflieCalibration, horizon_s: float, from_s: float | None = None,
                  grid: IntegrationGrid | None = None, until_s: float | None = None) -> dict[str, np.ndarray]:
    """Each window's error at its end (m): "model", "z_held", "constant_vz"; and its "start" and "end" rows."""
    starts, ends = check_windows(log, horizon_s, from_s, until_s)
    z, vz, t = log.z_m, log.vz_mps, log.t_s
    if len(starts):
        predicted = AltitudeModel(log, calibration, grid).predict(starts, ends[:, None])[:, 0]
    else:
        predicted = np.empty(0)
    return {
        "start": starts, "end": ends,
        "model": predicted - z[ends],
        "z_held": z[starts] - z[ends],
        "constant_vz": z[starts] + vz[starts] * (t[ends] - t[starts]) - z[ends],
    }


def check_calibration(log: FlightLog, calibration: CrazyflieCalibration, from_s: float | None = None,
                      default: CrazyflieCalibration | None = None) -> dict[str, Any]:
    """The --check figures of ``calibration`` on ``log``, as ``--json`` prints them.

    ``{"windows": {"1.0": {"rmse_m", "default_rmse_m", "z_held_rmse_m", "constant_vz_rmse_m", "n"}, "0.5": ..., "2.0": ...}}``;
    an RMSE is None where the log holds no whole window of that length.
    """
    default = default or default_calibration()
    grid = IntegrationGrid.of(log.t_s)
    figures: dict[str, Any] = {}
    for horizon in HORIZONS_S:
        ours = window_errors(log, calibration, horizon, from_s, grid)
        theirs = window_errors(log, default, horizon, from_s, grid)
        figures[f"{horizon:.1f}"] = {
            "rmse_m": _rmse(ours["model"]),
            "default_rmse_m": _rmse(theirs["model"]),
            "z_held_rmse_m": _rmse(ours["z_held"]),
            "constant_vz_rmse_m": _rmse(ours["constant_vz"]),
            "n": int(len(ours["start"])),
        }
    return {"windows": figures}
