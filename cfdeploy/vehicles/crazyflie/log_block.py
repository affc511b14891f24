"""The telemetry's log block: what a flight logs from a Crazyflie, and its samples counted by the vehicle's clock.

One log block: ``stateEstimate.z``, ``stateEstimate.vz``, ``pm.vbat`` at the
flight's period (10 ms: the firmware's fastest), and ``acc.z`` and
``supervisor.info`` where the firmware offers them (docs/crazyflie.md).
``SampleCount`` dates each sample on the host's clock (``SampleClock``:
delivered late, by the vehicle's) and counts the samples that came against
those the vehicle's clock says were due.
"""

from __future__ import annotations

from typing import Any

from cfdeploy.vehicles.crazyflie.link_timing import SampleClock
from cfdeploy.vehicles.crazyflie.own_failsafe import SUPERVISOR_INFO

LOG_VARIABLES = ("stateEstimate.z", "stateEstimate.vz", "pm.vbat")
# Logged where the firmware offers it: what identification needs beyond the altitude (docs/crazyflie.md).
OPTIONAL_LOG_VARIABLES = ("acc.z",)


def offered_log_variables(cf: Any) -> tuple[str, ...]:
    """The variables a flight logs from a connected ``cf``: ``LOG_VARIABLES``, and the optional ones its log offers."""
    toc = getattr(cf.log, "toc", None)
    offered = [name for name in (*OPTIONAL_LOG_VARIABLES, SUPERVISOR_INFO)
               if toc is not None and toc.get_element_by_complete_name(name) is not None]
    return (*LOG_VARIABLES, *offered)


def log_config(period_ms: int, variables: tuple[str, ...]) -> Any:
    """cflib's ``LogConfig`` of the flight's log block (``supervisor.info`` as its 16 bits, the rest as floats)."""
    from cflib.crazyflie.log import LogConfig

    config = LogConfig(name="cfdeploy", period_in_ms=period_ms)
    for name in variables:
        config.add_variable(name, "uint16_t" if name == SUPERVISOR_INFO else "float")
    return config


class SampleCount:
    """The log block's samples by the vehicle's clock: when each was sent (on the host's), how many came, how many were due."""

    def __init__(self) -> None:
        self.sample_clock = SampleClock()
        self._first_vehicle_ms: int | None = None
        self.received = 0
        self.vehicle_span_ms = 0  # unwrapped vehicle time from the first sample to the newest

    def sent_s(self, arrival_s: float, vehicle_ms: int, previous_ms: int | None) -> float:
        """Count a sample stamped ``vehicle_ms`` (the one before it: ``previous_ms``) that arrived at ``arrival_s``;
        when it was sent, on the host's clock."""
        if previous_ms is None:
            self._first_vehicle_ms = vehicle_ms
        else:
            self.vehicle_span_ms += (vehicle_ms - previous_ms) & 0xFFFFFF  # 24-bit ms counter
        self.received += 1
        return self.sample_clock.sent_s(arrival_s, (self._first_vehicle_ms + self.vehicle_span_ms) / 1000.0)

    def figures(self, period_ms: int) -> dict[str, Any]:
        """Telemetry packets received, expected (from the vehicle's timestamps), lost and delivered late."""
        received = self.received
        expected = self.vehicle_span_ms / period_ms + 1 if received else 0
        return {
            "telemetry_received": received,
            "telemetry_expected": round(expected) if received else 0,
            "telemetry_loss": (max(0.0, 1.0 - received / expected) if expected else None),
            "telemetry_late": self.sample_clock.late,
        }
