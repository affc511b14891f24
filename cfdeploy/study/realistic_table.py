"""The Crazyflie controllers on the realistic vehicle: the part of trained_models/README.md a flight cares about.

Every shipped Crazyflie controller (the LQI included) is run as
``cfdeploy sim --policy X --vehicle realistic --profile multistep`` runs it
(the dry run of a flight, on the default calibration) and judged by the
targets of a controller fit to fly (``cfdeploy.criteria.flight_targets``).
The table also says what each controller was trained on (its card's vehicle
and randomisation).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from cfdeploy.controllers.load import read_card
from cfdeploy.criteria.flight_targets import MAX_IACER_RATIO, MAX_OVERSHOOT_PCT, MAX_SETTLING_S, meets_flight_targets, realistic_metrics
from cfdeploy.reporting.format import fmt
from cfdeploy.safety.limits import SafetyLimits

COMMAND = "cfdeploy sim --policy {name} --vehicle realistic --profile multistep"
NOTES = "NOTES.md"  # trained_models/NOTES.md: kept by hand, appended below the generated part


def _trained_on(training: dict[str, Any]) -> str:
    vehicle = training.get("vehicle")
    if not training:
        return "-"
    if not vehicle:
        return "reduced model"
    if "calibrations" in vehicle:  # a mixture: each episode one of them (cfdeploy.training.vehicle_randomisation)
        parts = [_trained_on({"vehicle": one}).removeprefix("realistic ") for one in vehicle["calibrations"]]
        return "realistic, each episode one of: " + "; ".join(parts)
    spreads = []
    for name, spread in vehicle.get("randomisation", {}).items():
        if spread["kind"] == "relative":
            spreads.append(f"{name} x{spread['low']:g}..{spread['high']:g}")
        elif spread["kind"] == "absolute":
            spreads.append(f"{name} {spread['low']:g}..{spread['high']:g}")
        else:
            spreads.append(f"{name} +-{spread['high']:g}")
    return f"realistic ({vehicle.get('calibration')}; " + (", ".join(spreads) or "not randomised") + ")"


def realistic_section(paths: list[Path]) -> list[str]:
    """The markdown lines of the realistic-vehicle section for the Crazyflie's controllers ``paths``."""
    results = {path: realistic_metrics(path) for path in paths}
    lqi = next((m for p, m in results.items() if p.stem == "lqi"), None)
    lqi_iacer = lqi.overall["IACER"] if lqi is not None else None
    lines = [
        "", "### realistic vehicle (the dry run of a flight; default calibration)", "",
        f"Measured with `{COMMAND.format(name='X')}`: thrust map and lag, drag, ground",
        "effect, the floor, a delayed noisy estimate, battery sag; the flight's take-off first (a ramp from the floor at",
        f"{SafetyLimits().takeoff_rate_m_s:g} m/s), then the profile, measured over the profile as a flight is. Targets of a "
        "controller fit to fly: every",
        f"step's M_p at most {MAX_OVERSHOOT_PCT:g} %, t_s at most {MAX_SETTLING_S:g} s, IACER at most {MAX_IACER_RATIO:g} x the LQI's.",
        "",
        "| controller | M_p per step | t_s per step | IACER | IACER / LQI's | targets | trained on |",
        "|---|---|---|---|---|---|---|",
    ]
    for path, metrics in results.items():
        segments = [s for s in metrics.segments if s["r_to"] != s["r_from"]]
        overshoot = [s["M_p"] for s in segments]
        settling = [s["t_s"] for s in segments]
        iacer = metrics.overall["IACER"]
        ratio = iacer / lqi_iacer if lqi_iacer else None
        met = meets_flight_targets(metrics, lqi_iacer)
        card = read_card(path)
        lines.append(f"| {path.stem} | {' / '.join(fmt(m) for m in overshoot)} | {' / '.join(fmt(t) for t in settling)} | "
                     f"{fmt(iacer)} | {fmt(ratio)} | {'met' if met else 'NOT met'} | {_trained_on(card.training)} |")
    return lines


def notes_section(root: Path) -> list[str]:
    """trained_models/NOTES.md, where it exists: what a person measured (flights) and wrote, below the table."""
    path = root / NOTES
    if not path.is_file():
        return []
    return ["", path.read_text().rstrip()]
