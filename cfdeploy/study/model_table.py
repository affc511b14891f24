"""The shipped controllers' table, trained_models/README.md: metrics per plant and test, acceptance, training."""

from __future__ import annotations

import datetime as _dt
import math
from collections.abc import Collection
from pathlib import Path

from cfdeploy.analysis.metrics import METRIC_KEYS, response_label
from cfdeploy.controllers.load import read_card, trained_models_dir
from cfdeploy.criteria.acceptance import acceptance
from cfdeploy.criteria.judgement import LABEL_LEGEND, PlantOptima, plant_optima
from cfdeploy.criteria.model_runs import ModelRuns
from cfdeploy.criteria.study_figures import figure_name, other_tests, study_comparison, study_twin, study_twins, twin_of
from cfdeploy.criteria.training_cost import training_cost
from cfdeploy.reporting.format import fmt
from cfdeploy.runtime.errors import BadInput
from cfdeploy.session.simulate import default_profile
from cfdeploy.study.bench_rows import MARGIN_LEGEND, RESPONSE_LEGEND, margin_summary, margin_text
from cfdeploy.study.realistic_table import NOTES, notes_section, realistic_section
from cfdeploy.study.study_tables import COMPARISON_COLUMNS, bound_note, comparison_cells
from sim.plants import PLANTS

ALGORITHM_ORDER = ("lqi", "ddpg", "td3", "ppo", "tdmpc2")
PLANNER_SUFFIX = ".planner.onnx"  # a TD-MPC2 planner graph: the companion of a controller, not one itself


def order_key(stem: str) -> tuple[float, str]:
    """Where a shipped controller's row goes: ALGORITHM_ORDER, a study controller (``ppo_study``) just after the plant's
    own controller of its algorithm."""
    algorithm = twin_of(stem)
    if algorithm is not None:
        return (ALGORITHM_ORDER.index(algorithm) + 0.5, stem)
    return (ALGORITHM_ORDER.index(stem) if stem in ALGORITHM_ORDER else 99, stem)


def shipped_models(root: Path | None = None) -> dict[str, list[Path]]:
    """The controllers in trained_models/ per plant, in ALGORITHM_ORDER (planner graphs left out)."""
    root = root or trained_models_dir()
    found: dict[str, list[Path]] = {}
    for plant in PLANTS:
        controllers = (p for p in (root / plant).glob("*.onnx") if not p.name.endswith(PLANNER_SUFFIX))
        paths = sorted(controllers, key=lambda p: order_key(p.stem))
        if paths:
            found[plant] = paths
    return found


def shipped_twins(paths: list[Path]) -> frozenset[str]:
    """The algorithms of which a plant ships a study controller, ``<algo>_study.onnx``, among ``paths`` (the Crazyflie:
    beside its flight controllers, ``<algo>.onnx``, on the flight weights)."""
    return study_twins(p.stem for p in paths)


def row_name(stem: str, twins: Collection[str]) -> str:
    """A controller's row: its file's stem; the two of an algorithm in ``twins`` (``shipped_twins``) named by their
    weights, "ppo (study weights)" for ppo_study and "ppo (flight weights)" for ppo."""
    algorithm = twin_of(stem)
    if algorithm is not None:
        return f"{algorithm} (study weights)"
    if stem in twins:
        return f"{stem} (flight weights)"
    return stem


def flies(stem: str) -> bool:
    """Whether a shipped controller is one to fly (the realistic vehicle's table): not a study controller."""
    return twin_of(stem) is None


def on_study_weights(path: Path) -> bool:
    """Whether the model at ``path`` is on its plant's study weights: its card's cost names them ("weights": "study"),
    or its Q and R are the plant's (a learned controller's card names no weights)."""
    card = read_card(path)
    if card.cost.get("weights") is not None:
        return card.cost["weights"] == "study"
    spec = PLANTS[card.plant].spec
    Q, R = card.cost.get("Q"), card.cost.get("R")
    return Q is not None and R is not None and len(Q) == len(spec.Q) and \
        all(math.isclose(a, b, rel_tol=1e-9) for a, b in zip(Q, spec.Q)) and math.isclose(R, spec.R, rel_tol=1e-9)


