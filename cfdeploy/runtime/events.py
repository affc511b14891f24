"""What a run must report: a fault, a failsafe, an instability, an interruption (the loop and the safety layer alike)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class Event:
    """Something the run must report: a fault, a failsafe, an instability, an interruption."""

    t_s: float
    kind: str
    reason: str
    action: str = "stop"

    def to_dict(self) -> dict:
        return {"t_s": self.t_s, "kind": self.kind, "reason": self.reason, "action": self.action}
