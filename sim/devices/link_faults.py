"""What goes wrong on a virtual vehicle's link, and the seeded draws that make it go wrong, datagram by datagram.

Link faults, by the vehicle's clock (s since ``start``): packet loss (seeded,
each datagram in each direction, from ``loss_from_s`` on), added one-way
latency and jitter (each direction; order kept), going mute at a time (socket
open, nothing received or sent), dying at a time (socket closed: the peer sees
the link fail), and a telemetry gap (the downlink's telemetry silent, the
uplink working). ``LinkFaults`` says which; ``FaultDraws`` draws, for each
datagram in turn, whether it is lost and when it is due. The UDP server
(``sim.devices.udp``) puts every datagram through them.

This module never imports ``cfdeploy``.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass


@dataclass(frozen=True)
class LinkFaults:
    """What goes wrong on the link, by the vehicle's clock (s since start).

    loss : probability that a datagram is dropped, each direction.
    loss_from_s : loss applies from this time on (so a link can connect first).
    latency_ms, jitter_ms : each datagram, each direction, is delayed by
        latency + U(-jitter, +jitter) ms (never below 0), in order.
    mute_at_s : from then on nothing is received or sent; the socket stays open.
    die_at_s : then the socket closes and the vehicle stops.
    telemetry_gap_at_s, telemetry_gap_s : the downlink's telemetry silent for ``telemetry_gap_s`` from
        ``telemetry_gap_at_s`` on, the uplink working: the vehicle still receives and acts on every packet
        and answers every request, but streams none of its telemetry (the virtual Crazyflie's log
        blocks; the virtual MAVLink vehicle refuses the fault).
    seed : seed of the loss and jitter draws.
    """

    loss: float = 0.0
    loss_from_s: float = 0.0
    latency_ms: float = 0.0
    jitter_ms: float = 0.0
    mute_at_s: float | None = None
    die_at_s: float | None = None
    seed: int = 0
    telemetry_gap_at_s: float | None = None
    telemetry_gap_s: float = 0.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.loss <= 1.0:
            raise ValueError(f"packet loss must be between 0 and 1, not {self.loss}")
        for name in ("loss_from_s", "latency_ms", "jitter_ms", "telemetry_gap_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{name} must be a finite number >= 0, not {value}")
        for name in ("mute_at_s", "die_at_s", "telemetry_gap_at_s"):
            value = getattr(self, name)
            if value is not None and not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{name} must be a finite time >= 0 s, not {value}")
        if (self.telemetry_gap_at_s is None) != (self.telemetry_gap_s == 0.0):
            raise ValueError("a telemetry gap needs both its start (telemetry_gap_at_s) and its length (telemetry_gap_s > 0)")

    def telemetry_silent(self, now: float) -> bool:
        """Whether the telemetry is silent at ``now`` (the downlink's gap, the uplink working)."""
        at = self.telemetry_gap_at_s
        return at is not None and at <= now < at + self.telemetry_gap_s


class FaultDraws:
    """The faults' draws, one datagram at a time, from one seeded generator: lost or not, and when it is due.

    A datagram's delay never takes it before the one sent before it in the same direction ("in" or "out").
    """

    def __init__(self, seed: int) -> None:
        self._rng = random.Random(seed)
        self._last_due = {"in": 0.0, "out": 0.0}

    def lost(self, faults: LinkFaults, now: float) -> bool:
        return faults.loss > 0.0 and now >= faults.loss_from_s and self._rng.random() < faults.loss

    def due(self, faults: LinkFaults, now: float, direction: str) -> float:
        delay = faults.latency_ms
        if faults.jitter_ms > 0.0:
            delay += self._rng.uniform(-faults.jitter_ms, faults.jitter_ms)
        due = max(now + max(delay, 0.0) / 1000.0, self._last_due[direction])
        self._last_due[direction] = due
        return due
