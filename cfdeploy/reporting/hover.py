"""What a flight's take-off found of its vehicle's hover, in words: the flight's terminal line and the report's."""

from __future__ import annotations

from typing import Any

from cfdeploy.reporting.document import Paragraph

CALIBRATE_OVER_PCT = 10.0  # a hover this far from the calibration's is worth a calibration (the integral makes up 8 %)


def hover_difference_line(hover: dict[str, Any] | None) -> str | None:
    """One line on the hover the take-off found beside the calibration's (None before a lift-off was tried); beyond
    ``CALIBRATE_OVER_PCT`` it suggests ``cfdeploy calibrate``."""
    if not hover or "calibration_hover_n" not in hover:
        return None
    cal_n, cal_units = hover["calibration_hover_n"], hover.get("calibration_hover_units")
    if hover.get("found_hover_n") is None:
        return (f"hover: the vehicle never lifted off (ramp to {hover['ramp']['limit_n']:.3f} N); the calibration's is "
                f"{cal_n:.3f} N: check the battery and calibrate (cfdeploy calibrate)")
    found_n, pct = hover["found_hover_n"], hover["difference_pct"]
    units = f" ({hover['found_hover_units']:.0f} units against {cal_units:.0f})" if cal_units is not None else ""
    line = f"hover: the take-off found {found_n:.3f} N, {pct:+.1f} % from the calibration's {cal_n:.3f} N{units}"
    if abs(pct) > CALIBRATE_OVER_PCT:
        line += f"; over {CALIBRATE_OVER_PCT:g} %: calibrate this vehicle (cfdeploy calibrate RUN_DIR --out cal.json)"
    return line


def takeoff_paragraphs(runs: list[Any]) -> list[Paragraph]:
    """For each flown run whose manifest has the hover its take-off found (``hover``), its line; flagged beyond
    ``CALIBRATE_OVER_PCT``, where the vehicle is not its calibration and a simulation of it is not like for like."""
    out = []
    for run in runs:
        hover = run.manifest.sections.get("hover")
        line = hover_difference_line(hover)
        if line is None:
            continue
        off = hover.get("found_hover_n") is None or abs(hover["difference_pct"]) > CALIBRATE_OVER_PCT
        out.append(Paragraph(f"{run.label}: {line}", flag=off))
    return out
