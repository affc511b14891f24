"""Reports: one run, a simulation beside a flight, or several runs, in the terminal, as HTML or as Markdown.

``load_run`` reads a run directory (a simulation, a flight, an imported log)
into a ``RunData``: the profile part of its log (a flight's FLYING phase,
time from the profile's start), its metrics (metrics.json, or measured again
from the log when that is missing), its timing integrity and its events.
``build_report`` turns runs into a ``Document`` (sections of tables,
paragraphs and figures), which ``print_document``, ``html_document`` and
``write_document`` render. The benchmark (``cfdeploy.study.bench``) writes its
tables through the same document.

- one run: its metrics (tracking, control signal, robustness; per step for a
  multi-step profile), its plot, and its timing integrity;
- two runs (a simulation and a flight, say): every metric side by side with
  the absolute and relative difference, the differences that matter marked
  (``cfdeploy.analysis.compare``), the two aligned in time by cross-correlation with
  the offset stated, overlay plots, and what differs in the manifests;
- three or more: one table with a column per run, and mean and spread over
  the runs that repeat one another (same kind, controller, scenario, profile).
"""

from __future__ import annotations

import base64
import datetime as _dt
import html
import io
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from cfdeploy.analysis.compare import (
    METRIC_GROUPS,
    Alignment,
    Spread,
    align_responses,
    aligned_rms,
    first_move_s,
    manifest_differences,
    metric_difference,
    number,
    spread,
    tolerances,
)
from cfdeploy.runtime.errors import BadInput
from cfdeploy.analysis.metrics import METRIC_KEYS, run_metrics
from cfdeploy.record.runlog import read_run
from sim.plants import PLANTS
from cfdeploy.reporting.format import fmt

REAL_KINDS = ("flight", "import")
# A flight's events that are its normal sequence, not a fault or a failsafe.
NORMAL_ACTIONS = ("arm", "take_off", "fly_profile", "land", "motors_off", "disarm")
MATTERS_MARK = "!"


# -- the document ---------------------------------------------------------------------------------------


@dataclass
class Cell:
    text: str
    matters: bool = False  # a difference that matters: marked in every rendering


@dataclass
class Table:
    title: str
    columns: list[str]
    rows: list[list[Any]]  # str or Cell
    note: str = ""


@dataclass
class Paragraph:
    text: str
    flag: bool = False  # a warning: something in the report is missing or not like for like


@dataclass
class Figure:
    png: bytes
    caption: str
    slug: str


@dataclass
class Section:
    heading: str
    blocks: list[Any] = field(default_factory=list)


@dataclass
class Document:
    title: str
    sections: list[Section] = field(default_factory=list)
    flags: list[str] = field(default_factory=list)  # a partial report says so at the top
    subtitle: str = ""
    data: dict[str, Any] = field(default_factory=dict)  # the report's key figures, for programs (e.g. the offset found)


def _text(cell: Any) -> str:
    return cell.text if isinstance(cell, Cell) else str(cell)


def print_document(doc: Document, console: Any) -> None:
    """The document in the terminal: rich tables; figures are named (they are in the HTML or Markdown file)."""
    from rich.table import Table as RichTable

    console.rule(f"[bold]{doc.title}")
    if doc.subtitle:
        console.print(doc.subtitle, highlight=False)
    for flag in doc.flags:
        console.print(f"[bold yellow]partial:[/] {flag}", highlight=False)
    for section in doc.sections:
        console.print(f"\n[bold]{section.heading}[/]", highlight=False)
        for block in section.blocks:
            if isinstance(block, Table):
                table = RichTable(title=block.title or None, title_justify="left", caption=block.note or None, caption_justify="left")
                for i, column in enumerate(block.columns):
                    numeric = i > 0 and all(_numeric(_text(row[i])) for row in block.rows if i < len(row))
                    # The first column names the rows: keep it whole, let the others wrap in a narrow terminal.
                    widest = max([len(column), *(len(_text(row[0])) for row in block.rows if row)]) if i == 0 else None
                    table.add_column(column, justify="right" if numeric else "left", overflow="fold",
                                     min_width=min(widest, 40) if widest else None)
                for row in block.rows:
                    table.add_row(*[
                        f"[bold red]{_escape_rich(c.text)} {MATTERS_MARK}[/]" if isinstance(c, Cell) and c.matters else _escape_rich(_text(c))
                        for c in row
                    ])
                console.print(table)
            elif isinstance(block, Paragraph):
                console.print(("[bold yellow]" if block.flag else "") + _escape_rich(block.text) + ("[/]" if block.flag else ""),
                              highlight=False)
            elif isinstance(block, Figure):
                console.print(f"[dim]figure: {_escape_rich(block.caption)}[/]", highlight=False)


