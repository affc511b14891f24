"""The typed records of a run directory: ``Manifest`` (manifest.json: what ran) and ``Metrics`` (metrics.json: how it went).

Every kind of run (a simulation, a flight, an imported log) writes the same
two records, through ``cfdeploy.session.run_session.RunSession``, and every
reader (the report, the bench, the importer's report) reads them back
through ``from_dict``, the one place that knows how older files differ. A
record's common fields are attributes; what one kind of run adds (a flight's
URI, calibration and limits; a simulation's scenario and seed; an import's
source) is kept in ``sections``, written at the top level of the file as
before, so files written before these types existed read the same.
"""

from __future__ import annotations

import datetime as _dt
import math
import platform
import socket
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

from cfdeploy.analysis.metrics import all_settled, response_label
from cfdeploy.record.directory import RUN_FORMAT
from cfdeploy.runtime.errors import BadInput
from cfdeploy.runtime.events import Event

RUN_KINDS = ("sim", "flight", "import")
REAL_KINDS = ("flight", "import")  # runs of a real (or virtual) vehicle, not of the software plant


def utc_now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


def _number(value: Any) -> float | None:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    return float(value) if math.isfinite(value) else None


def _section(data: dict, key: str) -> dict[str, Any]:
    value = data.get(key)
    return dict(value) if isinstance(value, dict) else {}


def _host() -> dict[str, str]:
    return {"hostname": socket.gethostname(), "platform": platform.platform(), "python": platform.python_version()}


def _version() -> str:
    from cfdeploy import __version__

    return __version__


_MANIFEST_FIELDS = ("format", "kind", "status", "created_utc", "cfdeploy_version", "command", "host", "plant", "controller",
                    "profile", "loop", "exit_code", "finished_utc")


@dataclass
class Manifest:
    """manifest.json: what ran. ``sections`` holds what one kind of run adds (see the module's docstring)."""

    kind: str  # sim, flight or import
    status: str  # running / flying while it runs; then how it ended
    plant: dict[str, Any]  # at least "name"
    controller: dict[str, Any] = field(default_factory=dict)  # algorithm, model, card_sha256 (and the card)
    profile: dict[str, Any] = field(default_factory=dict)  # name, steps [[t_s, reference], ...], duration_s
    loop: dict[str, Any] = field(default_factory=dict)  # rate_hz, period_s, clock, overrun_policy
    sections: dict[str, Any] = field(default_factory=dict)
    format: int = RUN_FORMAT
    created_utc: str = field(default_factory=utc_now)
    cfdeploy_version: str = field(default_factory=_version)
    command: list[str] = field(default_factory=lambda: list(sys.argv[1:]))
    host: dict[str, str] = field(default_factory=_host)
    exit_code: int | None = None
    finished_utc: str | None = None

    # -- what readers ask of it ----------------------------------------------------------------------

    @property
    def plant_name(self) -> str:
        return str(self.plant.get("name"))

    @property
    def real(self) -> bool:
        return self.kind in REAL_KINDS

    @property
    def controller_name(self) -> str:
        """The model's file stem, else the algorithm, else (an import) the source log's stem."""
        model = self.controller.get("model")
        if model:
            return Path(str(model)).stem
        if self.controller.get("algorithm"):
            return str(self.controller["algorithm"])
        source = self.sections.get("source") if isinstance(self.sections.get("source"), dict) else {}
        return Path(str(source.get("file", "?"))).stem

    @property
    def controller_id(self) -> str:
        """What identifies the controller across runs: its card's hash where it has one."""
        c = self.controller
        return str(c.get("card_sha256") or c.get("algorithm") or c.get("model") or self.controller_name)

    @property
    def scenario_name(self) -> str:
        scenario = self.sections.get("scenario")
        if isinstance(scenario, dict) and scenario.get("name"):
            return str(scenario["name"])
        return "flight" if self.real else "-"

    @property
    def profile_steps(self) -> list[tuple[float, float]]:
        try:
            return [(float(a), float(b)) for a, b in self.profile.get("steps") or []]
        except (TypeError, ValueError):
            return []

    @property
    def rate_hz(self) -> float | None:
        return _number(self.loop.get("rate_hz"))

    @property
    def period_s(self) -> float | None:
        period = _number(self.loop.get("period_s"))
        if period is None and self.rate_hz:
            period = 1.0 / self.rate_hz
        return period

    @property
    def phase_codes(self) -> dict[str, int]:
        codes = self.sections.get("phase_codes")
        return dict(codes) if isinstance(codes, dict) else {}

    # -- the file ------------------------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        data: dict[str, Any] = {
            "format": self.format, "kind": self.kind, "status": self.status, "created_utc": self.created_utc,
            "cfdeploy_version": self.cfdeploy_version, "command": self.command, "host": self.host,
            "plant": self.plant, "controller": self.controller, "profile": self.profile, "loop": self.loop,
            **self.sections,
        }
        if self.exit_code is not None:
            data["exit_code"] = self.exit_code
        if self.finished_utc is not None:
            data["finished_utc"] = self.finished_utc
        return data

    @classmethod
    def from_dict(cls, data: Any, where: Path) -> "Manifest":
        """A manifest read back; ``BadInput`` naming ``where`` when it cannot be one."""
        if not isinstance(data, dict):
            raise BadInput(f"{where}: the manifest is not a JSON object")
        plant = _section(data, "plant")
        if not plant.get("name"):
            raise BadInput(f"{where} names no plant")
        exit_code = data.get("exit_code")
        return cls(
            kind=str(data.get("kind") or "sim"), status=str(data.get("status", "?")), plant=plant,
            controller=_section(data, "controller"), profile=_section(data, "profile"), loop=_section(data, "loop"),
            sections={k: v for k, v in data.items() if k not in _MANIFEST_FIELDS},
            format=data.get("format"), created_utc=str(data.get("created_utc", "")),
            cfdeploy_version=str(data.get("cfdeploy_version", "")),
            command=list(data.get("command") or []) if isinstance(data.get("command"), list) else [],
            host=_section(data, "host"), exit_code=exit_code if isinstance(exit_code, int) else None,
            finished_utc=data.get("finished_utc") if isinstance(data.get("finished_utc"), str) else None,
        )


