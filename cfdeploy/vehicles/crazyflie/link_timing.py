"""How fast a Crazyflie link is: what a connect that timed out saw, the round trip at connect, and in flight.

- ``connect_timeout_message``: cflib connects by some 60 request-reply pairs,
  one after another, so when the connect timeout passes with answers in, the
  gaps between them are round trips: the error says how many packets came,
  the round trip, and whether the link then went silent (packets lost: cflib
  never resends) or is merely slow (too slow to fly, or give it longer).
- ``measure_round_trip``: a few echo packets on the link port once connected,
  one after the other, for preflight (a link too slow for the loop is
  refused). They are laid out as cflib's own latency pings (a byte and a
  double) with another first byte, which cflib's latency statistics ignore.
- ``ping_round_trip_s``: cflib pings every 0.1 s once connected, each ping
  carrying its send time: each answer is the round trip as it is now.
- ``SampleClock``: when a log sample was sent, on the host's clock. cflib
  hands samples over as they come off the socket, and after a host that was
  stopped (SIGSTOP, a starved process) they come in a burst, seconds old:
  judged by their arrival they would look fresh. Each carries the vehicle's
  millisecond clock; the least offset between the two clocks is the fastest
  delivery, and a sample that arrives later than that by more than
  ``LATE_S`` is dated by the vehicle's clock instead.
"""

from __future__ import annotations

import struct
import threading
import time
from typing import Any

ROUND_TRIP_PINGS = 3  # echo packets for preflight's round trip, one after the other; the median counts
ECHO_MARK = 0xCF  # the first byte of our echo packets (cflib's own pings start with CFLIB_PING_HEADER)
CFLIB_PING_HEADER = 0x00  # cflib.crazyflie.link_statistics.PING_HEADER: its pings are this byte and time.time() as a double
CONNECT_ROUND_TRIPS = 60  # about how many request-reply pairs cflib's connection takes (docs/crazyflie.md)
LATE_S = 0.02  # a sample delivered this much later than the fastest is dated by the vehicle's clock (two log periods)
CLOCK_DRIFT = 1e-3  # the offset's reference rises this fast (s per s): far over two crystals' drift, far under a queue


def connect_timeout_message(uri: str, answers: list[float], opened_at: float, gave_up_at: float, timeout_s: float,
                            max_round_trip_s: float | None) -> str:
    """One line: what the connect timeout saw of a vehicle that answered ``answers`` (monotonic arrival times, s)."""
    gaps = sorted(b - a for a, b in zip(answers, answers[1:]))
    round_trip = gaps[len(gaps) // 2] if gaps else answers[0] - opened_at
    quiet = gave_up_at - answers[-1]
    packets = f"{len(answers)} packet{'s' if len(answers) != 1 else ''}"
    text = f"{uri} answered {packets} but did not finish connecting within {timeout_s:g} s: round trip {round_trip * 1e3:.0f} ms"
    if quiet > max(1.0, 5.0 * round_trip):
        return text + f", then nothing for {quiet:.1f} s (packets lost on the way: cflib never resends)"
    text += f" (connecting takes some {CONNECT_ROUND_TRIPS} round trips"
    if max_round_trip_s is not None and round_trip > max_round_trip_s:
        return text + f"; a flight needs a round trip under {max_round_trip_s * 1e3:.0f} ms: this link is too slow to fly)"
    return text + f": --connect-timeout {max(round_trip * CONNECT_ROUND_TRIPS * 2.0, timeout_s + 1.0):.0f})"


def measure_round_trip(cf: Any, deadline: float) -> float | None:
    """The median round trip (s) of a few echo packets through a connected cflib ``Crazyflie``; None: none answered."""
    from cflib.crtp.crtpstack import CRTPPacket, CRTPPort

    answered = threading.Event()
    times: list[float] = []

    def on_echo(pk: Any) -> None:
        data = bytes(pk.data)
        if len(data) == 9 and data[0] == ECHO_MARK:
            times.append(max(time.monotonic() - struct.unpack("<d", data[1:])[0], 0.0))
            answered.set()

    cf.add_header_callback(on_echo, CRTPPort.LINKCTRL, 0)
    try:
        for _ in range(ROUND_TRIP_PINGS):
            pk = CRTPPacket()
            pk.set_header(CRTPPort.LINKCTRL, 0)
            pk.data = struct.pack("<Bd", ECHO_MARK, time.monotonic())
            answered.clear()
            cf.send_packet(pk)
            if not answered.wait(max(deadline - time.monotonic(), 0.5)):
                break  # lost, or slower than the connect budget: what came back counts
    finally:
        cf.remove_header_callback(on_echo, CRTPPort.LINKCTRL, 0)
    return sorted(times)[len(times) // 2] if times else None


def echo_probe(now_s: float) -> Any:
    """One echo packet laid out as ours (``ECHO_MARK``, then a double): the vehicle's answer says it hears us."""
    from cflib.crtp.crtpstack import CRTPPacket, CRTPPort

    pk = CRTPPacket()
    pk.set_header(CRTPPort.LINKCTRL, 0)
    pk.data = struct.pack("<Bd", ECHO_MARK, now_s)
    return pk


def ping_round_trip_s(pk: Any) -> float | None:
    """The round trip (s) of one answer to cflib's own latency ping (link port, echo channel); None for other packets."""
    data = bytes(pk.data)
    if len(data) != 9 or data[0] != CFLIB_PING_HEADER:
        return None
    return max(time.time() - struct.unpack("<d", data[1:])[0], 0.0)


class SampleClock:
    """When each log sample was sent, on the host's clock, from its arrival and the vehicle's own clock (s).

    ``sent_s(arrival_s, vehicle_s)``: the arrival for a sample delivered about as fast as the fastest so
    far (the normal case: nothing changes), else the vehicle's clock moved onto the host's by the
    fastest delivery's offset. The offset's reference follows the least offset seen, rising by
    ``CLOCK_DRIFT`` per second so that the two clocks' drift never makes samples look late.
    """

    def __init__(self) -> None:
        self._offset_s: float | None = None  # arrival - vehicle clock, of the fastest delivery (drift allowed)
        self._last_arrival_s = 0.0
        self.late = 0  # samples dated by the vehicle's clock

    def sent_s(self, arrival_s: float, vehicle_s: float) -> float:
        offset = arrival_s - vehicle_s
        if self._offset_s is None:
            self._offset_s = offset
        else:
            self._offset_s = min(self._offset_s + CLOCK_DRIFT * max(arrival_s - self._last_arrival_s, 0.0), offset)
        self._last_arrival_s = arrival_s
        if offset - self._offset_s <= LATE_S:
            return arrival_s
        self.late += 1
        return vehicle_s + self._offset_s
