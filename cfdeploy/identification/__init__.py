"""System identification of the realistic Crazyflie from flight logs (``cfdeploy calibrate``; docs/calibration.md).

Layer: above ``analysis`` and ``record``, below ``session``; it imports
``sim``, ``record``, ``runtime`` and nothing above.

- ``logs``: a flight log (a run directory, or a CSV through the report's
  column mapping) to arrays, its floor reading and lift-off;
- ``model``: the realistic plant's altitude equations on the log's own time
  stamps, restartable from the logged z and vz;
- ``fit``: least squares over what a log identifies, a block bootstrap for
  the uncertainty, and the calibration file's record of the fit;
- ``check``: the --check method and the two naive predictors;
- ``plot``: measured against predicted altitude per window (imported on its
  own: it loads matplotlib).
"""

from cfdeploy.identification.check import HORIZONS_S, check_calibration, check_windows, window_errors
from cfdeploy.identification.fit import FITTED, HELD, FitResult, calibration_with, fit_calibration, recorded
from cfdeploy.identification.logs import CALIBRATE_ROLES, COLUMNS_EXAMPLE, LIFTOFF_M, FlightLog, read_flight_log
from cfdeploy.identification.model import AltitudeModel, IntegrationGrid, ThrustHistory

__all__ = [
    "CALIBRATE_ROLES", "COLUMNS_EXAMPLE", "FITTED", "HELD", "HORIZONS_S", "LIFTOFF_M", "AltitudeModel", "FitResult", "FlightLog",
    "IntegrationGrid", "ThrustHistory", "calibration_with", "check_calibration", "check_windows", "fit_calibration",
    "read_flight_log", "recorded", "window_errors",
]
