"""The control metrics of the benchmark: one module for simulated and real runs alike.

Pure functions over arrays (time in s, reference and output in the output's
unit, command in the actuator's unit). A run is split into segments at every
change of the reference; each segment is a step from ``r_from`` (the output
at the start of the run, or the previous reference) to ``r_to``. A caller
that knows where the first step really began (a flight: the floor, where its
take-off began, before the profile's first sample) gives it as ``first_from``.

    >>> import numpy as np
    >>> t = np.linspace(0.0, 10.0, 10001)
    >>> info = step_info(t, 1.0 - np.exp(-t), 0.0, 1.0)
    >>> round(info["t_r"], 3)  # tau ln 9
    2.197

Definitions (per segment, time measured from the segment's start):

- ``t_r``: rise time, from 10 % to 90 % of the step (linear interpolation
  between samples); None if the output never gets there.
- ``M_p``: overshoot beyond ``r_to``, percent of the step size.
- ``M_u``: undershoot, the largest move the wrong way from ``r_from``, percent.
- ``t_s``: settling time, the last entry into the band of 2 % of the step
  around the reference (not around the final value); None if the output is
  outside the band at the end of the segment.
- ``e_ss``: steady-state error, abs(r_to - mean of y over the last 10 % of
  the segment).
- ``ISE`` = integral of e^2 dt, ``ITAE`` = integral of t abs(e) dt
  (trapezoidal rule; e = r - y, each step's reference held up to the next
  step's first sample, so a step's integrals hold none of the next one's error).
- ``IACE`` = integral of abs(u) dt (the command is held between ticks, so the
  rectangle rule is exact), ``IACER`` = integral of abs(du/dt) dt = sum of
  abs(du) between ticks, ``u_max`` = max abs(u).

Over the whole run ("overall"): ISE, IACE, IACER and u_max over all samples,
ITAE with t from the start of the run; t_r, M_p, M_u and t_s are the worst
over the segments (None if any segment has none); e_ss is the last
segment's. GM_dB and DM_s are properties of the loop, not of a segment: they
come from ``cfdeploy.analysis.margins`` and stand under "overall" only.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

METRIC_KEYS = ("t_r", "M_p", "M_u", "t_s", "e_ss", "ISE", "ITAE", "IACE", "IACER", "u_max", "GM_dB", "DM_s")
SETTLING_BAND = 0.02
STEADY_TAIL = 0.10
MIN_STEP = 1e-9


def _crossing_time(t: np.ndarray, x: np.ndarray, level: float) -> float | None:
    """First time ``x`` reaches ``level`` from below, linearly interpolated."""
    above = np.nonzero(x >= level)[0]
    if above.size == 0:
        return None
    i = int(above[0])
    if i == 0:
        return float(t[0])
    x0, x1 = x[i - 1], x[i]
    frac = (level - x0) / (x1 - x0) if x1 != x0 else 1.0
    return float(t[i - 1] + frac * (t[i] - t[i - 1]))


def step_info(t: np.ndarray, y: np.ndarray, r_from: float, r_to: float, band: float = SETTLING_BAND) -> dict[str, Any]:
    """Tracking metrics of one step from ``r_from`` to ``r_to`` (times relative to ``t[0]``).

    Returns t_r, M_p, M_u, t_s, e_ss and ``settled``; the step metrics are
    None for a step of (almost) zero size.
    """
    t = np.asarray(t, dtype=float)
    y = np.asarray(y, dtype=float)
    tail = y[int(math.floor(len(y) * (1.0 - STEADY_TAIL))):] if len(y) > 1 else y
    e_ss = float(abs(r_to - np.mean(tail)))
    step = r_to - r_from
    if abs(step) < MIN_STEP:
        return {"t_r": None, "M_p": None, "M_u": None, "t_s": None, "e_ss": e_ss, "settled": None}
    tau = t - t[0]
    sign = 1.0 if step > 0 else -1.0
    progress = (y - r_from) * sign / abs(step)  # 0 at the start, 1 at the reference
    t10 = _crossing_time(tau, progress, 0.1)
    t90 = _crossing_time(tau, progress, 0.9)
    t_r = t90 - t10 if t10 is not None and t90 is not None else None
    M_p = float(max(0.0, np.max(progress) - 1.0) * 100.0)
    M_u = float(max(0.0, -np.min(progress)) * 100.0)
    error = r_to - y
    limit = band * abs(step)
    outside = np.nonzero(np.abs(error) > limit)[0]
    if outside.size == 0:
        t_s: float | None = 0.0
    elif outside[-1] == len(y) - 1:
        t_s = None
    else:
        j = int(outside[-1])
        edge = math.copysign(limit, error[j])
        e0, e1 = error[j], error[j + 1]
        frac = (e0 - edge) / (e0 - e1) if e0 != e1 else 1.0
        t_s = float(tau[j] + frac * (tau[j + 1] - tau[j]))
    return {"t_r": t_r, "M_p": M_p, "M_u": M_u, "t_s": t_s, "e_ss": e_ss, "settled": t_s is not None}


def _trapezoid(t: np.ndarray, f: np.ndarray) -> float:
    if len(t) < 2:
        return 0.0
    return float(np.sum(0.5 * (f[1:] + f[:-1]) * np.diff(t)))


def _held(t: np.ndarray, period_s: float) -> np.ndarray:
    """How long each sample's command was held (the last one for one period)."""
    if len(t) == 0:
        return np.zeros(0)
    return np.append(np.diff(t), period_s)


