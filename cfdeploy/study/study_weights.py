"""The study's cost weights, identified from its LQI rows.

The LQI is fixed by the cost weights (Q, R): its row in the study's results
table (``cfdeploy/criteria/data/study_nominal.json``) is the study's weights
made visible. This module finds the diagonal (Q, R) whose LQI, on the plant's
nominal test through cfdeploy's own loop (exactly what ``cfdeploy sim --plant P
--controller lqi`` runs: the step, or the Crazyflie's multi-step profile on the
reduced model), gives the study's row: a least-squares fit over the log-weights
(``scipy.optimize.least_squares``) from several starts.

The scale of (Q, R) is free (the LQR gain depends on Q / R alone), so R is
fixed to 1 and the fit moves the weights of the plant's states and of the
integral of the error. Each metric's residual is counted in its tolerance:
M_p in points over ``M_P_POINTS``, every positive figure as the log of ours over
the study's, over log(1 + ``RATIO``). The margins are the linear ones of the
sampled loop (the study gives them for its linear LQI); everything else is
``cfdeploy.session.simulate.measure_run``'s figures, with no run directory written.
The study's figures that no weights can give on our plant (``NOT_FITTED``:
each with the reason, from the study's own other figures) are printed, not
fitted.

    python -m cfdeploy.study.study_weights --plant tms            # fit, print the weights and the table
    python -m cfdeploy.study.study_weights --plant tms --check    # the plant's own weights against the study
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from cfdeploy.analysis.margins import linear_margins
from cfdeploy.criteria.study_figures import study_nominal
from cfdeploy.runtime.errors import BadInput
from cfdeploy.session.closed_loop import closed_loop
from cfdeploy.session.simulate import SimConfig, measure_run, prepare
from sim.plants import PLANTS, make_plant

FIT_METRICS = ("t_r", "M_p", "t_s", "ISE", "ITAE", "IACE", "IACER", "u_max", "GM_dB", "DM_s")
TARGET_METRICS = ("M_p", "t_s", "ISE", "IACE")  # what "reproduces the study's row" asks for
M_P_POINTS = 3.0  # one unit of M_p's residual: 3 points of overshoot
RATIO = 0.15  # one unit of any other figure's residual: ours 15 % off the study's
MISSING = 30.0  # the residual of a figure ours does not have (a step that never settles)
LOG10_BOUNDS = (-6.0, 6.0)

# The study's figures that no weights can give on our plant and test, left out of the fit (still printed), and why.
NOT_FITTED: dict[str, dict[str, str]] = {
    "nmp": {
        "u_max": "1.65 is below the 1.71 its steady state needs (5.47 / 3.199): no loop that tracks the step gives it",
        "GM_dB": "40 dB is above what the sampled loop has (its phase crosses -180 deg at the Nyquist frequency)",
    },
    "tms": {
        "ISE": "6.04 is above the 5.71 its own t_s and M_p allow (e in [-0.112, 1] until 5.7 s, within 0.02 after)",
        "IACE": "15.18 (and IACER 45.86, u_max 3.14) is an input busy over the whole run, as the study's Euler-integrated "
                "model's growing energy makes it; a linear LQI on the exact model gives it only in a saturated limit cycle",
        "IACER": "see IACE",
        "u_max": "3.14 is beyond the actuator's bound of 1",
    },
    "auv": {
        "ISE": "15.2 at a 10 deg step with t_r 2.3 s is impossible (the rise alone gives more than 70); with u_max it "
               "points to a step of about 3.7 deg, which the ITAE (31.2) contradicts",
        "u_max": "scales with the step: 0.5 deg of rudder is a step of about 3 to 4 deg, not the 10 deg of the test",
        "IACE": "11.0 over 25 s with u_max 0.5 is a rudder near its peak throughout (IACE / u_max = 22 s); a heading "
                "that settles needs no rudder, so no weights give it at any step size",
        "IACER": "10.0 is a rudder that travels 20 times its peak: busy throughout, as IACE",
    },
    "crazyflie": {
        "u_max": "0.30 N is beyond the actuator's bound of 0.2 N, which its t_r 0.23 s (the rise of a 0.5 m step under "
                 "a full 0.2 N) shows its LQI met",
    },
}  # each weight within 1e-6 .. 1e6 of R = 1 (1e-6: as good as a zero weight)


@dataclass(frozen=True)
class Weights:
    """Diagonal cost weights: Q over the plant's states and the integral of e, R over the input."""

    Q: tuple[float, ...]
    R: float

    def text(self, digits: int = 3) -> str:
        return f"Q = diag({', '.join(f'{q:.{digits}g}' for q in self.Q)}), R = {self.R:.{digits}g}"


