"""The one loop: its clocks, its overrun policy and how every run ends.

Real-time tests are kept short (about a second) and their tolerances loose:
a CI machine is noisy. The deterministic versions of the same policies run
under the simulated clock, where a "slow" controller advances simulated time.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from cfdeploy.controllers.lqi import design_lqi
from cfdeploy.runtime.card import ActionSpec, ModelCard, ObservationSpec
from cfdeploy.runtime.clock import RealTimeClock, SimulatedClock
from cfdeploy.runtime.loop import DivergenceMonitor, LoopResult, run_loop
from cfdeploy.runtime.observation import ObservationBuilder
from cfdeploy.runtime.profiles import Profile, load_profile
from cfdeploy.vehicles.plant import PlantBackend
from sim.plants import make_plant, plant_spec

SPEC = plant_spec("crazyflie")
DT = 0.01
RATE = 100.0
OBS = (
    ObservationSpec("z", "signal", "m", signal="z"),
    ObservationSpec("e", "error", "m"),
    ObservationSpec("integral_e", "integral_error", "m s"),
)


class Scripted:
    """A controller whose act() does what a test needs on given ticks (counted from 0).

    ``gain`` gives u = gain * e (e = obs[1]); ``on_tick`` maps a call number to
    a function of the observation that returns the command or raises.
    """

    def __init__(self, gain: float = 0.0, on_tick: dict | None = None, every_tick=None):
        self.card = ModelCard("crazyflie", "scripted", DT, OBS, ActionSpec("thrust", "N", -0.2, 0.2), {"Q": [0.0, 0.0, 1.0], "R": 1.0})
        self.gain = gain
        self.on_tick = on_tick or {}
        self.every_tick = every_tick
        self.calls = 0
        self.seen: list[list[float]] = []

    def reset(self) -> None:
        self.calls = 0
        self.seen = []

    def act(self, obs) -> float:
        n = self.calls
        self.calls += 1
        self.seen.append(list(obs))
        if self.every_tick is not None:
            self.every_tick()
        if n in self.on_tick:
            return self.on_tick[n](obs)
        return self.gain * obs[1]

    def linear_gain(self):
        return None

    def describe(self) -> dict:
        return {"algorithm": "scripted"}


class RecordingBackend(PlantBackend):
    """The in-process plant, recording what the loop and its context did to it."""

    def __init__(self, plant):
        super().__init__(plant)
        self.calls: list[str] = []
        self.applied: list[float] = []

    def open(self) -> None:
        self.calls.append("open")
        super().open()

    def apply(self, u: float, now: float) -> None:
        self.applied.append(u)
        super().apply(u, now)

    def safe_stop(self) -> None:
        self.calls.append("safe_stop")
        super().safe_stop()

    def close(self) -> None:
        self.calls.append("close")
        super().close()


def _run(controller, profile: Profile, clock, monitor=None, max_overruns=None, backend=None) -> tuple[LoopResult, RecordingBackend]:
    backend = backend or RecordingBackend(make_plant("crazyflie"))
    builder = ObservationBuilder(controller.card.observations, "y", 1.0 / RATE)
    with backend:
        result = run_loop(backend, controller, builder, profile, clock, RATE, "y",
                          monitor=monitor or DivergenceMonitor(SPEC.divergence_bound), max_overruns=max_overruns)
    return result, backend


def _hold(duration_s: float, level: float = 0.5) -> Profile:
    return Profile("hold", (0.0,), (level,), duration_s)


def _slow_for(clock, periods: float):
    """A stand-in for a controller that computes for ``periods`` control periods."""
    if clock.realtime:
        return lambda: time.sleep(periods * DT)
    return lambda: clock.sleep_until(clock.now() + periods * DT)


# --- the simulated clock


def test_simulated_clock_runs_a_30_s_profile_on_an_exact_10_ms_grid() -> None:
    profile = load_profile("multistep", SPEC)
    controller = design_lqi(make_plant("crazyflie"), period_s=DT)
    builder = ObservationBuilder(controller.card.observations, "y", DT)
    with PlantBackend(make_plant("crazyflie")) as backend:
        result = run_loop(backend, controller, builder, profile, SimulatedClock(), RATE, "y",
                          monitor=DivergenceMonitor(SPEC.divergence_bound))
    assert result.status == "complete" and result.events == []
    assert len(result.rows) == 3000
    assert result.array("tick").tolist() == list(range(3000))
    assert np.allclose(result.array("t"), np.arange(3000) * DT, rtol=0.0, atol=1e-9)
    assert np.all(result.array("late") == 0.0)
    assert result.overruns == 0
    # The reference in force at each tick is the profile's.
    r = result.array("r")
    assert r[0] == 0.5 and r[999] == 0.5 and r[1000] == 1.0 and r[1999] == 1.0 and r[2000] == 0.5


def test_slow_controller_under_the_simulated_clock_skips_missed_ticks_exactly() -> None:
    clock = SimulatedClock()
    controller = Scripted(on_tick={10: lambda obs: (_slow_for(clock, 2.5)(), 0.0)[1]})
    result, _ = _run(controller, _hold(0.3), clock)
    ticks = result.array("tick").astype(int).tolist()
    # Tick 10 ends at 125 ms: tick 11 (due at 110 ms) is skipped, tick 12 (due
    # at 120 ms) runs 5 ms late, tick 13 is on time again. Never back to back.
    assert ticks == [*range(11), *range(12, 30)]
    assert result.overruns == 1
    late = dict(zip(ticks, result.array("late")))
    assert late[12] == pytest.approx(5.0)
    assert late[13] == pytest.approx(0.0)
    t = dict(zip(ticks, result.array("t")))
    assert t[12] == pytest.approx(0.125) and t[13] == pytest.approx(0.130)
    assert result.status == "complete"


def test_overruns_count_only_ticks_of_the_profile() -> None:
    clock = SimulatedClock()
    # Tick 28 of 30 computes for 3.5 periods: only tick 29 is lost; the deadline
    # after it is past the end of the run and was never due.
    controller = Scripted(on_tick={28: lambda obs: (_slow_for(clock, 3.5)(), 0.0)[1]})
    result, _ = _run(controller, _hold(0.3), clock)
    assert result.array("tick").astype(int).tolist() == list(range(29))
    assert result.overruns == 1
    assert result.status == "complete"


def test_integral_observation_integrates_the_time_that_really_elapsed() -> None:
    clock = SimulatedClock()
    # u = 0 keeps the drone at z = 0: a constant error of 1 m, so the integral is
    # the time integrated. The first tick integrates one nominal period.
    controller = Scripted(on_tick={10: lambda obs: (_slow_for(clock, 2.5)(), 0.0)[1]})
    result, _ = _run(controller, _hold(0.3, level=1.0), clock)
    t = result.array("t")
    integral = result.array("obs.integral_e")
    assert np.allclose(result.array("obs.e"), 1.0)
    assert np.allclose(integral, t + DT, atol=1e-12)
    ticks = result.array("tick").astype(int).tolist()
    i12 = ticks.index(12)
    # The late tick 12 integrates the 25 ms since tick 10, not one period.
    assert integral[i12] - integral[i12 - 1] == pytest.approx(0.025)


def test_more_overruns_than_allowed_end_the_run_with_a_fault() -> None:
    clock = SimulatedClock()
    controller = Scripted(every_tick=_slow_for(clock, 2.5))
    result, backend = _run(controller, _hold(1.0), clock, max_overruns=3)
    assert result.status == "fault"
    assert [e.kind for e in result.events] == ["overruns"]
    assert "limit 3" in result.events[0].reason
    assert result.overruns > 3
    assert len(result.rows) < 10
    assert backend.calls == ["open", "safe_stop", "close"]


# --- the real-time clock


@pytest.mark.realtime
def test_realtime_clock_keeps_absolute_deadlines() -> None:
    result, _ = _run(Scripted(gain=0.05), _hold(1.0), RealTimeClock())
    assert result.status == "complete"
    ticks = result.array("tick")
    t = result.array("t")
    since_deadline = t - ticks * DT  # t0 is within microseconds of the clock's zero
    # Each tick starts at or a little after its own deadline k dt, never a whole
    # period later (that tick would have been skipped), wherever it is in the run:
    # a loop paced by sleep(dt) after its work would drift off this grid.
    assert np.all(since_deadline >= -1e-6)
    assert np.all(since_deadline < DT)
    assert np.allclose(since_deadline, result.array("late") / 1e3, atol=1e-3)
    # Every tick of the grid either ran or was counted as skipped (on a quiet
    # machine none is; a loaded CI machine skips some).
    assert len(ticks) + result.overruns == 100
    # No drift over the second: the last tick starts within 20 ms of its deadline
    # (0.99 s for tick 99), however many periods ran late.
    assert ticks[-1] * DT + since_deadline[-1] <= 0.99 + 0.020
    assert since_deadline[-1] < 0.020


@pytest.mark.realtime
def test_realtime_overrun_skips_missed_ticks_and_never_bursts() -> None:
    controller = Scripted(on_tick={10: lambda obs: (time.sleep(2.5 * DT), 0.0)[1]})
    result, _ = _run(controller, _hold(0.4), RealTimeClock())
    ticks = result.array("tick").astype(int).tolist()
    t = result.array("t")
    late_ms = result.array("late")
    assert result.overruns >= 1
    assert len(ticks) + result.overruns == 40  # every missed tick is skipped, and counted
    # The 11th act() (tick 10 on a quiet machine) computed for 25 ms: the next
    # deadline passed a period and more before the loop got to it, so that tick
    # never ran; the loop went on on its grid.
    i = 10
    assert ticks[i + 1] - ticks[i] >= 2
    assert t[i + 1] - t[i] >= 2.5 * DT - 1e-3
    # No burst: no tick runs a period or more after its deadline.
    assert np.all(late_ms < DT * 1e3)
    assert np.allclose(t - np.array(ticks) * DT, late_ms / 1e3, atol=1e-3)


# --- how a run ends


def test_nan_action_is_a_fault_logged_and_never_applied() -> None:
    controller = Scripted(gain=0.05, on_tick={5: lambda obs: math.nan})
    backend = RecordingBackend(make_plant("crazyflie"))
    result, backend = _run(controller, _hold(1.0), SimulatedClock(), backend=backend)
    assert result.status == "fault"
    assert [e.kind for e in result.events] == ["non_finite_action"]
    assert result.events[0].t_s == pytest.approx(5 * DT)
    assert result.array("tick")[-1] == 5
    assert math.isnan(result.array("u")[-1])  # the bad tick is in the log
    assert all(math.isfinite(u) for u in backend.applied)
    assert len(backend.applied) == 5
    assert math.isfinite(backend.plant.output)
    assert backend.calls == ["open", "safe_stop", "close"]


def test_diverging_loop_ends_unstable() -> None:
    # Positive feedback: thrust pushes away from the reference, harder the further it gets.
    controller = Scripted(gain=-0.2)
    result, _ = _run(controller, _hold(30.0), SimulatedClock())
    assert result.status == "unstable"
    assert [e.kind for e in result.events] == ["unstable"]
    assert len(result.rows) < 3000  # stopped early, not at the end of the profile
    assert abs(result.array("r")[-1] - result.array("y")[-1]) > SPEC.divergence_bound
    assert np.all(np.abs(result.array("r")[:-1] - result.array("y")[:-1]) <= SPEC.divergence_bound)


def test_keyboard_interrupt_in_the_controller_ends_interrupted_and_leaves_the_vehicle_safe() -> None:
    def interrupt(obs):
        raise KeyboardInterrupt

    controller = Scripted(gain=0.05, on_tick={7: interrupt})
    backend = RecordingBackend(make_plant("crazyflie"))
    result, backend = _run(controller, _hold(1.0), SimulatedClock(), backend=backend)
    assert result.status == "interrupted"
    assert [e.kind for e in result.events] == ["interrupt"]
    assert len(result.rows) == 7  # ticks 0..6; tick 7 never produced a command
    assert backend.calls == ["open", "safe_stop", "close"]  # safe stop first, then the link
