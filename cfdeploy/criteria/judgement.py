"""A learned controller judged by both: the study's bound on M_p and t_s, and the cost it was trained on.

The study's bound (``cfdeploy.criteria.study_figures``) asks for a response like the study's; the training
cost J (``cfdeploy.criteria.training_cost``) is what the controller was trained to minimise, and under it the
best response overshoots (docs/study.md, "What the cost rewards"). J* is the lowest J any input achieves on
the nominal test, J*_bound the lowest of any response within the study's bound for that plant and algorithm
(``cfdeploy.criteria.optimum``). Each learned controller gets one label:

- *within the study's bound*: the existing verdict (nominal M_p and t_s within the bound, and it holds its
  plant's other tests);
- *not dominated*: outside the bound, but its J is at or below J*_bound: no response within the bound is
  better at the cost it was trained on, so what it gave up of the study's figures it gained in J;
- *dominated*: neither: some response within the bound is better at its own cost too.

J/J* says how far a controller is from the best its cost admits (1.04: little left to learn; 13: most of it).

    >>> judge(within=False, J=3.19, J_star=3.066, J_star_bound=9.551).label
    'not dominated'
    >>> judge(within=False, J=20.3, J_star=3.066, J_star_bound=9.551).label
    'dominated'
    >>> judge(within=True, J=46.7, J_star=3.066, J_star_bound=7.883).label
    "within the study's bound"
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np

from cfdeploy.criteria.optimum import TESTS, Optimum, ResponseBound, optimum
from cfdeploy.criteria.study_figures import LEARNED, StudyFigure, StudyTable, study_nominal
from cfdeploy.criteria.training_cost import training_cost
from cfdeploy.record.run_data import RunData
from cfdeploy.runtime.loop import LoopResult
from cfdeploy.runtime.profiles import default_profile, load_profile
from sim.plants import PLANTS, make_plant

WITHIN = "within the study's bound"
NOT_DOMINATED = "not dominated"
DOMINATED = "dominated"
# J at or below J*_bound counts to this relative tolerance: J*_bound is solved to IPOPT's tolerance, within a bound a
# hair tighter than the study's (cfdeploy.criteria.optimum.BOUND_MARGIN), so a response on the bound's edge may pay a
# rounding less than it.
COST_TOLERANCE = 1e-6

LABEL_LEGEND = (
    "Judged by both: each learned controller is 'within the study's bound' (its nominal M_p and t_s within the bound "
    "and it holds its other tests, as the verdict beside the study says), or else 'not dominated' (its J, the cost it "
    "was trained to minimise, is at or below J*_bound, the lowest J of any response within the study's bound for its "
    "plant and algorithm: no response as good as the study's is better at that cost, so what it gave up of the "
    "study's figures it gained in J), or 'dominated' (neither: some response within the bound is better at its own "
    "cost too). J/J*: its J over J*, the lowest J any input within the plant's bounds achieves on the nominal test "
    "(1.04: little left to learn; 13: most of it); the optimum overshoots, since the integral of the error enters "
    "the cost as it is. J* and J*_bound: docs/optimum.md.")


@dataclass(frozen=True)
class Judgement:
    """One controller's J beside J* and J*_bound, and its label (None where it cannot be told: no J*_bound, or no J)."""

    label: str | None
    J: float | None
    J_star: float | None
    J_star_bound: float | None

    @property
    def ratio(self) -> float | None:
        """J / J*."""
        return _ratio(self.J, self.J_star)

    @property
    def bound_ratio(self) -> float | None:
        """J / J*_bound."""
        return _ratio(self.J, self.J_star_bound)

    @property
    def text(self) -> str:
        """The label with J/J*, as a reader meets it: "not dominated (J/J* 1.04)"."""
        label = self.label or "-"
        return label if self.ratio is None else f"{label} (J/J* {self.ratio:.3g})"

    def to_dict(self) -> dict[str, Any]:
        return {"label": self.label, "J": self.J, "J_star": self.J_star, "J_star_bound": self.J_star_bound,
                "J_over_J_star": self.ratio, "J_over_J_star_bound": self.bound_ratio}


def _ratio(a: float | None, b: float | None) -> float | None:
    if a is None or b is None or not (math.isfinite(a) and math.isfinite(b)) or b <= 0:
        return None
    return a / b


def judge(within: bool | None, J: float | None, J_star: float | None, J_star_bound: float | None) -> Judgement:
    """The label of a learned controller: ``within`` the study's bound (its verdict), else not dominated (J at or below
    J*_bound), else dominated; None where it is outside the bound and J or J*_bound is unknown (or ``within`` is None:
    the study has no figure)."""
    if within is None:
        label = None
    elif within:
        label = WITHIN
    elif J is None or J_star_bound is None or not math.isfinite(J_star_bound):
        label = None
    elif math.isfinite(J) and J <= J_star_bound * (1.0 + COST_TOLERANCE):
        label = NOT_DOMINATED
    else:
        label = DOMINATED  # a J that is not finite (a diverged run) is dominated by any response within the bound
    return Judgement(label, J, J_star, J_star_bound)


