"""Two runs side by side (a simulation and a flight, say), run B beside run A.

Every metric side by side with the absolute and relative difference, the
differences that matter marked (``cfdeploy.analysis.compare``), the two
aligned in time by cross-correlation with the offset stated, overlay plots,
and what differs in the manifests.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from cfdeploy.analysis.compare import (
    METRIC_GROUPS,
    Alignment,
    align_responses,
    aligned_rms,
    first_move_s,
    manifest_differences,
    metric_difference,
    number,
    tolerances,
)
from cfdeploy.record.run_data import RunData
from cfdeploy.reporting.document import MATTERS_MARK, Cell, Document, Figure, Paragraph, Section, Table
from cfdeploy.reporting.figures import Trace, overlay_png
from cfdeploy.reporting.format import fmt
from cfdeploy.reporting.tables import TIMING_NOTE, events_table, group_row, profile_text, runs_table, timing_rows
from sim.plants import PLANTS


def _step_size(runs: list[RunData]) -> float:
    sizes = [abs(number(s.get("r_to")) - number(s.get("r_from")))
             for run in runs for s in (run.metrics.segments)
             if number(s.get("r_to")) is not None and number(s.get("r_from")) is not None]
    return max(sizes) if sizes else 1.0


def _u_range(plant: str) -> float:
    spec = PLANTS[plant].spec if plant in PLANTS else None
    return float(spec.u_bounds[1] - spec.u_bounds[0]) if spec else 1.0


def _rel_text(rel: float | None) -> str:
    return "-" if rel is None else f"{rel * 100:+.4g} %"


def _diff_rows(key_label: str, key: str, a: Any, b: Any, tol: dict[str, float], judge: bool = True) -> list[Any]:
    """One row of a side-by-side table; ``judge`` False: a metric one of the runs cannot have (a flight's margins)."""
    d = metric_difference(key, a, b, tol)
    if not judge and (number(a) is None or number(b) is None):
        return [key_label, fmt(number(a)), fmt(number(b)), "-", "-", "not measured in flight"]
    return [key_label, fmt(number(a) if number(a) is not None else a), fmt(number(b) if number(b) is not None else b),
            Cell(fmt(d.abs) if d.abs is not None else ("-" if not d.matters else d.reason), d.matters),
            Cell(_rel_text(d.rel), d.matters), "yes" if d.matters else ""]


def _profiles_match(a: RunData, b: RunData) -> bool:
    pa, pb = a.profile_steps, b.profile_steps
    if len(pa) != len(pb):
        return False
    period = max(a.period_s, b.period_s)
    return all(abs(ta - tb) <= period + 1e-9 and abs(ra - rb) <= 1e-6 * max(1.0, abs(ra)) for (ta, ra), (tb, rb) in zip(pa, pb))


def max_lag_for(runs: list[RunData]) -> float:
    """The alignment's search range: a quarter of the shorter run, and under half its shortest step."""
    spans = [float(r.t[-1] - r.t[0]) for r in runs if len(r.t) > 1]
    lag = 0.25 * min(spans) if spans else 1.0
    for run in runs:
        steps = [t for t, _ in run.profile_steps]
        holds = np.diff([*steps, run.manifest.profile.get("duration_s") or (steps[-1] if steps else 0)])
        holds = holds[holds > 0]
        if len(holds):
            lag = min(lag, 0.45 * float(np.min(holds)))
    return lag


def _first_moves(a: RunData, b: RunData) -> float | None:
    """B's 10 % time of its first step minus A's (both from their profile's start)."""
    times = []
    for run in (a, b):
        segments = run.metrics.segments
        if not segments or not run.has_r:
            return None
        first = segments[0]
        r_from, r_to = number(first.get("r_from")), number(first.get("r_to"))
        if r_from is None or r_to is None:
            return None
        t = first_move_s(run.t, run.y, r_from, r_to)
        if t is None:
            return None
        times.append(t)
    return times[1] - times[0]


def comparison_report(a: RunData, b: RunData) -> Document:
    """Run B beside run A (A the reference: the simulation, where one of them is)."""
    doc = Document(f"{a.label} vs {b.label}", subtitle=f"A = {a.path}; B = {b.path}",
                   flags=[f"{r.label}: {n}" for r in (a, b) for n in r.notes])
    doc.sections.append(Section("Runs", [runs_table([a, b])]))
    warnings = []
    if not _profiles_match(a, b):
        warnings.append(f"the profiles differ ({profile_text(a)} vs {profile_text(b)}): the step metrics are not like for like")
    hash_a = a.manifest.controller.get("card_sha256")
    hash_b = b.manifest.controller.get("card_sha256")
    if hash_a and hash_b and hash_a != hash_b:
        warnings.append(f"the controllers differ ({a.controller} vs {b.controller}: their model cards' hashes differ)")
    elif not (hash_a and hash_b):
        missing = " and ".join(x.label for x, h in ((a, hash_a), (b, hash_b)) if not h)
        warnings.append(f"{missing} has no model card hash (a log from elsewhere): that both ran the same controller "
                        f"({a.controller}, {b.controller}) cannot be checked")
    for w in warnings:
        doc.sections[-1].blocks.append(Paragraph(w, flag=True))

    tol = tolerances(_step_size([a, b]), max(a.period_s, b.period_s), _u_range(a.plant))
    oa, ob = a.metrics.overall or {}, b.metrics.overall or {}
    rows: list[list[Any]] = []
    for group, keys in METRIC_GROUPS.items():
        rows.append(group_row(group, 6))
        for key in keys:
            judge = not (key in METRIC_GROUPS["robustness"] and (a.real or b.real))
            rows.append(_diff_rows(key, key, oa.get(key), ob.get(key), tol, judge))
    alignment: Alignment | None = None
    rms = None
    if len(a.t) > 3 and len(b.t) > 3:
        alignment = align_responses(a.t, a.y, b.t, b.y, max_lag_s=max_lag_for([a, b]))
        rms = aligned_rms(a.t, a.y, b.t, b.y, alignment.offset_s)
    rows.append(["stable", fmt(a.metrics.stable), fmt(b.metrics.stable),
                 Cell("-" if a.metrics.stable == b.metrics.stable else "differs",
                      a.metrics.stable != b.metrics.stable), "", ""])
    ra, rb = a.metrics.response, b.metrics.response
    rows.append(["response", ra, rb, Cell("-" if ra == rb else "differs", ra != rb), "", ""])
    note = (f"B - A and (B - A) / |A|. A difference matters (marked {MATTERS_MARK}) when it is beyond the metric's "
            f"tolerance and, except for GM_dB, beyond 20 % of |A| (docs/reports.md): here t_r {tol['t_r']:.3g} s, "
            f"t_s {tol['t_s']:.3g} s, M_p and M_u 2 points, e_ss {tol['e_ss']:.3g}, u_max {tol['u_max']:.3g}, GM 3 dB, "
            f"DM {tol['DM_s']:.3g} s; the integrals by the 20 % alone.")
    blocks: list[Any] = [Table("overall", ["metric", f"A: {a.label}", f"B: {b.label}", "B - A", "relative", "matters"], rows, note)]
    sa, sb = a.metrics.segments, b.metrics.segments
    if len(sa) > 1 and len(sa) == len(sb):
        for i, (x, y) in enumerate(zip(sa, sb)):
            seg_rows = [_diff_rows(key, key, x.get(key), y.get(key), tol) for key in (*METRIC_GROUPS["tracking"], *METRIC_GROUPS["control signal"])]
            blocks.append(Table(f"step {i + 1}: {fmt(x.get('r_from'))} -> {fmt(x.get('r_to'))}",
                                ["metric", "A", "B", "B - A", "relative", "matters"], seg_rows))
    elif len(sa) != len(sb):
        blocks.append(Paragraph(f"The runs have {len(sa)} and {len(sb)} steps: only the overall metrics are compared.", flag=True))
    matters = [row[0] for row in rows if isinstance(row[3], Cell) and row[3].matters]
    doc.data["matters"] = matters
    summary = (f"Differences that matter: {', '.join(matters)}." if matters else "No difference matters by the thresholds of docs/reports.md.")
    blocks.insert(0, Paragraph(summary, flag=bool(matters)))
    doc.sections.append(Section("Metrics side by side", blocks))

    if alignment is not None:
        spec = PLANTS[a.plant].spec if a.plant in PLANTS else None
        y_unit = spec.output_unit if spec else "-"
        u_name, u_unit = (spec.input_name, spec.input_unit) if spec else ("u", "-")
        text = alignment.describe("A", "B")
        if rms is not None:
            text += f". After aligning, the outputs differ by {rms:.4g} {y_unit} RMS."
        moves = _first_moves(a, b)
        if moves is not None:
            text += (f" For comparison, B first gets 10 % of the way through its first step {moves:+.3f} s after A "
                     f"(a dead time where the two differ in shape).")
        shift = f"t {'-' if alignment.offset_s >= 0 else '+'} {abs(alignment.offset_s):.3f} s"
        traces = [Trace(f"A: {a.label}", a.t, a.y, a.u if a.has_u else None),
                  Trace(f"B: {b.label} ({shift})", b.t - alignment.offset_s, b.y, b.u if b.has_u else None)]
        png = overlay_png(traces, (a.t, a.r) if a.has_r else None, f"A and B aligned: B plotted at {shift}",
                          y_unit, u_name, u_unit)
        doc.sections.append(Section("Aligned in time", [
            Paragraph(text), Figure(png, f"reference, A and B (aligned) above; the commands ({u_name}, {u_unit}) below", "overlay"),
        ]))
        doc.data["alignment"] = {"offset_s": alignment.offset_s, "correlation": alignment.correlation,
                                 "max_lag_s": alignment.max_lag_s, "aligned_rms": rms, "text": text}

    timing = [Table("", ["", f"A: {a.label}", f"B: {b.label}"], timing_rows([a, b]), TIMING_NOTE)]
    for run in (a, b):
        events = events_table(run)
        if events is not None:
            timing.append(events)
    doc.sections.append(Section("Timing integrity", timing))
    diffs = manifest_differences(a.manifest.to_dict(), b.manifest.to_dict())
    doc.sections.append(Section("What differs in the manifests", [
        Table("", ["field", "A", "B"], [list(d) for d in diffs]) if diffs else Paragraph("Nothing that says what ran differs.")
    ]))
    return doc