def segment_bounds(r: np.ndarray) -> list[tuple[int, int]]:
    """Index ranges [start, end) of constant reference."""
    r = np.asarray(r, dtype=float)
    if len(r) == 0:
        return []
    changes = np.nonzero(np.abs(np.diff(r)) > MIN_STEP)[0] + 1
    starts = [0, *changes.tolist()]
    ends = [*changes.tolist(), len(r)]
    return list(zip(starts, ends))


def oscillation_growing(t: np.ndarray, e: np.ndarray, floor: float) -> bool:
    """True when the error's peak-to-peak swing does not shrink over the last half.

    Compares the last quarter with the quarter before it. A constant offset
    has no swing and is not growth; a swing smaller than ``floor`` is ignored.
    """
    n = len(e)
    if n < 8:
        return False
    q = n // 4
    last = np.ptp(e[n - q:])
    before = np.ptp(e[n - 2 * q: n - q])
    return bool(last > floor and last >= 0.995 * before)


def lost_stability(e: np.ndarray, size: float) -> str | None:
    """Whether a segment's error shows the loop losing stability, and how: "growing" or "sustained", else None.

    The error's peak-to-peak swing over each quarter of the segment is set
    against the first quarter's, which holds the step's own transient (or
    ``size``, the step, where that is larger). The loop has lost stability
    when, after the first quarter, the swing never falls below half of it
    (a sustained oscillation: a limit cycle) or when it ends at least as wide
    as the step's own and still widening (a growing one). A swing that dies
    down and comes back smaller than the step made it (measurement noise, a
    late disturbance being recovered from) is a bounded response: the loop
    is stable, even where it does not settle in the band. A swing under 2 %
    of the step is never a loss of stability.
    """
    n = len(e)
    if n < 8:
        return None
    q = n // 4
    swing = [float(np.ptp(e[k * q:(k + 1) * q] if k < 3 else e[3 * q:])) for k in range(4)]
    reference = max(swing[0], abs(size))
    if swing[3] <= SETTLING_BAND * abs(size):
        return None
    if swing[3] >= reference and swing[3] >= swing[2]:
        return "growing"
    if min(swing[1:]) >= 0.5 * reference:
        return "sustained"
    return None


RESPONSES = ("settled", "not settled", "unstable", "fault", "interrupted")


def response_label(status: str | None, stable: bool | None, settled: bool | None) -> str:
    """What a run's loop did, in one word or two: settled, not settled, unstable, fault or interrupted.

    "unstable": it diverged past the plant's bound, or its error kept
    swinging (``lost_stability``). "not settled": the loop is stable (its
    response stays bounded and does not grow) but some step ends outside the
    band of 2 % around its reference, e.g. held out of it by measurement
    noise. A run measured before ``settled`` was recorded reads "-" for it.
    """
    if status == "fault":
        return "fault"
    if status == "unstable" or stable is False:
        return "unstable"
    if status == "interrupted":
        return "interrupted"
    if stable is None or settled is None:
        return "-"
    return "settled" if settled else "not settled"


