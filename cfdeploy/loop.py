"""The one fixed-rate control loop, for every backend and both clocks.

Tick k is due at t0 + k dt on the clock (absolute deadlines: no sleep(dt)
drift). Each tick reads the measurement, builds the observation from the
model card, asks the controller, checks the result with the monitor, applies
the command, and records one row with its timing: how late the tick started,
how long the controller took, how old the measurement was.

Overrun policy ("skip, never burst"): a tick that starts a whole period or
more after its deadline has missed the deadlines in between; those ticks are
skipped, not run back to back, each is counted as an overrun, and the loop
goes on on its original time grid (the row's ``tick`` column shows the gap).
A run may set ``max_overruns``; past it the monitor's fault policy applies
(the run stops with a fault event).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable, Protocol

import numpy as np

from cfdeploy.backends.base import Backend, Measurement
from cfdeploy.controllers.base import Controller
from cfdeploy.events import Event
from cfdeploy.observation import ObservationBuilder
from cfdeploy.profiles import Profile


class Monitor(Protocol):
    def check(self, t: float, measurement: Measurement, y: float, r: float, u: float) -> Event | None:
        """An event that must end the run, or None."""


class DivergenceMonitor:
    """The simulation's fault policy: end the run, and say why.

    A non-finite measurement or action is a fault; an output error beyond the
    plant's divergence bound means the closed loop went unstable (a result,
    not a crash).
    """

    def __init__(self, bound: float):
        self.bound = bound

    def check(self, t: float, measurement: Measurement, y: float, r: float, u: float) -> Event | None:
        if not math.isfinite(u):
            return Event(t, "non_finite_action", f"the controller returned {u!r}")
        if not math.isfinite(y):
            return Event(t, "unstable", "the output is no longer finite")
        if abs(r - y) > self.bound:
            return Event(t, "unstable", f"|r - y| = {abs(r - y):.3g} exceeds the divergence bound {self.bound:g}")
        return None


STATUS_BY_EVENT = {"unstable": "unstable", "interrupt": "interrupted"}


@dataclass
class LoopResult:
    columns: list[str]
    rows: list[tuple]
    events: list[Event] = field(default_factory=list)
    overruns: int = 0
    status: str = "complete"

    def array(self, name: str) -> np.ndarray:
        i = self.columns.index(name)
        return np.array([row[i] for row in self.rows], dtype=float)


class RowSink(Protocol):
    def append(self, row: tuple) -> None: ...


def loop_columns(obs_names: list[str]) -> list[str]:
    """Names of one row's fields, in order (units are added by the log writer)."""
    return ["tick", "t", "r", "y", "y_meas", "u", *(f"obs.{name}" for name in obs_names), "late", "compute", "meas_age"]


def run_loop(
    backend: Backend,
    controller: Controller,
    builder: ObservationBuilder,
    profile: Profile,
    clock,
    rate_hz: float,
    output: str,
    monitor: Monitor | None = None,
    sink: RowSink | None = None,
    progress: Callable[[float], None] | None = None,
    max_overruns: int | None = None,
) -> LoopResult:
    """Run ``profile`` at ``rate_hz`` against an opened ``backend``; return every tick's row.

    The caller owns the backend's context (and so its safe stop).
    """
    dt = 1.0 / rate_hz
    n_ticks = int(round(profile.duration_s * rate_hz))
    references = [profile.reference(k * dt) for k in range(n_ticks)]
    columns = loop_columns([o.name for o in builder.spec])
    rows: list[tuple] = []
    result = LoopResult(columns, rows)
    builder.reset()
    controller.reset()
    perf = time.perf_counter
    act = controller.act
    build = builder.build
    read, apply, truth = backend.read, backend.apply, backend.truth
    check = monitor.check if monitor is not None else None
    append = sink.append if sink is not None else None
    clock.start()
    t0 = clock.now()
    k = 0
    try:
        while k < n_ticks:
            deadline = t0 + k * dt
            clock.sleep_until(deadline)
            start = clock.now()
            late = start - deadline
            if late >= dt:  # missed whole periods: skip them, never burst
                missed = min(int(late // dt), n_ticks - k)  # ticks past the profile's end were never due
                result.overruns += missed
                k += missed
                if k >= n_ticks:
                    break
                deadline = t0 + k * dt
                late = start - deadline
                if max_overruns is not None and result.overruns > max_overruns:
                    result.events.append(Event(start - t0, "overruns", f"{result.overruns} overruns exceed the limit {max_overruns}"))
                    result.status = "fault"
                    break
            t = start - t0
            r = references[k]
            measurement = read(start)
            signals = measurement.signals
            y_meas = signals["y"]
            y_true = truth()
            y = y_meas if y_true is None else y_true
            obs = build(signals, r, t)
            c0 = perf()
            u = act(obs)
            compute = perf() - c0
            row = (k, t, r, y, y_meas, u, *obs, late * 1e3, compute * 1e3, (start - measurement.t_s) * 1e3)
            event = check(t, measurement, y, r, u) if check is not None else None
            if event is None:
                apply(u, clock.now())
            rows.append(row)
            if append is not None:
                append(row)
            if event is not None:
                result.events.append(event)
                result.status = STATUS_BY_EVENT.get(event.kind, "fault")
                break
            k += 1
            if progress is not None and (k & 255) == 0:
                progress(k / n_ticks)
    except KeyboardInterrupt:
        result.events.append(Event(clock.now() - t0, "interrupt", "interrupted by the user (Ctrl-C)"))
        result.status = "interrupted"
    if progress is not None:
        progress(1.0)
    return result
