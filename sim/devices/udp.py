"""What the virtual vehicles share: a UDP server on 127.0.0.1 in its own thread, with link faults.

The virtual Crazyflie (``sim.devices.crazyflie``) and the virtual MAVLink
multirotor (``sim.devices.mavlink``) differ in their protocol and their
firmware, not in how they live on the host or how their link fails, so that
part is here once: ``VirtualDevice`` binds the socket, runs the serve loop in
a daemon thread, puts every datagram through the link faults (``LinkFaults``)
and stops by itself after ``duration_s``. A vehicle subclasses it and fills in
the hooks (``state``, ``_on_datagram``, ``_serve``, ``_note``, and where it
needs them ``_streams_due``, ``_wind_down``, ``_encode``) with its protocol and
its firmware.

The loop sleeps in ``select`` until a datagram arrives or something falls due
(the next tick, a delayed datagram, the vehicle's streams, the end, the mute
or death time): a vehicle keeps time as well as the host lets a thread.

The link faults and their draws are ``sim.devices.link_faults``'s (packet
loss, latency and jitter, going mute, dying, a telemetry gap); the server
applies them to every datagram, and mutes and dies on time.

One peer at a time (``_take_peer``): while the peer that has the link is
heard from, a datagram from a second address is ignored and noted, as a real
vehicle answers one pilot; a peer silent for ``_peer_timeout_s`` is gone, and
the next one takes the link (noted too).

Every virtual vehicle logs what happens to it (its firmware's decisions, the
link's mute and death) as ``DeviceEvent`` pairs of time and text
(``sim.devices.vehicle_record``); given a ``log_path``, it also writes its own record: its true
state at every physics step, with those events, flushed as it goes. A
vehicle names the record's columns (``_record_columns``), gives their values
(``_record_values``) and its live event list (``_event_list``), and calls
``_write_record`` each time it advances its plant.

This module never imports ``cfdeploy``.
"""

from __future__ import annotations

import math
import os
import select
import socket
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any, TypeVar

from sim.devices.link_faults import FaultDraws, LinkFaults
from sim.devices.vehicle_record import VehicleRecord

HOST = "127.0.0.1"
TICK_S = 0.005  # how often the serve loop wakes when nothing else is due

_Device = TypeVar("_Device", bound="VirtualDevice")


def _keep_own_time(priority: int = 10) -> bool:
    """Run the calling thread (the serve loop) at SCHED_FIFO where the OS allows it; True if it took.

    A real vehicle's firmware keeps its own time whatever the host does, and a flight's loop runs at
    SCHED_FIFO itself (``cfdeploy.runtime.clock.realtime_thread``): at normal priority on a loaded
    machine, the virtual vehicle was the one starved, silent both ways for 100 ms and more, and the
    flight lost its link to it. The loop sleeps in ``select`` between passes, so it starves no one.
    """
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        return True
    except (OSError, AttributeError):
        return False


