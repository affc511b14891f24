"""The targets of a Crazyflie controller fit to fly, judged on the dry run of a flight on the realistic vehicle.

The dry run is ``cfdeploy sim --policy X --vehicle realistic --profile multistep``: the flight's take-off
first, then the multi-step profile, measured over the profile as a flight is. A controller fit to fly
overshoots every step by at most ``MAX_OVERSHOOT_PCT``, settles each within ``MAX_SETTLING_S``, and has an
IACER at most ``MAX_IACER_RATIO`` times the LQI's on the same vehicle.
"""

from __future__ import annotations

from pathlib import Path

from cfdeploy.record import Metrics
from cfdeploy.session.closed_loop import closed_loop
from cfdeploy.session.simulate import SimConfig, measure_run, prepare

MAX_OVERSHOOT_PCT = 25.0
MAX_SETTLING_S = 4.0
MAX_IACER_RATIO = 1.5


def realistic_metrics(path: Path | str, calibration: str | None = None) -> Metrics:
    """The metrics of the dry run of ``path`` (or a shipped model's name) on the realistic vehicle of
    ``calibration`` (None: the default; multistep, no margins)."""
    run = prepare(SimConfig(plant="crazyflie", policy=str(path), profile="multistep", vehicle="realistic", margins=False,
                            calibration=calibration))
    return measure_run(run, closed_loop(run, run.plant, run.profile), margins=False)


def meets_flight_targets(metrics: Metrics, lqi_iacer: float | None) -> bool:
    """Whether the dry run's ``metrics`` meet every target; ``lqi_iacer``: the LQI's IACER on the same vehicle."""
    steps = [s for s in metrics.segments if s["r_to"] != s["r_from"]]
    ratio = metrics.overall["IACER"] / lqi_iacer if lqi_iacer else None
    return (metrics.status == "complete"
            and all(s["M_p"] is not None and s["M_p"] <= MAX_OVERSHOOT_PCT for s in steps)
            and all(s["t_s"] is not None and s["t_s"] <= MAX_SETTLING_S for s in steps)
            and ratio is not None and ratio <= MAX_IACER_RATIO)
