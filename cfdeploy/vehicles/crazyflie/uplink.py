"""Whether a Crazyflie still hears the host when its telemetry stops: the time since anything last came from it.

The safety machine holds a telemetry gap only while the uplink works
(docs/safety.md, "A telemetry gap"), so the backend must tell a vehicle that
stopped sending telemetry from a link that is gone. ``UplinkWatch`` keeps the
time anything last came from the vehicle, on the loop's clock:

- every packet (cflib's ``Crazyflie.packet_received``: a log sample, a ping's
  answer, a param reply; on a Crazyradio every acknowledgement that carries a
  payload);
- every radio acknowledgement (cflib's ``link_statistics.link_quality_updated``,
  called once per acknowledged packet with its retry count; never on a UDP link);
- the answers to echo probes: once the newest sample is ``PROBE_AFTER_S`` old,
  each setpoint goes with one (``link_timing.echo_probe``, the link port's echo
  channel, which every firmware answers), so over a link without
  acknowledgements a vehicle that hears the host answers within a round trip.
"""

from __future__ import annotations

from typing import Any

PROBE_AFTER_S = 0.03  # the newest sample this old (three log periods): each setpoint goes with an echo probe


class UplinkWatch:
    """When anything last came from the vehicle (``heard``, from cflib's threads), on ``clock``'s time."""

    def __init__(self, clock: Any) -> None:
        self.clock = clock
        self.heard_s: float | None = None
        self.probes_sent = 0

    def attach(self, cf: Any) -> None:
        """Listen to a connected cflib ``Crazyflie``: every packet, and every radio acknowledgement."""
        cf.packet_received.add_callback(self.heard)
        statistics = getattr(cf, "link_statistics", None)
        if statistics is not None and hasattr(statistics, "link_quality_updated"):
            statistics.link_quality_updated.add_callback(self.heard)

    def heard(self, *_: Any) -> None:
        self.heard_s = self.clock.now()

    def age_s(self, now: float) -> float | None:
        """How long since anything came from the vehicle; None before it was first heard."""
        heard = self.heard_s
        return None if heard is None else max(now - heard, 0.0)

    def probe_due(self, now: float, sample_t_s: float | None) -> bool:
        """Whether this setpoint should go with an echo probe: the telemetry is ``PROBE_AFTER_S`` old."""
        return sample_t_s is not None and now - sample_t_s >= PROBE_AFTER_S
