"""The backend interface: read the measurement, apply the command, leave the actuator safe.

One loop serves every backend. A backend owns its link (an in-process plant,
cflib, pymavlink) and nothing else: no control law, no timing policy. It is a
context manager: leaving it by any path (return, exception, Ctrl-C) calls
``safe_stop`` and then ``close``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any


@dataclass
class Measurement:
    """A plant's signals (interface units, by name, including "y") and the clock time they were sampled at.

    What the in-process plant backend reads. A vehicle's backend reads a ``Telemetry`` instead
    (``cfdeploy.runtime.telemetry``): the loop reads both alike, through ``t_s`` and ``signals``.
    """

    t_s: float
    signals: dict[str, float]


class Backend:
    name = "backend"
    #: True where the backend's telemetry arrives on its own schedule and the
    #: loop should wait for a fresh sample instead of only its deadline.
    paced_by_telemetry = False

    def open(self) -> None:
        """Connect and get ready to be read (preflight checks belong here)."""

    def read(self, now: float) -> Measurement:
        """The newest measurement at ``now`` (a vehicle's backend reads a ``Telemetry``: its sample and its link's state)."""
        raise NotImplementedError

    def apply(self, u: float, now: float) -> None:
        raise NotImplementedError

    def truth(self) -> float | None:
        """The true output where the backend knows it (a simulator); None for a real vehicle."""
        return None

    def safe_stop(self) -> None:
        """Leave the actuator safe. Must be callable at any time, more than once."""

    def close(self) -> None:
        """Release the link. Must be callable more than once."""

    def describe(self) -> dict[str, Any]:
        return {"name": self.name}

    def __enter__(self) -> "Backend":
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        try:
            self.safe_stop()
        finally:
            self.close()