@dataclass(frozen=True)
class Fit:
    """The weights found, what their LQI gives, and each metric's residual (in tolerances)."""

    plant: str
    weights: Weights
    ours: dict[str, float | None]
    study: dict[str, float]
    residuals: dict[str, float]
    starts: int

    @property
    def reproduced(self) -> bool:
        """Within M_p 3 points and t_s, ISE, IACE 15 % of the study's."""
        return all(abs(self.residuals[key]) <= 1.0 for key in TARGET_METRICS if key in self.residuals)


def study_lqi_row(plant: str) -> dict[str, float]:
    """The study's LQI row for ``plant`` (metrics.json's keys); BadInput for a plant it does not have."""
    if plant not in PLANTS:
        raise BadInput(f"unknown plant {plant!r}; choose one of {', '.join(PLANTS)}")
    figure = study_nominal().figure(plant, "lqi")
    if figure is None:
        raise BadInput(f"the study has no LQI row for the {plant} plant")
    return dict(figure.row)


def lqi_figures(plant: str, weights: Weights, margins: str = "linear") -> dict[str, float | None]:
    """The figures of the LQI designed on ``weights``, on the plant's nominal test through the loop of ``cfdeploy sim``.

    ``margins``: "linear" (the sampled loop's, cheap: what the fit uses), "empirical" (``cfdeploy sim``'s headline,
    by bisection in closed loop: seconds) or "none".
    """
    run = prepare(SimConfig(plant=plant, controller="lqi", Q=list(weights.Q), R=weights.R, margins=margins == "empirical"))
    result = closed_loop(run, run.plant, run.profile)
    metrics = measure_run(run, result, margins=margins == "empirical")
    figures: dict[str, float | None] = dict(metrics.overall)
    if margins == "linear":
        controller = run.controller
        linear = linear_margins(make_plant(plant).linearize(), controller.card.observations, controller.linear_gain(),
                                1.0 / run.rate_hz)
        figures["GM_dB"], figures["DM_s"] = linear["GM_dB"], linear["DM_s"]
    if not metrics.stable:
        figures = {key: None for key in figures}
    return figures


def residuals(ours: dict[str, float | None], study: dict[str, float], metrics: Sequence[str] = FIT_METRICS) -> dict[str, float]:
    """Each of ``metrics`` the study gives, ours against it in tolerances: M_p in points / 3, the others
    log(ours / study) / log(1.15)."""
    out: dict[str, float] = {}
    for key in metrics:
        if key not in study:
            continue
        value = ours.get(key)
        if value is None or not math.isfinite(value):
            out[key] = MISSING
        elif key == "M_p":
            out[key] = (value - study[key]) / M_P_POINTS
        elif value <= 0.0 or study[key] <= 0.0:
            out[key] = MISSING
        else:
            out[key] = math.log(value / study[key]) / math.log(1.0 + RATIO)
    return out


def fitted_metrics(plant: str) -> tuple[str, ...]:
    """The metrics the fit measures ours against on ``plant``: the study's row less ``NOT_FITTED``."""
    return tuple(key for key in FIT_METRICS if key not in NOT_FITTED.get(plant, {}))


def _weights_of(log10_q: np.ndarray) -> Weights:
    return Weights(tuple(float(10.0 ** v) for v in log10_q), 1.0)


def plant_weights(plant: str) -> Weights:
    spec = PLANTS[plant].spec
    return Weights(tuple(spec.Q), spec.R)


def fit_weights(plant: str, starts: int = 6, seed: int = 0, max_nfev: int = 60, scan: int = 60,
                metrics: Sequence[str] | None = None, progress: Callable[[int, float], None] | None = None) -> Fit:
    """The least-squares fit of the LQI's weights to the study's row, best of ``starts`` starts.

    The starts are the plant's own weights (divided by R) and the best
    ``starts - 1`` of ``scan`` weights drawn log-uniformly over 1e-4 .. 1e5
    (seeded): a local search from a scan's best, so that a start finds the
    valley a far-off optimum lies in. ``progress(start, best_cost)`` is called
    after each start.
    """
    from scipy.optimize import least_squares  # the fit alone pays its import

    study = study_lqi_row(plant)
    metrics = fitted_metrics(plant) if metrics is None else tuple(metrics)
    spec = PLANTS[plant].spec
    n = len(spec.Q)
    low, high = LOG10_BOUNDS
    own = np.clip(np.log10(np.maximum(np.asarray(spec.Q, dtype=float) / spec.R, 10.0 ** low)), low, high)
    rng = np.random.default_rng(seed)
    cache: dict[tuple[float, ...], np.ndarray] = {}

    def vector(x: np.ndarray) -> np.ndarray:
        key = tuple(np.round(x, 12))
        if key not in cache:
            try:
                res = residuals(lqi_figures(plant, _weights_of(x)), study, metrics)
            except BadInput:  # a design that fails (no stabilising gain): as far from the study as can be
                res = {k: MISSING for k in metrics if k in study}
            cache[key] = np.array(list(res.values()))
        return cache[key]

    drawn = [rng.uniform(-4.0, 5.0, n) for _ in range(scan)]
    drawn.sort(key=lambda x: float(np.sum(vector(x) ** 2)))
    x0s = [own] + drawn[:starts - 1]
    best_x, best_cost = None, math.inf
    for i, x0 in enumerate(x0s):
        solution = least_squares(vector, x0, bounds=(np.full(n, low), np.full(n, high)), diff_step=0.05,
                                 max_nfev=max_nfev, x_scale=1.0)
        cost = float(np.sum(vector(solution.x) ** 2))
        if cost < best_cost:
            best_x, best_cost = solution.x, cost
        if progress is not None:
            progress(i + 1, best_cost)
    weights = _weights_of(best_x)
    ours = lqi_figures(plant, weights)
    return Fit(plant, weights, ours, study, residuals(ours, study), starts)


