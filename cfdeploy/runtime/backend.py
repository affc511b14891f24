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
    """Signals (interface units, by name, including "y") and the clock time they were sampled at."""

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


class SampledLink:
    """What both vehicle backends share: the newest sample, why the link is lost, and the loop's waits on them.

    A subclass sets ``clock`` (the loop's), ``watchdog_s``, ``_cond`` (a
    ``threading.Condition``) and, under it, ``_sample`` (newest first, with
    ``seq`` and ``t_s``) and ``_lost_reason``, notifying on every change.
    """

    clock: Any
    watchdog_s: float
    _cond: Any
    _sample: Any
    _lost_reason: str | None

    @property
    def sample(self) -> Any:
        return self._sample

    @property
    def lost_reason(self) -> str | None:
        return self._lost_reason

    def wait_for_sample(self, after_seq: int, until_s: float) -> bool:
        """Wait until a sample newer than ``after_seq`` is in (True), the link is lost, or the clock passes ``until_s``."""
        with self._cond:
            while True:
                sample = self._sample
                if sample is not None and sample.seq > after_seq:
                    return True
                if self._lost_reason is not None:
                    return False
                remaining = until_s - self.clock.now()
                if remaining <= 0:
                    return False
                self._cond.wait(remaining)

    def link_alive(self, now: float) -> bool:
        """False once the link is lost, or when the newest sample is older than ``watchdog_s``."""
        sample = self._sample
        return self._lost_reason is None and sample is not None and now - sample.t_s <= self.watchdog_s
