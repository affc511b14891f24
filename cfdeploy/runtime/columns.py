"""The loop's log columns and their units, declared once: what a row of log.csv holds, for every kind of run.

Every run logs the loop's columns (``loop_columns``: the tick, time, reference,
outputs, command, observation and the tick's timing); a simulation that flies
a flight's take-off first adds ``LEAD_IN_COLUMNS`` (the phase and the command
the plant got), and a flight adds ``FLIGHT_COLUMNS``. ``loop_units`` gives the
unit of every column a loop can log, from the plant's output and input units
and the model card's observations; the log writer puts them in the header.
"""

from __future__ import annotations

from typing import Sequence

from cfdeploy.runtime.card import ObservationSpec

PHASE_COLUMN = "phase"  # the column a run with a lead-in logs (the codes of log.csv's "phase", as a flight's)
APPLIED_COLUMN = "u_applied"  # and the command the plant got (the lead-in's, or the policy's: u), in the plant's input unit
LEAD_IN_COLUMNS = (PHASE_COLUMN, APPLIED_COLUMN)

# What a flight logs beyond the loop's columns: the safety phase, the telemetry identification needs (vz, battery,
# the accelerometer's z where the vehicle logs it), the thrust asked for, the command as sent, the link, and how long
# since the vehicle last answered anything (an acknowledgement, any packet: NaN where the backend cannot tell), and the
# hover the tick's policy thrust was taken about (the take-off's, then following the vehicle: docs/safety.md).
# A run under run-time assurance (cfdeploy.assurance) logs, last, who was in control: 0 the policy, 1 the recovery
# controller, NaN neither (the policy was not asked).
CONTROL_COLUMN = "ctl"

FLIGHT_COLUMNS = ("phase", "vz", "vbat", "acc_z", "thrust", "cmd", "link", "heard_age", "hover")
FLIGHT_UNITS = {"phase": "code", "vz": "m/s", "vbat": "V", "acc_z": "g", "thrust": "N", "cmd": "units", "link": "alive",
                "heard_age": "ms", "hover": "N"}


def loop_columns(obs_names: Sequence[str], lead_in: bool = False, assured: bool = False) -> list[str]:
    """Names of one row's fields, in order; ``lead_in``: the row of a run that flies a lead-in first; ``assured``: of
    a run under run-time assurance (``CONTROL_COLUMN`` last)."""
    columns = ["tick", "t", "r", "y", "y_meas", "u", *(f"obs.{name}" for name in obs_names), "late", "compute", "meas_age"]
    columns += list(LEAD_IN_COLUMNS) if lead_in else []
    return columns + [CONTROL_COLUMN] if assured else columns


def loop_units(output_unit: str, input_unit: str, observations: Sequence[ObservationSpec]) -> dict[str, str]:
    """The unit of each column ``loop_columns`` names (its lead-in's included): time in s, timing in ms."""
    units = {"t": "s", "r": output_unit, "y": output_unit, "y_meas": output_unit, "u": input_unit,
             "late": "ms", "compute": "ms", "meas_age": "ms", PHASE_COLUMN: "code", APPLIED_COLUMN: input_unit,
             CONTROL_COLUMN: "code"}
    for obs in observations:
        units[f"obs.{obs.name}"] = obs.unit
    return units
