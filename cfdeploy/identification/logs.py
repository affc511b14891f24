"""A flight log as identification reads it: time, altitude estimate, vertical speed and thrust command.

Two kinds of log are read the same way into a ``FlightLog``:

- the tool's own run directories (``cfdeploy.record.read_run``): a flight's
  log.csv has ``t``, ``y`` (the estimate), ``vz`` and ``cmd``, the command as
  sent; a ``sim --vehicle realistic`` run has the estimate as ``y_meas`` and
  ``obs.vz``, and its command is rebuilt from ``u_applied`` (what the plant
  got: the take-off's command, then the policy's; ``u`` in a run without a
  take-off) through the thrust law its manifest records (``flight_thrust_law``),
  the law the run applied;
- foreign CSVs (``cfdeploy.record.read_table``), through the same column
  mapping as ``cfdeploy report --import`` (``cfdeploy.record.foreign_columns``), with
  the roles time, y (the altitude estimate), vz and cmd (the firmware's thrust
  command, 0..65535, not newtons).

Rows without time, altitude, vertical speed or command are left out; time
counts from the log's first row. The floor reading is the median of the
estimate over the first ``FLOOR_SAMPLES`` rows (a log starts on the floor); the
vehicle has lifted off at the first row whose estimate is ``LIFTOFF_M`` above
it.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cfdeploy.record import read_run, read_table
from cfdeploy.record.foreign_columns import columns_list, find_column, guess_columns, time_scale
from cfdeploy.runtime.errors import BadInput
from sim.devices.crazyflie.firmware import MAX_THRUST, MIN_THRUST  # below 1000 is 0, above 60000 is 60000
from sim.plants.crazyflie_calibration import CMD_FULL

CALIBRATE_ROLES = ("time", "y", "vz", "cmd")  # what --columns takes for calibrate, in the order shown
_GUESS_ORDER = ("time", "ref", "vz", "cmd", "y")  # the reference too, so that "z ref" never becomes the altitude
COLUMNS_EXAMPLE = "time=Time,y=Altitude,vz=Velocity,cmd=PWM"
FLOOR_SAMPLES = 10
LIFTOFF_M = 0.05  # lift-off: the estimate this far above its floor reading


@dataclass
class FlightLog:
    """One flight log, row by row on its own time stamps (arrays of equal length)."""

    source: str  # the path as given, for messages
    sha256: str  # of the CSV, or of a run directory's log.csv
    t_s: np.ndarray  # from the log's first row
    z_m: np.ndarray  # the altitude estimate as logged (its floor reading included)
    vz_mps: np.ndarray  # the vertical-speed estimate as logged
    cmd: np.ndarray  # the thrust command as sent, firmware units
    columns: dict[str, str]  # role -> the column it came from (or how it was made)
    notes: list[str] = field(default_factory=list)
    floor_m: float = 0.0  # the estimate's reading on the floor
    liftoff: int = 0  # the first row LIFTOFF_M above the floor reading

    @property
    def name(self) -> str:
        return Path(self.source).name

    @property
    def rows(self) -> int:
        return len(self.t_s)

    @property
    def liftoff_s(self) -> float:
        return float(self.t_s[self.liftoff])

    @property
    def flight_s(self) -> float:
        """Seconds from lift-off to the log's last row."""
        return float(self.t_s[-1] - self.t_s[self.liftoff])


def read_flight_log(path: Path, columns: dict[str, str] | None = None) -> FlightLog:
    """A flight log from a run directory or a CSV; ``BadInput`` naming the file and what is wrong.

    Parameters
    ----------
    path : a run directory of this tool, or a CSV from elsewhere.
    columns : role -> column (roles time, y, vz, cmd), overriding the guess
        from the header's names (a run directory's own names need none).
    """
    path = Path(path)
    if not path.exists():
        raise BadInput(f"no flight log at {path}")
    if path.is_dir():
        log = _from_run_directory(path, dict(columns or {}))
    else:
        log = _from_csv(path, dict(columns or {}))
    return _with_liftoff(_cleaned(log))


def _pick(table, role: str, given: dict[str, str], candidates: tuple[str, ...], path: Path) -> str | None:
    if role in given:
        name = find_column(table, given[role])
        if name is None:
            raise BadInput(f"{path}: --columns {role}={given[role]}: no such column; the columns are {columns_list(table)}")
        if name not in table.columns:
            raise table.not_a_number(name)
        return name
    return next((c for c in candidates if c in table.columns), None)


