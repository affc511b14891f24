"""Runs read back for measuring and reporting: the profile part of the log, its metrics, its timing integrity and its events.

``load_run`` reads a run directory (a simulation, a flight, an imported log)
through the one reader (``read_run``) into a ``RunData``: the typed records,
the profile part of its log (a flight's FLYING phase, and that of a
realistic dry run, which flies the flight's take-off first; time from the
profile's start), its metrics (metrics.json, or measured again from the log
when that is missing), and its timing integrity. ``load_runs`` reads several,
each once, and labels them for the columns of a table.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from cfdeploy.analysis.compare import METRIC_GROUPS
from cfdeploy.analysis.metrics import run_metrics, takeoff_floor
from cfdeploy.analysis.timing import timing_integrity
from cfdeploy.record.reader import read_run
from cfdeploy.record.records import Manifest, Metrics
from cfdeploy.runtime.errors import BadInput
from cfdeploy.runtime.events import Event

FLYING_CODE = 3  # the FLYING phase's code in log.csv, for a manifest that does not list its phase codes
TAKEOFF_CODE = 2  # and the TAKEOFF phase's


@dataclass
class RunData:
    """One run read back (see ``load_run``)."""

    path: Path
    manifest: Manifest
    metrics: Metrics  # as metrics.json has them, or measured again from the log
    t: np.ndarray  # the profile part, time from the profile's start
    r: np.ndarray
    y: np.ndarray
    u: np.ndarray
    has_r: bool
    has_u: bool
    timing: dict[str, Any]  # timing integrity of the whole log (``timing_integrity``)
    notes: list[str]  # what makes this run's part of a report partial
    label: str = ""
    columns: dict[str, np.ndarray] = field(default_factory=dict, repr=False)  # the whole log, every column as read
    ctl: np.ndarray | None = None  # the profile part's "ctl" (run-time assurance: who flew each tick), None: not logged

    @property
    def kind(self) -> str:
        return self.manifest.kind

    @property
    def plant(self) -> str:
        return self.manifest.plant_name

    @property
    def real(self) -> bool:
        return self.manifest.real

    @property
    def controller(self) -> str:
        return self.manifest.controller_name

    @property
    def controller_id(self) -> str:
        return self.manifest.controller_id

    @property
    def scenario(self) -> str:
        return self.manifest.scenario_name

    @property
    def profile_steps(self) -> list[tuple[float, float]]:
        return self.manifest.profile_steps

    @property
    def link(self) -> dict[str, Any] | None:
        return self.metrics.link

    @property
    def events(self) -> list[Event]:
        return self.metrics.events

    @property
    def period_s(self) -> float:
        period = self.manifest.period_s
        if period is None and len(self.t) > 1:
            period = float(np.median(np.diff(self.t)))
        return period or 0.01

    @property
    def identity(self) -> tuple:
        """Runs with the same identity repeat one another (their spread is reported)."""
        return ("real" if self.real else "sim", self.plant, self.controller_id, self.scenario, tuple(self.profile_steps))


def measure_arrays(metrics: Metrics, t: np.ndarray, r: np.ndarray | None, y: np.ndarray, u: np.ndarray | None,
                   period_s: float | None, first_from: float | None = None) -> Metrics:
    """``metrics`` with run_metrics' measurement put in, where some columns may be missing: the metrics that need
    them are left out (None).

    ``first_from``: where the first step began (a flight's take-off floor), as ``run_metrics`` takes it.
    """
    measured = run_metrics(t, r if r is not None else np.zeros_like(t), y, u if u is not None else np.zeros_like(t), period_s=period_s,
                           first_from=first_from)
    blank = METRIC_GROUPS["tracking"] if r is None else ()
    blank += METRIC_GROUPS["control signal"] if u is None else ()
    metrics.stable = bool(measured.pop("stable"))
    return metrics.with_measurement(measured).leave_out(blank)


def has_phases(manifest: Manifest, columns: dict[str, np.ndarray]) -> bool:
    """The log's profile part is its FLYING rows: a flight's, and a simulation that flew a flight's take-off first
    (the realistic dry run: its manifest lists the phase codes)."""
    return "phase" in columns and (manifest.kind == "flight" or (manifest.kind == "sim" and bool(manifest.phase_codes)))


def load_run(path: Path) -> RunData:
    """A run directory read back; ``BadInput`` when nothing in it can be measured."""
    run = read_run(path)
    path, m = run.path, run.manifest
    notes = list(run.notes)
    cols = run.log.columns
    for needed in ("t", "y"):
        if needed not in cols:
            raise BadInput(f"{path / 'log.csv'} has no {needed!r} column: nothing in it can be measured")
    mask = np.ones(len(cols["t"]), dtype=bool)
    floor = None  # where step 1 began: the floor where the take-off did (as cfdeploy fly and the dry run measure it)
    phased = has_phases(m, cols)
    if phased:
        mask = cols["phase"] == float(m.phase_codes.get("flying", FLYING_CODE))
        codes = tuple(float(m.phase_codes[name]) for name in ("liftoff", "takeoff") if name in m.phase_codes)
        floor = takeoff_floor(cols["phase"], cols["y"], codes or float(TAKEOFF_CODE))
        if mask.sum() < 2:
            phase = run.metrics.status if run.metrics is not None else "?"
            what = "flight" if m.kind == "flight" else "run"
            notes.append(f"the {what} never flew its profile (it ended {phase}): no tracking data")
    t = cols["t"][mask]
    if len(t):
        t = t - t[0]
    y = cols["y"][mask]
    r = cols["r"][mask] if "r" in cols else np.full(len(t), math.nan)
    u = cols["u"][mask] if "u" in cols else np.full(len(t), math.nan)
    has_r = bool(np.isfinite(r).any())
    has_u = bool(np.isfinite(u).any())
    never_flew = phased and len(t) < 2
    if not has_r and not never_flew:
        notes.append("log.csv has no reference ('r'): the tracking metrics are left out")
    if not has_u and not never_flew:
        notes.append("log.csv has no command ('u'): the control-signal metrics are left out")
    metrics = run.metrics if run.metrics is not None else Metrics(status="")
    if not metrics.measured and not never_flew:
        keep = np.isfinite(t) & np.isfinite(y)
        if keep.sum() < 2:
            raise BadInput(f"{path / 'log.csv'}: fewer than two rows with a time and an output: nothing to measure")
        if not (has_r or has_u):
            raise BadInput(f"{path / 'log.csv'} has neither a reference ('r') nor a command ('u'): nothing to measure")
        measure_arrays(metrics, t[keep], r[keep] if has_r else None, y[keep], u[keep] if has_u else None, m.period_s, floor)
        if run.metrics is not None:
            notes.append("metrics.json has no metrics: they are measured again from log.csv")
    timing = timing_integrity(cols["t"], m.rate_hz, cols.get("late"), cols.get("meas_age"))
    if "overruns" in metrics.timing:
        timing["overruns"] = metrics.timing["overruns"]
    ctl = cols["ctl"][mask] if "ctl" in cols else None
    return RunData(path, m, metrics, t, r, y, u, has_r, has_u, timing, notes, columns=dict(cols), ctl=ctl)


def load_runs(paths: Iterable[Path]) -> list[RunData]:
    """Every run, read once and labelled for the columns of a table (``label_runs``)."""
    return label_runs([load_run(Path(p)) for p in paths])


def label_runs(runs: list[RunData]) -> list[RunData]:
    """Label runs already read for the columns of a table ("sim lqi", "sim lqi #2"); runs of different plants are refused."""
    plants = {run.plant for run in runs}
    if len(plants) > 1:
        which = ", ".join(f"{run.path.name} is {run.plant}" for run in runs)
        raise BadInput(f"runs of different plants cannot be put side by side ({which})")
    bases = [f"{run.kind} {run.controller}" for run in runs]
    seen: dict[str, int] = {}
    for run, base in zip(runs, bases):
        seen[base] = seen.get(base, 0) + 1
        run.label = base if bases.count(base) == 1 else f"{base} #{seen[base]}"  # "sim lqi #1", "sim lqi #2", ...
    return runs