def study_twins_note(twins: Collection[str], bench: bool = False) -> str:
    """What the Crazyflie's two kinds of controller are and how the tables (``bench``: the bench's) read them;
    ``twins``: the algorithms it ships in both kinds."""
    names = sorted(twins, key=ALGORITHM_ORDER.index)
    if bench:
        where = ("the study controller alone runs the reduced model's tests and is set beside the study's figures for its "
                 "algorithm, the flight one alone the realistic vehicle's test")
        alone = "that one runs every test and is set beside the study's figures"
    else:
        where = ("the study controller is the one set beside the study's figures for its algorithm, the flight one the "
                 "one in the realistic vehicle's table")
        alone = "that one is set beside the study's figures and is in the realistic vehicle's table"
    text = ("The Crazyflie ships two kinds of controller. A flight controller, named by its algorithm alone (ppo.onnx), is "
            "one to fly (cfdeploy fly --policy ppo): designed or trained on the flight weights, it is measured on the "
            "realistic vehicle against the flight targets (the flight LQI's IACER is their reference). A study controller, "
            "its algorithm's name with _study (ppo_study.onnx), is designed or trained on the reduced model with the study's "
            "weights (identified from its LQI row), as the study's controllers were, and is not flown. Where an algorithm "
            "ships both, the two are named by their weights, 'ppo (study weights)' and 'ppo (flight weights)': "
            f"{where}. Where it ships only its flight controller, {alone}. Shipped in both kinds: "
            f"{', '.join(study_twin(n) + '.onnx beside ' + n + '.onnx' for n in names)}.")
    if "lqi" in names:
        text += (" The LQI on the study's weights is unfit to fly: it saturates its thrust on every step, and fails a "
                 "Crazyflie controller's acceptance (unstable on the 1 m step, and with the mass at -/+20 %, 20 ms delay "
                 "and noise).")
    return text


def catalog_markdown(root: Path | None = None) -> str:
    """trained_models/README.md: every shipped controller's metrics per plant and test, and how it was trained."""
    root = root or trained_models_dir()
    shipped = shipped_models(root)
    crazyflie_twins = shipped_twins(shipped.get("crazyflie", []))
    lines = [
        "# Shipped controllers",
        "",
        "Generated by `cfdeploy models table` (do not edit by hand). Every controller is an ONNX file with its",
        "model card in its metadata (`cfdeploy inspect FILE.onnx` prints it); all run through the same",
        "onnxruntime, loop and metrics. GM_dB and DM_s are the empirical margins (bisection in closed-loop",
        "simulation), the same method for every controller. Acceptance: stable, settled within the episode,",
        "e_ss under 2 % of the step; the Crazyflie's also on the multi-step profile and with mass -/+20 %,",
        "20 ms delay and 0.01 m noise.",
        f"The Crazyflie's are also measured on the realistic vehicle; {NOTES} (kept by hand) is appended at the end.",
        "",
        RESPONSE_LEGEND.replace(" Over several seeds, how many of them ended each way.", ""),
        "",
        MARGIN_LEGEND.replace("in bench.json under 'prior'", "in the run's metrics.json, margins.empirical.prior")
        .replace("the margins' note", "metrics.json's margins.empirical.note"),
        "",
        "Each plant's nominal test is set beside the study's own figures (\"beside the study\"). " + bound_note(),
        "",
        LABEL_LEGEND,
        "",
        *([study_twins_note(crazyflie_twins), ""] if crazyflie_twins else []),
        f"Generated {_dt.date.today().isoformat()}.",
    ]
    for plant, paths in shipped.items():
        spec = PLANTS[plant].spec
        twins = shipped_twins(paths)
        tests = ["nominal", *other_tests(plant)]
        runs = {path: ModelRuns(path, plant) for path in paths}  # the nominal row is also an acceptance check: run once
        lines += ["", f"## {plant}: {spec.title}", ""]
        profile = default_profile(plant)
        for scenario in tests:
            margins_note = "margins on the nominal plant" if scenario == "nominal" else "margins: see nominal"
            lines += [f"### {scenario} ({profile} profile; {margins_note})", "", "| controller | " + " | ".join(METRIC_KEYS) + " | response |",
                      "|---" * (len(METRIC_KEYS) + 2) + "|"]
            for path in paths:
                metrics = runs[path].metrics(scenario=scenario, margins=scenario == "nominal")
                margins = margin_summary(metrics.margins, planner=False) if metrics.measured and metrics.margins else None
                row = [margin_text(margins, k) if margins and k in ("GM_dB", "DM_s") else fmt((metrics.overall or {}).get(k))
                       for k in METRIC_KEYS]
                response = response_label(metrics.status, metrics.stable, metrics.settled)
                lines.append(f"| {row_name(path.stem, twins)} | " + " | ".join(row) + f" | {response} |")
            lines.append("")
        lines += study_lines(plant, paths, runs, tests[1:])
        lines += ["### acceptance and training", "", "| controller | acceptance | steps | seed | wall time [s] | parity error | trained with |",
                  "|---|---|---|---|---|---|---|"]
        for path in paths:
            card = read_card(path)
            checks = acceptance(path, plant, runs[path])
            verdict = "pass" if all(c.passed for c in checks) else "FAIL: " + "; ".join(f"{c.name}: {c.reason}" for c in checks if not c.passed)
            training = card.training
            steps, seed, wall = (training.get(k, "-") for k in ("steps", "seed", "wall_time_s"))
            before = training.get("continued_from") or {}
            if before.get("steps") is not None:  # a training that went on from a saved model: both parts
                steps = f"{before['steps']} + {steps}"
                seed = f"{before.get('seed', '-')}, then {seed}"
                wall = f"{before.get('wall_time_s', '-')} + {wall}"
            lines.append(
                f"| {row_name(path.stem, twins)} | {verdict} | {steps} | {seed} | {wall} | {fmt(card.export.get('parity_max_abs_error'))} | "
                f"{training.get('library', training.get('method', '-'))}"
                f"{', warm-started from the ' + training['warm_start']['controller'].upper() if training.get('warm_start') else ''} |"
            )
        if plant == "crazyflie":
            lines += realistic_section([p for p in paths if flies(p.stem)])
    lines += notes_section(root)
    return "\n".join(lines) + "\n"


