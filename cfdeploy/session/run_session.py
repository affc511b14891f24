"""One run's directory, from claim to close: the lifecycle every kind of run goes through.

A simulation, a flight and an imported log all write their run directory
the same way::

    session = RunSession.claim(manifest, out=config.out, runs_root=config.runs_root, label=label)
    with session.log(columns, units) as log:      # log.csv, flushed as it goes
        ...                                       # the loop appends a row per tick
    session.finish(metrics, status, plot=...)     # metrics.json, plot.png, the manifest's end

``claim`` writes manifest.json at once (status "running" or "flying"), so a
run killed at any point leaves a directory that says what ran;
``finish`` writes metrics.json before the plot (a plot that fails loses no
figures) and the manifest last. ``abandon`` records a run that ended before
its loop (a vehicle that refused to arm).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from cfdeploy.record import LogWriter, Manifest, Metrics, claim_run_dir, new_run_dir, write_json
from cfdeploy.record.records import utc_now


@dataclass
class RunSession:
    """A claimed run directory and its manifest (``RunSession.claim``)."""

    path: Path
    manifest: Manifest

    @classmethod
    def claim(cls, manifest: Manifest, out: Path | None, runs_root: Path, label: str) -> "RunSession":
        """``out`` (new or empty), else a fresh ``runs_root/<UTC time>-<label>``; the manifest is written at once."""
        path = claim_run_dir(out) if out is not None else new_run_dir(runs_root, label)
        session = cls(path, manifest)
        session.write_manifest()
        return session

    def write_manifest(self) -> None:
        write_json(self.path / "manifest.json", self.manifest.to_dict())

    def log(self, columns: list[str], units: dict[str, str]) -> LogWriter:
        """log.csv with these columns (units in the header); a context manager that flushes and closes it."""
        return LogWriter(self.path / "log.csv", columns, units)

    def abandon(self, status: str) -> None:
        """The run ended before its loop ran: the manifest says how (e.g. "refused")."""
        self.manifest.status = status
        self.write_manifest()

    def finish(self, metrics: Metrics, status: str, plot: Callable[[Path], None] | None = None,
               exit_code: int | None = None, **sections: Any) -> None:
        """metrics.json, then plot.png (``plot(path)``), then the manifest with how the run ended and ``sections``."""
        write_json(self.path / "metrics.json", metrics.to_dict())
        if plot is not None:
            plot(self.path / "plot.png")
        self.manifest.status = status
        self.manifest.exit_code = exit_code
        self.manifest.sections.update(sections)
        self.manifest.finished_utc = utc_now()
        self.write_manifest()