def _numeric(text: str) -> bool:
    """A cell that reads as a number (or a number with ± spread, a unit or a mark), for right-justifying its column."""
    head = text.replace("±", " ").replace("%", " ").replace(MATTERS_MARK, " ").replace("/", " ").split()
    if not head:
        return True
    try:
        float(head[0])
        return True
    except ValueError:
        return head[0] in ("-", "inf", "-inf", "yes", "no")


def _escape_rich(text: str) -> str:
    from rich.markup import escape

    return escape(text)


_CSS = """
body { font-family: system-ui, sans-serif; margin: 2em auto; max-width: 1200px; color: #222; }
h1 { font-size: 1.5em; } h2 { font-size: 1.2em; margin-top: 1.6em; border-bottom: 1px solid #ccc; }
table { border-collapse: collapse; margin: 0.8em 0; font-size: 0.9em; }
th, td { border: 1px solid #ccc; padding: 0.25em 0.6em; text-align: right; }
th:first-child, td:first-child { text-align: left; }
th { background: #f3f3f3; }
td.matters { background: #fde2e2; color: #a00; font-weight: bold; }
caption { caption-side: top; text-align: left; font-weight: bold; padding: 0.3em 0; }
p.note { color: #555; font-size: 0.85em; }
p.flag, div.flag { background: #fff4d6; border-left: 4px solid #e0a800; padding: 0.4em 0.8em; }
figure { margin: 1em 0; } figure img { max-width: 100%; } figcaption { color: #555; font-size: 0.85em; }
"""


def html_document(doc: Document) -> str:
    """One self-contained HTML file: styles inline, every figure a base64 PNG data URI."""
    e = html.escape
    parts = ["<!DOCTYPE html>", "<html lang=\"en\"><head><meta charset=\"utf-8\">", f"<title>{e(doc.title)}</title>",
             f"<style>{_CSS}</style></head><body>", f"<h1>{e(doc.title)}</h1>"]
    if doc.subtitle:
        parts.append(f"<p>{e(doc.subtitle)}</p>")
    for flag in doc.flags:
        parts.append(f"<div class=\"flag\"><b>Partial report:</b> {e(flag)}</div>")
    for section in doc.sections:
        parts.append(f"<h2>{e(section.heading)}</h2>")
        for block in section.blocks:
            if isinstance(block, Table):
                parts.append("<table>")
                if block.title:
                    parts.append(f"<caption>{e(block.title)}</caption>")
                parts.append("<tr>" + "".join(f"<th>{e(c)}</th>" for c in block.columns) + "</tr>")
                for row in block.rows:
                    cells = []
                    for c in row:
                        if isinstance(c, Cell) and c.matters:
                            cells.append(f"<td class=\"matters\" title=\"a difference that matters\">{e(c.text)} {MATTERS_MARK}</td>")
                        else:
                            cells.append(f"<td>{e(_text(c))}</td>")
                    parts.append("<tr>" + "".join(cells) + "</tr>")
                parts.append("</table>")
                if block.note:
                    parts.append(f"<p class=\"note\">{e(block.note)}</p>")
            elif isinstance(block, Paragraph):
                parts.append(f"<p class=\"flag\">{e(block.text)}</p>" if block.flag else f"<p>{e(block.text)}</p>")
            elif isinstance(block, Figure):
                data = base64.b64encode(block.png).decode("ascii")
                parts.append(f"<figure><img alt=\"{e(block.caption)}\" src=\"data:image/png;base64,{data}\">"
                             f"<figcaption>{e(block.caption)}</figcaption></figure>")
    parts.append("</body></html>")
    return "\n".join(parts) + "\n"


