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
from cfdeploy.reporting.assurance import assurance_paragraphs
from cfdeploy.reporting.document import MATTERS_MARK, Cell, Document, Figure, Paragraph, Section, Table
from cfdeploy.reporting.figures import Trace, overlay_png
from cfdeploy.reporting.format import fmt
from cfdeploy.reporting.hover import takeoff_paragraphs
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


def _step_start(run: RunData, i: int) -> tuple[np.ndarray, np.ndarray, float, float] | None:
    """Step i of a run: its time (from the step's start) and output, r_from and r_to; None where it cannot be told."""
    segments = run.metrics.segments
    if i >= len(segments) or not run.has_r:
        return None
    seg = segments[i]
    r_from, r_to, t0, t1 = (number(seg.get(k)) for k in ("r_from", "r_to", "t_start", "t_end"))
    if r_from is None or r_to is None or t0 is None or abs(r_to - r_from) < 1e-12:
        return None
    inside = (run.t >= t0 - 1e-9) & (run.t < (t1 if t1 is not None else np.inf) - 1e-9)
    if inside.sum() < 2:
        return None
    return run.t[inside] - t0, run.y[inside], r_from, r_to


def _first_moves(a: RunData, b: RunData) -> tuple[int, float] | None:
    """B's 10 % time minus A's (each from the step's start) on the first step both runs begin short of 10 % of.

    With that step's index. A flight's step 1 is measured from the floor where
    its take-off began, and the profile finds it already most of the way up:
    its 10 % time is not in the profile, and the next step that both begin
    short of 10 % (steps are paired by their order where the runs have as
    many) is taken instead.
    """
    count = min(len(a.metrics.segments), len(b.metrics.segments))
    for i in range(count if len(a.metrics.segments) == len(b.metrics.segments) else min(count, 1)):
        steps = [_step_start(run, i) for run in (a, b)]
        if any(step is None for step in steps):
            continue
        if not all((y[0] - r_from) / (r_to - r_from) < 0.1 for _, y, r_from, r_to in steps):
            continue  # one run is already past 10 % at the step's start (a flight's take-off took it there)
        times = [first_move_s(t, y, r_from, r_to) for t, y, r_from, r_to in steps]
        if times[0] is None or times[1] is None:
            return None
        return i, times[1] - times[0]
    return None


def comparison_report(a: RunData, b: RunData) -> Document:
    """Run B beside run A (A the reference: the simulation, where one of them is)."""
    doc = Document(f"{a.label} vs {b.label}", subtitle=f"A = {a.path}; B = {b.path}",
                   flags=[f"{r.label}: {n}" for r in (a, b) for n in r.notes])
    doc.sections.append(Section("Runs", [runs_table([a, b]), *takeoff_paragraphs([a, b]), *assurance_paragraphs([a, b])]))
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
            i, delay = moves
            which = "its first step" if i == 0 else f"step {i + 1} (the first that both begin short of 10 % of)"
            text += (f" For comparison, B first gets 10 % of the way through {which} {delay:+.3f} s after A "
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
