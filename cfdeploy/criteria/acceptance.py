"""The acceptance tests of a shipped controller.

Acceptance (per shipped model): on its plant's nominal step the closed loop
is stable, e_ss is under 2 % of the step and the output settles within the
episode. The Crazyflie's controllers also pass the multi-step profile, and
the multi-step profile under the realities of flight: mass -20 % and +20 %,
each with a 20 ms input delay and 0.01 m of altitude noise.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from cfdeploy.criteria.model_runs import ModelRuns
from cfdeploy.record import Metrics
from cfdeploy.session.simulate import PerturbationOptions

E_SS_LIMIT = 0.02  # fraction of the step


@dataclass
class Check:
    name: str
    passed: bool
    reason: str
    metrics: Metrics  # the run the check judged


def judge(name: str, metrics: Metrics) -> Check:
    """Stable, every step settled within its segment, e_ss under 2 % of each step."""
    if not metrics.stable or metrics.status != "complete":
        why = metrics.instability if metrics.status == "complete" else None
        return Check(name, False, f"unstable ({why or metrics.status})", metrics)
    for i, seg in enumerate(metrics.segments):
        step = abs(seg["r_to"] - seg["r_from"])
        if step == 0:
            continue
        if seg["t_s"] is None:
            return Check(name, False, f"step {i + 1} did not settle (the loop is stable: not settled)", metrics)
        if seg["e_ss"] > E_SS_LIMIT * step:
            return Check(name, False, f"step {i + 1}: e_ss {seg['e_ss']:.3g} is over 2 % of the step", metrics)
    return Check(name, True, "ok", metrics)


def acceptance(path: Path, plant: str, runs: ModelRuns | None = None) -> list[Check]:
    """The model's checks on its plant, in order; ``runs``: the model's runs already made (the model table's)."""
    if runs is None:
        runs = ModelRuns(path, plant)
    checks = [judge("nominal step", runs.metrics(profile="step"))]
    if plant == "crazyflie":
        checks.append(judge("multistep", runs.metrics(profile="multistep")))
        for mass in (0.8, 1.2):
            perturb = PerturbationOptions(delay_s=0.02, noise_sigma=0.01, scale={"m": mass})
            checks.append(judge(f"multistep, mass x{mass:g}, 20 ms delay, noise 0.01 m",
                                runs.metrics(profile="multistep", perturb=perturb)))
    return checks