def _md_cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def markdown_document(doc: Document, figure_name: Any) -> str:
    """Markdown; ``figure_name(i, figure)`` gives the file name each figure is written to (beside it)."""
    lines = [f"# {doc.title}", ""]
    if doc.subtitle:
        lines += [doc.subtitle, ""]
    for flag in doc.flags:
        lines += [f"> **Partial report:** {flag}", ""]
    n = 0
    for section in doc.sections:
        lines += [f"## {section.heading}", ""]
        for block in section.blocks:
            if isinstance(block, Table):
                if block.title:
                    lines += [f"**{_md_cell(block.title)}**", ""]
                lines.append("| " + " | ".join(_md_cell(c) for c in block.columns) + " |")
                lines.append("|" + "---|" * len(block.columns))
                for row in block.rows:
                    lines.append("| " + " | ".join(
                        f"**{_md_cell(c.text)}** {MATTERS_MARK}" if isinstance(c, Cell) and c.matters else _md_cell(_text(c)) for c in row
                    ) + " |")
                lines.append("")
                if block.note:
                    lines += [f"_{block.note}_", ""]
            elif isinstance(block, Paragraph):
                lines += [(f"> **Note:** {block.text}" if block.flag else block.text), ""]
            elif isinstance(block, Figure):
                n += 1
                lines += [f"![{block.caption}]({figure_name(n, block)})", "", f"_{block.caption}_", ""]
    return "\n".join(lines) + "\n"


def write_document(doc: Document, out: Path) -> list[Path]:
    """Write the document as ``out`` (.html: self-contained; .md: PNGs beside it); the paths written."""
    out = Path(out)
    suffix = out.suffix.lower()
    if suffix not in (".html", ".htm", ".md", ".markdown"):
        raise BadInput(f"--out {out}: give a file name ending in .html (one self-contained file) or .md (PNGs beside it)")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        if suffix in (".html", ".htm"):
            out.write_text(html_document(doc), encoding="utf-8")
            return [out]
        written: list[Path] = []

        def figure_name(i: int, figure: Figure) -> str:
            name = f"{out.stem}-{i:02d}-{figure.slug}.png"
            (out.parent / name).write_bytes(figure.png)
            written.append(out.parent / name)
            return name

        out.write_text(markdown_document(doc, figure_name), encoding="utf-8")
        return [out, *written]
    except OSError as exc:
        raise BadInput(f"cannot write {out}: {exc.strerror}") from None


# -- runs -----------------------------------------------------------------------------------------------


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


# -- figures --------------------------------------------------------------------------------------------


def _png(fig: Any) -> bytes:
    import matplotlib.pyplot as plt

    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=100)
    plt.close(fig)
    return buffer.getvalue()


@dataclass
class Trace:
    label: str
    t: np.ndarray
    y: np.ndarray
    u: np.ndarray | None