def all_settled(segments: list[dict[str, Any]]) -> bool:
    """Every step of non-zero size settled (has a t_s) within its segment."""
    return all(s.get("t_s") is not None for s in segments if s.get("r_from") != s.get("r_to"))


def takeoff_floor(phase: np.ndarray, y: np.ndarray, takeoff_code: float | tuple[float, ...]) -> float | None:
    """Where a flight's take-off began: y at its first row (``phase`` one of ``takeoff_code``: LIFTOFF's and
    TAKEOFF's codes, or TAKEOFF's alone in a log from before LIFTOFF) with a finite y.

    A flight's first step is measured from there (``run_metrics``' ``first_from``);
    None where no such row has a finite y (a flight that never took off).
    """
    phase, y = np.asarray(phase, dtype=float), np.asarray(y, dtype=float)
    codes = np.atleast_1d(np.asarray(takeoff_code, dtype=float))
    rows = np.nonzero(np.isin(phase, codes) & np.isfinite(y))[0]
    return float(y[rows[0]]) if rows.size else None


FLOOR_SCOPE = "step 1 from the floor where the take-off began (its z at the take-off's first row)"
HANDOVER_SCOPE = "step 1 from where the profile began (no take-off with an altitude was logged)"


def profile_phase_metrics(t: np.ndarray, phase: np.ndarray, r: np.ndarray, y: np.ndarray, u: np.ndarray, flying_code: float,
                          takeoff_code: float | tuple[float, ...], period_s: float | None = None, margins: dict[str, Any] | None = None,
                          t0_s: float | None = None) -> dict[str, Any] | None:
    """``run_metrics`` over the profile part of a run that took off first: how a flight and the realistic dry run are measured.

    The rows in the profile's phase (``phase == flying_code``: FLYING) with a
    finite r, y and u, t from the profile's start (``t0_s``, default the first
    such row's t), step 1 from the floor where the take-off began
    (``takeoff_floor``: y at the take-off's first row with one), as a simulation
    without one measures it from rest. A run with no such row measures step 1
    from the profile's first sample. "scope" says which. None where fewer than
    two rows are left.
    """
    t, phase, r, y, u = (np.asarray(a, dtype=float) for a in (t, phase, r, y, u))
    flying = phase == flying_code
    if flying.sum() < 2:
        return None
    t0 = float(t[flying][0]) if t0_s is None else float(t0_s)
    tf, rf, yf, uf = t[flying] - t0, r[flying], y[flying], u[flying]
    keep = np.isfinite(rf) & np.isfinite(yf) & np.isfinite(uf)
    if keep.sum() < 2:
        return None
    floor = takeoff_floor(phase, y, takeoff_code)
    measured = run_metrics(tf[keep], rf[keep], yf[keep], uf[keep], period_s=period_s, margins=margins, first_from=floor)
    measured["scope"] = ("the profile phase (FLYING) only; t from the profile's start; "
                         f"{FLOOR_SCOPE if floor is not None else HANDOVER_SCOPE}; u is the policy's thrust deviation (N)")
    return measured


