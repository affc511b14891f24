"""The report of one run: its metrics (per step for a multi-step profile), its plot, and its timing integrity."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from cfdeploy.record.run_data import RunData
from cfdeploy.reporting.assurance import assurance_paragraphs, recovery_spans
from cfdeploy.reporting.document import Document, Figure, Paragraph, Section, Table
from cfdeploy.reporting.figures import Trace, overlay_png
from cfdeploy.reporting.format import fmt
from cfdeploy.reporting.hover import takeoff_paragraphs
from cfdeploy.reporting.tables import TIMING_NOTE, events_table, metrics_table, runs_table, timing_rows
from sim.plants import PLANTS


@dataclass(frozen=True)
class OptimumBeside:
    """The optimum of the run's test, handed in by the caller (the criteria compute it; the report only draws it): the
    run's J (training cost), J*, and the optimal response (t in s, y and u in the plant's units)."""

    J: float
    J_star: float
    t: np.ndarray
    y: np.ndarray
    u: np.ndarray
    M_p: float | None = None  # the optimal response's, % of the step
    t_s: float | None = None  # s

    @property
    def ratio(self) -> float | None:
        return self.J / self.J_star if self.J_star > 0 else None

    def text(self) -> str:
        return (f"J (training cost) {fmt(self.J)}, J/J* {fmt(self.ratio)}: J* = {fmt(self.J_star)} is the lowest J any input "
                f"within the plant's bounds achieves on this test (its response, dashed in the plot: M_p {fmt(self.M_p)} %, "
                f"t_s {fmt(self.t_s)} s; docs/optimum.md).")


def single_report(run: RunData, optimum: OptimumBeside | None = None) -> Document:
    """One run: what it is, its metrics (with J and J/J* where ``optimum`` is given), its plot (the optimal response
    dashed beside it), its timing integrity and its events."""
    doc = Document(f"Run report: {run.label}", subtitle=f"{run.path}", flags=list(run.notes))
    doc.sections.append(Section("Run", [runs_table([run])]))
    if run.kind == "import":
        source = run.manifest.sections.get("source") or {}
        doc.sections[-1].blocks.append(Paragraph("Imported: " + "; ".join(str(n) for n in source.get("notes", []))))
    doc.sections[-1].blocks.extend(takeoff_paragraphs([run]))
    doc.sections[-1].blocks.extend(assurance_paragraphs([run]))
    blocks: list[Any] = []
    if run.metrics.overall:
        blocks.append(metrics_table(run))
        scope = run.metrics.sections.get("scope")
        if scope:
            blocks.append(Paragraph(f"Scope: {scope}."))
        if optimum is not None:
            blocks.append(Paragraph(optimum.text()))
    else:
        blocks.append(Paragraph("No metrics: nothing of the profile was logged.", flag=True))
    doc.sections.append(Section("Metrics", blocks))
    figure = _run_figure(run, optimum)
    if figure is not None:
        doc.sections.append(Section("Plot", [figure]))
    timing = [Table("", ["", run.label], timing_rows([run]), TIMING_NOTE)]
    events = events_table(run)
    if events is not None:
        timing.append(events)
    doc.sections.append(Section("Timing integrity", timing))
    return doc


def _run_figure(run: RunData, optimum: OptimumBeside | None = None) -> Figure | None:
    """The run's reference, output and command against time, the optimal response dashed beside them (None when it
    logged under two rows)."""
    if len(run.t) < 2:
        return None
    spec = PLANTS[run.plant].spec if run.plant in PLANTS else None
    y_unit = spec.output_unit if spec else "-"
    u_name, u_unit = (spec.input_name, spec.input_unit) if spec else ("u", "-")
    traces = [Trace("output", run.t, run.y, run.u if run.has_u else None)]
    if optimum is not None:
        traces.append(Trace("optimum (J*)", optimum.t, optimum.y, optimum.u, dashed=True))
    png = overlay_png(traces, (run.t, run.r) if run.has_r else None, f"{run.label}: {run.path.name}", y_unit, u_name, u_unit,
                      spans=recovery_spans(run.t, run.ctl))
    return Figure(png, f"{run.label}: reference, output and command ({u_name}, {u_unit}) against time", "run")