def study_bound(figure: StudyFigure, table: StudyTable | None = None) -> ResponseBound:
    """The study's bound of "as good as the study's" for one figure: M_p <= the study's + its points, t_s <= its ratio x the study's."""
    table = table or study_nominal()
    return ResponseBound(figure.M_p + table.M_p_points, table.t_s_ratio * figure.t_s)


@lru_cache(maxsize=None)
def cached_optimum(plant: str, bound: ResponseBound | None = None) -> Optimum:
    """``optimum(plant, bound=bound)`` on the plant's benchmark profile, solved once a process (BadInput as optimum's)."""
    return optimum(plant, bound=bound)


@dataclass(frozen=True)
class PlantOptima:
    """J* of a plant's nominal test, and J*_bound within the study's bound of each learned algorithm (None: infeasible)."""

    plant: str
    best: Optimum
    bounds: dict[str, ResponseBound]  # algorithm -> the study's bound for it
    bounded: dict[str, Optimum | None]  # algorithm -> J*_bound's optimum; None where no input meets the bound

    @property
    def J_star(self) -> float:
        return self.best.J_measured

    def J_star_bound(self, algorithm: str) -> float | None:
        found = self.bounded.get(algorithm)
        return None if found is None else found.J_measured

    def judge(self, algorithm: str, within: bool | None, J: float | None) -> Judgement:
        """``algorithm``'s label on this plant (the LQI and a controller the study lacks: no label, J/J* only)."""
        if algorithm not in self.bounds:
            return Judgement(None, J, self.J_star, None)
        return judge(within, J, self.J_star, self.J_star_bound(algorithm))


def plant_optima(plant: str, algorithms: tuple[str, ...] | list[str] = LEARNED) -> PlantOptima:
    """J* of ``plant``'s nominal test and J*_bound within the study's bound of each of ``algorithms`` the study has a
    figure for (solved once a process: ``cached_optimum``). BadInput as ``optimum``'s (CasADi missing, say)."""
    table = study_nominal()
    best = cached_optimum(plant)
    bounds = {algo: study_bound(figure, table) for algo in algorithms if algo in LEARNED
              for figure in [table.figure(plant, algo)] if figure is not None}
    bounded = {}
    for algo, bound in bounds.items():
        found = cached_optimum(plant, bound)
        bounded[algo] = found if found.status.success else None
    return PlantOptima(plant, best, bounds, bounded)


@dataclass(frozen=True)
class RunBesideOptimum:
    """A simulated run of a plant's nominal benchmark test: its J, and the optimum of that test (J* and its response)."""

    J: float
    best: Optimum

    @property
    def ratio(self) -> float | None:
        return _ratio(self.J, self.best.J_measured)


def nominal_benchmark_reason(run: RunData) -> str | None:
    """Why ``run`` is not a simulation of its plant's nominal benchmark test (the test J* is of); None where it is.

    It is one when it is a simulation (not a flight, not an import) of the nominal scenario on the nominal plant
    (no perturbation, no scaled parameter, not the realistic vehicle), on the plant's benchmark profile at its period,
    and its log holds the states ``training_cost`` reads.
    """
    plant = run.plant
    if plant not in PLANTS:
        return f"no optimum for plant {plant!r}"
    if run.kind != "sim":
        return f"a {run.kind} run, not a simulation"
    if run.scenario not in TESTS:
        return f"the {run.scenario} test has no optimum (its noise is random)"
    spec = PLANTS[plant].spec
    if run.manifest.plant != make_plant(plant).describe() or run.manifest.phase_codes:
        return "not the nominal plant (a perturbation, a scaled parameter, or the realistic vehicle)"
    profile = load_profile(default_profile(plant), spec)
    if run.manifest.profile.get("name") != profile.name or run.profile_steps != [tuple(s) for s in profile.describe()["steps"]] \
            or run.manifest.profile.get("duration_s") != profile.duration_s:
        return f"not the plant's benchmark profile ({profile.name}, {profile.duration_s:g} s)"
    if run.period_s is None or abs(run.period_s - spec.period_s) > 1e-12:
        return f"not at the plant's period ({spec.period_s:g} s)"
    missing = [name for name in ("t", "r", "y", "u", *(f"obs.{s}" for s in spec.states)) if name not in run.columns]
    if missing:
        return f"its log has no {', '.join(missing)}"
    return None


def run_beside_optimum(run: RunData) -> RunBesideOptimum | None:
    """J of ``run`` and the optimum of its test, where it is a simulation of its plant's nominal benchmark test
    (``nominal_benchmark_reason``); None where it is not, or its log is not the test's whole length.
    BadInput as ``optimum``'s (CasADi missing)."""
    if nominal_benchmark_reason(run) is not None:
        return None
    spec = PLANTS[run.plant].spec
    names = ["t", "r", "y", "u", *(f"obs.{s}" for s in spec.states)]
    arrays = [np.asarray(run.columns[name], dtype=float) for name in names]
    best = cached_optimum(run.plant)
    if len(arrays[0]) != len(best.t) or not np.allclose(arrays[0], best.t, atol=1e-9):
        return None  # stopped early (unstable, interrupted): not the test's J
    cost = training_cost(run.plant, LoopResult(names, list(zip(*(a.tolist() for a in arrays)))))
    return None if cost is None else RunBesideOptimum(cost.J, best)
