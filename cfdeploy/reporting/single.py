"""The report of one run: its metrics (per step for a multi-step profile), its plot, and its timing integrity."""

from __future__ import annotations

from typing import Any

from cfdeploy.record.run_data import RunData
from cfdeploy.reporting.document import Document, Figure, Paragraph, Section, Table
from cfdeploy.reporting.figures import Trace, overlay_png
from cfdeploy.reporting.hover import takeoff_paragraphs
from cfdeploy.reporting.tables import TIMING_NOTE, events_table, metrics_table, runs_table, timing_rows
from sim.plants import PLANTS


def single_report(run: RunData) -> Document:
    """One run: what it is, its metrics, its plot, its timing integrity and its events."""
    doc = Document(f"Run report: {run.label}", subtitle=f"{run.path}", flags=list(run.notes))
    doc.sections.append(Section("Run", [runs_table([run])]))
    if run.kind == "import":
        source = run.manifest.sections.get("source") or {}
        doc.sections[-1].blocks.append(Paragraph("Imported: " + "; ".join(str(n) for n in source.get("notes", []))))
    doc.sections[-1].blocks.extend(takeoff_paragraphs([run]))
    blocks: list[Any] = []
    if run.metrics.overall:
        blocks.append(metrics_table(run))
        scope = run.metrics.sections.get("scope")
        if scope:
            blocks.append(Paragraph(f"Scope: {scope}."))
    else:
        blocks.append(Paragraph("No metrics: nothing of the profile was logged.", flag=True))
    doc.sections.append(Section("Metrics", blocks))
    figure = _run_figure(run)
    if figure is not None:
        doc.sections.append(Section("Plot", [figure]))
    timing = [Table("", ["", run.label], timing_rows([run]), TIMING_NOTE)]
    events = events_table(run)
    if events is not None:
        timing.append(events)
    doc.sections.append(Section("Timing integrity", timing))
    return doc


def _run_figure(run: RunData) -> Figure | None:
    """The run's reference, output and command against time (None when it logged under two rows)."""
    if len(run.t) < 2:
        return None
    spec = PLANTS[run.plant].spec if run.plant in PLANTS else None
    y_unit = spec.output_unit if spec else "-"
    u_name, u_unit = (spec.input_name, spec.input_unit) if spec else ("u", "-")
    png = overlay_png([Trace("output", run.t, run.y, run.u if run.has_u else None)],
                      (run.t, run.r) if run.has_r else None, f"{run.label}: {run.path.name}", y_unit, u_name, u_unit)
    return Figure(png, f"{run.label}: reference, output and command ({u_name}, {u_unit}) against time", "run")