def check_weights(plant: str, weights: Weights | None = None, margins: str = "linear") -> Fit:
    """The plant's own weights (or ``weights``) against the study's row, without a fit."""
    study = study_lqi_row(plant)
    weights = weights or plant_weights(plant)
    ours = lqi_figures(plant, weights, margins=margins)
    return Fit(plant, weights, ours, study, residuals(ours, study), 0)


def table_lines(fit: Fit) -> list[str]:
    """The fit as text: the weights, then each metric ours beside the study's with its residual."""
    spec = PLANTS[fit.plant].spec
    names = ", ".join((*spec.states, "integral of e"))
    lines = [f"{fit.plant}: {fit.weights.text(4)}  (Q over {names})",
             f"{'metric':<7} {'ours':>10} {'study':>10} {'residual':>9}  (M_p: points / {M_P_POINTS:g}; "
             f"others: log ratio / log {1 + RATIO:g})"]
    for key in FIT_METRICS:
        if key not in fit.study:
            continue
        value = fit.ours.get(key)
        ours = "-" if value is None else f"{value:.4g}"
        mark = "" if abs(fit.residuals[key]) <= 1.0 else "  off"
        if key in NOT_FITTED.get(fit.plant, {}):
            mark += "  (not fitted)"
        lines.append(f"{key:<7} {ours:>10} {fit.study[key]:>10.4g} {fit.residuals[key]:>9.2f}{mark}")
    for key, why in NOT_FITTED.get(fit.plant, {}).items():
        lines.append(f"not fitted, {key}: {why}")
    cost = sum(fit.residuals[key] ** 2 for key in fitted_metrics(fit.plant) if key in fit.residuals)
    verdict = "reproduces" if fit.reproduced else "does not reproduce"
    lines.append(f"sum of squared residuals (fitted) {cost:.3g}; {verdict} the study's row (M_p 3 points; t_s, ISE, IACE 15 %)")
    return lines


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m cfdeploy.study.study_weights", description=__doc__.split("\n\n")[0])
    parser.add_argument("--plant", required=True, help=f"one of {', '.join(PLANTS)}")
    parser.add_argument("--starts", type=int, default=6, help="starts of the least-squares search (default 6)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random starts")
    parser.add_argument("--max-nfev", type=int, default=60, help="evaluations per start (default 60)")
    parser.add_argument("--scan", type=int, default=60, help="weights drawn to choose the starts from (default 60)")
    parser.add_argument("--no-margins", action="store_true",
                        help="fit the step's figures alone, not GM and DM (still printed)")
    parser.add_argument("--check", action="store_true", help="no fit: the plant's own weights against the study's row")
    args = parser.parse_args(argv)
    try:
        study_lqi_row(args.plant)
        if args.starts < 1 or args.max_nfev < 1 or args.scan < args.starts - 1:
            raise BadInput("--starts and --max-nfev must be at least 1, and --scan at least --starts - 1")
        if args.check:
            fit = check_weights(args.plant, margins="linear")
        else:
            metrics = tuple(k for k in fitted_metrics(args.plant) if not (args.no_margins and k in ("GM_dB", "DM_s")))
            fit = fit_weights(args.plant, args.starts, args.seed, args.max_nfev, args.scan, metrics,
                              progress=lambda i, cost: print(f"start {i}/{args.starts}: best sum of squares {cost:.4g}",
                                                             file=sys.stderr))
    except BadInput as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print("\n".join(table_lines(fit)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
