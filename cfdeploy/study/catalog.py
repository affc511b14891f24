"""The shipped controllers: the LQI exports, the acceptance tests, and the generated trained_models/README.md.

Acceptance (per shipped model): on its plant's nominal step the closed loop
is stable, e_ss is under 2 % of the step and the output settles within the
episode. The Crazyflie's controllers also pass the multi-step profile, and
the multi-step profile under the realities of flight: mass -20 % and +20 %,
each with a 20 ms input delay and 0.01 m of altitude noise.
"""

from __future__ import annotations

import datetime as _dt
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from cfdeploy.controllers.lqi import design_lqi
from cfdeploy.analysis.metrics import METRIC_KEYS
from cfdeploy.controllers.onnx_io import linear_policy_graph
from cfdeploy.controllers.load import trained_models_dir
from cfdeploy.session.simulate import PerturbationOptions, SimConfig, closed_loop, default_profile, measure, prepare
from sim.plants import PLANTS, make_plant
from sim.scenarios import SCENARIOS

ALGORITHM_ORDER = ("lqi", "ddpg", "td3", "ppo", "tdmpc2")
PLANNER_SUFFIX = ".planner.onnx"  # a TD-MPC2 planner graph: the companion of a controller, not one itself
E_SS_LIMIT = 0.02  # fraction of the step


def export_lqi(plant: str, path: Path, samples: int = 10_000) -> float:
    """The plant's LQI as a linear ONNX graph with its card; returns the parity error against the Python LQI."""
    import onnx
    import onnxruntime as ort

    controller = design_lqi(make_plant(plant))
    card = controller.card
    graph = linear_policy_graph(controller.linear_gain(), card.action.low, card.action.high, card)
    rng = np.random.default_rng(0)
    spec = PLANTS[plant].spec
    scale = np.array([abs(spec.step_reference)] * len(card.observations))
    obs = (rng.uniform(-2.0, 2.0, size=(samples, len(card.observations))) * scale).astype(np.float32)
    session = ort.InferenceSession(graph.SerializeToString(), providers=["CPUExecutionProvider"])
    got = np.array([session.run(None, {"obs": o[None, :]})[0][0, 0] for o in obs])
    want = np.array([controller.act(o.astype(np.float64).tolist()) for o in obs])
    error = float(np.max(np.abs(got - want)))
    export = {"exporter": "onnx.helper (MatMul + Clip)", "parity_samples": samples, "parity_max_abs_error": error,
              "parity_reference": "the Python LQI (float64)"}
    card = replace(card, export=export)
    graph = linear_policy_graph(controller.linear_gain(), card.action.low, card.action.high, card)
    path.parent.mkdir(parents=True, exist_ok=True)
    onnx.save(graph, str(path))
    return error


@dataclass
class Check:
    name: str
    passed: bool
    reason: str
    metrics: dict[str, Any] = field(default_factory=dict)


def _run(path: Path, plant: str, scenario: str = "nominal", profile: str | None = None, margins: bool = False,
         perturb: PerturbationOptions | None = None) -> dict[str, Any]:
    config = SimConfig(plant=plant, policy=str(path), scenario=scenario, profile=profile, margins=margins,
                       perturb=perturb or PerturbationOptions())
    run = prepare(config)
    result = closed_loop(run, run.plant, run.profile)
    return measure(run, result, margins=margins)


def judge(name: str, metrics: dict[str, Any]) -> Check:
    """Stable, every step settled within its segment, e_ss under 2 % of each step."""
    if not metrics.get("stable") or metrics["status"] != "complete":
        return Check(name, False, f"not stable ({metrics['status']})", metrics)
    for i, seg in enumerate(metrics["segments"]):
        step = abs(seg["r_to"] - seg["r_from"])
        if step == 0:
            continue
        if seg["t_s"] is None:
            return Check(name, False, f"step {i + 1} did not settle", metrics)
        if seg["e_ss"] > E_SS_LIMIT * step:
            return Check(name, False, f"step {i + 1}: e_ss {seg['e_ss']:.3g} is over 2 % of the step", metrics)
    return Check(name, True, "ok", metrics)


