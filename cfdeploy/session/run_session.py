"""One run's directory, from claim to close: the lifecycle every kind of run goes through.

A simulation, a flight and an imported log all write their run directory
the same way::

    session = RunSession.claim(manifest, out=config.out, runs_root=config.runs_root, label=label)
    with session.log(columns, units) as log:      # log.csv, flushed as it goes
        ...                                       # the loop appends a row per tick
    with session.guard():                         # measuring: an exception marks the manifest too
        metrics = ...
    session.finish(metrics, status, plot=...)     # metrics.json, plot.png, the manifest's end

``claim`` writes manifest.json at once (status "running" or "flying"), so a
run killed at any point leaves a directory that says what ran;
``finish`` writes metrics.json before the plot (a plot that fails loses no
figures: the manifest keeps the run's status and says the plot failed) and
the manifest last. ``abandon`` records a run that ended before
its loop (a vehicle that refused to arm).

No exception leaves a manifest at "running": the log, ``guard`` and
``finish`` mark it with what happened before the exception goes on, status
"failed" with the error's line (``RunFailed``, which the command line shows
as one line, exit code 1), "refused" for a ``BadInput``, "interrupted" for
Ctrl-C.
"""

from __future__ import annotations

import contextlib
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator

from cfdeploy.record import LogWriter, Manifest, Metrics, claim_run_dir, new_run_dir, write_json
from cfdeploy.record.records import utc_now
from cfdeploy.runtime.errors import BadInput


class RunFailed(Exception):
    """A run that raised after its directory was claimed; its manifest says "failed" and why.

    Not the user's input (that is a ``BadInput``, refused before anything is
    written) and not a result (a diverged loop is one): the command line
    prints the message on one line and exits with 1.
    """

    exit_code = 1

    def __init__(self, message: str, path: Path):
        super().__init__(message)
        self.path = path


def error_line(exc: BaseException) -> str:
    """The exception as one line: its type and message (a MemoryError's message is often empty)."""
    message = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {message}" if message else type(exc).__name__


def _where(exc: BaseException) -> str | None:
    """The innermost frame the exception came from, ``file:line in function`` (for whoever debugs it)."""
    frames = traceback.extract_tb(exc.__traceback__)
    if not frames:
        return None
    last = frames[-1]
    return f"{Path(last.filename).name}:{last.lineno} in {last.name}"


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

    @contextlib.contextmanager
    def log(self, columns: list[str], units: dict[str, str]) -> Iterator[LogWriter]:
        """log.csv with these columns (units in the header); flushed and closed on the way out, whatever the way.

        An exception inside marks the manifest (``guard``).
        """
        with self.guard(), LogWriter(self.path / "log.csv", columns, units) as writer:
            yield writer

    @contextlib.contextmanager
    def guard(self) -> Iterator[None]:
        """Mark the manifest with what an exception inside did to the run, then let it go on.

        Ctrl-C: status "interrupted" (KeyboardInterrupt goes on). A
        ``BadInput`` (a vehicle that refused to arm): "refused", with its line.
        Anything else: "failed", with the error's line and where it came from,
        and it goes on as ``RunFailed`` (one line for the user, exit code 1;
        the original is its ``__cause__``).
        """
        try:
            yield
        except RunFailed:
            raise  # an inner guard has marked it
        except KeyboardInterrupt:
            self._mark("interrupted", "interrupted (Ctrl-C)", None)
            raise
        except BadInput as exc:
            self._mark("refused", str(exc), None)
            raise
        except Exception as exc:
            line = error_line(exc)
            self._mark("failed", line, _where(exc))
            raise RunFailed(f"the run failed: {line}; run directory: {self.path} (marked failed)", self.path) from exc

    def _mark(self, status: str, error: str, where: str | None) -> None:
        """The manifest's end for a run an exception ended: its status and the error's line."""
        self.manifest.status = status
        self.manifest.exit_code = RunFailed.exit_code if status == "failed" else None
        self.manifest.sections["error"] = {"line": error, **({"where": where} if where else {})}
        self.manifest.finished_utc = utc_now()
        self.write_manifest()

    def abandon(self, status: str) -> None:
        """The run ended before its loop ran: the manifest says how (e.g. "refused")."""
        self.manifest.status = status
        self.write_manifest()

    def finish(self, metrics: Metrics, status: str, plot: Callable[[Path], None] | None = None,
               exit_code: int | None = None, **sections: Any) -> None:
        """metrics.json, then plot.png (``plot(path)``), then the manifest with how the run ended and ``sections``.

        A plot that fails costs only the plot: the manifest keeps the run's
        status, with the error's line beside it, and ``RunFailed`` says so.
        """
        with self.guard():
            write_json(self.path / "metrics.json", metrics.to_dict())
        plot_error = None
        if plot is not None:
            try:
                plot(self.path / "plot.png")
            except Exception as exc:  # whatever broke the figure: the numbers are in metrics.json already
                plot_error = exc
                sections["error"] = {"line": f"plot.png: {error_line(exc)}", **({"where": _where(exc)} if _where(exc) else {})}
        self.manifest.status = status
        self.manifest.exit_code = exit_code
        self.manifest.sections.update(sections)
        self.manifest.finished_utc = utc_now()
        self.write_manifest()
        if plot_error is not None:
            raise RunFailed(f"the run ended {status}, but its plot failed: {error_line(plot_error)}; run directory: {self.path}",
                            self.path) from plot_error