def overlay_png(traces: list[Trace], reference: tuple[np.ndarray, np.ndarray] | None, title: str, y_unit: str,
                u_name: str, u_unit: str) -> bytes:
    """Reference and every trace's output above, every trace's command below, against time."""
    import cfdeploy.reporting.figures  # noqa: F401  (selects the Agg backend before pyplot)
    import matplotlib.pyplot as plt

    fig, (ax_y, ax_u) = plt.subplots(2, 1, sharex=True, figsize=(9, 6), height_ratios=(3, 2))
    if reference is not None:
        ax_y.step(reference[0], reference[1], where="post", color="k", ls="--", lw=1.2, label="reference")
    for i, trace in enumerate(traces):
        color = f"C{i % 10}"
        ax_y.plot(trace.t, trace.y, color=color, lw=1.4, label=trace.label)
        if trace.u is not None and np.isfinite(trace.u).any():
            ax_u.step(trace.t, trace.u, where="post", color=color, lw=1.0, label=trace.label)
    ax_y.set_ylabel(f"output [{y_unit}]")
    ax_y.set_title(title, fontsize=10)
    ax_y.grid(alpha=0.3)
    ax_y.legend(loc="best", fontsize=8)
    ax_u.set_ylabel(f"{u_name} [{u_unit}]")
    ax_u.set_xlabel("time [s]")
    ax_u.grid(alpha=0.3)
    fig.tight_layout()
    return _png(fig)


def _run_figure(run: RunData) -> Figure | None:
    if len(run.t) < 2:
        return None
    spec = PLANTS[run.plant].spec if run.plant in PLANTS else None
    y_unit = spec.output_unit if spec else "-"
    u_name, u_unit = (spec.input_name, spec.input_unit) if spec else ("u", "-")
    png = overlay_png([Trace("output", run.t, run.y, run.u if run.has_u else None)],
                      (run.t, run.r) if run.has_r else None, f"{run.label}: {run.path.name}", y_unit, u_name, u_unit)
    return Figure(png, f"{run.label}: reference, output and command ({u_name}, {u_unit}) against time", "run")


# -- tables ---------------------------------------------------------------------------------------------


def _group_row(group: str, width: int) -> list[Any]:
    """A row that heads a group of metrics (tracking, control signal, robustness)."""
    return [f"{group}:", *[""] * (width - 1)]


def _groups_rows(values: dict[str, list[Any]]) -> list[list[Any]]:
    rows = []
    width = 1 + len(next(iter(values.values())))
    for group, keys in METRIC_GROUPS.items():
        rows.append(_group_row(group, width))
        for key in keys:
            rows.append([key, *values[key]])
    return rows


def _margin_note(run: RunData) -> str:
    margins = run.metrics.get("margins")
    if isinstance(margins, dict) and margins.get("headline"):
        return f"GM_dB and DM_s: the {margins['headline']} margins of the simulated loop."
    if run.real:
        return "GM_dB and DM_s: a flight has no margin test (margins are measured in simulation)."
    return "GM_dB and DM_s: not computed for this run (--no-margins)."


def metrics_table(run: RunData) -> Table:
    overall = run.metrics.get("overall") or {}
    segments = run.metrics.get("segments") or []
    columns = ["metric", "overall"]
    if len(segments) > 1:
        columns += [f"step {i + 1}: {fmt(s.get('r_from'))} -> {fmt(s.get('r_to'))}" for i, s in enumerate(segments)]
    values = {key: [fmt(overall.get(key)), *([fmt(s.get(key)) for s in segments] if len(segments) > 1 else [])] for key in METRIC_KEYS}
    stable = run.metrics.get("stable")
    note = _margin_note(run) + (f" Stable: {fmt(stable)}." if stable is not None else "")
    return Table("metrics", columns, _groups_rows(values), note)


def _timing_rows(runs: list[RunData]) -> list[list[Any]]:
    def get(run: RunData, key: str, source: str = "timing") -> Any:
        where = run.timing if source == "timing" else (run.link or {})
        return where.get(key)

    def rate(run: RunData) -> str:
        nominal, effective = run.timing.get("rate_hz_nominal"), run.timing.get("rate_hz_effective")
        return f"{fmt(effective)} (aims for {fmt(nominal)})"

    events = lambda run: str(len([e for e in run.events if e.get("action") not in NORMAL_ACTIONS]))  # noqa: E731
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


