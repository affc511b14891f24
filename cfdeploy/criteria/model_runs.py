"""One model's simulated runs on its plant, made once and measured for whichever criterion asks."""

from __future__ import annotations

from pathlib import Path

from cfdeploy.record import Metrics
from cfdeploy.runtime.loop import LoopResult
from cfdeploy.session.closed_loop import closed_loop
from cfdeploy.session.simulate import PerturbationOptions, SimConfig, SimRun, default_profile, measure_run, prepare


class ModelRuns:
    """One model's simulated runs on its plant, each prepared and run once, whoever asks for it.

    The model table and the acceptance tests ask for some of the same runs:
    the nominal benchmark profile is a table row (with margins) and an
    acceptance check (without). A run is keyed by what makes its loop
    (scenario, profile, perturbations); its metrics with and without margins
    are measured from that one loop. The margin tests run loops of their own
    after it, and every loop resets the controller and the plant (the
    planner's generator included), so a run's metrics do not depend on which
    caller asked first.
    """

    def __init__(self, path: Path, plant: str):
        self.path = path
        self.plant = plant
        self._loops: dict[tuple[str, str, str], tuple[SimRun, LoopResult]] = {}
        self._metrics: dict[tuple[tuple[str, str, str], bool], Metrics] = {}

    def metrics(self, scenario: str = "nominal", profile: str | None = None, margins: bool = False,
                perturb: PerturbationOptions | None = None) -> Metrics:
        """The run's metrics (what its metrics.json would hold); ``profile`` None is the plant's benchmark profile."""
        perturb = perturb or PerturbationOptions()
        key = (scenario, profile or default_profile(self.plant), repr(perturb))
        if (key, margins) not in self._metrics:
            run, result = self._loop(key, scenario, profile, perturb, margins)
            self._metrics[(key, margins)] = measure_run(run, result, margins=margins)
        return self._metrics[(key, margins)]

    def result(self, scenario: str = "nominal", profile: str | None = None, perturb: PerturbationOptions | None = None) -> LoopResult:
        """The run's loop (its log's rows), made once as for ``metrics``."""
        perturb = perturb or PerturbationOptions()
        key = (scenario, profile or default_profile(self.plant), repr(perturb))
        return self._loop(key, scenario, profile, perturb, margins=False)[1]

    def _loop(self, key: tuple[str, str, str], scenario: str, profile: str | None, perturb: PerturbationOptions,
              margins: bool) -> tuple[SimRun, LoopResult]:
        if key not in self._loops:
            config = SimConfig(plant=self.plant, policy=str(self.path), scenario=scenario, profile=profile, margins=margins,
                               perturb=perturb)
            run = prepare(config)
            self._loops[key] = (run, closed_loop(run, run.plant, run.profile))
        return self._loops[key]
