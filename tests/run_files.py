"""A run's files as the tests write and read them: the reference profile in, ``log.csv`` out."""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import pandas as pd

from cfdeploy.session.flight import PHASE_CODES

PHASE_NAMES = {code: name for name, code in PHASE_CODES.items()}  # log.csv's "phase" column, read back


def profile_csv(folder: Path, *steps: tuple[float, float], name: str = "profile.csv") -> str:
    """Write the steps ``(time_s, reference)`` as a profile CSV in ``folder``; its path, as the CLI takes it."""
    path = folder / name
    path.write_text("time_s,reference\n" + "".join(f"{t},{r}\n" for t, r in steps))
    return str(path)


def read_log(run_dir: Path) -> pd.DataFrame:
    """``run_dir``'s log.csv with pandas, the units stripped from the column names ("y [m]" -> "y")."""
    log = pd.read_csv(run_dir / "log.csv")
    log.columns = [c.split(" [")[0] for c in log.columns]
    return log


def copy_without_metrics(run_dir: Path, to: Path) -> Path:
    """A copy of ``run_dir`` at ``to`` whose metrics.json has lost its measurement: ``load_run`` measures it from the log."""
    shutil.copytree(run_dir, to)
    raw = json.loads((to / "metrics.json").read_text())
    for key in ("overall", "segments", "settled", "stable"):
        raw.pop(key, None)
    (to / "metrics.json").write_text(json.dumps(raw))
    return to


def phases(log: pd.DataFrame) -> list[str]:
    """The phases in the order flown (each once)."""
    seen: list[str] = []
    for code in log["phase"]:
        name = PHASE_NAMES[int(code)]
        if not seen or seen[-1] != name:
            seen.append(name)
    return seen


def wait_for_phase(run_dir: Path, phase: str, timeout_s: float) -> None:
    """Wait until the log of a flight still running (another process writes it) holds a row in ``phase``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            if (run_dir / "log.csv").is_file() and (read_log(run_dir)["phase"] == PHASE_CODES[phase]).any():
                return
        except (pd.errors.EmptyDataError, KeyError, ValueError):
            pass
        time.sleep(0.05)
    raise AssertionError(f"the flight never reached {phase} within {timeout_s} s")
