"""The one telemetry record: what a vehicle's backend reads, and what the safety machine is handed, as it is.

A vehicle's backend keeps its newest sample as a ``Telemetry`` (the state, its
sequence number, the vehicle's and the host's clocks), and its ``read(now)``
returns that sample with the link's state at ``now`` filled in
(``with_link``): whether the link is alive, why it is lost, how long since the
vehicle last answered anything, the link's round trip. Fields a backend cannot
tell are None. ``SampledLink`` is what both vehicle links share: the newest
sample, why the link is lost, and the loop's waits on them. The flight loop builds the policy's observation from it
(``signals``), logs it, and hands it to the safety machine unchanged.

A plant's ``Measurement`` (``cfdeploy.runtime.backend``) is not a vehicle's
telemetry: it holds whatever named signals a benchmark plant has, with no
link. The loop reads both alike (``t_s``, ``signals``); a simulated vehicle
that the safety machine flies (the realistic dry run's take-off) hands it its
measurement as telemetry over a link that never fails (``from_measurement``).
"""

from __future__ import annotations

import math
from dataclasses import KW_ONLY, dataclass, replace
from typing import Any

from cfdeploy.runtime.backend import Measurement


@dataclass(frozen=True)
class Telemetry:
    """The newest sample from a vehicle, stamped on the loop's clock, and the link's state when it was read.

    The state first (positional): ``t_s``, ``z_m``, ``vz_m_s``, ``vbat_v``, ``var_z_m2``; the rest by name.
    """

    t_s: float  # when it was sampled, on the loop's clock: its arrival (delivered late: when the vehicle sent it)
    z_m: float  # the estimate's altitude, up-positive
    vz_m_s: float  # the estimate's vertical speed, up-positive
    vbat_v: float | None = None  # the battery (a MAVLink vehicle's: per cell), where the vehicle reports it
    var_z_m2: float | None = None  # the estimator's variance on z, where the vehicle reports it
    _: KW_ONLY
    acc_z_g: float | None = None  # the accelerometer's z (g), where the vehicle logs it
    seq: int = 0  # the backend's count of fresh samples, from 0
    vehicle_ms: int | None = None  # the vehicle's own timestamp (ms)
    arrived_s: float | None = None  # its arrival on the loop's clock (``t_s`` may be earlier: a sample delivered late)
    # The link's state at the read (``with_link``): the sample alone says nothing of it.
    link_alive: bool = False  # the backend's word on its link
    lost_reason: str | None = None  # why the link is lost (None while it is alive, or where the backend cannot say)
    uplink_age_s: float | None = None  # how long since the vehicle last answered anything (None: the backend cannot tell)
    round_trip_s: float | None = None  # the link's latest measured round trip (None: not measured)

    def with_link(self, alive: bool, lost_reason: str | None = None, uplink_age_s: float | None = None,
                  round_trip_s: float | None = None) -> "Telemetry":
        """This sample with the link's state as the backend has it now."""
        return replace(self, link_alive=bool(alive), lost_reason=lost_reason, uplink_age_s=uplink_age_s,
                       round_trip_s=round_trip_s)

    @property
    def signals(self) -> dict[str, float]:
        """The state as the observation builder reads it: the output "y" (the altitude), "z" and "vz"."""
        return {"y": self.z_m, "z": self.z_m, "vz": self.vz_m_s}

    @classmethod
    def from_measurement(cls, measurement: Measurement) -> "Telemetry":
        """A simulated vehicle's measurement (signals "z" or "y", "vz", and where present "vbat" and "var_z") as
        telemetry over a link that never fails: alive, and nothing else known of it."""
        s = measurement.signals
        z = s.get("z", s.get("y", math.nan))
        return cls(measurement.t_s, float(z), float(s.get("vz", math.nan)), s.get("vbat"), s.get("var_z"), link_alive=True)


class SampledLink:
    """What both vehicle backends share: the newest sample, why the link is lost, and the loop's waits on them.

    A subclass sets ``clock`` (the loop's), ``watchdog_s``, ``_cond`` (a
    ``threading.Condition``) and, under it, ``_sample`` (the newest
    ``Telemetry``, as it arrived) and ``_lost_reason``, notifying on every change.
    """

    clock: Any
    watchdog_s: float
    _cond: Any
    _sample: Telemetry | None
    _lost_reason: str | None

    @property
    def sample(self) -> Telemetry | None:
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