def _events_table(run: RunData) -> Table | None:
    rows = [[fmt(e.get("t_s")), str(e.get("kind", "")), str(e.get("action", "")), str(e.get("reason", ""))] for e in run.events]
    if not rows:
        return None
    return Table(f"events: {run.label}", ["t, s", "kind", "action", "reason"], rows)


def _runs_table(runs: list[RunData]) -> Table:
    def created(run: RunData) -> str:
        return str(run.manifest.get("created_utc", "-"))

    rows = [
        ["directory", *[r.path.name for r in runs]],
        ["kind", *[r.kind for r in runs]],
        ["status", *[str(r.metrics.get("status") or r.manifest.get("status") or "-") for r in runs]],
        ["plant", *[r.plant for r in runs]],
        ["controller", *[r.controller for r in runs]],
        ["card sha256", *[str((r.manifest.get("controller") or {}).get("card_sha256") or "-")[:12] for r in runs]],
        ["scenario", *[r.scenario for r in runs]],
        ["profile", *[r.profile_text for r in runs]],
        ["created (UTC)", *[created(r) for r in runs]],
    ]
    if any(r.kind == "import" for r in runs):
        rows.append(["source", *[str((r.manifest.get("source") or {}).get("file", "-")) for r in runs]])
    return Table("", ["", *[r.label for r in runs]], rows)


# -- reports --------------------------------------------------------------------------------------------


def single_report(run: RunData) -> Document:
    doc = Document(f"Run report: {run.label}", subtitle=f"{run.path}", flags=list(run.notes))
    doc.sections.append(Section("Run", [_runs_table([run])]))
    if run.kind == "import":
        source = run.manifest.get("source") or {}
        doc.sections[-1].blocks.append(Paragraph("Imported: " + "; ".join(str(n) for n in source.get("notes", []))))
    blocks: list[Any] = []
    if run.metrics.get("overall"):
        blocks.append(metrics_table(run))
        scope = run.metrics.get("scope")
        if scope:
            blocks.append(Paragraph(f"Scope: {scope}."))
    else:
        blocks.append(Paragraph("No metrics: nothing of the profile was logged.", flag=True))
    doc.sections.append(Section("Metrics", blocks))
    figure = _run_figure(run)
    if figure is not None:
        doc.sections.append(Section("Plot", [figure]))
    timing = [Table("", ["", run.label], _timing_rows([run]), TIMING_NOTE)]
    events = _events_table(run)
    if events is not None:
        timing.append(events)
    doc.sections.append(Section("Timing integrity", timing))
    return doc


def _step_size(runs: list[RunData]) -> float:
    sizes = [abs(number(s.get("r_to")) - number(s.get("r_from")))
             for run in runs for s in (run.metrics.get("segments") or [])
             if number(s.get("r_to")) is not None and number(s.get("r_from")) is not None]
    return max(sizes) if sizes else 1.0


def _u_range(plant: str) -> float:
    spec = PLANTS[plant].spec if plant in PLANTS else None
    return float(spec.u_bounds[1] - spec.u_bounds[0]) if spec else 1.0


def _rel_text(rel: float | None) -> str:
    return "-" if rel is None else f"{rel * 100:+.4g} %"


def _diff_rows(key_label: str, key: str, a: Any, b: Any, tol: dict[str, float], judge: bool = True) -> list[Any]:
    """One row of a side-by-side table; ``judge`` False: a metric one of the runs cannot have (a flight's margins)."""
    d = metric_difference(key, a, b, tol)
    if not judge and (number(a) is None or number(b) is None):
        return [key_label, fmt(number(a)), fmt(number(b)), "-", "-", "not measured in flight"]
    return [key_label, fmt(number(a) if number(a) is not None else a), fmt(number(b) if number(b) is not None else b),
            Cell(fmt(d.abs) if d.abs is not None else ("-" if not d.matters else d.reason), d.matters),
            Cell(_rel_text(d.rel), d.matters), "yes" if d.matters else ""]


