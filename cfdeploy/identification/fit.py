"""Fitting the realistic vehicle to flight logs: least squares over what a log identifies, and a block bootstrap.

**What is fitted** (``FITTED``): the hover command at the log's start (with
the vehicle's mass held, the thrust gain ``motor_thrust_full_n`` follows from
it), the thrust map's exponent, the thrust's drift with the load drawn (the
battery's sag) along a discharge curve of ``DRIFT_SEGMENTS`` segments of
``DRIFT_KNOT_S`` hover-seconds (a loss rate each; a segment the logs do not
reach at least half-way is tied to the last one they do), the thrust lag,
the command delay, the ground effect's strength (``ground_effect_floor``, the
curve's shape held) and the lag of the voltage reading the firmware's battery
compensation uses (``vbat_compensation_lag_s``). Everything else is held at
the prior calibration (``--calibration``, default ``cf21plus_default.json``):
the mass (only thrust over mass shows in a log), drag, the ground-effect
curve's shape, the estimate's delay and noise, the battery model (its
internal-resistance drop sets how far the compensation's lag moves the
thrust).

**The objective.** Windows start every ``FIT_STRIDE_S`` from lift-off; each is
restarted from the logged z and vz and predicted ``FIT_HORIZONS_S`` ahead
(``AltitudeModel``); the residuals are predicted minus logged altitude at
those horizons, over every window of every log, and
``scipy.optimize.least_squares`` minimises their sum of squares within
``BOUNDS``.

**The uncertainty** is a circular block bootstrap over each log's windows:
blocks of ``BLOCK_S`` of consecutive window starts (as long as the longest
horizon, so that the windows that share samples mostly fall in one block) are
drawn with replacement until a replica holds as many windows as the log,
and the fit is repeated on that weighting. The standard deviation over the
replicas is each value's uncertainty. (The Jacobian's covariance would treat
overlapping windows as independent, and claim far too much.)
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from scipy.optimize import least_squares

from cfdeploy.identification.check import window_errors
from cfdeploy.identification.logs import FlightLog
from cfdeploy.identification.model import AltitudeModel, IntegrationGrid, ThrustHistory
from cfdeploy.runtime.errors import BadInput
from sim.plants.crazyflie_calibration import CMD_FULL, DRIFT_FIELDS, CrazyflieCalibration

FIT_STRIDE_S = 0.05
FIT_HORIZONS_S = (0.5, 1.0)
BLOCK_S = 1.0
BOOTSTRAP = 30  # replicas, by default
DRIFT_KNOT_S = 3.0  # the discharge curve's knot spacing, hover-seconds (held: the prior's, where it has one)
DIFF_STEP = 1e-6  # the Jacobian's step, relative to the (scaled) parameter; the model is smooth in every one


@dataclass(frozen=True)
class Fitted:
    """One fitted value: its calibration field, unit, bounds and the scale the optimiser sees it at."""

    name: str
    unit: str
    lower: float
    upper: float
    scale: float
    text: str


FITTED = (
    Fitted("hover_cmd", "cmd", 1000.0, float(CMD_FULL), 1e4, "hover at the log's start"),
    Fitted("thrust_exponent", "-", 0.2, 3.0, 1.0, "p of (cmd / 65535)^p"),
    # A battery's sag only lowers the gain; a negative drift fitted to part of a flight extrapolates badly.
    Fitted("thrust_drift_per_s", "1/s", 0.0, 0.05, 1e-3, "gain lost per hover-second, first segment"),
    Fitted("thrust_drift_2_per_s", "1/s", 0.0, 0.05, 1e-3, "... second segment"),
    Fitted("thrust_drift_3_per_s", "1/s", 0.0, 0.05, 1e-3, "... third segment"),
    Fitted("thrust_drift_4_per_s", "1/s", 0.0, 0.05, 1e-3, "... fourth segment"),
    Fitted("thrust_drift_5_per_s", "1/s", 0.0, 0.05, 1e-3, "... fifth segment, on"),
    Fitted("thrust_tau_s", "s", 0.01, 0.5, 0.1, "thrust lag"),
    Fitted("command_delay_s", "s", 0.0, 0.3, 0.1, "command delay"),
    Fitted("ground_effect_floor", "-", 0.0, 3.0, 1.0, "ground effect g(0)"),
    Fitted("vbat_compensation_lag_s", "s", 0.0, 0.5, 0.1, "battery reading's lag"),
)
_INDEX = {f.name: i for i, f in enumerate(FITTED)}
HELD = ("mass_kg", "drag_n_per_mps", "ground_effect_height_m", "ground_effect_exponent", "estimate_delay_s",
        "estimate_noise_z_m", "estimate_noise_vz_mps", "thrust_drift_knot_s", "vbat_* (but the compensation's lag)")


@dataclass
class FitResult:
    """What a fit found: the values, their bootstrap spread and the calibration that holds them."""

    calibration: CrazyflieCalibration
    values: dict[str, float]  # by FITTED name, and "effective_lag_s"
    sd: dict[str, float]
    replicas: np.ndarray  # (bootstrap, len(FITTED)): each replica's fitted values
    residual_rms_m: float  # over the fit's residuals
    logs: list[FlightLog] = field(default_factory=list)
    until_s: float | None = None  # each log was used up to this time (None: whole)
    tied: dict[str, str] = field(default_factory=dict)  # drift segments the logs do not reach -> the segment they copy
    reach_s: float = 0.0  # the load the logs' fit windows reach (hover-seconds): the drift is known up to here

    def in_sample(self, horizon_s: float = 1.0) -> list[dict[str, np.ndarray]]:
        """The --check window errors of the fitted calibration on each log, over the part of it the fit used."""
        return [window_errors(log, self.calibration, horizon_s, until_s=self.until_s) for log in self.logs]


def calibration_with(prior: CrazyflieCalibration, values: dict[str, float]) -> CrazyflieCalibration:
    """``prior`` with the fitted values; the thrust gain is the one that makes ``hover_cmd`` hover with the prior's mass.

    A value not given keeps the prior's; any drift segment beyond the first given sets the discharge curve's knot
    spacing (the prior's, or ``DRIFT_KNOT_S``).
    """
    p = values["thrust_exponent"]
    full = prior.weight_n / (values["hover_cmd"] / CMD_FULL) ** p
    others = {f.name: values[f.name] for f in FITTED if f.name in values and f.name != "hover_cmd"}
    if any(name in values for name in DRIFT_FIELDS[1:]):
        others["thrust_drift_knot_s"] = prior.thrust_drift_knot_s or DRIFT_KNOT_S
    return dataclasses.replace(prior, motor_thrust_full_n=full / prior.motor_count, **others)


class _Windows:
    """One log's fit windows: start rows, the rows at each horizon, and the log's integration grid."""

    def __init__(self, log: FlightLog, until_s: float | None):
        t = log.t_s
        last = len(t) - 1 if until_s is None else int(np.searchsorted(t, until_s, side="right")) - 1
        boundaries = np.arange(log.liftoff_s, t[last], FIT_STRIDE_S)
        starts = np.unique(np.searchsorted(t, boundaries - 1e-9))
        at = np.stack([np.searchsorted(t, t[starts] + h - 1e-9) for h in FIT_HORIZONS_S], axis=1)
        keep = at.max(axis=1) <= last
        self.log, self.starts, self.at = log, starts[keep], at[keep]
        self.grid = IntegrationGrid.of(t)
        self.measured = log.z_m[self.at]
        self.block = max(1, int(round(BLOCK_S / FIT_STRIDE_S)))

    def residuals(self, calibrations: list[CrazyflieCalibration]) -> np.ndarray:
        """(copies, windows, horizons): predicted minus logged, for each calibration (predicted together)."""
        return AltitudeModel(self.log, calibrations, self.grid).predict(self.starts, self.at) - self.measured

    def block_weights(self, rng: np.random.Generator) -> np.ndarray:
        """How often each window is drawn in one circular block-bootstrap replica."""
        n = len(self.starts)
        counts = np.zeros(n)
        if n == 0:
            return counts
        for start in rng.integers(0, n, size=int(math.ceil(n / self.block))):
            counts[(start + np.arange(self.block)) % n] += 1.0
        return counts


def fit_calibration(
    logs: list[FlightLog],
    prior: CrazyflieCalibration,
    bootstrap: int = BOOTSTRAP,
    seed: int = 0,
    until_s: float | None = None,
    progress: Callable[[int, int, str], None] | None = None,
) -> FitResult:
    """Fit ``FITTED`` to ``logs`` (one vehicle), the rest held at ``prior``; bootstrap the uncertainty.

    Parameters
    ----------
    bootstrap : replicas of the block bootstrap (0: no uncertainty).
    seed : seed of the bootstrap's draws.
    until_s : use each log only up to this time (s from its first row), e.g.
        to fit one half of a flight and check the other.
    progress : called with (done, total, what) as the work goes on.
    """
    sets = [_Windows(log, until_s) for log in logs]
    start = _start(logs, prior)
    tied, reach = _tied_segments(sets, calibration_with(prior, start))
    free = [f for f in FITTED if f.name not in tied]
    if sum(len(w.starts) for w in sets) < 2 * len(free):
        raise BadInput("the logs hold too few windows of flight to fit (at least about 1.5 s after lift-off is needed)")
    scale = np.array([f.scale for f in free])
    lower = np.array([f.lower for f in free]) / scale
    upper = np.array([f.upper for f in free]) / scale

    def values_of(x: np.ndarray) -> dict[str, float]:
        x = np.where(x - lower < 1e-9, lower, np.where(upper - x < 1e-9, upper, x))  # on a bound is on it, not 1e-30 off
        values = {f.name: float(v) for f, v in zip(free, x * scale)}
        for name, copied in tied.items():
            values[name] = values[copied]
        return values

    def stacked(xs: list[np.ndarray], weights: list[np.ndarray] | None) -> np.ndarray:
        """(len(xs), residuals): the residuals at each parameter vector, all predicted in one pass per log."""
        cals = [calibration_with(prior, values_of(x)) for x in xs]
        parts = [w.residuals(cals) for w in sets]
        if weights is not None:
            parts = [r * np.sqrt(wt)[None, :, None] for r, wt in zip(parts, weights)]
        return np.concatenate([r.reshape(len(xs), -1) for r in parts], axis=1)

    def residuals(x: np.ndarray, weights: list[np.ndarray] | None) -> np.ndarray:
        return stacked([x], weights)[0]

    def jacobian(x: np.ndarray, weights: list[np.ndarray] | None) -> np.ndarray:
        """Forward differences (backward at an upper bound), every column from one batched pass."""
        steps = DIFF_STEP * np.maximum(1.0, np.abs(x))
        steps = np.where(x + steps > upper, -steps, steps)
        rows = stacked([x] + [x + steps[i] * np.eye(len(x))[i] for i in range(len(x))], weights)
        return ((rows[1:] - rows[0]) / steps[:, None]).T

    total = 1 + bootstrap
    if progress:
        progress(0, total, "fitting")
    x0 = np.clip(np.array([start[f.name] for f in free]) / scale, lower, upper)
    best = least_squares(residuals, x0, jac=jacobian, bounds=(lower, upper), args=(None,), x_scale=1.0)
    rng = np.random.default_rng(seed)
    replicas = []
    for k in range(bootstrap):
        if progress:
            progress(1 + k, total, f"bootstrap {k + 1}/{bootstrap}")
        weights = [w.block_weights(rng) for w in sets]
        refit = least_squares(residuals, best.x, jac=jacobian, bounds=(lower, upper), args=(weights,), x_scale=1.0, xtol=1e-4,
                              ftol=1e-4)
        replica = values_of(refit.x)
        replicas.append([replica[f.name] for f in FITTED])
    if progress:
        progress(total, total, "done")
    values = values_of(best.x)
    fitted = calibration_with(prior, values)
    values["effective_lag_s"] = fitted.effective_lag_s()
    draws = np.array(replicas).reshape(-1, len(FITTED))
    sd = {f.name: float(np.std(draws[:, i], ddof=1)) if len(draws) > 1 else 0.0 for i, f in enumerate(FITTED)}
    for name in tied:  # a copy is not a fit: no uncertainty of its own
        sd[name] = 0.0
    if len(draws) > 1:
        lags = draws[:, _INDEX["thrust_tau_s"]] + draws[:, _INDEX["command_delay_s"]] + prior.estimate_delay_s
        sd["effective_lag_s"] = float(np.std(lags, ddof=1))
    else:
        sd["effective_lag_s"] = 0.0
    rms = float(np.sqrt(np.mean(best.fun**2)))
    return FitResult(fitted, values, sd, draws, rms, list(logs), until_s, tied, reach)


def _tied_segments(sets: list[_Windows], start: CrazyflieCalibration) -> tuple[dict[str, str], float]:
    """The drift segments the logs do not reach at least half-way into, each tied to the last segment they do; the reach.

    How far the logs reach is the load drawn (hover-seconds) by the last row any fit window uses, as the starting
    vehicle draws it: the prior's curve is what a log says nothing about, and the last rate it saw is the stated prior
    for the rest.
    """
    knot = start.thrust_drift_knot_s
    reach = 0.0
    for w in sets:
        if len(w.starts):
            history = ThrustHistory(w.log.t_s, w.log.cmd, start)
            reach = max(reach, float(history.drawn_s[int(w.at.max())]))
    tied: dict[str, str] = {}
    last = DRIFT_FIELDS[0]
    for i, name in enumerate(DRIFT_FIELDS[1:], start=1):
        if reach > (i + 0.5) * knot:
            last = name
        else:
            tied[name] = last
    return tied, reach


def _start(logs: list[FlightLog], prior: CrazyflieCalibration) -> dict[str, float]:
    """Where the optimiser starts: the median command in flight as the hover command, the rest at the prior."""
    flying = np.concatenate([log.cmd[log.liftoff:] for log in logs])
    rates = prior.drift_rates()
    return {
        "hover_cmd": float(np.median(flying)), "thrust_exponent": prior.thrust_exponent,
        **{name: max(rate, 0.001) for name, rate in zip(DRIFT_FIELDS, rates)},  # off the bound at 0: a gradient to follow
        "thrust_tau_s": prior.thrust_tau_s, "command_delay_s": max(prior.command_delay_s, 0.01),
        "ground_effect_floor": prior.ground_effect_floor,
        "vbat_compensation_lag_s": max(prior.vbat_compensation_lag_s, 0.2),
    }


def recorded(result: FitResult, prior: CrazyflieCalibration, name: str, sources: list[str]) -> CrazyflieCalibration:
    """The fitted calibration as it is written: named, with what was fitted, from which logs, and each value's uncertainty."""
    sd = result.sd
    one_s = result.in_sample(1.0)
    model = np.concatenate([e["model"] for e in one_s])
    naive = np.concatenate([e["constant_vz"] for e in one_s])
    used = "" if result.until_s is None else f" up to {result.until_s:g} s"
    check = (f" On the fitted logs{used}, 1 s ahead (the method of cfdeploy calibrate --check): {_cm(model)} cm RMSE, "
             f"constant vz {_cm(naive)} cm." if len(model) else "")
    names = [f.name for f in FITTED if f.name not in result.tied]
    ties = "".join(f"; {name} = {copied} (the logs do not reach its segment)" for name, copied in result.tied.items())
    knot = result.calibration.thrust_drift_knot_s
    notes = (f"Fitted by cfdeploy calibrate to {', '.join(sources)}, from the prior {prior.name}: "
             f"{', '.join(names)} fitted (motor_thrust_full_n from the hover command and the prior's mass; the drift's "
             f"segments {knot:g} hover-seconds long{ties}); "
             # Past the load the logs reach the gain is held: the last rate a short log sees is its battery's first
             # minute, not its plateau (docs/calibration.md).
             f"the gain held past the {result.reach_s:.3g} hover-seconds the logs reach; "
             f"held at the prior: {', '.join(HELD)}. Uncertainties (the *_sd fields) are one standard deviation over a "
             f"block bootstrap of the logs.{check} See docs/calibration.md.")
    return dataclasses.replace(
        result.calibration, name=name, notes=notes, thrust_drift_until_s=round(result.reach_s, 3),
        fitted=",".join(names), fitted_from=", ".join(sources),
        effective_lag_s_sd=sd["effective_lag_s"], **{f"{f.name}_sd": sd[f.name] for f in FITTED},
    )


def _cm(errors: np.ndarray) -> str:
    return f"{100.0 * float(np.sqrt(np.mean(errors**2))):.2f}"
