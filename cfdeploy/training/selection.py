"""Checkpoint selection: the policy is measured on the plant's own tests while it trains, and the best is kept.

A training's last policy is not its best: TD3 and DDPG wander from one
policy to the next as the critic moves, and the return they are trained on
is not the figure a user judges a controller by. With ``--select-by``,
``cfdeploy train`` exports the policy every ``--select-every`` steps (and at
the end), measures it as the chosen criterion says, and exports the best one
as ``<algo>.onnx`` (its model saved as ``<algo>.zip``; the last one as
``<algo>.last.zip``). Every checkpoint's ONNX stays in ``checkpoints/``, and
the card records each one's figures (``training.selection``).

Each criterion gives a checkpoint a *shortfall*: 0 where it meets everything
the criterion asks, more the further it is from it, so that a checkpoint that
misses by a little ranks before one that misses by much. Ties among those
that meet it are broken by the ISE of the nominal test (``flight``: the mean
ISE of its dry runs, on the vehicles it is to fly; ``cost``: J). Every criterion
counts a failed acceptance check (``cfdeploy models accept``) as a whole unit:
a controller that is not accepted is not shipped, whatever else it does.

- ``acceptance``: the acceptance checks alone.
- ``study``: the study's nominal figures (``cfdeploy bench``'s comparison):
  M_p at most the study's plus 5 points, t_s at most 1.1 times the study's,
  the plant's other tests held.
- ``cost``: the training cost J on the plant's nominal test (the Crazyflie: its
  multi-step profile), the figure the training optimises (``cfdeploy.criteria.
  training_cost``); among the accepted checkpoints the lowest J wins.
- ``flight`` (the Crazyflie): the targets of a controller fit to fly, on the
  dry run of the multi-step profile on the realistic vehicle of every
  calibration trained on: each step's M_p at most 25 %, t_s at most 4 s,
  IACER at most 1.5 times the LQI's on the same vehicle.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

from cfdeploy.criteria.acceptance import acceptance
from cfdeploy.criteria.flight_targets import MAX_IACER_RATIO, MAX_OVERSHOOT_PCT, MAX_SETTLING_S, realistic_metrics
from cfdeploy.criteria.model_runs import ModelRuns
from cfdeploy.criteria.study_figures import other_tests, study_comparison, study_nominal
from cfdeploy.criteria.training_cost import training_cost
from cfdeploy.record import Metrics
from cfdeploy.runtime.errors import BadInput

CRITERIA = ("acceptance", "study", "cost", "flight")


@dataclass
class Evaluation:
    """One checkpoint's figures under the criterion."""

    step: int
    shortfall: float  # 0: meets the criterion; the larger, the further from it
    meets: bool
    tiebreak: float  # the nominal ISE (flight: the dry runs' mean ISE): among equal shortfalls, the lower wins
    summary: str
    onnx: str
    candidate: bool = True  # False: measured and recorded only (a warm start's policy, before or within its hold)

    def key(self) -> tuple[float, float]:
        return (round(self.shortfall, 9), self.tiebreak)


@dataclass
class Selection:
    """What ``--select-by`` and ``--select-every`` asked for, and the checkpoints measured so far."""

    criterion: str
    every: int
    until_met: bool = False  # stop the training at the first checkpoint that meets the criterion
    calibrations: list[str | None] = field(default_factory=lambda: [None])  # the flight criterion's vehicles
    evaluations: list[Evaluation] = field(default_factory=list)

    def check(self, plant: str, algo: str) -> None:
        """BadInput for a selection that cannot run on ``plant`` with ``algo``, before any training starts."""
        if self.criterion not in CRITERIA:
            raise BadInput(f"--select-by: unknown criterion {self.criterion!r}; choose one of {', '.join(CRITERIA)}")
        if self.every < 1:
            raise BadInput(f"--select-every must be at least 1, not {self.every}")
        if self.criterion == "flight" and plant != "crazyflie":
            raise BadInput(f"--select-by flight is the Crazyflie's (its dry run on the realistic vehicle); the {plant} plant has none")
        if self.criterion == "study" and plant not in study_nominal().figures:
            raise BadInput(f"--select-by study: the study has no figures for the {plant} plant")
        if algo == "tdmpc2":
            raise BadInput("--select-by is stable-baselines3's (DDPG, TD3, PPO); TD-MPC2's planner is exported at the end only")

    def best(self) -> Evaluation | None:
        candidates = [e for e in self.evaluations if e.candidate]
        return min(candidates, key=Evaluation.key) if candidates else None

    def measure(self, onnx: Path, plant: str, algo: str, step: int, candidate: bool = True) -> Evaluation:
        """Measure the checkpoint at ``onnx`` and keep its figures; True in ``meets`` where it meets the criterion."""
        shortfall, tiebreak, summary = _CRITERION[self.criterion](self, Path(onnx), plant, algo)
        evaluation = Evaluation(step, shortfall, shortfall == 0.0 and candidate, tiebreak, summary, str(onnx), candidate)
        self.evaluations.append(evaluation)
        return evaluation

    def record(self) -> dict[str, Any]:
        best = self.best()
        return {"criterion": self.criterion, "every": self.every, "until_met": self.until_met,
                "calibrations": [_named(c) for c in self.calibrations] if self.criterion == "flight" else None,
                "best_step": None if best is None else best.step,
                "checkpoints": [{**asdict(e), "onnx": Path(e.onnx).name} for e in self.evaluations]}


