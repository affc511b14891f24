"""What a report says of a run flown under run-time assurance (``--recovery``): its hand-overs and the ticks the
recovery flew, in words and as the shaded spans of the plot."""

from __future__ import annotations

from typing import Any

import numpy as np

from cfdeploy.reporting.document import Paragraph
from cfdeploy.reporting.format import fmt

RECOVERY_CODE = 1.0  # log.csv's ctl: 1 the recovery flew the tick (cfdeploy.assurance.switch.RECOVERY)


def recovery_spans(t: np.ndarray, ctl: np.ndarray | None) -> list[tuple[float, float]]:
    """The (start, end) times of each stretch of ticks the recovery flew (none without a ctl column)."""
    if ctl is None or len(t) == 0:
        return []
    under = ctl == RECOVERY_CODE
    spans, start = [], None
    for i, flag in enumerate(under):
        if flag and start is None:
            start = t[i]
        elif not flag and start is not None:
            spans.append((float(start), float(t[i])))
            start = None
    if start is not None:
        spans.append((float(start), float(t[-1])))
    return spans


def assurance_paragraphs(runs: list[Any]) -> list[Paragraph]:
    """For each run flown under run-time assurance, one line: the recovery, the hand-overs and hand-backs, the share
    of the profile it flew, the monitor's cost; flagged where the recovery flew any of it."""
    out = []
    for run in runs:
        summary = run.metrics.sections.get("assurance")
        if not summary:
            continue
        ctl = run.ctl
        flown = np.isfinite(ctl) if ctl is not None else None
        share = float((ctl[flown] == RECOVERY_CODE).mean()) * 100.0 if flown is not None and flown.any() else None
        kinds = [e.kind for e in run.metrics.events]
        text = (f"{run.label}: run-time assurance, recovery {summary.get('recovery', '?')}: {kinds.count('handover')} "
                f"hand-over(s), {kinds.count('hand_back')} hand-back(s); the recovery flew {fmt(share)} % of the profile's "
                f"ticks (shaded in the plot); the monitor's prediction p99 {fmt(summary.get('monitor_us_p99'))} us a tick")
        out.append(Paragraph(text, flag=bool(summary.get("handovers"))))
    return out