def _profiles_match(a: RunData, b: RunData) -> bool:
    pa, pb = a.profile_steps, b.profile_steps
    if len(pa) != len(pb):
        return False
    period = max(a.period_s, b.period_s)
    return all(abs(ta - tb) <= period + 1e-9 and abs(ra - rb) <= 1e-6 * max(1.0, abs(ra)) for (ta, ra), (tb, rb) in zip(pa, pb))


def max_lag_for(runs: list[RunData]) -> float:
    """The alignment's search range: a quarter of the shorter run, and under half its shortest step."""
    spans = [float(r.t[-1] - r.t[0]) for r in runs if len(r.t) > 1]
    lag = 0.25 * min(spans) if spans else 1.0
    for run in runs:
        steps = [t for t, _ in run.profile_steps]
        holds = np.diff([*steps, (run.manifest.get("profile") or {}).get("duration_s") or (steps[-1] if steps else 0)])
        holds = holds[holds > 0]
        if len(holds):
            lag = min(lag, 0.45 * float(np.min(holds)))
    return lag


def _first_moves(a: RunData, b: RunData) -> float | None:
    """B's 10 % time of its first step minus A's (both from their profile's start)."""
    times = []
    for run in (a, b):
        segments = run.metrics.get("segments") or []
        if not segments or not run.has_r:
            return None
        first = segments[0]
        r_from, r_to = number(first.get("r_from")), number(first.get("r_to"))
        if r_from is None or r_to is None:
            return None
        t = first_move_s(run.t, run.y, r_from, r_to)
        if t is None:
            return None
        times.append(t)
    return times[1] - times[0]


