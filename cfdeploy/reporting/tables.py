"""The run tables every report shares: the runs, their metrics, their timing integrity and their events."""

from __future__ import annotations

from typing import Any

from cfdeploy.analysis.compare import METRIC_GROUPS
from cfdeploy.analysis.metrics import METRIC_KEYS
from cfdeploy.record.run_data import RunData
from cfdeploy.reporting.document import Table
from cfdeploy.reporting.format import fmt

# A flight's events that are its normal sequence, not a fault or a failsafe.
NORMAL_ACTIONS = ("arm", "take_off", "fly_profile", "land", "motors_off", "disarm")


def group_row(group: str, width: int) -> list[Any]:
    """A row that heads a group of metrics (tracking, control signal, robustness)."""
    return [f"{group}:", *[""] * (width - 1)]


def groups_rows(values: dict[str, list[Any]]) -> list[list[Any]]:
    """The rows of a metrics table, each group of metrics under its heading row; ``values[key]`` fills a row."""
    rows = []
    width = 1 + len(next(iter(values.values())))
    for group, keys in METRIC_GROUPS.items():
        rows.append(group_row(group, width))
        for key in keys:
            rows.append([key, *values[key]])
    return rows


def _margin_note(run: RunData) -> str:
    margins = run.metrics.margins
    if isinstance(margins, dict) and margins.get("not_defined"):
        return f"GM_dB and DM_s: {margins['not_defined']} (the policy prior's are in metrics.json, margins.empirical.prior)."
    if isinstance(margins, dict) and margins.get("headline"):
        empirical = margins.get("empirical") or {}
        why = empirical.get("reason") or empirical.get("note")
        return f"GM_dB and DM_s: the {margins['headline']} margins of the simulated loop" + (f"; {why}." if why else ".")
    if run.real:
        return "GM_dB and DM_s: a flight has no margin test (margins are measured in simulation)."
    return "GM_dB and DM_s: not computed for this run (--no-margins)."


def metrics_table(run: RunData) -> Table:
    """One run's metrics: overall, and per step for a multi-step profile."""
    overall = run.metrics.overall or {}
    segments = run.metrics.segments
    columns = ["metric", "overall"]
    if len(segments) > 1:
        columns += [f"step {i + 1}: {fmt(s.get('r_from'))} -> {fmt(s.get('r_to'))}" for i, s in enumerate(segments)]
    values = {key: [fmt(overall.get(key)), *([fmt(s.get(key)) for s in segments] if len(segments) > 1 else [])] for key in METRIC_KEYS}
    stable = run.metrics.stable
    note = _margin_note(run) + (f" Stable: {fmt(stable)}; response: {run.metrics.response}." if stable is not None else "")
    return Table("metrics", columns, groups_rows(values), note)


def timing_rows(runs: list[RunData]) -> list[list[Any]]:
    """The timing-integrity rows, a column per run."""
    def get(run: RunData, key: str, source: str = "timing") -> Any:
        where = run.timing if source == "timing" else (run.link or {})
        return where.get(key)

    def rate(run: RunData) -> str:
        nominal, effective = run.timing.get("rate_hz_nominal"), run.timing.get("rate_hz_effective")
        return f"{fmt(effective)} (aims for {fmt(nominal)})"

    events = lambda run: str(len([e for e in run.events if e.action not in NORMAL_ACTIONS]))  # noqa: E731
    rows = [
        ["ticks logged", *[fmt(get(r, "ticks")) for r in runs]],
        ["rate, Hz", *[rate(r) for r in runs]],
        ["loop period p50, ms", *[fmt(get(r, "period_ms_p50")) for r in runs]],
        ["loop period p99, ms", *[fmt(get(r, "period_ms_p99")) for r in runs]],
        ["loop period max, ms", *[fmt(get(r, "period_ms_max")) for r in runs]],
        ["ticks missing at the nominal rate", *[fmt(get(r, "ticks_missing")) for r in runs]],
        ["behind the nominal grid at the end, s", *[fmt(get(r, "drift_s")) for r in runs]],
        ["whole periods lost in gaps", *[fmt(get(r, "missed_periods")) for r in runs]],
        ["lateness p50 / p99 / max, ms", *[" / ".join(fmt(get(r, k)) for k in ("late_ms_p50", "late_ms_p99", "late_ms_max"))
                                          if get(r, "late_ms_p50") is not None else "not in the log" for r in runs]],
        ["telemetry age p50 / p99, ms", *[" / ".join(fmt(get(r, k)) for k in ("telemetry_age_ms_p50", "telemetry_age_ms_p99"))
                                         if r.real and get(r, "telemetry_age_ms_p50") is not None else
                                         ("not in the log" if r.real else "-") for r in runs]],
        ["telemetry packet loss", *[fmt(get(r, "telemetry_loss", "link")) if r.link else ("not in the log" if r.real else "-") for r in runs]],
        ["radio round trip, ms", *[fmt(get(r, "round_trip_ms", "link")) if r.link else ("not in the log" if r.real else "-") for r in runs]],
        ["overruns (the loop's count)", *[fmt(get(r, "overruns")) if get(r, "overruns") is not None else "not in the log" for r in runs]],
        ["faults and failsafes (events)", *[events(r) for r in runs]],
    ]
    return rows


TIMING_NOTE = ("From the log's own time stamps (every row, takeoff and landing included for a flight). Ticks missing: "
               "how many ticks the nominal rate would have run in that time that the log lacks; a loop paced by "
               "sleep falls behind without ever missing a deadline outright.")


def events_table(run: RunData) -> Table | None:
    """A run's events (None when it has none)."""
    rows = [[fmt(e.t_s), e.kind, e.action, e.reason] for e in run.events]
    if not rows:
        return None
    return Table(f"events: {run.label}", ["t, s", "kind", "action", "reason"], rows)


def runs_table(runs: list[RunData]) -> Table:
    """What each run is: directory, kind, plant, controller, scenario, profile."""
    def created(run: RunData) -> str:
        return run.manifest.created_utc or "-"

    rows = [
        ["directory", *[r.path.name for r in runs]],
        ["kind", *[r.kind for r in runs]],
        ["status", *[r.metrics.status or r.manifest.status or "-" for r in runs]],
        ["plant", *[r.plant for r in runs]],
        ["controller", *[r.controller for r in runs]],
        ["card sha256", *[str(r.manifest.controller.get("card_sha256") or "-")[:12] for r in runs]],
        ["scenario", *[r.scenario for r in runs]],
        ["profile", *[profile_text(r) for r in runs]],
        ["created (UTC)", *[created(r) for r in runs]],
    ]
    if any(r.kind == "import" for r in runs):
        rows.append(["source", *[str((r.manifest.sections.get("source") or {}).get("file", "-")) for r in runs]])
    return Table("", ["", *[r.label for r in runs]], rows)


def profile_text(run: RunData) -> str:
    """A run's profile in words: its name, its steps and its length."""
    steps = ", ".join(f"{r:g} at {t:g} s" for t, r in run.profile_steps) or "?"
    return f"{run.manifest.profile.get('name', '?')} ({steps}; {fmt(run.manifest.profile.get('duration_s'))} s)"
