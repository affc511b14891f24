"""Plots people would rather look at than tables: reference, output and command against time.

``plot_run`` draws one run's plot to a file; ``overlay_png`` draws several traces on
one figure, as PNG bytes for a report.
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure


def _two_panels() -> tuple[Figure, Any, Any]:
    """A figure with the output above and the command below, drawn by Agg (no screen, and not pyplot's stack)."""
    fig = Figure(figsize=(9, 6))
    FigureCanvasAgg(fig)
    ax_y, ax_u = fig.subplots(2, 1, sharex=True, height_ratios=(3, 2))
    return fig, ax_y, ax_u


def plot_run(
    path: Path,
    t: np.ndarray,
    r: np.ndarray,
    y: np.ndarray,
    u: np.ndarray,
    y_unit: str,
    u_name: str,
    u_unit: str,
    title: str,
    y_meas: np.ndarray | None = None,
    u_bounds: tuple[float, float] | None = None,
    events: list[dict] | None = None,
) -> None:
    fig, ax_y, ax_u = _two_panels()
    if y_meas is not None and not np.allclose(y_meas, y):
        ax_y.plot(t, y_meas, color="0.75", lw=0.8, label="measured")
    ax_y.step(t, r, where="post", color="k", ls="--", lw=1.2, label="reference")
    ax_y.plot(t, y, color="C0", lw=1.6, label="output")
    ax_y.set_ylabel(f"output [{y_unit}]")
    ax_y.set_title(title)
    ax_y.grid(alpha=0.3)
    ax_u.step(t, u, where="post", color="C1", lw=1.2, label=u_name)
    if u_bounds is not None:
        for bound in u_bounds:
            ax_u.axhline(bound, color="C3", lw=0.8, ls=":")
    ax_u.set_ylabel(f"{u_name} [{u_unit}]")
    ax_u.set_xlabel("time [s]")
    ax_u.grid(alpha=0.3)
    for event in events or []:
        for ax in (ax_y, ax_u):
            ax.axvline(event["t_s"], color="C3", lw=1.0)
        ax_y.annotate(event["kind"], (event["t_s"], 0.95), xycoords=("data", "axes fraction"), color="C3", fontsize=8)
    ax_y.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


@dataclass
class Trace:
    label: str
    t: np.ndarray
    y: np.ndarray
    u: np.ndarray | None
    dashed: bool = False  # drawn dashed, in red: a response beside the run's (the optimum's), not a run


def overlay_png(traces: list[Trace], reference: tuple[np.ndarray, np.ndarray] | None, title: str, y_unit: str,
                u_name: str, u_unit: str, spans: list[tuple[float, float]] | None = None) -> bytes:
    """Reference and every trace's output above, every trace's command below, against time; ``spans`` shaded (the
    ticks a recovery controller flew)."""
    fig, ax_y, ax_u = _two_panels()
    for i, (t0, t1) in enumerate(spans or []):
        for ax in (ax_y, ax_u):
            ax.axvspan(t0, t1, color="C2", alpha=0.15, lw=0, label="recovery in control" if i == 0 and ax is ax_y else None)
    if reference is not None:
        ax_y.step(reference[0], reference[1], where="post", color="k", ls="--", lw=1.2, label="reference")
    runs = 0
    for trace in traces:
        color, style = ("C3", "--") if trace.dashed else (f"C{runs % 10}", "-")
        runs += not trace.dashed
        ax_y.plot(trace.t, trace.y, color=color, ls=style, lw=1.4, label=trace.label)
        if trace.u is not None and np.isfinite(trace.u).any():
            ax_u.step(trace.t, trace.u, where="post", color=color, ls=style, lw=1.0, label=trace.label)
    ax_y.set_ylabel(f"output [{y_unit}]")
    ax_y.set_title(title, fontsize=10)
    ax_y.grid(alpha=0.3)
    ax_y.legend(loc="best", fontsize=8)
    ax_u.set_ylabel(f"{u_name} [{u_unit}]")
    ax_u.set_xlabel("time [s]")
    ax_u.grid(alpha=0.3)
    if any(trace.dashed for trace in traces):
        ax_u.legend(loc="best", fontsize=8)
    fig.tight_layout()
    return _png(fig)


def _png(fig: Any) -> bytes:
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=100)
    return buffer.getvalue()
