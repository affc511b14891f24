"""A run directory on disk: claiming one, and writing and reading its JSON files.

A run directory holds log.csv, manifest.json, metrics.json and plot.png
(docs/reports.md). JSON files are written atomically (a temporary file, then
a rename): a file that exists is whole. A run is never written over another.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
from pathlib import Path
from typing import Any

from cfdeploy.analysis.metrics import json_safe
from cfdeploy.runtime.errors import BadInput

RUN_FORMAT = 1  # the run-directory format this version writes and the newest it reads


def write_json(path: Path, data: Any) -> None:
    """Write JSON atomically; NaN becomes null, infinity "inf"."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(json_safe(data), indent=2, allow_nan=False) + "\n")
    os.replace(tmp, path)


def read_json(path: Path, what: str) -> Any:
    """A JSON file's content; ``BadInput`` naming the file for one that is not text, not JSON or unreadable."""
    try:
        return json.loads(Path(path).read_text(encoding="utf-8"))
    except UnicodeDecodeError:
        raise BadInput(f"{path}: the {what} is not text") from None
    except json.JSONDecodeError as exc:
        raise BadInput(f"{path}: the {what} is not valid JSON ({exc.msg}, line {exc.lineno})") from None
    except OSError as exc:
        raise BadInput(f"cannot read {path}: {exc.strerror}") from None


def check_format(value: Any, where: Path) -> None:
    """A run file's ``format`` must be one this version reads."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise BadInput(f"{where}: no run format number (\"format\"); not a cfdeploy run file")
    if value > RUN_FORMAT:
        raise BadInput(
            f"{where} was written by a newer cfdeploy (run format {value}; this one reads format {RUN_FORMAT} "
            f"and older): upgrade cfdeploy to read it"
        )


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


def check_out_dir(path: Path) -> None:
    """``--out`` must be a new or empty directory: ``BadInput`` before anything runs if it is not."""
    path = Path(path)
    if path.exists():
        if not path.is_dir():
            raise BadInput(f"--out {path} exists and is not a directory")
        if any(path.iterdir()):
            raise BadInput(f"--out {path} is not empty; a run is never written over another")


def claim_run_dir(path: Path) -> Path:
    """Use ``path`` for a run: create it, or accept it if empty; never overwrite a run."""
    path = Path(path)
    check_out_dir(path)
    if not path.exists():
        try:
            path.mkdir(parents=True)
        except OSError as exc:
            raise BadInput(f"cannot create run directory {path}: {exc.strerror}") from None
    return path
