"""The table and the limits rendered for docs/safety.md, which holds a copy (tests/test_safety.py checks they agree).

``python -m cfdeploy.safety`` prints the three blocks: the state diagram
(mermaid), the transition table and the limits table (markdown).
"""

from __future__ import annotations

from dataclasses import fields

from cfdeploy.safety.limits import SafetyLimits
from cfdeploy.safety.phases import Action
from cfdeploy.safety.table import COMMAND, PREFLIGHT, TICK, TRANSITIONS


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
        target = row.target.name if row.target is not None else "(unchanged)"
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
            edges.setdefault((source.name, row.target.name), []).append(row.kind)
    lines = ["stateDiagram-v2", "    [*] --> PREFLIGHT"]
    for (a, b), kinds in edges.items():
        lines.append(f"    {a} --> {b}: {', '.join(kinds)}")
    lines += ["    DISARMED --> [*]", "    EMERGENCY_STOP --> [*]"]
    return "\n".join(lines)
