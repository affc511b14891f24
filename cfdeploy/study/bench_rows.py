"""The cells of the bench's tables that need words, not just numbers: how runs ended, margins, the study's figures.

- ``response_cell``: settled, not settled or unstable over a test's seeds
  (``cfdeploy.analysis.metrics.response_label``); unstable is marked.
- ``margin_summary`` and ``margin_text``: a margin job's result as the bench
  keeps it, and its cell: a number, "n/d" where the margin is not defined
  (a sampling planner), "none" where the nominal loop is already unstable,
  and "(lc)" after a number measured from a limit cycle the loop already
  holds (``cfdeploy.analysis.margin_search``).
- ``study_table``: each controller's nominal M_p and t_s beside the study's
  (``cfdeploy.criteria.study_figures``), with the verdict.
- ``judged_table`` and ``optimum_paragraph``: each controller's J beside J*
  and J*_bound, and its label, judged by both (``cfdeploy.criteria.judgement``).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Collection
from typing import Any

from cfdeploy.analysis.margin_search import PLANNER_NOT_DEFINED
from cfdeploy.criteria.judgement import judge
from cfdeploy.criteria.study_figures import WORSE_MARK, compare, figure_name
from cfdeploy.reporting.document import Cell, Paragraph, Table
from cfdeploy.reporting.format import fmt
from cfdeploy.study.study_tables import COMPARISON_COLUMNS, comparison_cells

RESPONSE_LEGEND = ("response: 'settled', every step entered and stayed in its band of 2 % around the reference; "
                   "'not settled', the loop is stable (its response stays bounded and its error's swing dies down "
                   "below what the step made it) but some step ends outside the band, e.g. held out of it by "
                   "measurement noise or still recovering from a late disturbance; 'unstable', the output diverged past "
                   "the plant's bound, or its error kept swinging as wide as the step made it (a limit cycle) or wider. "
                   "Over several seeds, how many of them ended each way.")
MARGIN_LEGEND = ("Margins: 'n/d', not defined (a sampling planner draws its command anew every tick, so its loop never "
                 "comes to rest: the policy prior's margins are in bench.json under 'prior'); 'none', the loop is "
                 "already unstable at the nominal gain; '(lc)', the nominal loop holds a limit cycle of its own "
                 "(a policy not smooth at its operating point; the margins' note gives its swings), and the margin is "
                 "where that swing doubles or the loop diverges.")


def response_cell(labels: list[str]) -> Any:
    """How a test's runs ended: one label, or each label with its count; marked where any was unstable."""
    counts = Counter(labels)
    if len(counts) == 1:
        text = labels[0]
    else:
        text = ", ".join(f"{label} {k}/{len(labels)}" for label, k in counts.most_common())
    return Cell(text, True) if "unstable" in counts or "fault" in counts else text


def margin_summary(margins: dict[str, Any], planner: bool) -> dict[str, Any]:
    """What the bench keeps of ``margin_tests``' result (the empirical margins), plain data.

    ``planner``: the margins were measured on a sampling planner's policy
    prior: the planner's own are not defined, the prior's go under "prior".
    """
    empirical = margins.get("empirical") or {}
    measured = {key: margins.get(key) for key in ("GM_dB", "DM_s", "headline", "plant")}
    measured["GM_low_dB"] = empirical.get("GM_low_dB")
    measured["at_limit"] = {k: empirical.get(k) for k in ("GM_at_limit", "DM_at_limit")}
    for key in ("limit_cycle", "note", "reason", "not_defined"):
        if empirical.get(key) is not None:
            measured[key] = empirical[key]
    if not planner:
        return measured
    return {"GM_dB": None, "DM_s": None, "headline": measured["headline"], "plant": measured["plant"], "GM_low_dB": None,
            "not_defined": PLANNER_NOT_DEFINED, "prior": measured}


def margin_text(margins: dict[str, Any] | None, key: str) -> str:
    """A margin's cell: the number, 'n/d' (not defined), 'none' (unstable at the nominal gain), '(lc)' after a limit cycle's."""
    if margins is None:
        return "-"
    if margins.get("not_defined"):
        return "n/d"
    if margins.get("reason"):
        return "none"
    text = fmt(margins.get(key))
    return f"{text} (lc)" if margins.get("limit_cycle") else text


def _mean(spread: Any) -> float | None:
    """The mean of a metric over the seeds, where every seed has it (a step unsettled in any has no t_s)."""
    return spread.mean if spread.mean is not None and spread.n == spread.of else None