def comparison_report(a: RunData, b: RunData) -> Document:
    """Run B beside run A (A the reference: the simulation, where one of them is)."""
    doc = Document(f"{a.label} vs {b.label}", subtitle=f"A = {a.path}; B = {b.path}",
                   flags=[f"{r.label}: {n}" for r in (a, b) for n in r.notes])
    doc.sections.append(Section("Runs", [_runs_table([a, b])]))
    warnings = []
    if not _profiles_match(a, b):
        warnings.append(f"the profiles differ ({a.profile_text} vs {b.profile_text}): the step metrics are not like for like")
    hash_a = (a.manifest.get("controller") or {}).get("card_sha256")
    hash_b = (b.manifest.get("controller") or {}).get("card_sha256")
    if hash_a and hash_b and hash_a != hash_b:
        warnings.append(f"the controllers differ ({a.controller} vs {b.controller}: their model cards' hashes differ)")
    elif not (hash_a and hash_b):
        missing = " and ".join(x.label for x, h in ((a, hash_a), (b, hash_b)) if not h)
        warnings.append(f"{missing} has no model card hash (a log from elsewhere): that both ran the same controller "
                        f"({a.controller}, {b.controller}) cannot be checked")
    for w in warnings:
        doc.sections[-1].blocks.append(Paragraph(w, flag=True))

    tol = tolerances(_step_size([a, b]), max(a.period_s, b.period_s), _u_range(a.plant))
    oa, ob = a.metrics.get("overall") or {}, b.metrics.get("overall") or {}
    rows: list[list[Any]] = []
    for group, keys in METRIC_GROUPS.items():
        rows.append(_group_row(group, 6))
        for key in keys:
            judge = not (key in METRIC_GROUPS["robustness"] and (a.real or b.real))
            rows.append(_diff_rows(key, key, oa.get(key), ob.get(key), tol, judge))
    alignment: Alignment | None = None
    rms = None
    if len(a.t) > 3 and len(b.t) > 3:
        alignment = align_responses(a.t, a.y, b.t, b.y, max_lag_s=max_lag_for([a, b]))
        rms = aligned_rms(a.t, a.y, b.t, b.y, alignment.offset_s)
    rows.append(["stable", fmt(a.metrics.get("stable")), fmt(b.metrics.get("stable")),
                 Cell("-" if a.metrics.get("stable") == b.metrics.get("stable") else "differs",
                      a.metrics.get("stable") != b.metrics.get("stable")), "", ""])
    note = (f"B - A and (B - A) / |A|. A difference matters (marked {MATTERS_MARK}) when it is beyond the metric's "
            f"tolerance and, except for GM_dB, beyond 20 % of |A| (docs/reports.md): here t_r {tol['t_r']:.3g} s, "
            f"t_s {tol['t_s']:.3g} s, M_p and M_u 2 points, e_ss {tol['e_ss']:.3g}, u_max {tol['u_max']:.3g}, GM 3 dB, "
            f"DM {tol['DM_s']:.3g} s; the integrals by the 20 % alone.")
    blocks: list[Any] = [Table("overall", ["metric", f"A: {a.label}", f"B: {b.label}", "B - A", "relative", "matters"], rows, note)]
    sa, sb = a.metrics.get("segments") or [], b.metrics.get("segments") or []
    if len(sa) > 1 and len(sa) == len(sb):
        for i, (x, y) in enumerate(zip(sa, sb)):
            seg_rows = [_diff_rows(key, key, x.get(key), y.get(key), tol) for key in (*METRIC_GROUPS["tracking"], *METRIC_GROUPS["control signal"])]
            blocks.append(Table(f"step {i + 1}: {fmt(x.get('r_from'))} -> {fmt(x.get('r_to'))}",
                                ["metric", "A", "B", "B - A", "relative", "matters"], seg_rows))
    elif len(sa) != len(sb):
        blocks.append(Paragraph(f"The runs have {len(sa)} and {len(sb)} steps: only the overall metrics are compared.", flag=True))
    matters = [row[0] for row in rows if isinstance(row[3], Cell) and row[3].matters]
    doc.data["matters"] = matters
    summary = (f"Differences that matter: {', '.join(matters)}." if matters else "No difference matters by the thresholds of docs/reports.md.")
    blocks.insert(0, Paragraph(summary, flag=bool(matters)))
    doc.sections.append(Section("Metrics side by side", blocks))

    if alignment is not None:
        spec = PLANTS[a.plant].spec if a.plant in PLANTS else None
        y_unit = spec.output_unit if spec else "-"
        u_name, u_unit = (spec.input_name, spec.input_unit) if spec else ("u", "-")
        text = alignment.describe("A", "B")
        if rms is not None:
            text += f". After aligning, the outputs differ by {rms:.4g} {y_unit} RMS."
        moves = _first_moves(a, b)
        if moves is not None:
            text += (f" For comparison, B first gets 10 % of the way through its first step {moves:+.3f} s after A "
                     f"(a dead time where the two differ in shape).")
        shift = f"t {'-' if alignment.offset_s >= 0 else '+'} {abs(alignment.offset_s):.3f} s"
        traces = [Trace(f"A: {a.label}", a.t, a.y, a.u if a.has_u else None),
                  Trace(f"B: {b.label} ({shift})", b.t - alignment.offset_s, b.y, b.u if b.has_u else None)]
        png = overlay_png(traces, (a.t, a.r) if a.has_r else None, f"A and B aligned: B plotted at {shift}",
                          y_unit, u_name, u_unit)
        doc.sections.append(Section("Aligned in time", [
            Paragraph(text), Figure(png, f"reference, A and B (aligned) above; the commands ({u_name}, {u_unit}) below", "overlay"),
        ]))
        doc.data["alignment"] = {"offset_s": alignment.offset_s, "correlation": alignment.correlation,
                                 "max_lag_s": alignment.max_lag_s, "aligned_rms": rms, "text": text}

    timing = [Table("", ["", f"A: {a.label}", f"B: {b.label}"], _timing_rows([a, b]), TIMING_NOTE)]
    for run in (a, b):
        events = _events_table(run)
        if events is not None:
            timing.append(events)
    doc.sections.append(Section("Timing integrity", timing))
    diffs = manifest_differences(a.manifest, b.manifest)
    doc.sections.append(Section("What differs in the manifests", [
        Table("", ["field", "A", "B"], [list(d) for d in diffs]) if diffs else Paragraph("Nothing that says what ran differs.")
    ]))
    return doc


