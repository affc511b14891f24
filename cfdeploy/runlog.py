"""The run directory: log.csv, manifest.json, metrics.json and plot.png.

``log.csv`` has one row per tick and a header whose cells carry their units,
``name [unit]`` (e.g. ``y [m]``, ``late [ms]``), so it opens as is in pandas
and PlotJuggler. It is flushed as it goes (at least every ``flush_s`` of wall
time), so a killed process loses at most the last 0.1 s. JSON files are
written atomically (temporary file, then rename): a file that exists is whole.
"""

from __future__ import annotations

import csv
import datetime as _dt
import json
import os
import platform
import re
import socket
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from cfdeploy.errors import BadInput
from cfdeploy.metrics import json_safe

RUN_FORMAT = 1
_HEADER_CELL = re.compile(r"^(?P<name>[^\[\]]+?)\s*(?:\[(?P<unit>[^\]]*)\])?$")


class LogWriter:
    """Appends tick rows to log.csv, flushing at least every ``flush_s`` seconds of wall time."""

    def __init__(self, path: Path, columns: list[str], units: dict[str, str], flush_s: float = 0.05):
        self.path = Path(path)
        self.columns = columns
        self.flush_s = flush_s
        self._handle = self.path.open("w", newline="", buffering=1 << 16)
        header = [name if name == "tick" else f"{name} [{units.get(name, '-')}]" for name in columns]
        self._handle.write(",".join(header) + "\n")
        self._handle.flush()
        self._pending: list[tuple] = []
        self._row_format = "%d" + ",%.10g" * (len(columns) - 1)
        self._last_flush = time.monotonic()

    def append(self, row: tuple) -> None:
        self._pending.append(row)
        now = time.monotonic()
        if now - self._last_flush >= self.flush_s:
            self.flush()
            self._last_flush = now

    def flush(self) -> None:
        if self._pending:
            fmt = self._row_format
            self._handle.write("\n".join([fmt % row for row in self._pending]) + "\n")
            self._pending.clear()
        self._handle.flush()

    def close(self) -> None:
        if not self._handle.closed:
            self.flush()
            self._handle.close()

    def __enter__(self) -> "LogWriter":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def write_json(path: Path, data: Any) -> None:
    """Write JSON atomically; NaN becomes null, infinity "inf"."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(json_safe(data), indent=2, allow_nan=False) + "\n")
    os.replace(tmp, path)


def parse_header(cells: list[str]) -> tuple[list[str], dict[str, str]]:
    names, units = [], {}
    for cell in cells:
        match = _HEADER_CELL.match(cell.strip())
        name = match.group("name").strip() if match else cell.strip()
        names.append(name)
        if match and match.group("unit") is not None:
            units[name] = match.group("unit")
    return names, units


def read_log(path: Path) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """Columns of a log.csv by name (units stripped from the header), and their units.

    Rows cut short by a killed writer (the last line only) are dropped.
    """
    path = Path(path)
    if not path.is_file():
        raise BadInput(f"no log at {path}")
    try:
        with path.open(newline="") as handle:
            reader = csv.reader(handle)
            header = next(reader, None)
            if not header:
                raise BadInput(f"{path}: the log is empty")
            names, units = parse_header(header)
            data: list[list[float]] = []
            for line_no, row in enumerate(reader, start=2):
                if len(row) != len(names):
                    continue  # a torn last line
                try:
                    data.append([float(cell) for cell in row])
                except ValueError:
                    raise BadInput(f"{path}, line {line_no}: a value is not a number") from None
    except UnicodeDecodeError:
        raise BadInput(f"{path} is not a text CSV file") from None
    array = np.array(data, dtype=float).reshape(-1, len(names))
    return {name: array[:, i] for i, name in enumerate(names)}, units


def manifest_header(kind: str, status: str) -> dict:
    """What every manifest.json starts with, whatever ran (a simulation, a flight)."""
    from cfdeploy import __version__

    return {
        "format": RUN_FORMAT,
        "kind": kind,
        "status": status,
        "created_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "cfdeploy_version": __version__,
        "command": sys.argv[1:],
        "host": {"hostname": socket.gethostname(), "platform": platform.platform(), "python": platform.python_version()},
    }


def new_run_dir(root: Path, label: str) -> Path:
    """A fresh directory ``root/<UTC time>-<label>``, never an existing one."""
    stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%d-%H%M%S")
    base = Path(root) / f"{stamp}-{label}"
    path, n = base, 1
    while path.exists():
        n += 1
        path = base.with_name(f"{base.name}-{n}")
    path.mkdir(parents=True)
    return path


def claim_run_dir(path: Path) -> Path:
    """Use ``path`` for a run: create it, or accept it if empty; never overwrite a run."""
    path = Path(path)
    if path.exists():
        if not path.is_dir():
            raise BadInput(f"--out {path} exists and is not a directory")
        if any(path.iterdir()):
            raise BadInput(f"--out {path} is not empty; a run is never written over another")
    else:
        try:
            path.mkdir(parents=True)
        except OSError as exc:
            raise BadInput(f"cannot create run directory {path}: {exc.strerror}") from None
    return path