_METRICS_FIELDS = ("format", "status", "exit_code", "stable", "settled", "overall", "segments", "margins", "timing", "link", "safety", "events")


@dataclass
class Metrics:
    """metrics.json: the control metrics over the whole run and per reference step, margins, timing, link and events."""

    status: str
    stable: bool | None = None  # the loop did not diverge and its error did not keep swinging
    settled: bool | None = None  # every step settled in its band (None: a run recorded before this was)
    overall: dict[str, Any] | None = None  # METRIC_KEYS -> value (None: not measured)
    segments: list[dict[str, Any]] = field(default_factory=list)  # one per reference step
    margins: dict[str, Any] | None = None
    timing: dict[str, Any] = field(default_factory=dict)
    link: dict[str, Any] | None = None  # a flight's telemetry and link figures
    safety: dict[str, Any] | None = None  # a flight's safety machine summary
    events: list[Event] = field(default_factory=list)
    exit_code: int | None = None
    sections: dict[str, Any] = field(default_factory=dict)  # what else a kind of run records (e.g. "scope")
    format: int = RUN_FORMAT
    has_margins_key: bool = True  # a simulation writes "margins" (null when not measured); a flight does not

    @property
    def measured(self) -> bool:
        return self.overall is not None

    @property
    def instability(self) -> str | None:
        """How a loop that ran to its end lost stability (``run_metrics``' "instability"), or None."""
        return self.sections.get("instability")

    @property
    def response(self) -> str:
        """settled, not settled, unstable, fault or interrupted (``cfdeploy.analysis.metrics.response_label``)."""
        settled = self.settled
        if settled is None and self.overall is not None:  # a run recorded before "settled" was: from its steps
            settled = all_settled(self.segments)
        return response_label(self.status, self.stable, settled)

    def with_measurement(self, measured: dict[str, Any]) -> "Metrics":
        """Put ``run_metrics``' result in: overall, segments and stable (anything else it returns into sections)."""
        measured = dict(measured)
        self.overall = measured.pop("overall")
        self.segments = measured.pop("segments")
        if "stable" in measured:
            stable = measured.pop("stable")
            self.stable = bool(stable) if self.stable is None else (self.stable and bool(stable))
        if "settled" in measured:
            self.settled = bool(measured.pop("settled"))
        self.sections.update(measured)
        return self

    def leave_out(self, keys: Iterable[str]) -> "Metrics":
        """The figures ``keys`` as None, overall and in every step: what a log without the columns they need cannot tell."""
        keys = tuple(keys)
        for scope in (self.overall or {}, *self.segments):
            for key in keys:
                scope[key] = None
        return self

    def to_dict(self) -> dict[str, Any]:
        data: dict[str, Any] = {"format": self.format, "status": self.status}
        if self.exit_code is not None:
            data["exit_code"] = self.exit_code
        if self.stable is not None:
            data["stable"] = self.stable
        if self.settled is not None:
            data["settled"] = self.settled
        if self.overall is not None:
            data["overall"] = self.overall
            data["segments"] = self.segments
        data.update(self.sections)
        if self.has_margins_key and self.overall is not None:
            data["margins"] = self.margins
        data["timing"] = self.timing
        if self.link is not None:
            data["link"] = self.link
        if self.safety is not None:
            data["safety"] = self.safety
        data["events"] = [e.to_dict() for e in self.events]
        return data

    @classmethod
    def from_dict(cls, data: Any, where: Path) -> "Metrics":
        if not isinstance(data, dict):
            raise BadInput(f"{where}: not a JSON object")
        overall = data.get("overall") if isinstance(data.get("overall"), dict) else None
        segments = [s for s in data.get("segments") or [] if isinstance(s, dict)] if overall is not None else []
        safety = data.get("safety") if isinstance(data.get("safety"), dict) else None
        raw_events = data.get("events")
        if not isinstance(raw_events, list):
            raw_events = safety.get("events", []) if safety is not None else []
        events = [e for e in (Event.from_dict(item) for item in raw_events) if e is not None]
        stable = data.get("stable")
        settled = data.get("settled")
        exit_code = data.get("exit_code")
        return cls(
            status=str(data.get("status", "?")), stable=stable if isinstance(stable, bool) else None, settled=settled if isinstance(settled, bool) else None,
            overall=overall,
            segments=segments, margins=data.get("margins") if isinstance(data.get("margins"), dict) else None,
            timing=dict(data["timing"]) if isinstance(data.get("timing"), dict) else {},
            link=dict(data["link"]) if isinstance(data.get("link"), dict) else None, safety=safety, events=events,
            exit_code=exit_code if isinstance(exit_code, int) and not isinstance(exit_code, bool) else None,
            sections={k: v for k, v in data.items() if k not in _METRICS_FIELDS}, format=data.get("format"),
            has_margins_key="margins" in data,
        )
