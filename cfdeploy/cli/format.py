"""What the commands share on the way in and out: option parsers and the terminal metrics table."""

from __future__ import annotations

from rich.table import Table

from cfdeploy.analysis.metrics import METRIC_KEYS
from cfdeploy.reporting.format import fmt
from cfdeploy.runtime.errors import BadInput


def parse_floats(text: str | None, option: str) -> list[float] | None:
    """``1,2;3`` as [1.0, 2.0, 3.0] (None stays None); a bad number is a BadInput naming ``option``."""
    if text is None:
        return None
    try:
        return [float(v) for v in text.replace(";", ",").split(",") if v.strip()]
    except ValueError:
        raise BadInput(f"{option} must be a comma-separated list of numbers, not {text!r}") from None


def parse_scales(items: list[str]) -> dict[str, float]:
    """Repeated ``--scale PARAMETER=FACTOR`` as {parameter: factor}."""
    scales = {}
    for item in items:
        name, sep, value = item.partition("=")
        try:
            if not sep or not name.strip():
                raise ValueError
            scales[name.strip()] = float(value)
        except ValueError:
            raise BadInput(f"--scale takes PARAMETER=FACTOR (e.g. m=1.2), not {item!r}") from None
    return scales


def metrics_table(metrics: dict, title: str) -> Table:
    """A run's metrics for the terminal: one row per metric, overall and per step."""
    table = Table(title=title, title_justify="left")
    table.add_column("metric")
    table.add_column("overall", justify="right")
    segments = metrics.get("segments", [])
    for i, seg in enumerate(segments):
        table.add_column(f"step {i + 1}: {seg['r_from']:.3g}->{seg['r_to']:.3g}", justify="right")
    for key in METRIC_KEYS:
        table.add_row(key, fmt(metrics["overall"].get(key)), *(fmt(seg.get(key)) for seg in segments))
    return table