def _acceptance_part(onnx: Path, plant: str) -> tuple[int, float, list[str], Any]:
    """Failed acceptance checks, the nominal ISE, the names of the failed checks, and the runs (to reuse)."""
    runs = ModelRuns(onnx, plant)
    checks = acceptance(onnx, plant, runs)
    failed = [c.name for c in checks if not c.passed]
    ise = (runs.metrics(profile="step").overall or {}).get("ISE")
    tiebreak = float(ise) if ise is not None and math.isfinite(ise) else math.inf
    return len(failed), tiebreak, failed, runs


def _acceptance(selection: Selection, onnx: Path, plant: str, algo: str) -> tuple[float, float, str]:
    failed, tiebreak, names, _ = _acceptance_part(onnx, plant)
    return float(failed), tiebreak, "accepted" if not failed else "not accepted: " + ", ".join(names)


def _study(selection: Selection, onnx: Path, plant: str, algo: str) -> tuple[float, float, str]:
    failed, tiebreak, names, runs = _acceptance_part(onnx, plant)
    item = study_comparison(plant, algo, runs, other_tests(plant))
    shortfall = float(failed)
    if item.verdict is not None:
        v = item.verdict
        # A unit per 10 points over (at most 5), and per 110 % of the study's t_s over (at most 2: not settled).
        shortfall += 5.0 if v.M_p_excess is None else min(5.0, max(0.0, v.M_p_excess) / 10.0)
        shortfall += 2.0 if v.t_s_ratio is None else min(2.0, max(0.0, v.t_s_ratio / 1.1 - 1.0))
        shortfall += sum(1.0 for held in item.holds.values() if not held)
    mp, ts = item.M_p, item.t_s
    text = f"M_p {_fmt(mp)} %, t_s {_fmt(ts)} s: " + ("within the study's bound" if item.verdict and item.verdict.within
                                                      else (item.verdict.cell if item.verdict else "no study figure"))
    return shortfall, tiebreak, text + ("" if not failed else "; not accepted: " + ", ".join(names))


def _cost(selection: Selection, onnx: Path, plant: str, algo: str) -> tuple[float, float, str]:
    failed, _, names, runs = _acceptance_part(onnx, plant)
    cost = training_cost(plant, runs.result())
    J = math.inf if cost is None or not math.isfinite(cost.J) else cost.J
    return float(failed), J, f"J {_fmt(J)}" + ("" if not failed else "; not accepted: " + ", ".join(names))


_LQI_IACER: dict[str | None, float] = {}


def lqi_iacer(calibration: str | None) -> float:
    """The shipped LQI's IACER on the dry run of the multi-step profile on the realistic vehicle of ``calibration``."""
    if calibration not in _LQI_IACER:
        _LQI_IACER[calibration] = float(realistic_metrics("lqi", calibration).overall["IACER"])
    return _LQI_IACER[calibration]


def flight_shortfall(metrics: Metrics, lqi: float) -> tuple[float, str]:
    """How far one dry run is from the flight targets (``cfdeploy.criteria.flight_targets``), and the figures as text."""
    if metrics.status != "complete":
        return 4.0 * 3 + 2.0, f"the run stopped ({metrics.status})"
    steps = [s for s in metrics.segments if s["r_to"] != s["r_from"]]
    shortfall = 0.0
    for s in steps:  # a unit per target's worth over, at most 2 each (a step that does not settle: 2)
        shortfall += min(2.0, max(0.0, (s["M_p"] or 0.0) / MAX_OVERSHOOT_PCT - 1.0))
        shortfall += 2.0 if s["t_s"] is None else min(2.0, max(0.0, s["t_s"] / MAX_SETTLING_S - 1.0))
    ratio = float(metrics.overall["IACER"]) / lqi
    shortfall += min(2.0, max(0.0, ratio / MAX_IACER_RATIO - 1.0))
    text = ("M_p " + "/".join(_fmt(s["M_p"]) for s in steps) + " %, t_s " + "/".join(_fmt(s["t_s"]) for s in steps)
            + f" s, IACER {ratio:.2f} x LQI")
    return shortfall, text


def _flight(selection: Selection, onnx: Path, plant: str, algo: str) -> tuple[float, float, str]:
    failed, _, names, _ = _acceptance_part(onnx, plant)
    shortfall, texts, ises = float(failed), [], []
    for calibration in selection.calibrations:
        metrics = realistic_metrics(onnx, calibration)
        part, text = flight_shortfall(metrics, lqi_iacer(calibration))
        shortfall += part
        texts.append(f"{Path(calibration).stem if calibration else 'default'}: {text}")
        ise = (metrics.overall or {}).get("ISE")
        ises.append(float(ise) if ise is not None and math.isfinite(ise) else math.inf)
    # Among checkpoints fit to fly, the one that tracks best on the vehicles themselves (the dry runs' mean ISE).
    tiebreak = sum(ises) / len(ises)
    return shortfall, tiebreak, "; ".join(texts) + ("" if not failed else "; not accepted: " + ", ".join(names))


_CRITERION: dict[str, Callable[[Selection, Path, str, str], tuple[float, float, str]]] = {
    "acceptance": _acceptance, "study": _study, "cost": _cost, "flight": _flight}


def _named(calibration: str | None) -> str:
    """A calibration as the card records it: the repository's path where it is one of its files, else its file name."""
    if calibration is None:
        return "default"
    path = Path(calibration).resolve()
    root = Path(__file__).resolve().parents[2]
    return path.relative_to(root).as_posix() if path.is_relative_to(root) else path.name


def _fmt(value: Any) -> str:
    return "-" if value is None else f"{value:.3g}"
