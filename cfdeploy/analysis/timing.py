"""How well a loop kept time: percentiles of its lateness, period and compute time, and a log's timing integrity.

Pure functions over arrays (milliseconds in, milliseconds out). One
percentile rule everywhere: non-finite values are left out, and an empty
array has no percentile (None).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np


def percentile(values: np.ndarray | None, q: float) -> float | None:
    """The q-th percentile of the finite values; None when there are none."""
    if values is None:
        return None
    values = np.asarray(values, dtype=float)
    values = values[np.isfinite(values)]
    return float(np.percentile(values, q)) if len(values) else None


def finite_max(values: np.ndarray | None) -> float | None:
    if values is None:
        return None
    values = np.asarray(values, dtype=float)
    return float(np.max(values[np.isfinite(values)])) if np.isfinite(values).any() else None


def loop_timing(t_s: np.ndarray, late_ms: np.ndarray, compute_ms: np.ndarray, overruns: int, overrun_policy: str,
                rate_hz: float, late_max: bool = True) -> dict[str, Any]:
    """metrics.json's "timing": ticks, the period's, lateness's and compute time's p50 and p99 (ms), overruns.

    ``rate_hz`` stands in for the period of a run of one tick. ``late_max``
    adds the largest lateness (a simulation records it; a flight does not).
    """
    period_ms = np.diff(t_s) * 1e3 if len(t_s) > 1 else np.array([1e3 / rate_hz])
    figures: dict[str, Any] = {"ticks": int(len(t_s))}
    figures.update({"late_ms_p50": percentile(late_ms, 50), "late_ms_p99": percentile(late_ms, 99)})
    if late_max:
        figures["late_ms_max"] = finite_max(late_ms)
    figures.update({
        "period_ms_p50": percentile(period_ms, 50), "period_ms_p99": percentile(period_ms, 99),
        "compute_ms_p50": percentile(compute_ms, 50), "compute_ms_p99": percentile(compute_ms, 99),
        "overruns": overruns, "overrun_policy": overrun_policy,
    })
    return figures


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
        "period_ms_p50": percentile(period_ms, 50), "period_ms_p99": percentile(period_ms, 99), "period_ms_max": float(np.max(period_ms)),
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
        out.update({"late_ms_p50": percentile(late_ms, 50), "late_ms_p99": percentile(late_ms, 99),
                    "late_ms_max": float(np.nanmax(late_ms)) if np.isfinite(late_ms).any() else None})
    if age_ms is not None:
        out.update({"telemetry_age_ms_p50": percentile(age_ms, 50), "telemetry_age_ms_p99": percentile(age_ms, 99)})
    return out
