"""A virtual vehicle's own record: its true state at every physics step, as CSV, flushed as it goes.

What happened to a virtual vehicle while the host could not see it (a killed
or frozen host, a mute link) is in no host-side log; the vehicle writes it
itself. ``VehicleRecord`` is the writer both virtual vehicles share: one row
each time the vehicle advances its plant (every pass of its serve loop, at
least every ``sim.devices.udp.TICK_S``), with the vehicle's clock (``t_s``,
s since it started), the columns the vehicle names (its true z and vz, the
motor command it applies, armed or locked...) and, last, the events of its
firmware or autopilot since the row before (``events``, joined by "; "):
each a ``DeviceEvent``, a pair of time and text.
Each row is flushed when written, so a reader (a test, ``tail -f``) sees it
at once and nothing is lost when the process dies.

``cfdeploy emulate --log FILE.csv`` writes one; in-process, pass
``log_path`` to the vehicle. This module never imports ``cfdeploy``.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from pathlib import Path
from typing import IO, Any, NamedTuple

EVENT_SEPARATOR = "; "


class DeviceEvent(NamedTuple):
    """One event of a virtual vehicle: when, on its clock (s since start), and what, in words.

    A NamedTuple: code that wants the pair unpacks it (``for t, text in events``).
    """

    t_s: float
    text: str


def _cell(value: Any) -> Any:
    """Booleans as 0/1 and floats to the microsecond or the micrometre: short rows, exact enough for any test."""
    if isinstance(value, bool):
        return int(value)
    if isinstance(value, float):
        return f"{value:.6f}" if math.isfinite(value) else str(value)
    return value


class VehicleRecord:
    """A CSV file of a vehicle's true state, one row per physics step.

    Parameters
    ----------
    path : the CSV file (created or truncated on ``open``).
    columns : the vehicle's columns, after ``t_s`` and before ``events``.
    """

    def __init__(self, path: str | Path, columns: Sequence[str]) -> None:
        self.path = Path(path)
        self.columns = ("t_s", *columns, "events")
        self._file: IO[str] | None = None
        self._writer: Any = None
        self.rows = 0

    def open(self) -> "VehicleRecord":
        """Create the file and write the header; OSError in one line naming the file."""
        try:
            self._file = open(self.path, "w", newline="", encoding="utf-8")
        except OSError as error:
            raise OSError(f"cannot write the vehicle's record {self.path}: {error.strerror}") from None
        self._writer = csv.writer(self._file)
        self._writer.writerow(self.columns)
        self._file.flush()
        return self

    def write(self, t_s: float, values: Sequence[Any], events: Sequence[str] = ()) -> None:
        """One row: the time, the vehicle's values (in ``columns`` order), the events since the last row."""
        if self._writer is None:
            return
        self._writer.writerow((f"{t_s:.6f}", *(_cell(v) for v in values), EVENT_SEPARATOR.join(events)))
        self._file.flush()
        self.rows += 1

    def close(self) -> None:
        """Close the file (idempotent); what was written stays."""
        file, self._file, self._writer = self._file, None, None
        if file is not None:
            file.close()
