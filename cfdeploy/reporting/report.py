"""Reports: one run, a simulation beside a flight, or several runs, in the terminal, as HTML or as Markdown.

``build_report`` picks the report the runs make and returns a ``Document``;
the parts live beside it in ``cfdeploy.reporting``:

- the runs come from ``cfdeploy.record.run_data`` (``load_run``/``load_runs``:
  the profile part of the log, its typed metrics, its timing integrity and
  its events), each read once;
- ``single``: one run: its metrics (tracking, control signal, robustness; per
  step for a multi-step profile), its plot, and its timing integrity;
- ``comparison``: two runs (a simulation and a flight, say): every metric side
  by side with the absolute and relative difference, the differences that
  matter marked (``cfdeploy.analysis.compare``), the two aligned in time by
  cross-correlation with the offset stated, overlay plots, and what differs in
  the manifests;
- ``several``: three or more: one table with a column per run, and mean and
  spread over the runs that repeat one another (same kind, controller,
  scenario, profile);
- ``tables``: the run tables they share; ``figures``: the overlay plots;
- ``document``: the document (sections of tables, paragraphs and figures),
  which ``terminal`` (``print_document``), ``html`` (``html_document``) and
  ``markdown`` (``markdown_document``) render and ``writer``
  (``write_document``) writes. The benchmark (``cfdeploy.study.bench``) writes
  its tables through the same document.

The names callers import from this module are re-exported here.
"""

from __future__ import annotations

import datetime as _dt
from pathlib import Path

from cfdeploy.analysis.compare import Spread
from cfdeploy.record.run_data import RunData, load_run, load_runs
from cfdeploy.reporting.comparison import comparison_report
from cfdeploy.reporting.document import Cell, Document, Figure, Paragraph, Section, Table
from cfdeploy.reporting.figures import Trace, overlay_png
from cfdeploy.reporting.format import fmt
from cfdeploy.reporting.html import html_document
from cfdeploy.reporting.markdown import markdown_document
from cfdeploy.reporting.several import several_report
from cfdeploy.reporting.single import OptimumBeside, single_report
from cfdeploy.reporting.terminal import print_document
from cfdeploy.reporting.writer import write_document
from cfdeploy.runtime.errors import BadInput


def order_for_comparison(runs: list[RunData]) -> list[RunData]:
    """A simulation first (the reference, A) when one run is simulated and the other real."""
    if len(runs) == 2 and runs[0].real and not runs[1].real:
        return [runs[1], runs[0]]
    return runs


def build_report(runs: list[RunData], optimum: OptimumBeside | None = None) -> Document:
    """The report the runs make: one run's, two side by side (A the simulation, where one is), or several.

    ``optimum``: one run's test's optimum (J* and its response), computed by the caller: drawn beside it.
    """
    if not runs:
        raise BadInput("give one or more run directories, or --import FILE.csv")
    if len(runs) == 1:
        return single_report(runs[0], optimum)
    if len(runs) == 2:
        a, b = order_for_comparison(runs)
        return comparison_report(a, b)
    return several_report(runs)


def default_report_path(runs: list[RunData], root: Path = Path("runs")) -> Path:
    """Where a report goes when no --out is given: ``root/reports/<UTC time>-<runs>.html``."""
    stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%d-%H%M%S")
    label = "-vs-".join(r.label.replace(" ", "_").replace("#", "") for r in runs[:2]) + ("-and-more" if len(runs) > 2 else "")
    return root / "reports" / f"{stamp}-{label}.html"


__all__ = [
    "Cell", "Document", "Figure", "OptimumBeside", "Paragraph", "RunData", "Section", "Spread", "Table", "Trace", "build_report",
    "comparison_report", "default_report_path", "fmt", "html_document", "load_run", "load_runs", "markdown_document",
    "order_for_comparison", "overlay_png", "print_document", "several_report", "single_report",
    "write_document",
]
