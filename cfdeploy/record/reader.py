"""Reading a run directory back: the one reader that the report, the bench and the importer share.

``read_run`` returns the typed records (``Manifest``, ``Metrics``) and the
log; a missing or corrupt manifest or log, or a run written by a newer
format, is a ``BadInput`` naming the file; a missing or corrupt metrics.json
is a note (the log can be measured again).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from cfdeploy.record.directory import check_format, read_json
from cfdeploy.record.log import LogTable, read_table
from cfdeploy.record.records import Manifest, Metrics
from cfdeploy.runtime.errors import BadInput


@dataclass
class RunDirectory:
    """What a run directory holds, read back (``read_run``)."""

    path: Path
    manifest: Manifest
    metrics: Metrics | None  # None when metrics.json is missing or unreadable (see notes)
    log: LogTable
    notes: list[str] = field(default_factory=list)


def read_run(path: Path) -> RunDirectory:
    """Read a run directory back: manifest.json (required), metrics.json (if whole), log.csv (required)."""
    path = Path(path)
    if not path.exists():
        raise BadInput(f"no run directory at {path}")
    if not path.is_dir():
        raise BadInput(f"{path} is a file, not a run directory (a log from elsewhere? cfdeploy report --import {path})")
    manifest_path = path / "manifest.json"
    if not manifest_path.is_file():
        raise BadInput(f"{path} is not a run directory: it has no manifest.json")
    raw = read_json(manifest_path, "manifest")
    if not isinstance(raw, dict):
        raise BadInput(f"{manifest_path}: the manifest is not a JSON object")
    check_format(raw.get("format"), manifest_path)
    manifest = Manifest.from_dict(raw, manifest_path)
    notes: list[str] = []
    metrics = None
    metrics_path = path / "metrics.json"
    if metrics_path.is_file():
        try:
            raw_metrics = read_json(metrics_path, "metrics file")
            if not isinstance(raw_metrics, dict):
                raise BadInput(f"{metrics_path}: not a JSON object")
        except BadInput as exc:
            notes.append(f"{exc}: the metrics are measured again from log.csv")
            raw_metrics = None
        if raw_metrics is not None:
            check_format(raw_metrics.get("format"), metrics_path)
            metrics = Metrics.from_dict(raw_metrics, metrics_path)
    else:
        notes.append("no metrics.json (the run did not finish?): the metrics are measured from log.csv")
    log = read_table(path / "log.csv")
    notes.extend(f"log.csv: {note}" for note in log.notes)
    return RunDirectory(path, manifest, metrics, log, notes)