def several_report(runs: list[RunData]) -> Document:
    """One table, a column per run, and mean and spread for each set of runs that repeat one another."""
    doc = Document(f"{len(runs)} runs of the {runs[0].plant} plant", flags=[f"{r.label}: {n}" for r in runs for n in r.notes])
    doc.sections.append(Section("Runs", [_runs_table(runs)]))
    groups: dict[tuple, list[RunData]] = {}
    for run in runs:
        groups.setdefault(run.identity, []).append(run)
    repeats = [g for g in groups.values() if len(g) > 1]
    columns = ["metric", *[r.label for r in runs]]
    summaries: list[tuple[str, list[RunData]]] = []
    for group in repeats:
        name = f"{group[0].kind} {group[0].controller}: mean ± sd (n={len(group)})"
        columns.append(name)
        summaries.append((name, group))
    values: dict[str, list[Any]] = {}
    for key in METRIC_KEYS:
        row = [fmt((r.metrics.get("overall") or {}).get(key)) for r in runs]
        for _, group in summaries:
            row.append(spread((g.metrics.get("overall") or {}).get(key) for g in group).text())
        values[key] = row
    rows = _groups_rows(values)
    rows.append(["stable", *[fmt(r.metrics.get("stable")) for r in runs],
                 *[f"{sum(1 for g in group if g.metrics.get('stable'))}/{len(group)}" for _, group in summaries]])
    note = ("Runs repeat one another when they share kind (simulated or real), controller, scenario and profile; "
            "sd is the sample standard deviation; (k/n): the metric exists in k of the n runs.") if summaries else ""
    doc.sections.append(Section("Metrics", [Table("overall", columns, rows, note)]))
    spec = PLANTS[runs[0].plant].spec if runs[0].plant in PLANTS else None
    traces = [Trace(r.label, r.t, r.y, r.u if r.has_u else None) for r in runs if len(r.t) > 1]
    if traces:
        first = next(r for r in runs if len(r.t) > 1)
        png = overlay_png(traces, (first.t, first.r) if first.has_r else None, "every run (not aligned)",
                          spec.output_unit if spec else "-", spec.input_name if spec else "u", spec.input_unit if spec else "-")
        doc.sections.append(Section("Plot", [Figure(png, "the outputs and commands of every run", "runs")]))
    doc.sections.append(Section("Timing integrity", [Table("", ["", *[r.label for r in runs]], _timing_rows(runs), TIMING_NOTE)]))
    return doc


def order_for_comparison(runs: list[RunData]) -> list[RunData]:
    """A simulation first (the reference, A) when one run is simulated and the other real."""
    if len(runs) == 2 and runs[0].real and not runs[1].real:
        return [runs[1], runs[0]]
    return runs


def build_report(runs: list[RunData]) -> Document:
    if not runs:
        raise BadInput("give one or more run directories, or --import FILE.csv")
    if len(runs) == 1:
        return single_report(runs[0])
    if len(runs) == 2:
        a, b = order_for_comparison(runs)
        return comparison_report(a, b)
    return several_report(runs)


def default_report_path(runs: list[RunData], root: Path = Path("runs")) -> Path:
    stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%d-%H%M%S")
    label = "-vs-".join(r.label.replace(" ", "_").replace("#", "") for r in runs[:2]) + ("-and-more" if len(runs) > 2 else "")
    return root / "reports" / f"{stamp}-{label}.html"


__all__ = [
    "Cell", "Document", "Figure", "Paragraph", "RunData", "Section", "Spread", "Table", "build_report", "fmt",
    "html_document", "load_run", "load_runs", "markdown_document", "overlay_png", "print_document", "timing_integrity",
    "write_document",
]