def study_table(plant: str, nominal: Any, summary: dict[str, dict[str, dict[str, Any]]], tests: list[Any],
                names: dict[str, str] | None = None, twins: Collection[str] = ()) -> tuple[Table, dict[str, Any]]:
    """The nominal test's M_p and t_s beside the study's, a row per controller (``names``: its row's name, default its
    own; ``twins``: the algorithms whose study controller ships beside the plant's own, ``figure_name``); and the same
    for bench.json."""
    names = names or {}
    others = [t for t in tests if t.plant == plant and t.vehicle == nominal.vehicle and t.key != nominal.key]
    rows, data = [], {}
    for controller, row in summary.get(nominal.key, {}).items():
        holds = {}
        for test in others:
            other = summary.get(test.key, {}).get(controller)
            if other is not None:
                k, n = other["stable"]
                holds[test.scenario] = k == n
        item = compare(plant, controller, _mean(row["M_p"]), _mean(row["t_s"]), holds, twins=twins)
        cells = comparison_cells(item, fmt, names.get(controller))
        worse = item.verdict is not None and not item.verdict.within
        rows.append([*cells[:-1], Cell(cells[-1], worse)])
        data[controller] = item.to_dict()
    note = f"The study's figures, the bound and {WORSE_MARK}: see Setup."
    return Table(f"{plant}, {nominal.title}: ours beside the study's", COMPARISON_COLUMNS, rows, note), data


def optimum_paragraph(plant: str, optima: dict[str, dict[str, Any]]) -> Paragraph:
    """The plant's J* (and its optimal response's M_p and t_s), and J*_bound within each learned algorithm's study bound;
    or why there is none. ``optima``: name ("" for J*, else the algorithm) -> the optimum job's summary."""
    best = optima.get("")
    if best is None or best.get("error") or best.get("J") is None:
        why = (best or {}).get("error") or (best or {}).get("solver") or "not solved"
        return Paragraph(f"{plant}: J* left out: {why}.")
    bounds = []
    for name, item in optima.items():
        if not name:
            continue
        bound = item.get("bound") or {}
        within = f"M_p <= {fmt(bound.get('max_overshoot_pct'))} %, t_s <= {fmt(bound.get('max_settling_s'))} s"
        value = fmt(item["J"]) if item.get("J") is not None else f"none ({item.get('error') or item.get('solver')})"
        bounds.append(f"{name} ({within}) {value}")
    return Paragraph(f"{plant}: J* = {fmt(best['J'])}, the lowest J (training cost) any input within the plant's bounds "
                     f"achieves on the nominal test; the optimal response overshoots by M_p {fmt(best.get('M_p'))} % "
                     f"(M_u {fmt(best.get('M_u'))} %) and settles in t_s {fmt(best.get('t_s'))} s. J*_bound, the lowest J "
                     f"within each algorithm's study bound: " + ("; ".join(bounds) or "-") + ".")


def judged_table(plant: str, nominal: Any, summary: dict[str, dict[str, dict[str, Any]]], verdicts: dict[str, Any],
                 optima: dict[str, dict[str, Any]], names: dict[str, str] | None = None,
                 twins: Collection[str] = ()) -> tuple[Table, dict[str, Any]]:
    """J, J/J*, J*_bound and the label of each controller on the nominal test, judged by both; and the same for bench.json.

    ``verdicts``: the study table's data (controller -> its comparison's dict); ``optima``: as ``optimum_paragraph``'s
    (a study controller, ppo_study, is judged by its algorithm's J*_bound: ``figure_name``, with ``twins``).
    """
    names = names or {}
    best = optima.get("", {})
    J_star = best.get("J")
    rows, data = [], {}
    for controller, row in summary.get(nominal.key, {}).items():
        spread = row.get("J")
        J = _mean(spread) if spread is not None else None
        verdict = (verdicts.get(controller) or {}).get("verdict")
        within = None if verdict is None else verdict == "within"
        algorithm = figure_name(controller, twins)
        bounded = optima.get(algorithm) if algorithm else None  # optima[""] is J*'s, not a bound
        J_bound = None if bounded is None else bounded.get("J")
        if bounded is None:  # the LQI, or a controller the study has no figure of: J/J* only
            judgement = judge(None, J, J_star, None)
        else:
            judgement = judge(within, J, J_star, J_bound)
        rows.append([names.get(controller, controller), fmt(J), fmt(judgement.ratio), fmt(J_bound), fmt(judgement.bound_ratio),
                     Cell(judgement.label or "-", judgement.label == "dominated")])
        data[controller] = judgement.to_dict()
    columns = ["controller", "J", "J/J*", "J*_bound", "J/J*_bound", "judged by both"]
    note = (f"J* = {fmt(J_star)}. J*_bound: within the study's bound for that algorithm; '-': the LQI, or no figure of the "
            "study's to bound it. Judged by both: see Setup.")
    return Table(f"{plant}, {nominal.title}: J (training cost) beside J*, judged by both", columns, rows, note), data
