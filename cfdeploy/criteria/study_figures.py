"""The study's own figures, its bound of "as good as the study's", and the verdict of ours beside them.

The study ("Deep Reinforcement Learning in Applied Control: Challenges,
Analysis, and Insights", Agyei, Sarhadi, Polani) gives, in its results table
of the nominal test, the overshoot M_p (% of the step) and the settling time
t_s (s) of each controller on each plant, the LQI's included. They are kept in
``cfdeploy/criteria/data/study_nominal.json`` with their source, their test,
their units and the bound of "as good as the study's"; this module is the one
reader of that file. For the LQI the file keeps the study's whole row (t_r,
ISE, ITAE, IACE, IACER, u_max and, except on the Crazyflie, GM_dB and DM_s):
the LQI is fixed by the cost weights (Q, R), so its row is the study's weights
made visible (``cfdeploy.study.study_weights`` identifies them from it).

The bound (``verdict``): ours is within it when its nominal M_p is at most
the study's plus ``M_p_points`` and its nominal t_s at most ``t_s_ratio``
times the study's, and it holds each of its plant's other tests (perturbed;
the AUV's operational too): stable, in every seed. A controller that never
settles has no t_s and is worse.

    >>> table = study_nominal()
    >>> table.figure("nmp", "td3")
    StudyFigure(M_p=0.1, t_s=3.3)
    >>> table.figure("tms", "lqi").row["IACE"]
    15.18
    >>> verdict(table, table.figure("nmp", "td3"), M_p=4.0, t_s=3.5, holds={"perturbed": True}).within
    True
"""

from __future__ import annotations

import json
from collections.abc import Collection, Iterable
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

from cfdeploy.criteria.model_runs import ModelRuns
from sim.scenarios import SCENARIOS

DATA = Path(__file__).parent / "data" / "study_nominal.json"
LEARNED = ("ddpg", "td3", "ppo", "tdmpc2")
ALGORITHMS = ("lqi", *LEARNED)
# A study controller: <algo>_study.onnx, designed or trained on the study's weights, shipped beside a plant's own
# <algo>.onnx where that one is on other weights (the Crazyflie's flight controllers, on the flight weights). It, not
# the plant's own, is set beside the study's figures for its algorithm.
STUDY_SUFFIX = "_study"
WORSE_MARK = "✗"  # before the verdict of a controller worse than the study's


@dataclass(frozen=True)
class StudyFigure:
    M_p: float  # % of the step
    t_s: float  # s
    # Every figure the study gives for it, by metrics.json's keys (M_p and t_s too); the LQI's is its whole row.
    row: dict[str, float] = field(default_factory=dict, repr=False, compare=False)


@dataclass(frozen=True)
class StudyTable:
    source: str
    test: str
    units: dict[str, str]
    M_p_points: float  # ours may overshoot this many points more than the study's
    t_s_ratio: float  # and settle this many times slower
    bound_text: str
    figures: dict[str, dict[str, StudyFigure]]  # plant -> algorithm -> figure

    def to_dict(self) -> dict[str, Any]:
        """The table as bench.json carries it: source, test, units, bound and every figure."""
        return {"source": self.source, "test": self.test, "units": self.units,
                "bound": {"M_p_points": self.M_p_points, "t_s_ratio": self.t_s_ratio, "text": self.bound_text},
                "figures": {plant: {algo: {"M_p": f.M_p, "t_s": f.t_s, **f.row} for algo, f in algos.items()}
                            for plant, algos in self.figures.items()}}

    def figure(self, plant: str, algorithm: str) -> StudyFigure | None:
        """The study's figure of ``algorithm`` on ``plant``; None where it has none (a controller of ours)."""
        return self.figures.get(plant, {}).get(algorithm)


@lru_cache(maxsize=None)
def study_nominal(path: Path = DATA) -> StudyTable:
    """The study's nominal-test figures, read from the package's data file."""
    raw = json.loads(Path(path).read_text())
    figures = {plant: {algo: StudyFigure(float(v["M_p"]), float(v["t_s"]), {key: float(x) for key, x in v.items()})
                       for algo, v in algos.items()}
               for plant, algos in raw["figures"].items()}
    bound = raw["bound"]
    return StudyTable(raw["source"], raw["test"], dict(raw["units"]), float(bound["M_p_points"]), float(bound["t_s_ratio"]),
                      bound["text"], figures)


@dataclass(frozen=True)
class Verdict:
    within: bool
    reasons: list[str] = field(default_factory=list)  # why it is worse: each failed part of the bound, by how much
    M_p_excess: float | None = None  # points over the bound (negative: under it)
    t_s_ratio: float | None = None  # ours / the study's (None: ours did not settle)

    short: list[str] = field(default_factory=list)  # the same, in a few characters each (a table's cell)

    @property
    def text(self) -> str:
        return "within" if self.within else "worse: " + "; ".join(self.reasons)

    @property
    def cell(self) -> str:
        return "within" if self.within else f"{WORSE_MARK} worse: " + ", ".join(self.short)

    def to_dict(self) -> dict[str, Any]:
        return {"verdict": "within" if self.within else "worse", "reasons": self.reasons,
                "M_p_over_bound_points": self.M_p_excess, "t_s_over_study": self.t_s_ratio}