class VirtualDevice:
    """A UDP server on 127.0.0.1 with link faults, serving in one daemon thread until ``duration_s``.

    Subclasses are the vehicles; they implement the hooks (see the module) and
    name themselves in ``_noun`` (errors), ``_thread_prefix`` (the thread's
    name) and ``_address_format`` (the bind error). ``_recv_bytes`` is the
    largest datagram read; the rest of a longer one is discarded, as UDP does.
    ``log_path``: where to write the vehicle's own record (``VehicleRecord``), or None.
    """

    _noun = "virtual device"
    _thread_prefix = "virtual-device"
    _address_format = "udp {host}:{port}"
    _recv_bytes = 4096
    _record_columns: tuple[str, ...] = ()
    _peer_timeout_s = 1.0  # a peer silent this long is gone (cflib pings every 0.1 s once connected)

    def __init__(self, port: int, *, faults: LinkFaults | None, duration_s: float, log_path: str | Path | None = None) -> None:
        if not 0 <= int(port) <= 65535:
            raise ValueError(f"a UDP port is between 0 and 65535, not {port}")
        if not (math.isfinite(duration_s) and duration_s > 0):
            raise ValueError(f"duration must be a finite number of seconds > 0, not {duration_s}")
        self.faults = faults or LinkFaults()
        self.duration_s = float(duration_s)
        self._requested_port = int(port)
        self.port = int(port)
        self._lock = threading.Lock()
        self._stop_event = threading.Event()
        self._thread: threading.Thread | None = None
        self._sock: socket.socket | None = None
        self._t0 = 0.0
        self._client: tuple[str, int] | None = None
        self._client_heard_s = -math.inf
        self._refused_peers: set[tuple[str, int]] = set()
        self._draws = FaultDraws(self.faults.seed)  # the seeded loss and delay of each datagram, in turn
        self._incoming: deque[tuple[float, bytes, tuple[str, int]]] = deque()
        self._outgoing: deque[tuple[float, bytes, tuple[str, int]]] = deque()
        self._counts = {"in": 0, "out": 0, "dropped_in": 0, "dropped_out": 0}
        self._muted = False
        self._dead = False
        self._record = VehicleRecord(log_path, self._record_columns) if log_path is not None else None
        self._recorded_events: tuple[list[Any] | None, int] = (None, 0)  # the event list last recorded from, and how far
        self._recorded_t_s = -math.inf
        self.realtime = False  # the serve loop runs at SCHED_FIFO (set when it starts)

    # -- lifetime --------------------------------------------------------------------------
    def start(self: _Device) -> _Device:
        """Bind the socket (``port`` is then the one bound) and start serving; the clock starts now."""
        if self._thread is not None:
            raise RuntimeError(f"this {self._noun} was already started")
        if self._record is not None:
            self._record.open()  # before the socket: a record that cannot be written costs no port
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.bind((HOST, self._requested_port))
        except OSError as error:
            sock.close()
            if self._record is not None:
                self._record.close()
            address = self._address_format.format(host=HOST, port=self._requested_port)
            raise OSError(f"cannot bind {address}: {error.strerror}") from None
        sock.setblocking(False)
        self._sock = sock
        self.port = sock.getsockname()[1]
        self._t0 = time.monotonic()
        self._thread = threading.Thread(target=self._run, name=f"{self._thread_prefix}-{self.port}", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 2.0) -> None:
        """Stop the vehicle (motors off with it) and close the socket."""
        self._stop_event.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout_s)
        self._close_socket()
        if self._thread is None and self._record is not None:
            self._record.close()  # never started: no thread to close it

    def join(self, timeout_s: float | None = None) -> bool:
        """Wait until the vehicle stops by itself; True if it has."""
        if self._thread is None:
            return True
        self._thread.join(timeout_s)
        return not self._thread.is_alive()

    def __enter__(self: _Device) -> _Device:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def elapsed_s(self) -> float:
        return time.monotonic() - self._t0

    def serve_until_done(self) -> None:
        """Serve a started vehicle until its duration ends, it dies, or Ctrl-C; then stop it."""
        try:
            while not self.join(0.5):
                pass
        except KeyboardInterrupt:
            pass
        finally:
            self.stop()

    # -- what tests and the command line use ---------------------------------------------
    def state(self) -> Any:
        """A snapshot of the vehicle (each vehicle has its own dataclass)."""
        raise NotImplementedError

    def wait_for(self, predicate: Callable[[Any], bool], timeout_s: float, poll_s: float = 0.005) -> bool:
        """Poll ``predicate(state())`` until it holds (True) or ``timeout_s`` passes (False)."""
        deadline = time.monotonic() + timeout_s
        while True:
            if predicate(self.state()):
                return True
            if time.monotonic() >= deadline:
                return False
            time.sleep(poll_s)

    def set_faults(self, **changes: float | None) -> None:
        """Change link faults while running, e.g. ``set_faults(loss=0.3, loss_from_s=0)``."""
        with self._lock:
            self.faults = replace(self.faults, **changes)

    def _link_state(self) -> dict[str, Any]:
        """The link's part of ``state()`` (under the lock): packet counts, mute, death, the thread."""
        return {
            "packets_in": self._counts["in"],
            "packets_out": self._counts["out"],
            "dropped_in": self._counts["dropped_in"],
            "dropped_out": self._counts["dropped_out"],
            "muted": self._muted,
            "dead": self._dead,
            "running": self.running,
        }

    # -- the hooks a vehicle implements ---------------------------------------------------
    def _on_datagram(self, datagram: bytes, addr: tuple[str, int], now: float) -> None:
        """One datagram from ``addr``, once loss and latency have let it arrive (under the lock)."""
        raise NotImplementedError

    def _serve(self, now: float) -> None:
        """One pass of the vehicle, under the lock, between reading the socket and sending what is due:
        run the plant, handle what has arrived (``_process_incoming``), queue what it sends (``_queue_out``)."""
        raise NotImplementedError

    def _streams_due(self) -> float:
        """When the vehicle next has something of its own to send (so the loop wakes for it); inf: nothing."""
        return math.inf

    def _note(self, now: float, text: str) -> None:
        """An event of the link (mute, death) for the vehicle's own event log (a ``DeviceEvent``)."""
        raise NotImplementedError

    def _wind_down(self) -> None:
        """The thread's last work, before the socket closes."""

    def _encode(self, message: Any) -> bytes:
        """A queued message as its datagram; called only once the faults let it go out."""
        return message

    def _record_values(self) -> tuple[Any, ...]:
        """The record's values now, in ``_record_columns`` order (under the lock)."""
        return ()

    def _event_list(self) -> list[Any]:
        """The vehicle's live event list (``DeviceEvent`` or (t, text) pairs), for the record's ``events`` column."""
        return []

    def _take_peer(self, addr: tuple[str, int], now: float) -> bool:
        """Whether a datagram from ``addr`` is the link's (under the lock): the peer that has it, or a new one once
        the old one has been silent for ``_peer_timeout_s``. A second peer is ignored, and noted once."""
        client = self._client
        if client is not None and addr != client and now - self._client_heard_s <= self._peer_timeout_s:
            if addr not in self._refused_peers:
                self._refused_peers.add(addr)
                self._note(now, f"ignored a second peer {addr[0]}:{addr[1]}: {client[0]}:{client[1]} has the link")
            return False
        if client is not None and addr != client:
            self._note(now, f"peer {addr[0]}:{addr[1]} took the link: {client[0]}:{client[1]} was silent for "
                            f"{now - self._client_heard_s:.1f} s")
        self._client, self._client_heard_s = addr, now
        return True

    # -- the vehicle's own record ----------------------------------------------------------
    def _write_record(self, now: float) -> None:
        """One row of the record (if there is one): the state now and the events since the row before (under the lock)."""
        record = self._record
        if record is None:
            return
        events = self._event_list()
        seen, count = self._recorded_events
        if events is not seen or count > len(events):  # a new list (a reboot): from its start
            count = 0
        if now <= self._recorded_t_s and count == len(events):
            return  # nothing moved and nothing happened since the last row
        self._recorded_events, self._recorded_t_s = (events, len(events)), now
        record.write(now, self._record_values(), [event[1] for event in events[count:]])

    # -- the loop ---------------------------------------------------------------------------
    def _run(self) -> None:
        self.realtime = _keep_own_time()
        try:
            self._loop()
        finally:
            self._wind_down()
            self._close_socket()
            if self._record is not None:
                with self._lock:
                    self._record.close()

    def _loop(self) -> None:
        next_tick = 0.0
        while not self._stop_event.is_set():
            now = self.elapsed_s()
            faults = self.faults
            if now >= self.duration_s:
                return
            if faults.die_at_s is not None and now >= faults.die_at_s:
                with self._lock:
                    self._dead = True
                    self._note(now, "died: socket closed")
                return
            with self._lock:
                wake = min(next_tick, self._next_wake(), self.duration_s)
            if faults.mute_at_s is not None and not self._muted:  # once mute, the past mute time must not wake it: a busy loop
                wake = min(wake, max(faults.mute_at_s, now))
            if faults.die_at_s is not None:
                wake = min(wake, faults.die_at_s)
            sock = self._sock
            if sock is None:
                return
            try:
                readable, _, _ = select.select([sock], [], [], max(0.0, wake - now))
            except (OSError, ValueError):
                return
            with self._lock:
                now = self.elapsed_s()
                if faults.mute_at_s is not None and now >= faults.mute_at_s and not self._muted:
                    self._muted = True
                    self._incoming.clear()
                    self._outgoing.clear()
                    self._note(now, "mute: nothing received or sent from now on")
                if readable:
                    self._receive(sock, now)
                self._serve(now)
                self._flush_outgoing(sock, now)
            if now >= next_tick:
                next_tick = now + TICK_S

    def _next_wake(self) -> float:
        due = self._streams_due()
        if self._incoming:
            due = min(due, self._incoming[0][0])
        if self._outgoing:
            due = min(due, self._outgoing[0][0])
        return due

    def _close_socket(self) -> None:
        with self._lock:
            sock, self._sock = self._sock, None
        if sock is not None:
            sock.close()

    # -- the link ----------------------------------------------------------------------------
    def _receive(self, sock: socket.socket, now: float) -> None:
        for _ in range(256):
            try:
                datagram, addr = sock.recvfrom(self._recv_bytes)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            if self._muted or not datagram:
                continue
            self._counts["in"] += 1
            if self._draws.lost(self.faults, now):
                self._counts["dropped_in"] += 1
                continue
            self._incoming.append((self._draws.due(self.faults, now, "in"), datagram, addr))

    def _process_incoming(self, now: float) -> None:
        """Hand every datagram whose delay is over to ``_on_datagram``, in the order they came."""
        while self._incoming and self._incoming[0][0] <= now:
            _, datagram, addr = self._incoming.popleft()
            self._on_datagram(datagram, addr, now)

    def _queue_out(self, message: Any, addr: tuple[str, int] | None, now: float) -> None:
        """Send one message to ``addr`` through the faults: nothing while mute or with no one to send to."""
        if addr is None or self._muted:
            return
        self._counts["out"] += 1
        if self._draws.lost(self.faults, now):
            self._counts["dropped_out"] += 1
            return
        self._outgoing.append((self._draws.due(self.faults, now, "out"), self._encode(message), addr))

    def _flush_outgoing(self, sock: socket.socket, now: float) -> None:
        while self._outgoing and self._outgoing[0][0] <= now:
            _, datagram, addr = self._outgoing.popleft()
            try:
                sock.sendto(datagram, addr)
            except OSError:
                pass  # nobody listens there (yet), or a client went away: UDP has no one to tell