def acceptance(path: Path, plant: str) -> list[Check]:
    checks = [judge("nominal step", _run(path, plant, profile="step"))]
    if plant == "crazyflie":
        checks.append(judge("multistep", _run(path, plant, profile="multistep")))
        for mass in (0.8, 1.2):
            perturb = PerturbationOptions(delay_s=0.02, noise_sigma=0.01, scale={"m": mass})
            checks.append(judge(f"multistep, mass x{mass:g}, 20 ms delay, noise 0.01 m",
                                _run(path, plant, profile="multistep", perturb=perturb)))
    return checks


def shipped_models(root: Path | None = None) -> dict[str, list[Path]]:
    root = root or trained_models_dir()
    found: dict[str, list[Path]] = {}
    for plant in PLANTS:
        paths = sorted((p for p in (root / plant).glob("*.onnx") if not p.name.endswith(PLANNER_SUFFIX)), key=lambda p: (ALGORITHM_ORDER.index(p.stem) if p.stem in ALGORITHM_ORDER else 99, p.stem))
        if paths:
            found[plant] = paths
    return found


def _fmt(value: Any) -> str:
    if value is None:
        return "-"
    if isinstance(value, str):
        return value
    return f"{value:.4g}"


def catalog_markdown(root: Path | None = None) -> str:
    """trained_models/README.md: every shipped controller's metrics per plant and test, and how it was trained."""
    from cfdeploy.controllers.load import read_card

    root = root or trained_models_dir()
    lines = [
        "# Shipped controllers",
        "",
        "Generated by `cfdeploy models table` (do not edit by hand). Every controller is an ONNX file with its",
        "model card in its metadata (`cfdeploy inspect FILE.onnx` prints it); all run through the same",
        "onnxruntime, loop and metrics. GM_dB and DM_s are the empirical margins (bisection in closed-loop",
        "simulation), the same method for every controller. Acceptance: stable, settled within the episode,",
        "e_ss under 2 % of the step; the Crazyflie's also on the multi-step profile and with mass -/+20 %,",
        "20 ms delay and 0.01 m noise.",
        "",
        f"Generated {_dt.date.today().isoformat()}.",
    ]
    for plant, paths in shipped_models(root).items():
        spec = PLANTS[plant].spec
        tests = ["nominal", *[s for s in SCENARIOS[plant] if s != "nominal"]]
        lines += ["", f"## {plant}: {spec.title}", ""]
        profile = default_profile(plant)
        for scenario in tests:
            margins_note = "margins on the nominal plant" if scenario == "nominal" else "margins: see nominal"
            lines += [f"### {scenario} ({profile} profile; {margins_note})", "", "| controller | " + " | ".join(METRIC_KEYS) + " | stable |",
                      "|---" * (len(METRIC_KEYS) + 2) + "|"]
            for path in paths:
                metrics = _run(path, plant, scenario=scenario, margins=scenario == "nominal")
                row = [_fmt(metrics["overall"].get(k)) for k in METRIC_KEYS]
                lines.append(f"| {path.stem} | " + " | ".join(row) + f" | {'yes' if metrics['stable'] else 'NO'} |")
            lines.append("")
        lines += ["### acceptance and training", "", "| controller | acceptance | steps | seed | wall time [s] | parity error | trained with |",
                  "|---|---|---|---|---|---|---|"]
        for path in paths:
            card = read_card(path)
            checks = acceptance(path, plant)
            verdict = "pass" if all(c.passed for c in checks) else "FAIL: " + "; ".join(f"{c.name}: {c.reason}" for c in checks if not c.passed)
            training = card.training
            steps, seed, wall = (training.get(k, "-") for k in ("steps", "seed", "wall_time_s"))
            before = training.get("continued_from") or {}
            if before.get("steps") is not None:  # a training that went on from a saved model: both parts
                steps = f"{before['steps']} + {steps}"
                seed = f"{before.get('seed', '-')}, then {seed}"
                wall = f"{before.get('wall_time_s', '-')} + {wall}"
            lines.append(
                f"| {path.stem} | {verdict} | {steps} | {seed} | {wall} | {_fmt(card.export.get('parity_max_abs_error'))} | "
                f"{training.get('library', training.get('method', '-'))} |"
            )
    return "\n".join(lines) + "\n"