def _from_run_directory(path: Path, given: dict[str, str]) -> FlightLog:
    run = read_run(path)
    table = run.log
    where = path / "log.csv"
    t_name = _pick(table, "time", given, ("t",), path)
    z_name = _pick(table, "y", given, ("y_meas", "y"), path)
    vz_name = _pick(table, "vz", given, ("vz", "obs.vz"), path)
    if t_name is None or z_name is None:
        raise BadInput(f"{where}: no time or altitude column; the columns are {columns_list(table)}")
    if vz_name is None:
        raise BadInput(f"{where}: no vertical speed (vz or obs.vz); the columns are {columns_list(table)}; give --columns vz=NAME")
    mapping = {"time": t_name, "y": z_name, "vz": vz_name}
    cmd_name = _pick(table, "cmd", given, ("cmd",), path)
    if cmd_name is not None:
        cmd = table.columns[cmd_name]
        mapping["cmd"] = cmd_name
    else:
        law = next((p for p in run.manifest.plant.get("perturbations") or []
                    if isinstance(p, dict) and p.get("kind") == "flight_thrust_law"), None)
        if law is None or "u" not in table.columns:
            raise BadInput(f"{where}: no thrust command column (cmd), and no thrust law in the manifest to make one from u "
                           f"(a run of the {run.manifest.plant_name} plant?); give --columns cmd=NAME")
        # What the plant got (u_applied: the take-off's command, then the policy's), or the policy's u.
        applied = "u_applied" if "u_applied" in table.columns else "u"
        cmd = thrust_law_command(table.columns[applied], float(law["hover_thrust_n"]), float(law["newtons_per_cmd"]))
        mapping["cmd"] = f"{applied} through the run's thrust law"
    digest = hashlib.sha256(where.read_bytes()).hexdigest()
    return FlightLog(str(path), digest, table.columns[t_name], table.columns[z_name], table.columns[vz_name], cmd, mapping,
                     notes=list(run.notes))


def thrust_law_command(u_n: np.ndarray, hover_thrust_n: float, newtons_per_cmd: float) -> np.ndarray:
    """The command the flight's thrust law sends for thrust deviations ``u_n`` (N): as ``RealisticVehicle.command``."""
    total = hover_thrust_n + np.asarray(u_n, dtype=float)
    with np.errstate(invalid="ignore", divide="ignore"):
        cmd = np.minimum(np.round(total / newtons_per_cmd), MAX_THRUST)
    cmd = np.where(np.isfinite(total) & (total > 0.0), cmd, 0.0)
    return np.where(cmd < MIN_THRUST, 0.0, cmd)


def _from_csv(path: Path, given: dict[str, str]) -> FlightLog:
    table = read_table(path, allow_text=True)
    guessed = guess_columns(table.names, _GUESS_ORDER)
    mapping: dict[str, str] = {}
    for role in CALIBRATE_ROLES:
        name = _pick(table, role, given, (), path) if role in given else guessed.get(role)
        if name is None:
            hint = " (the firmware's thrust command as sent, 0..65535, not newtons)" if role == "cmd" else ""
            raise BadInput(f"{path}: no column for {_ROLE_TEXT[role]} ({role}); the columns are {columns_list(table)}; "
                           f"give --columns {role}=NAME{hint}")
        if name not in table.columns:
            raise table.not_a_number(name)
        mapping[role] = name
    scale, _ = time_scale(mapping["time"], table.units.get(mapping["time"]))
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    notes = [f"{role} <- {name!r}" + ("" if role in given else " (guessed from its name)") for role, name in mapping.items()]
    return FlightLog(str(path), digest, table.columns[mapping["time"]] * scale, table.columns[mapping["y"]],
                     table.columns[mapping["vz"]], table.columns[mapping["cmd"]], mapping, notes=[*table.notes, *notes])


_ROLE_TEXT = {"time": "time", "y": "the altitude", "vz": "the vertical speed", "cmd": "the thrust command"}


def _cleaned(log: FlightLog) -> FlightLog:
    t, z, vz, cmd = (np.asarray(a, dtype=float) for a in (log.t_s, log.z_m, log.vz_mps, log.cmd))
    keep = np.isfinite(t) & np.isfinite(z) & np.isfinite(vz) & np.isfinite(cmd)
    if keep.sum() < len(t):
        log.notes.append(f"{len(t) - int(keep.sum())} rows without time, altitude, vertical speed or command are left out")
    t, z, vz, cmd = t[keep], z[keep], vz[keep], cmd[keep]
    if len(t) < 2:
        raise BadInput(f"{log.source}: fewer than two rows have time, altitude, vertical speed and command")
    dt = np.diff(t)
    if (dt < 0).any():
        raise BadInput(f"{log.source}: time goes backwards after {t[int(np.nonzero(dt < 0)[0][0])]:.6g} s; the log is out of order")
    distinct = np.concatenate([[True], dt > 0])
    if not distinct.all():
        log.notes.append(f"{int((~distinct).sum())} rows repeat the time stamp before them and are left out")
        t, z, vz, cmd = t[distinct], z[distinct], vz[distinct], cmd[distinct]
    top = float(np.max(cmd))
    if top < MIN_THRUST or top > CMD_FULL or float(np.min(cmd)) < 0.0:
        raise BadInput(f"{log.source}: the command column {log.columns['cmd']!r} runs from {np.min(cmd):g} to {top:g}: not a "
                       f"thrust command in firmware units (0..{CMD_FULL}); give --columns cmd=NAME")
    log.t_s, log.z_m, log.vz_mps, log.cmd = t - t[0], z, vz, cmd
    return log


def _with_liftoff(log: FlightLog) -> FlightLog:
    floor = float(np.median(log.z_m[:FLOOR_SAMPLES]))
    above = np.nonzero(log.z_m > floor + LIFTOFF_M)[0]
    if len(above) == 0:
        raise BadInput(f"{log.source}: the vehicle never lifts off (the altitude estimate never rises {LIFTOFF_M * 100:g} cm "
                       f"above its floor reading, {floor:.3g} m)")
    log.floor_m, log.liftoff = floor, int(above[0])
    if not math.isfinite(log.flight_s) or log.flight_s < 1.0:
        raise BadInput(f"{log.source}: only {log.flight_s:.2g} s of flight after lift-off; identification needs at least 1 s")
    return log