def run_metrics(
    t: np.ndarray,
    r: np.ndarray,
    y: np.ndarray,
    u: np.ndarray,
    period_s: float | None = None,
    margins: dict[str, Any] | None = None,
    first_from: float | None = None,
) -> dict[str, Any]:
    """The metrics of a whole run: {"overall": {...}, "segments": [...], "stable": bool, "settled": bool, "instability": ...}.

    ``first_from``: the level the first step starts from (default: ``y[0]``,
    the output at the run's first sample). Only the first segment's ``r_from``
    changes, and with it what ``step_info`` makes of the step's size: its
    M_p, M_u and the 10 % and 90 % levels of t_r in percent of the step from
    ``first_from``, its t_s band 2 % of that step. Times stay from the
    segment's start. A flight gives the floor where its take-off began: its
    profile begins with the vehicle already part of the way up (the take-off
    ramp took it there), and measured from that hand-over height its first
    step would be 5 to 30 cm, its band of 2 % under the estimate's noise. An
    output already past 10 % at the first sample has its 10 % time there, so
    its t_r is from the run's start to 90 %.

    ``stable`` is False when the error over the last segment keeps swinging
    (``lost_stability``: a sustained or growing oscillation; "instability"
    says which); a loop stopped on the divergence bound is marked by its
    caller. Only the output is judged: in a noisy run (any flight) the command
    always keeps moving. ``settled``: every step settled in its band.
    """
    t = np.asarray(t, dtype=float)
    r = np.asarray(r, dtype=float)
    y = np.asarray(y, dtype=float)
    u = np.asarray(u, dtype=float)
    if len(t) == 0:
        raise ValueError("no samples")
    if period_s is None:
        period_s = float(np.median(np.diff(t))) if len(t) > 1 else 0.0
    e = r - y
    held = _held(t, period_s)
    du = np.abs(np.diff(u, prepend=u[0]))
    segments = []
    bounds = segment_bounds(r)
    ise_total = itae_total = 0.0
    for n, (i0, i1) in enumerate(bounds):
        j1 = min(i1 + 1, len(t)) if n < len(bounds) - 1 else i1  # integrals run to the next segment's start
        if n == 0:
            r_from = float(y[0]) if first_from is None else float(first_from)
        else:
            r_from = float(r[i0 - 1])
        r_to = float(r[i0])
        info = step_info(t[i0:i1], y[i0:i1], r_from, r_to)
        tau = t[i0:j1] - t[i0]
        # The reference is held until the next segment's first sample: the last
        # interval's error is against this segment's reference, not the next one.
        e_seg = r_to - y[i0:j1]
        ise_total += _trapezoid(t[i0:j1], e_seg**2)
        itae_total += _trapezoid(t[i0:j1], (t[i0:j1] - t[0]) * np.abs(e_seg))
        segment = {
            "t_start": float(t[i0]),
            "t_end": float(t[j1 - 1]) if n < len(bounds) - 1 else float(t[i1 - 1] + period_s),
            "r_from": r_from,
            "r_to": r_to,
            **{key: info[key] for key in ("t_r", "M_p", "M_u", "t_s", "e_ss")},
            "ISE": _trapezoid(t[i0:j1], e_seg**2),
            "ITAE": _trapezoid(t[i0:j1], tau * np.abs(e_seg)),
            "IACE": float(np.sum(np.abs(u[i0:i1]) * held[i0:i1])),
            "IACER": float(np.sum(du[i0:i1])),
            "u_max": float(np.max(np.abs(u[i0:i1]))),
            "GM_dB": None,
            "DM_s": None,
            "settled": info["settled"],
        }
        segments.append(segment)

    def worst(key: str) -> float | None:
        values = [s[key] for s in segments if not (s["r_from"] == s["r_to"])]
        if not values or any(v is None for v in values):
            return None
        return float(max(values))

    overall = {
        "t_r": worst("t_r"),
        "M_p": worst("M_p"),
        "M_u": worst("M_u"),
        "t_s": worst("t_s"),
        "e_ss": segments[-1]["e_ss"],
        "ISE": ise_total,
        "ITAE": itae_total,
        "IACE": float(np.sum(np.abs(u) * held)),
        "IACER": float(np.sum(du)),
        "u_max": float(np.max(np.abs(u))),
        "GM_dB": None,
        "DM_s": None,
    }
    if margins:
        overall["GM_dB"] = margins.get("GM_dB")
        overall["DM_s"] = margins.get("DM_s")
    last = bounds[-1]
    steps = [abs(s["r_to"] - s["r_from"]) for s in segments]
    # A last segment of zero size (a hold) is judged against the run's largest step.
    size = steps[-1] or max(steps) or max(abs(segments[-1]["r_to"]), 1.0)
    how = lost_stability(e[last[0]:last[1]], size)
    return {"overall": overall, "segments": segments, "stable": how is None, "settled": all_settled(segments),
            "instability": None if how is None else f"a {how} oscillation of the error over the last step"}


def json_safe(value: Any) -> Any:
    """Floats made JSON-safe: NaN becomes null and infinity the string "inf" (or "-inf")."""
    if isinstance(value, dict):
        return {key: json_safe(v) for key, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, (float, np.floating)):
        value = float(value)
        if math.isnan(value):
            return None
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return value
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    return value
