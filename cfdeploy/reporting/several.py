"""Three or more runs: one table with a column per run, and mean and spread over the runs that repeat one another."""

from __future__ import annotations

from typing import Any

from cfdeploy.analysis.compare import spread
from cfdeploy.analysis.metrics import METRIC_KEYS
from cfdeploy.record.run_data import RunData
from cfdeploy.reporting.document import Document, Figure, Section, Table
from cfdeploy.reporting.figures import Trace, overlay_png
from cfdeploy.reporting.format import fmt
from cfdeploy.reporting.tables import TIMING_NOTE, groups_rows, runs_table, timing_rows
from sim.plants import PLANTS


def several_report(runs: list[RunData]) -> Document:
    """One table, a column per run, and mean and spread for each set of runs that repeat one another."""
    doc = Document(f"{len(runs)} runs of the {runs[0].plant} plant", flags=[f"{r.label}: {n}" for r in runs for n in r.notes])
    doc.sections.append(Section("Runs", [runs_table(runs)]))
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
        row = [fmt((r.metrics.overall or {}).get(key)) for r in runs]
        for _, group in summaries:
            row.append(spread((g.metrics.overall or {}).get(key) for g in group).text())
        values[key] = row
    rows = groups_rows(values)
    rows.append(["stable", *[fmt(r.metrics.stable) for r in runs],
                 *[f"{sum(1 for g in group if g.metrics.stable)}/{len(group)}" for _, group in summaries]])
    rows.append(["response", *[r.metrics.response for r in runs],
                 *[f"{sum(1 for g in group if g.metrics.response == 'settled')}/{len(group)} settled" for _, group in summaries]])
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
    doc.sections.append(Section("Timing integrity", [Table("", ["", *[r.label for r in runs]], timing_rows(runs), TIMING_NOTE)]))
    return doc
