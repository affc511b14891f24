"""Runs read back for a report: the profile part of the log, its metrics, its timing integrity and its events.

``load_run`` reads a run directory (a simulation, a flight, an imported log)
into a ``RunData``: the profile part of its log (a flight's FLYING phase,
time from the profile's start), its metrics (metrics.json, or measured again
from the log when that is missing), its timing integrity and its events.
``load_runs`` reads several and labels them for the columns of a table.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from cfdeploy.analysis.compare import METRIC_GROUPS, number
from cfdeploy.analysis.metrics import run_metrics
from cfdeploy.record.runlog import read_run
from cfdeploy.reporting.format import fmt
from cfdeploy.runtime.errors import BadInput

REAL_KINDS = ("flight", "import")


def _pct(values: np.ndarray | None, q: float) -> float | None:
    if values is None:
        return None
    values = values[np.isfinite(values)]
    return float(np.percentile(values, q)) if len(values) else None


def timing_integrity(t: np.ndarray, rate_hz: float | None, late_ms: np.ndarray | None = None,
                     age_ms: np.ndarray | None = None) -> dict[str, Any]:
    """How well a logged loop kept time, from its time stamps (and, where logged, lateness and telemetry age).

    ``rate_hz`` is the rate the loop aimed for. ``ticks_missing`` counts the
    ticks that rate would have run that the log does not have (a loop paced by
    sleep falls behind without ever missing a deadline outright);
    ``missed_periods`` counts the whole periods lost in long gaps;
    ``drift_s`` is how far the last tick is behind the nominal grid.
    """
    t = np.asarray(t, dtype=float)
    t = t[np.isfinite(t)]
    out: dict[str, Any] = {"ticks": int(len(t)), "rate_hz_nominal": rate_hz}
    if len(t) < 2:
        return out
    period_ms = np.diff(t) * 1e3
    span = float(t[-1] - t[0])
    out.update({
        "duration_s": span,
        "rate_hz_effective": (len(t) - 1) / span if span > 0 else None,
        "period_ms_p50": _pct(period_ms, 50), "period_ms_p99": _pct(period_ms, 99), "period_ms_max": float(np.max(period_ms)),
    })
    if rate_hz:
        nominal_ms = 1e3 / rate_hz
        expected = int(math.floor(span * rate_hz + 1e-6)) + 1
        out.update({
            "ticks_expected": expected,
            "ticks_missing": max(0, expected - len(t)),
            "drift_s": span - (len(t) - 1) / rate_hz,
            "gaps_over_1p5_periods": int(np.sum(period_ms > 1.5 * nominal_ms)),
            "missed_periods": int(np.sum(np.maximum(np.round(period_ms / nominal_ms) - 1, 0))),
        })
    if late_ms is not None:
        out.update({"late_ms_p50": _pct(late_ms, 50), "late_ms_p99": _pct(late_ms, 99),
                    "late_ms_max": float(np.nanmax(late_ms)) if np.isfinite(late_ms).any() else None})
    if age_ms is not None:
        out.update({"telemetry_age_ms_p50": _pct(age_ms, 50), "telemetry_age_ms_p99": _pct(age_ms, 99)})
    return out


@dataclass
class RunData:
    """One run read back for a report (see ``load_run``)."""

    path: Path
    kind: str  # sim, flight or import
    plant: str
    manifest: dict
    metrics: dict  # overall, segments, stable (and what metrics.json had besides)
    t: np.ndarray  # the profile part, time from the profile's start
    r: np.ndarray
    y: np.ndarray
    u: np.ndarray
    has_r: bool
    has_u: bool
    timing: dict
    link: dict | None
    events: list[dict]
    notes: list[str]  # what makes this run's part of a report partial
    label: str = ""

    @property
    def real(self) -> bool:
        return self.kind in REAL_KINDS

    @property
    def controller(self) -> str:
        c = self.manifest.get("controller") or {}
        model = c.get("model")
        if model:
            return Path(str(model)).stem
        if c.get("algorithm"):
            return str(c["algorithm"])
        source = self.manifest.get("source") or {}
        return Path(str(source.get("file", "?"))).stem

    @property
    def controller_id(self) -> str:
        c = self.manifest.get("controller") or {}
        return str(c.get("card_sha256") or c.get("algorithm") or c.get("model") or self.controller)

    @property
    def scenario(self) -> str:
        scenario = self.manifest.get("scenario")
        if isinstance(scenario, dict) and scenario.get("name"):
            return str(scenario["name"])
        return "flight" if self.real else "-"

    @property
    def profile_steps(self) -> list[tuple[float, float]]:
        profile = self.manifest.get("profile") or {}
        steps = profile.get("steps") or []
        try:
            return [(float(a), float(b)) for a, b in steps]
        except (TypeError, ValueError):
            return []

    @property
    def profile_text(self) -> str:
        profile = self.manifest.get("profile") or {}
        steps = ", ".join(f"{r:g} at {t:g} s" for t, r in self.profile_steps) or "?"
        duration = profile.get("duration_s")
        return f"{profile.get('name', '?')} ({steps}; {fmt(duration)} s)"

    @property
    def period_s(self) -> float:
        loop = self.manifest.get("loop") or {}
        period = number(loop.get("period_s"))
        if period is None and number(loop.get("rate_hz")):
            period = 1.0 / float(loop["rate_hz"])
        if period is None and len(self.t) > 1:
            period = float(np.median(np.diff(self.t)))
        return period or 0.01

    @property
    def identity(self) -> tuple:
        """Runs with the same identity repeat one another (their spread is reported)."""
        return ("real" if self.real else "sim", self.plant, self.controller_id, self.scenario, tuple(self.profile_steps))


def measure_arrays(t: np.ndarray, r: np.ndarray | None, y: np.ndarray, u: np.ndarray | None, period_s: float | None) -> dict[str, Any]:
    """run_metrics where some columns may be missing: the metrics that need them are left out (None)."""
    measured = run_metrics(t, r if r is not None else np.zeros_like(t), y, u if u is not None else np.zeros_like(t), period_s=period_s)
    blank = METRIC_GROUPS["tracking"] if r is None else ()
    blank += METRIC_GROUPS["control signal"] if u is None else ()
    for scope in (measured["overall"], *measured["segments"]):
        for key in blank:
            scope[key] = None
    return measured


def load_run(path: Path) -> RunData:
    """A run directory read for a report; ``BadInput`` when nothing in it can be reported."""
    run = read_run(path)
    path = run.path
    m = run.manifest
    kind = str(m.get("kind") or "sim")
    plant_info = m.get("plant")
    plant = plant_info.get("name") if isinstance(plant_info, dict) else None
    if not plant:
        raise BadInput(f"{path / 'manifest.json'} names no plant")
    notes = list(run.notes)
    cols = run.log.columns
    for needed in ("t", "y"):
        if needed not in cols:
            raise BadInput(f"{path / 'log.csv'} has no {needed!r} column: nothing in it can be measured")
    n = len(cols["t"])
    mask = np.ones(n, dtype=bool)
    if kind == "flight" and "phase" in cols:
        codes = m.get("phase_codes") if isinstance(m.get("phase_codes"), dict) else {}
        mask = cols["phase"] == float(codes.get("flying", 3))
        if mask.sum() < 2:
            phase = (run.metrics or {}).get("status", "?")
            notes.append(f"the flight never flew its profile (it ended {phase}): no tracking data")
    t = cols["t"][mask]
    if len(t):
        t = t - t[0]
    y = cols["y"][mask]
    r = cols["r"][mask] if "r" in cols else np.full(len(t), math.nan)
    u = cols["u"][mask] if "u" in cols else np.full(len(t), math.nan)
    has_r = bool(np.isfinite(r).any())
    has_u = bool(np.isfinite(u).any())
    never_flew = kind == "flight" and len(t) < 2
    if not has_r and not never_flew:
        notes.append("log.csv has no reference ('r'): the tracking metrics are left out")
    if not has_u and not never_flew:
        notes.append("log.csv has no command ('u'): the control-signal metrics are left out")
    metrics = dict(run.metrics or {})
    if "overall" not in metrics and not never_flew:
        keep = np.isfinite(t) & np.isfinite(y)
        if keep.sum() < 2:
            raise BadInput(f"{path / 'log.csv'}: fewer than two rows with a time and an output: nothing to measure")
        if not (has_r or has_u):
            raise BadInput(f"{path / 'log.csv'} has neither a reference ('r') nor a command ('u'): nothing to measure")
        loop = m.get("loop") or {}
        metrics.update(measure_arrays(t[keep], r[keep] if has_r else None, y[keep], u[keep] if has_u else None,
                                      number(loop.get("period_s"))))
        if run.metrics is not None:
            notes.append("metrics.json has no metrics: they are measured again from log.csv")
    loop = m.get("loop") or {}
    rate = number(loop.get("rate_hz"))
    timing = timing_integrity(cols["t"], rate, cols.get("late"), cols.get("meas_age"))
    file_timing = metrics.get("timing") if isinstance(metrics.get("timing"), dict) else {}
    if "overruns" in file_timing:
        timing["overruns"] = file_timing["overruns"]
    link = metrics.get("link") if isinstance(metrics.get("link"), dict) else None
    events = metrics.get("events")
    if not isinstance(events, list):
        events = (metrics.get("safety") or {}).get("events", []) if isinstance(metrics.get("safety"), dict) else []
    return RunData(path, kind, str(plant), m, metrics, t, r, y, u, has_r, has_u, timing, link,
                   [e for e in events if isinstance(e, dict)], notes)


def load_runs(paths: Iterable[Path]) -> list[RunData]:
    """Every run, labelled for the columns of a table; runs of different plants are refused."""
    runs = [load_run(Path(p)) for p in paths]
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
