"""What a run must report: a fault, a failsafe, an instability, an interruption (the loop, the safety layer and the backends alike).

One type for every event of a run, written to metrics.json as
``{"t_s", "kind", "reason", "action"}``: ``kind`` is a fixed snake_case name a
program can filter on, ``reason`` the sentence a person reads.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any


def in_time_order(*lists: list["Event"]) -> list["Event"]:
    """The events of ``lists`` together, by time (those without one first)."""
    return sorted((e for events in lists for e in events), key=lambda e: -math.inf if e.t_s is None else e.t_s)


@dataclass
class Event:
    """Something the run must report: a fault, a failsafe, an instability, an interruption."""

    t_s: float | None  # on the run's clock; None where the time is not known
    kind: str
    reason: str
    action: str = "stop"

    def to_dict(self) -> dict:
        return {"t_s": self.t_s, "kind": self.kind, "reason": self.reason, "action": self.action}

    @classmethod
    def from_dict(cls, data: Any) -> "Event | None":
        """An event read back from a run file; None for an entry that is not one."""
        if not isinstance(data, dict):
            return None
        t = data.get("t_s")
        t_s = float(t) if isinstance(t, (int, float)) and not isinstance(t, bool) and math.isfinite(t) else None
        reason = data.get("reason", data.get("text", ""))  # "text": what the MAVLink backend wrote before events had a kind
        return cls(t_s, str(data.get("kind", "event")), str(reason), str(data.get("action", "none")))
