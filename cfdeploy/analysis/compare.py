"""Putting runs side by side: metric differences, time alignment, manifest differences, repeats.

Pure functions over numbers, arrays and dicts; ``cfdeploy.reporting.report`` builds
the tables and plots from them. docs/reports.md states every threshold.

Differences that matter
-----------------------
A difference between run A (the reference, e.g. the simulation) and run B
(e.g. the flight) *matters* when it is larger than the metric's absolute
tolerance and, for metrics judged relatively as well, larger than 20 % of
abs(A). The absolute tolerances follow the plant (its control period, its
step size, its actuator range), so one rule serves every plant:

    >>> tol = tolerances(step=1.0, period_s=0.01, u_range=0.4)
    >>> metric_difference("t_r", 1.00, 1.30, tol).matters   # +30 %, and 0.3 s > 2 periods
    True
    >>> metric_difference("M_u", 0.003, 0.07, tol).matters  # 2000 % of almost nothing
    False

Time alignment
--------------
``align_responses`` finds the time offset between two runs' responses by
cross-correlating the derivatives of their outputs (smoothed, on a common
uniform grid). Sign convention: ``offset_s > 0`` means B's response comes
``offset_s`` *later* than A's; B's time minus ``offset_s`` lines it up with A.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Iterable

import numpy as np

TRACKING = ("t_r", "M_p", "M_u", "t_s", "e_ss", "ISE", "ITAE")
CONTROL = ("IACE", "IACER", "u_max")
ROBUSTNESS = ("GM_dB", "DM_s")
METRIC_GROUPS = {"tracking": TRACKING, "control signal": CONTROL, "robustness": ROBUSTNESS}

REL_THRESHOLD = 0.20  # a relative difference beyond 20 % of abs(A) matters ...
# ... if it is also beyond the metric's absolute tolerance (see ``tolerances``).
RELATIVE = frozenset({"t_r", "t_s", "e_ss", "ISE", "ITAE", "IACE", "IACER", "u_max", "DM_s", "M_p", "M_u"})


def number(value: Any) -> float | None:
    """A metric value as a float: None stays None, the JSON string "inf" becomes infinity."""
    if value is None or isinstance(value, bool):
        return None
    if isinstance(value, str):
        try:
            return float(value)
        except ValueError:
            return None
    try:
        value = float(value)
    except (TypeError, ValueError):
        return None
    return None if math.isnan(value) else value


def tolerances(step: float, period_s: float, u_range: float) -> dict[str, float]:
    """The absolute tolerance of each metric for a plant (see docs/reports.md).

    ``step``: the largest reference step of the profile (output units);
    ``period_s``: the control period; ``u_range``: the actuator's range
    (high - low, command units).
    """
    step = abs(step) or 1.0
    return {
        "t_r": 2.0 * period_s,  # two control periods
        "t_s": 5.0 * period_s,
        "M_p": 2.0,  # percentage points
        "M_u": 2.0,
        "e_ss": 0.02 * step,  # the settling band
        "ISE": 1e-12,  # the integrals are judged relatively only
        "ITAE": 1e-12,
        "IACE": 1e-12,
        "IACER": 1e-12,
        "u_max": 0.05 * u_range,  # 5 % of the actuator's range
        "GM_dB": 3.0,  # dB, judged absolutely only
        "DM_s": period_s,  # one control period
    }


@dataclass(frozen=True)
class Difference:
    abs: float | None  # B - A
    rel: float | None  # (B - A) / abs(A)
    matters: bool
    reason: str  # why it matters (or why it could not be judged)


def metric_difference(key: str, a: Any, b: Any, tol: dict[str, float]) -> Difference:
    """B - A for one metric, and whether it matters (see the module's docstring)."""
    x, y = number(a), number(b)
    if x is None and y is None:
        return Difference(None, None, False, "")
    if x is None or y is None:
        # One run has the metric and the other has not: a step that settled in one run only, say.
        which = "B" if y is None else "A"
        return Difference(None, None, True, f"{which} has none")
    if math.isinf(x) or math.isinf(y):
        same = x == y
        return Difference(0.0 if same else None, None, not same, "" if same else "infinite in one run")
    delta = y - x
    rel = delta / abs(x) if x != 0 else (math.inf if delta != 0 else 0.0)
    limit = tol.get(key, 0.0)
    beyond_abs = abs(delta) > limit
    beyond_rel = abs(rel) > REL_THRESHOLD if key in RELATIVE else True
    matters = beyond_abs and beyond_rel
    reason = ""
    if matters:
        reason = f"beyond {limit:.3g}" + (f" and {REL_THRESHOLD:.0%}" if key in RELATIVE else "")
    return Difference(delta, rel if math.isfinite(rel) else None, matters, reason)


# -- time alignment ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Alignment:
    offset_s: float  # > 0: B's response comes later than A's
    correlation: float  # normalised peak of the cross-correlation (1: identical shapes)
    grid_s: float  # the resampling step
    max_lag_s: float  # the search range, +/-
    note: str

    def describe(self, a: str = "A", b: str = "B") -> str:
        if self.offset_s == 0.0:
            return f"{b} and {a} respond at the same time (offset 0 s, correlation {self.correlation:.2f}) {self.note}".strip()
        later = "later" if self.offset_s > 0 else "earlier"
        return (f"{b} responds {abs(self.offset_s):.3f} s {later} than {a} (offset {self.offset_s:+.3f} s: {b}'s time "
                f"minus the offset lines it up with {a}; cross-correlation of the output derivatives, peak "
                f"{self.correlation:.2f}, searched +/-{self.max_lag_s:.2f} s)")


def _smoothed_derivative(t: np.ndarray, y: np.ndarray, grid: np.ndarray, width: int) -> np.ndarray:
    """dy/dt of y resampled on ``grid``, after a centred moving average over ``width`` samples.

    Outside its own span y is held at its first and last values (np.interp
    does that), so its derivative there is zero.
    """
    values = np.interp(grid, t, y)
    if width > 1:
        padded = np.pad(values, (width // 2, width - 1 - width // 2), mode="edge")
        values = np.convolve(padded, np.ones(width) / width, mode="valid")
    return np.gradient(values, grid)


def align_responses(
    t_a: np.ndarray, y_a: np.ndarray, t_b: np.ndarray, y_b: np.ndarray, max_lag_s: float | None = None,
    smooth_s: float | None = None,
) -> Alignment:
    """The time offset of B's response against A's, by cross-correlation of the output derivatives.

    Both outputs are resampled on one uniform grid (the finer of the two
    median sampling periods) over the union of their spans, differentiated
    after a moving average of ``smooth_s`` (default: 3 grid steps, which
    tames a flight's sensor noise) and cross-correlated; the peak within
    +/- ``max_lag_s`` (default: a quarter of the shorter run) is refined to
    a fraction of a grid step by a parabola through its neighbours.
    """
    t_a, y_a, t_b, y_b = (np.asarray(v, dtype=float) for v in (t_a, y_a, t_b, y_b))
    keep_a, keep_b = np.isfinite(t_a) & np.isfinite(y_a), np.isfinite(t_b) & np.isfinite(y_b)
    t_a, y_a, t_b, y_b = t_a[keep_a], y_a[keep_a], t_b[keep_b], y_b[keep_b]
    if len(t_a) < 4 or len(t_b) < 4:
        return Alignment(0.0, 0.0, 0.0, 0.0, "(too few samples to align)")
    dt = float(min(np.median(np.diff(t_a)), np.median(np.diff(t_b))))
    if not dt > 0:
        return Alignment(0.0, 0.0, 0.0, 0.0, "(time stamps do not advance)")
    span = min(t_a[-1] - t_a[0], t_b[-1] - t_b[0])
    if max_lag_s is None:
        max_lag_s = 0.25 * span
    start, end = min(t_a[0], t_b[0]), max(t_a[-1], t_b[-1])
    n = int(math.floor((end - start) / dt)) + 1
    if n > 2_000_000:  # a pathological grid (one tiny period in a long log)
        dt = (end - start) / 2_000_000
        n = 2_000_001
    grid = start + dt * np.arange(n)
    width = max(1, int(round((smooth_s if smooth_s is not None else 3 * dt) / dt)))
    da = _smoothed_derivative(t_a, y_a, grid, width)
    db = _smoothed_derivative(t_b, y_b, grid, width)
    energy = math.sqrt(float(np.dot(da, da)) * float(np.dot(db, db)))
    if energy <= 0.0:
        return Alignment(0.0, 0.0, dt, max_lag_s, "(no transient in one of the outputs: nothing to align on)")
    from scipy.signal import correlate, correlation_lags

    corr = correlate(db, da, mode="full", method="auto")
    lags = correlation_lags(len(db), len(da), mode="full")
    window = np.abs(lags) * dt <= max_lag_s + 1e-12
    corr_w, lags_w = corr[window], lags[window]
    i = int(np.argmax(corr_w))
    shift = float(lags_w[i])
    if 0 < i < len(corr_w) - 1:
        c0, c1, c2 = corr_w[i - 1], corr_w[i], corr_w[i + 1]
        denom = c0 - 2.0 * c1 + c2
        if denom < 0:
            shift += 0.5 * (c0 - c2) / denom
    offset = shift * dt
    if abs(offset) < 1e-12:
        offset = 0.0
    return Alignment(float(offset), float(corr_w[i] / energy), dt, float(max_lag_s), "")


def first_move_s(t: np.ndarray, y: np.ndarray, r_from: float, r_to: float, fraction: float = 0.1) -> float | None:
    """When the output first gets ``fraction`` of the way from ``r_from`` to ``r_to`` (linear interpolation)."""
    t, y = np.asarray(t, dtype=float), np.asarray(y, dtype=float)
    step = r_to - r_from
    if len(t) < 2 or abs(step) < 1e-12:
        return None
    progress = (y - r_from) / step
    above = np.nonzero(progress >= fraction)[0]
    if above.size == 0:
        return None
    i = int(above[0])
    if i == 0:
        return float(t[0])
    p0, p1 = progress[i - 1], progress[i]
    return float(t[i - 1] + (fraction - p0) / (p1 - p0) * (t[i] - t[i - 1]))


def aligned_rms(t_a: np.ndarray, y_a: np.ndarray, t_b: np.ndarray, y_b: np.ndarray, offset_s: float) -> float | None:
    """RMS of B(t + offset) - A(t) over the time both cover, after the alignment."""
    t_a, y_a, t_b, y_b = (np.asarray(v, dtype=float) for v in (t_a, y_a, t_b, y_b))
    keep = np.isfinite(t_b) & np.isfinite(y_b)
    t_b, y_b = t_b[keep] - offset_s, y_b[keep]
    keep = np.isfinite(t_a) & np.isfinite(y_a)
    t_a, y_a = t_a[keep], y_a[keep]
    if len(t_b) < 2 or len(t_a) < 2:
        return None
    inside = (t_a >= t_b[0]) & (t_a <= t_b[-1])
    if inside.sum() < 2:
        return None
    diff = np.interp(t_a[inside], t_b, y_b) - y_a[inside]
    return float(np.sqrt(np.mean(diff**2)))


# -- manifests -----------------------------------------------------------------------------------------

# What a reader of a sim-to-real comparison wants to see differ, in this order.
MANIFEST_KEYS = (
    "kind", "status", "plant", "scenario", "controller", "profile", "loop", "calibration", "thrust_calibration",
    "source", "backend", "uri", "seed", "cfdeploy_version",
)
_LEAVE_OUT = {"controller.card", "backend.versions.python"}


def _flatten(value: Any, prefix: str, out: dict[str, Any]) -> None:
    if prefix in _LEAVE_OUT:
        return
    if isinstance(value, dict):
        for key, item in value.items():
            _flatten(item, f"{prefix}.{key}", out)
    else:
        out[prefix] = value


def _short(value: Any, width: int = 60) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.6g}"
    text = str(value) if not isinstance(value, (list, tuple)) else ", ".join(_short(v, width) for v in value)
    if isinstance(value, list) and value and isinstance(value[0], list):
        text = "; ".join(", ".join(_short(x) for x in v) for v in value)
    return text if len(text) <= width else text[: width - 3] + "..."


def manifest_differences(a: dict, b: dict) -> list[tuple[str, str, str]]:
    """(field, A's value, B's value) for every field that differs in the parts of the manifests that say what ran.

    A whole section that only one run has (a flight's calibration, an
    import's source) is one row, not one per field.
    """
    rows: list[tuple[str, str, str]] = []
    for key in MANIFEST_KEYS:
        in_a, in_b = key in a, key in b
        if not in_a and not in_b:
            continue
        if in_a != in_b:
            present = a.get(key) if in_a else b.get(key)
            summary = _section_summary(present)
            rows.append((key, summary if in_a else "-", "-" if in_a else summary))
            continue
        flat_a: dict[str, Any] = {}
        flat_b: dict[str, Any] = {}
        _flatten(a[key], key, flat_a)
        _flatten(b[key], key, flat_b)
        for field in [*flat_a, *[k for k in flat_b if k not in flat_a]]:
            va, vb = flat_a.get(field), flat_b.get(field)
            if not _same(va, vb):
                rows.append((field, _short(va), _short(vb)))
    return rows


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, (int, float)) and isinstance(b, (int, float)) and not isinstance(a, bool) and not isinstance(b, bool):
        return a == b or (math.isfinite(a) and math.isfinite(b) and abs(a - b) <= 1e-9 * max(abs(a), abs(b)))
    return a == b


def _section_summary(value: Any) -> str:
    if isinstance(value, dict):
        name = value.get("name") or value.get("file") or value.get("model")
        return f"{name} ({len(value)} fields)" if name else f"({len(value)} fields)"
    return _short(value)


# -- repeats -------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Spread:
    mean: float | None
    sd: float | None  # sample standard deviation (n - 1); None for fewer than two values
    n: int  # runs that have the metric
    of: int  # runs in all

    def text(self, fmt: str = "{:.4g}", sd_fmt: str = "{:.2g}") -> str:
        """``mean ± sd`` (the spread to 2 significant digits), and ``(k/n)`` when only k of n runs have it."""
        if self.mean is None:
            return "-"
        if math.isinf(self.mean):
            body = "inf"
        else:
            body = fmt.format(self.mean) + (f" ± {sd_fmt.format(self.sd)}" if self.sd is not None else "")
        return body + (f" ({self.n}/{self.of})" if self.n < self.of else "")


def spread(values: Iterable[Any]) -> Spread:
    """Mean and sample standard deviation of the values that exist (None: a step that never settled, say)."""
    values = list(values)
    present = [v for v in (number(x) for x in values) if v is not None]
    if not present:
        return Spread(None, None, 0, len(values))
    array = np.array(present)
    if np.isinf(array).any():
        return Spread(math.inf, None, len(present), len(values))
    sd = float(np.std(array, ddof=1)) if len(array) > 1 else None
    return Spread(float(np.mean(array)), sd, len(present), len(values))