def optima_of(plant: str) -> tuple[PlantOptima | None, str | None]:
    """J* and the study's bounds' J*_bound of ``plant`` (solved once a process), or None and why (CasADi missing, say)."""
    try:
        return plant_optima(plant), None
    except BadInput as exc:
        return None, str(exc)


def optimum_line(optima: PlantOptima | None, why: str | None) -> str:
    """The plant's J* and its optimal response's M_p and t_s, in one sentence; or why it is left out."""
    if optima is None:
        return f"J* left out: {why}."
    overall = optima.best.metrics()["overall"]
    bounds = "; ".join(f"{algo} {fmt(optima.J_star_bound(algo))}" for algo in optima.bounds)
    return (f"J* = {fmt(optima.J_star)}: the lowest J any input within the plant's bounds achieves on this test; its response "
            f"overshoots by M_p {fmt(overall['M_p'])} % and settles in t_s {fmt(overall['t_s'])} s (docs/optimum.md). "
            f"J*_bound within each algorithm's study bound: {bounds or '-'}.")


def study_lines(plant: str, paths: list[Path], runs: dict[Path, ModelRuns], others: list[str]) -> list[str]:
    """The markdown lines of a plant's "beside the study" table: nominal M_p and t_s beside the study's, the verdict, and
    J beside J* with the label of each learned controller (judged by both)."""
    held = f"; other tests: {' and '.join(others)}, held where stable" if others else ""
    twins = shipped_twins(paths)
    optima, why = optima_of(plant)
    columns = [*COMPARISON_COLUMNS, "J (training cost)", "J/J*", "integral of e at the end", "judged by both"]
    lines = [f"### beside the study (the nominal test's M_p and t_s{held})", "",
             "| " + " | ".join(columns) + " |", "|---" * len(columns) + "|"]
    for path in paths:
        item = study_comparison(plant, path.stem, runs[path], others, margins=True, twins=twins)
        cost = training_cost(plant, runs[path].result(scenario="nominal"))
        J = None if cost is None else cost.J
        within = None if item.verdict is None else item.verdict.within
        judged = optima.judge(figure_name(path.stem, twins) or path.stem, within, J) if optima is not None else None
        cost_cells = ["-", "-", "-"] if cost is None else [fmt(cost.J), fmt(judged.ratio if judged else None), fmt(cost.integral_e_end)]
        label = judged.label if judged is not None and judged.label else "-"
        lines.append("| " + " | ".join([*comparison_cells(item, fmt, row_name(path.stem, twins)), *cost_cells, label]) + " |")
    return [*lines, "", optimum_line(optima, why), "", COST_NOTE, ""]


COST_NOTE = ("J: the cost the learned controllers were trained to minimise, on this run (cfdeploy/criteria/training_cost.py): the "
             "plant's quadratic cost in deviations from the reference's equilibrium, the integral of the error as it is. "
             "It grows for as long as that integral stays away from zero, so under it an overshoot that returns the "
             "integral to zero is part of the optimum, and a response that never overshoots pays its lag's area squared "
             "for every second left. The LQI is designed on the same weights for the integral's deviation from its own "
             "equilibrium, so its J here is large by design. A learned controller with a lower J than another is better "
             "at what it was trained for, whatever its M_p.")
