"""The comparison table of ours beside the study's: its columns, a row's cells and its note.

The figures, the bound and the verdict are the criteria's (``cfdeploy.criteria.study_figures``); this
module writes them as a table.
"""

from __future__ import annotations

from typing import Any

from cfdeploy.criteria.study_figures import WORSE_MARK, Comparison, StudyTable, study_nominal

COMPARISON_COLUMNS = ["controller", "M_p ours", "M_p study", "t_s ours", "t_s study", "other tests", "vs the study"]


def comparison_cells(item: Comparison, fmt: Any, name: str | None = None) -> list[str]:
    """A row of the comparison table as text (``fmt`` writes a number; ``name`` the row's, default the controller's);
    the verdict last, marked where ours is worse."""
    study = item.study
    failed = [test for test, ok in item.holds.items() if not ok]
    holds = ("NOT held: " + ", ".join(failed)) if failed else ("held" if item.holds else "-")
    text = "-" if item.verdict is None else item.verdict.cell
    return [name or item.controller, fmt(item.M_p), fmt(study.M_p) if study else "-", fmt(item.t_s), fmt(study.t_s) if study else "-", holds, text]


def bound_note(table: StudyTable | None = None) -> str:
    """The comparison table's note: where the study's figures come from, and the bound."""
    table = table or study_nominal()
    return (f"Study: {table.source}; {table.test}. M_p in {table.units['M_p']}, t_s in {table.units['t_s']}. Ours: the worst "
            f"step of the same test. Within the bound: {table.bound_text}. 'other tests': held where stable in every "
            f"seed. {WORSE_MARK} worse: which part of the bound ours misses and by how much (points of M_p over it, "
            f"t_s as a multiple of the study's); '-': the study has no figure (a controller of ours it does not have).")
