"""The table, the limits and the dead-man envelope's figures rendered for docs/safety.md, which holds a copy (tests/safety/test_safety.py checks they agree).

``python -m cfdeploy.safety`` prints the four blocks: the state diagram
(mermaid), the transition table, the limits table and the envelope's worst
cases for the default Crazyflie calibration (markdown).
"""

from __future__ import annotations

from dataclasses import fields

from cfdeploy.safety.envelope import crazyflie_dead_man_envelope, worst_case
from cfdeploy.safety.limits import SafetyLimits, crazyflie_thrust_calibration
from cfdeploy.safety.phases import Action
from cfdeploy.safety.table import COMMAND, PREFLIGHT, TICK, TRANSITIONS, resume_targets


def _markdown_row(cells: list[str]) -> str:
    return "| " + " | ".join(cell.replace("|", "\\|") for cell in cells) + " |"


def transition_table_markdown(limits: SafetyLimits | None = None) -> str:
    """The table as markdown, conditions filled in with ``limits`` (default: the defaults)."""
    values = {f.name: getattr(limits or SafetyLimits(), f.name) for f in fields(SafetyLimits)}
    lines = [
        "| # | kind | decided by | from | condition | action | to | failsafe |",
        "|---|---|---|---|---|---|---|---|",
    ]
    decided = {PREFLIGHT: "preflight()", TICK: "step()", COMMAND: "step(), on the command"}
    for i, row in enumerate(TRANSITIONS, start=1):
        sources = ", ".join(p.name for p in row.sources)
        targets = resume_targets(row)
        target = " or ".join(p.name for p in targets) if targets else "(unchanged)"
        if row.action is Action.RESUME:
            target += " (the phase held)"
        cells = [str(i), f"`{row.kind}`", decided[row.when], sources, row.condition.format(**values),
                 f"`{row.action.value}`", target, "yes" if row.failsafe else ""]
        lines.append(_markdown_row(cells))
    return "\n".join(lines)


def limits_table_markdown() -> str:
    """The defaults of SafetyLimits with why each is what it is."""
    lines = ["| limit | default | why |", "|---|---|---|"]
    for f in fields(SafetyLimits):
        lines.append(_markdown_row([f"`{f.name}`", f"{f.default:g}", f.metadata["why"]]))
    return "\n".join(lines)


def state_diagram_mermaid() -> str:
    """The phase changes of the table as a mermaid state diagram."""
    edges: dict[tuple[str, str], list[str]] = {}
    for row in TRANSITIONS:
        if row.target is None or row.action is Action.REFUSE:
            continue
        for source in row.sources:
            for target in resume_targets(row):
                edges.setdefault((source.name, target.name), []).append(row.kind)
    lines = ["stateDiagram-v2", "    [*] --> PREFLIGHT"]
    for (a, b), kinds in edges.items():
        lines.append(f"    {a} --> {b}: {', '.join(kinds)}")
    lines += ["    DISARMED --> [*]", "    EMERGENCY_STOP --> [*]"]
    return "\n".join(lines)


# The states of the envelope's table: on the floor, the multistep profile's levels, climbing, higher up (z, vz).
ENVELOPE_STATES = ((0.0, 0.0), (0.5, 0.0), (0.5, 0.5), (1.0, 0.0), (1.0, 1.0), (1.5, 0.0))
ENVELOPE_RATE_HZ = 100.0  # the shipped controllers' rate: the link bound is max_round_trip_periods of it


def envelope_table_markdown() -> str:
    """The dead-man envelope of the default Crazyflie calibration, with the default limits, at 100 Hz, from each of
    ``ENVELOPE_STATES`` with the rotors at hover thrust: the most thrust it sends, the worst case of that thrust, and
    the worst case of full thrust (what a host could send before the envelope: a climb at full thrust)."""
    from sim.plants.crazyflie_calibration import default_calibration

    limits, vehicle = SafetyLimits(), default_calibration()
    thrust = crazyflie_thrust_calibration(vehicle)
    round_trip_s = limits.max_round_trip_periods / ENVELOPE_RATE_HZ
    kept = crazyflie_dead_man_envelope(vehicle, keepalive=True, round_trip_s=round_trip_s)
    unkept = crazyflie_dead_man_envelope(vehicle, keepalive=False, round_trip_s=round_trip_s)
    cases = [(kept, z, vz) for z, vz in ENVELOPE_STATES] + [(unkept, z, 0.0) for z in (0.5, 1.0)]
    lines = [
        f"| z, vz | firmware cuts after | most thrust sent (hover {thrust.hover_thrust_n:.3f} N) | its worst-case apex | impact | "
        f"full thrust ({thrust.max_thrust_n:.3f} N): apex | impact |",
        "|---|---|---|---|---|---|---|",
    ]
    for envelope, z, vz in cases:
        w = worst_case(envelope, z, vz, thrust.hover_thrust_n, thrust.max_thrust_n, limits.ceiling_z_m, limits.max_impact_m_s)
        hold = f"{w.hold_s:g} s" + (" (keepalive)" if envelope is kept else " (--no-keepalive)")
        lines.append(_markdown_row([
            f"{z:g} m, {vz:g} m/s", hold, f"{w.allowed_n:.3f} N ({w.allowed_n - thrust.hover_thrust_n:+.3f})",
            f"{w.apex_m:.2f} m", f"{w.impact_m_s:.1f} m/s", f"{w.full_apex_m:.2f} m", f"{w.full_impact_m_s:.1f} m/s",
        ]))
    return "\n".join(lines)
