"""The one fixed-rate control loop, for every backend and both clocks.

:func:`run_ticks` is the loop. Each tick waits for its start (a
:class:`Schedule`), reads the measurement (a plant's ``Measurement``, a
vehicle's ``Telemetry``: the loop reads both through ``t_s`` and
``signals``), asks a :class:`Supervisor` for the
reference (None: the policy is not in control this tick), builds the
observation from the model card, asks the controller, lets the supervisor
decide and apply the command, and records one row with its timing: how late
the tick started, how long the controller took, how old the measurement was.
Two schedules and two supervisors make every run:

- :class:`DeadlineSchedule`: tick k is due at t0 + k dt on the clock (absolute
  deadlines: no sleep(dt) drift), on the simulated or the real-time clock.
- :class:`TelemetrySchedule`: in phase with a vehicle's telemetry (docs/loop.md:
  the state the loop acts on is fresh). A tick waits for a sample newer than
  the last one until its deadline plus ``margin`` of a period; a sample
  re-phases the deadline onto its arrival, and when none comes the tick runs
  on the deadline grid, so a silent link still gets a decision every period.
- :class:`ProfileSupervisor` (simulation, :func:`run_loop`): the profile's
  reference, the monitor's fault policy, the command applied as it is; after
  a :class:`LeadIn` where the run has one (the realistic dry run's take-off,
  flown by the flight's safety machine for as many ticks as it takes; then the
  profile's, and a ``phase`` column).
- ``cfdeploy.session.flight_loop.SafetySupervisor`` (a vehicle): the safety machine's
  reference and command, every tick.

Overrun policy ("skip, never burst"): a tick that starts a whole period or
more after its deadline has missed the deadlines in between; those ticks are
skipped, not run back to back, each is counted as an overrun, and the loop
goes on on its original time grid (the row's ``tick`` column shows the gap).
A run may set ``max_overruns``; past it the monitor's fault policy applies
(the run stops with a fault event). In flight, the safety machine reads the
count and lands past its limit.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable, Protocol

import numpy as np

from cfdeploy.runtime.backend import Backend, Measurement
from cfdeploy.runtime.columns import loop_columns
from cfdeploy.runtime.controller import Controller
from cfdeploy.runtime.events import Event
from cfdeploy.runtime.observation import ObservationBuilder
from cfdeploy.runtime.profiles import Profile
from cfdeploy.runtime.telemetry import Telemetry

# The overrun policy of every schedule, as manifests state it (the module's docstring says why).
OVERRUN_POLICY = ("skip, never burst: a tick that starts a whole period or more after its deadline skips the ticks it "
                  "missed, counts each as an overrun, and the loop goes on on its time grid")


class Assured(Protocol):
    """A policy under run-time assurance (``cfdeploy.assurance.Assurance``): it builds the observation, asks the
    policy, and decides who flies the tick."""

    def reset(self) -> None: ...

    def step(self, signals: dict[str, float], r: float, t: float) -> tuple[float, list[float], float, int]:
        """(the command, the policy's observation, the compute time in s, who is in control)."""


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
    assurance: dict | None = None  # a run under run-time assurance: its hand-overs and the monitor's settings and cost

    def array(self, name: str) -> np.ndarray:
        i = self.columns.index(name)
        return np.array([row[i] for row in self.rows], dtype=float)


class RowSink(Protocol):
    def append(self, row: tuple) -> None: ...


# A tick, as a plain tuple (made every tick: a named tuple costs half a microsecond more, a dataclass more still):
# (k, start, t, late) = its number on its schedule (the simulation's index into the profile), when it
# started on the clock, its time in the log (the simulation's: since the run's first deadline; a flight's:
# the clock's), and how many seconds after it was due.
Tick = tuple[int, float, float, float]


class Schedule(Protocol):
    def begin(self) -> None:
        """Time zero of the run is now."""

    def next(self, result: LoopResult) -> Tick | None:
        """Wait for the next tick and return it; None when the schedule is over (overruns counted in ``result``)."""


class DeadlineSchedule:
    """Tick k due at t0 + k dt on ``clock``, for ``n_ticks`` ticks; missed periods are skipped and counted."""

    def __init__(self, clock, rate_hz: float, n_ticks: int, max_overruns: int | None = None):
        self.clock, self.dt, self.n_ticks, self.max_overruns = clock, 1.0 / rate_hz, n_ticks, max_overruns
        self.t0 = 0.0
        self._k = 0

    def begin(self) -> None:
        self.clock.start()
        self.t0 = self.clock.now()
        self._k = 0

    def next(self, result: LoopResult) -> Tick | None:
        k, dt, t0 = self._k, self.dt, self.t0
        if k >= self.n_ticks:
            return None
        deadline = t0 + k * dt
        self.clock.sleep_until(deadline)
        start = self.clock.now()
        late = start - deadline
        if late >= dt:  # missed whole periods: skip them, never burst
            missed = min(int(late // dt), self.n_ticks - k)  # ticks past the profile's end were never due
            result.overruns += missed
            k += missed
            if k >= self.n_ticks:
                return None
            late = start - (t0 + k * dt)
            if self.max_overruns is not None and result.overruns > self.max_overruns:
                result.events.append(Event(start - t0, "overruns", f"{result.overruns} overruns exceed the limit {self.max_overruns}"))
                result.status = "fault"
                return None
        self._k = k + 1
        return (k, start, start - t0, late)


class TelemetrySchedule:
    """In phase with ``backend``'s samples (``wait_for_sample``, ``sample.seq``, ``sample.t_s``), on ``clock``."""

    def __init__(self, backend, clock, rate_hz: float, margin: float, max_ticks: int | None = None):
        self.backend, self.clock, self.dt, self.max_ticks = backend, clock, 1.0 / rate_hz, max_ticks
        self.margin = margin * self.dt
        self._deadline = 0.0
        self._last_seq = -1
        self._k = 0

    def begin(self) -> None:
        self._deadline = self.clock.now()
        self._last_seq = -1
        self._k = 0

    def next(self, result: LoopResult) -> Tick | None:
        if self.max_ticks is not None and self._k >= self.max_ticks:
            return None
        dt, margin, deadline = self.dt, self.margin, self._deadline
        fresh = self.backend.wait_for_sample(self._last_seq, deadline + margin)
        start = self.clock.now()
        if fresh:
            sample = self.backend.sample
            due = sample.t_s  # in phase: the tick is due when its sample arrives
            self._last_seq = sample.seq
        else:
            due = deadline + margin
        if start - deadline >= dt + margin:  # missed whole periods (a stall): count them, never burst
            result.overruns += int((start - deadline - margin) // dt)
        deadline = (due if fresh else deadline) + dt
        self._deadline = deadline if deadline > start else start + dt  # back on a grid from now
        tick = (self._k, start, start, max(start - due, 0.0))
        self._k += 1
        return tick


# What a supervisor made of a tick, as a plain tuple: (r, y, y_meas, extras, done) = the row's reference and
# outputs, its own columns' values, and whether the run is over.
Decision = tuple[float, float, float, tuple, bool]


class Supervisor(Protocol):
    """What becomes of each tick; the values of its own columns (after the loop's) come back in ``Decision.extras``."""

    def reference(self, tick: Tick) -> float | None:
        """The reference for this tick, or None where the policy is not in control."""

    def decide(self, tick: Tick, measurement: Measurement | Telemetry | None, r: float | None, u: float,
               result: LoopResult) -> Decision:
        """Apply (or withhold) the command for this tick; events and status go into ``result``."""


@dataclass(frozen=True)
class LeadDecision:
    """What a lead-in made of one of its ticks: the command to apply (the plant's input), the row's reference and
    phase code, whether the observation builder holds its integral on the next tick, whether the lead-in is over
    (this tick is the profile's first, as a flight's FLYING begins on the tick that ends its TAKEOFF), and the event
    that ends the run instead (None: none)."""

    u: float
    reference: float
    phase: int
    hold_integral: bool
    over: bool
    failed: Event | None = None


class LeadIn(Protocol):
    """Ticks a simulation flies before its profile, as a flight does (the realistic dry run's take-off, which the
    flight's own safety machine flies: ``cfdeploy.session.dry_run_takeoff``), for as many ticks as it takes.

    ``reference(t_s)``: the policy's reference on the tick (None: the policy is not asked); ``decide`` then turns
    the policy's action into the tick's ``LeadDecision``. The tick that is ``over`` is the profile's first, the
    profile's time from it; the log gets a ``phase`` column, ``profile_phase`` on the profile's.
    ``max_ticks`` bounds it: a lead-in that is not over by then ends the run.
    """

    profile_phase: int
    max_ticks: int

    def reference(self, t_s: float) -> float | None: ...

    def decide(self, t_s: float, measurement: Measurement, u: float) -> LeadDecision: ...


class ProfileSupervisor:
    """The simulation's: the profile's references, the monitor's fault policy, the command applied as it is.

    With a ``lead_in``: its ticks first, decided by it (``LeadIn``: the integral held as it says, through
    ``builder``), then the profile's.
    """

    def __init__(self, backend: Backend, clock, profile: Profile, rate_hz: float, n_ticks: int, monitor: Monitor | None = None,
                 progress: Callable[[float], None] | None = None, lead_in: LeadIn | None = None,
                 builder: ObservationBuilder | None = None):
        dt = 1.0 / rate_hz
        self.references = [profile.reference(k * dt) for k in range(n_ticks)]
        self.n_profile = n_ticks
        self.n_ticks = n_ticks + (lead_in.max_ticks if lead_in is not None else 0)
        self.progress = progress
        self.lead_in, self.builder = lead_in, builder
        self.n_lead: int | None = None if lead_in is not None else 0  # the lead-in's ticks, once it is over
        if lead_in is not None and builder is None:
            raise ValueError("a lead-in holds the integral through the observation builder: give it")
        self.check = monitor.check if monitor is not None else None
        self._truth, self._apply, self._now = backend.truth, backend.apply, clock.now  # bound once: they run every tick

    def reference(self, tick: Tick) -> float | None:
        if self.n_lead is None:
            return self.lead_in.reference(tick[2])
        return self.references[tick[0] - self.n_lead]

    def decide(self, tick: Tick, measurement: Measurement | None, r: float | None, u: float, result: LoopResult) -> Decision:
        if self.n_lead is None:
            return self._decide_lead(tick, measurement, u, result)
        y_meas = measurement.signals["y"]
        y_true = self._truth()
        y = y_meas if y_true is None else y_true
        event = self.check(tick[2], measurement, y, r, u) if self.check is not None else None
        if event is None:
            self._apply(u, self._now())
        else:
            result.events.append(event)
            result.status = STATUS_BY_EVENT.get(event.kind, "fault")
        k = tick[0] - self.n_lead
        if self.progress is not None and ((k + 1) & 255) == 0:
            self.progress((k + 1) / self.n_profile)
        over = event is not None or k + 1 >= self.n_profile
        return r, y, y_meas, (() if self.lead_in is None else (self.lead_in.profile_phase, u if event is None else math.nan)), over

    def _decide_lead(self, tick: Tick, measurement: Measurement | None, u: float, result: LoopResult) -> Decision:
        decision = self.lead_in.decide(tick[2], measurement, u)
        self._apply(decision.u, self._now())
        self.builder.hold_integral = decision.hold_integral
        y_meas = measurement.signals["y"]
        y_true = self._truth()
        failed = decision.failed
        if failed is None and tick[0] + 1 >= self.lead_in.max_ticks and not decision.over:
            failed = Event(tick[2], "lead_in_too_long", f"the lead-in was not over after {self.lead_in.max_ticks} ticks")
        if failed is not None:
            result.events.append(failed)
            result.status = STATUS_BY_EVENT.get(failed.kind, "fault")
        elif decision.over:
            self.n_lead = tick[0]  # the tick the lead-in ends on is the profile's first (a flight's FLYING begins there)
        return (decision.reference, (y_meas if y_true is None else y_true), y_meas, (decision.phase, decision.u),
                failed is not None)


def run_ticks(backend, controller: Controller, builder: ObservationBuilder, schedule: Schedule, supervisor: Supervisor,
              result: LoopResult, sink: RowSink | None = None, assured: Assured | None = None) -> LoopResult:
    """The loop: every tick of ``schedule``, decided by ``supervisor``, one row each into ``result`` (and ``sink``).

    The observation builder and the controller are reset at the first tick the
    policy is in control. The caller owns the backend's context (and so its safe stop).
    ``assured``: the policy under run-time assurance, which asks it and decides who flies each tick (its row ends
    with who did, ``CONTROL_COLUMN``).
    """
    perf = time.perf_counter
    act, build, read = controller.act, builder.build, backend.read
    decide, reference = supervisor.decide, supervisor.reference
    rows = result.rows
    append = sink.append if sink is not None else None
    nan_obs = (math.nan,) * len(builder.spec)
    in_control = False
    schedule.begin()
    next_tick = schedule.next
    while (tick := next_tick(result)) is not None:
        k, start, t, late = tick
        measurement = read(start)
        r = reference(tick)
        u, obs, compute, ctl = math.nan, nan_obs, 0.0, math.nan
        if r is not None and measurement is not None:
            if not in_control:
                builder.reset()
                controller.reset()
                if assured is not None:
                    assured.reset()
                in_control = True
            if assured is None:
                obs = build(measurement.signals, r, t)
                c0 = perf()
                u = act(obs)
                compute = perf() - c0
            else:
                u, obs, compute, ctl = assured.step(measurement.signals, r, t)
        r_row, y, y_meas, extras, done = decide(tick, measurement, r, u, result)
        age = (start - measurement.t_s) * 1e3 if measurement is not None else math.nan
        row = (k, t, r_row, y, y_meas, u, *obs, late * 1e3, compute * 1e3, age, *extras)
        if assured is not None:
            row += (ctl,)
        rows.append(row)
        if append is not None:
            append(row)
        if done:
            break
    return result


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
    lead_in: LeadIn | None = None,
    assured: Assured | None = None,
) -> LoopResult:
    """Run ``profile`` at ``rate_hz`` against an opened ``backend``; return every tick's row.

    ``lead_in``: ticks flown before the profile (``LeadIn``); the rows then
    have a ``phase`` column. The caller owns the backend's context (and so
    its safe stop). Ctrl-C ends the run with an "interrupt" event; every row
    up to it is kept.
    """
    n_ticks = int(round(profile.duration_s * rate_hz))
    result = LoopResult(loop_columns([o.name for o in builder.spec], lead_in=lead_in is not None, assured=assured is not None), [])
    supervisor = ProfileSupervisor(backend, clock, profile, rate_hz, n_ticks, monitor, progress, lead_in, builder)
    schedule = DeadlineSchedule(clock, rate_hz, supervisor.n_ticks, max_overruns)
    try:
        run_ticks(backend, controller, builder, schedule, supervisor, result, sink, assured)
    except KeyboardInterrupt:
        result.events.append(Event(clock.now() - schedule.t0, "interrupt", "interrupted by the user (Ctrl-C)"))
        result.status = "interrupted"
    if progress is not None:
        progress(1.0)
    return result
