"""A run's metrics as the terminal shows them after ``cfdeploy sim`` and ``cfdeploy fly``."""

from __future__ import annotations

from rich.table import Table

from cfdeploy.analysis.metrics import METRIC_KEYS
from cfdeploy.record import Metrics
from cfdeploy.reporting.format import fmt


def metrics_table(metrics: Metrics, title: str) -> Table:
    """A measured run's metrics for the terminal: one row per metric, overall and per step."""
    table = Table(title=title, title_justify="left")
    table.add_column("metric")
    table.add_column("overall", justify="right")
    segments = metrics.segments
    for i, seg in enumerate(segments):
        table.add_column(f"step {i + 1}: {seg['r_from']:.3g}->{seg['r_to']:.3g}", justify="right")
    for key in METRIC_KEYS:
        table.add_row(key, fmt(metrics.overall.get(key)), *(fmt(seg.get(key)) for seg in segments))
    return table