def verdict(table: StudyTable, study: StudyFigure, M_p: float | None, t_s: float | None, holds: dict[str, bool]) -> Verdict:
    """Ours (nominal M_p in %, t_s in s, and whether it held each other test) against the study's figure."""
    reasons, short = [], []
    excess = None if M_p is None else M_p - (study.M_p + table.M_p_points)
    if M_p is None:
        reasons.append("no M_p")
        short.append("no M_p")
    elif excess > 0:
        reasons.append(f"M_p {M_p:.3g} % is {excess:.3g} points over the study's {study.M_p:g} + {table.M_p_points:g}")
        short.append(f"M_p +{excess:.3g} pts")
    ratio = None if t_s is None or study.t_s <= 0 else t_s / study.t_s
    if t_s is None:
        reasons.append("never settles (no t_s)")
        short.append("no t_s")
    elif ratio is not None and ratio > table.t_s_ratio:
        reasons.append(f"t_s {t_s:.3g} s is {ratio:.2f} x the study's {study.t_s:g} s (bound {table.t_s_ratio:g} x)")
        short.append(f"t_s {ratio:.2f} x")
    for test, held in holds.items():
        if not held:
            reasons.append(f"does not hold its {test} test (not stable in every seed)")
            short.append(f"{test} not held")
    return Verdict(not reasons, reasons, excess, ratio, short)


@dataclass(frozen=True)
class Comparison:
    """One controller's nominal figures beside the study's, and the verdict (None where the study has no figure)."""

    controller: str
    M_p: float | None
    t_s: float | None
    holds: dict[str, bool]  # test -> held it (stable in every seed)
    study: StudyFigure | None
    verdict: Verdict | None

    def to_dict(self) -> dict[str, Any]:
        return {"ours": {"M_p": self.M_p, "t_s": self.t_s}, "holds": self.holds,
                "study": None if self.study is None else {"M_p": self.study.M_p, "t_s": self.study.t_s},
                **(self.verdict.to_dict() if self.verdict is not None else {"verdict": None, "reasons": ["the study has no figure"]})}


def study_twin(stem: str) -> str:
    """The file stem of the study controller of ``stem``'s algorithm.

    >>> study_twin("ppo")
    'ppo_study'
    """
    return stem + STUDY_SUFFIX


def twin_of(stem: str) -> str | None:
    """The algorithm whose study controller ``stem`` (a shipped file's stem) is; None where it is not one.

    >>> twin_of("lqi_study"), twin_of("ppo")
    ('lqi', None)
    """
    if not stem.endswith(STUDY_SUFFIX):
        return None
    algorithm = stem[: -len(STUDY_SUFFIX)]
    return algorithm if algorithm in ALGORITHMS else None


def study_twins(stems: Iterable[str]) -> frozenset[str]:
    """The algorithms among ``stems`` (a plant's shipped files' stems) that ship a study controller, ``<algo>_study``:
    for each, that one is set beside the study's figures, and ``<algo>`` itself, where it ships, is a flight controller.

    >>> sorted(study_twins(["lqi", "lqi_study", "ppo", "ppo_study", "td3"]))
    ['lqi', 'ppo']
    """
    return frozenset(algorithm for algorithm in map(twin_of, stems) if algorithm is not None)


def figure_name(controller: str, twins: Collection[str] = ()) -> str | None:
    """Which of the study's figures ``controller`` (a shipped file's stem) is set beside: its own; its algorithm's for a
    study controller (``ppo_study``: the study's PPO); none for a plant's own controller of an algorithm in ``twins``
    (``study_twins``: the Crazyflie's flight controller, on other weights, where the study controller ships beside it)."""
    algorithm = twin_of(controller)
    if algorithm is not None:
        return algorithm
    if controller in twins:
        return None
    return controller


def compare(plant: str, controller: str, M_p: float | None, t_s: float | None, holds: dict[str, bool],
            table: StudyTable | None = None, twins: Collection[str] = ()) -> Comparison:
    """``controller``'s nominal M_p and t_s on ``plant`` beside the study's figure (``figure_name``), with its verdict."""
    table = table or study_nominal()
    name = figure_name(controller, twins)
    study = None if name is None else table.figure(plant, name)
    return Comparison(controller, M_p, t_s, holds, study, None if study is None else verdict(table, study, M_p, t_s, holds))


def study_comparison(plant: str, controller: str, runs: ModelRuns, others: list[str], margins: bool = False,
                     twins: Collection[str] = ()) -> Comparison:
    """The controller's nominal M_p and t_s and whether it held each of ``others`` (stable), against the study's figure.

    ``margins``: take the nominal figures from the run measured with margins (the table's), the same loop either way.
    ``twins``: the algorithms whose study controller ships beside this plant's own (``figure_name``).
    """
    overall = runs.metrics(scenario="nominal", margins=margins).overall or {}
    holds = {scenario: bool(runs.metrics(scenario=scenario, margins=False).stable) for scenario in others}
    return compare(plant, controller, overall.get("M_p"), overall.get("t_s"), holds, twins=twins)


def other_tests(plant: str) -> list[str]:
    """The plant's tests besides the nominal one, which a controller as good as the study's must hold."""
    return [s for s in SCENARIOS[plant] if s != "nominal"]
