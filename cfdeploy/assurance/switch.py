"""The switch: who flies this tick, the policy or the recovery controller, and every hand-over, with why.

Each tick the policy is in control (``Assurance.step``, called by the loop in
place of building the observation and asking the controller):

1. the policy is asked, as without the monitor (its observation from its card);
2. what the monitor sees at once hands over: a command that is not finite, one
   held at its bound for ``max_saturated_s``, one that moves faster than
   ``max_rate_per_s`` for ``rate_ticks`` ticks in a row, a compute time over
   ``deadline_s``, ``oscillation_reversals`` reversals of the command by more
   than ``oscillation_share`` of its range within ``oscillation_window_s``;
3. what it predicts: the recovery, taking over after the policy's command
   (``Predictor.worst``), would leave the envelope (margin under 0): hand
   over now, while the recovery still can keep it inside.

The hand-over is bumpless: the recovery's integral is set so that its first
command is the policy's last (within its bounds). The recovery flies until the
state has been well inside the envelope (the error within
``hand_back_error_share`` of the band, the speed under ``hand_back_speed``)
for ``hand_back_s`` and the policy's command then, predicted as a hand-over is,
leaves ``hand_back_margin_share`` of the band to spare; then the policy has it back, its integral where it was
at the hand-over (over the recovery's ticks it is neither grown nor reset, as
over a telemetry gap); with ``latch`` the recovery keeps it to the end.

The envelope: the output within the reference's band (``band_share`` of the
step being flown, and at least ``band_min``, around the levels it goes from
and to) and under the geofence's top (``high``; the floor is ``floor``); the speed under
``max_speed``. The reference is held over the horizon (the monitor does not
read the profile ahead).
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import asdict, dataclass, field
from typing import Any, Callable

import numpy as np

from cfdeploy.analysis.timing import percentile
from cfdeploy.assurance.prediction import Envelope, Predictor
from cfdeploy.runtime.controller import Controller
from cfdeploy.runtime.events import Event
from cfdeploy.runtime.observation import ObservationBuilder

CAP_TICKS = 5  # a flight's dead-man cap is worked out again every this many ticks (50 ms at 100 Hz)
POLICY, RECOVERY = 0, 1  # the log's "ctl" column: who is in control (NaN: neither, the policy is not asked)


@dataclass(frozen=True)
class MonitorSettings:
    """The monitor's settings, as the manifest records them (the module's docstring says what each does)."""

    band_share: float = 0.15
    band_min: float = 0.03
    high: float = math.inf
    floor: float = -math.inf  # where the vehicle rests (the model stops it there)
    max_speed: float | None = None
    bias: float = 0.0
    lag_s: float = 0.0
    delay_s: float = 0.0
    horizon_s: float = 1.5
    step_s: float = 0.04
    max_saturated_s: float = 1.5
    max_rate_per_s: float = math.inf
    rate_ticks: int = 5
    deadline_s: float = math.inf
    oscillation_share: float = 0.2
    oscillation_reversals: int = 6
    oscillation_window_s: float = 1.0
    hand_back_s: float = 2.0
    hand_back_error_share: float = 0.5
    hand_back_speed: float = 0.1
    hand_back_margin_share: float = 0.5
    latch: bool = False

    def manifest(self) -> dict[str, Any]:
        return {k: (None if isinstance(v, float) and math.isinf(v) else v) for k, v in asdict(self).items()}


@dataclass
class AssuranceStats:
    handovers: int = 0
    hand_backs: int = 0
    recovery_ticks: int = 0
    policy_ticks: int = 0
    events: list[Event] = field(default_factory=list)
    monitor_s: list[float] = field(default_factory=list)  # each tick's prediction time (s)

    def summary(self) -> dict[str, Any]:
        ticks = self.recovery_ticks + self.policy_ticks
        return {"handovers": self.handovers, "hand_backs": self.hand_backs, "recovery_ticks": self.recovery_ticks,
                "policy_ticks": self.policy_ticks, "recovery_share": self.recovery_ticks / ticks if ticks else 0.0}


class Assurance:
    """The policy under the monitor, with the recovery controller ready (see the module's docstring).

    policy, builder : the policy and its observation builder (the loop's).
    recovery : the trusted controller (its card's observation built here, its integral set at each hand-over).
    predictor : the recovery's closed loop on the model.
    state_names : the model's states, as the measurement's signals name them.
    thrust_cap : what a flight's safety layer lets the command have now, at most (its dead-man envelope), in the
        policy's units; held over the prediction's horizon.
    """

    def __init__(self, policy: Controller, builder: ObservationBuilder, recovery: Controller, predictor: Predictor,
                 settings: MonitorSettings, state_names: tuple[str, ...], output: str, period_s: float,
                 thrust_cap: Callable[[list[float], float], float] | None = None):
        self.policy, self.builder, self.recovery, self.predictor = policy, builder, recovery, predictor
        self.thrust_cap = thrust_cap  # (state, rotor) -> the most the command can get now (a flight's dead-man envelope)
        self.settings, self.state_names, self.output, self.period_s = settings, state_names, output, period_s
        self.rec_builder = ObservationBuilder(recovery.card.observations, output, period_s)
        low, high = policy.card.action.low, policy.card.action.high
        self.u_low, self.u_high, self.u_span = low, high, high - low
        self.stats = AssuranceStats()
        self.reset()

    def reset(self) -> None:
        self.in_control = POLICY
        self.rotor = 0.0  # the model's lagged input (what the vehicle's rotors have)
        self.u_last = math.nan
        self.t_last: float | None = None
        self.r_from: float | None = None  # the level the reference steps from, and to
        self.r_to: float | None = None
        self.r_moved = False  # the reference changed on the last tick (a ramp goes on)
        self.r_rate = 0.0  # a ramp's rate (per s): the envelope runs on ahead of it over the horizon
        self.saturated_since: float | None = None
        self.fast_ticks = 0
        self.reversals: deque[float] = deque()
        self.du_sign = 0
        self.u_turn = math.nan
        self.calm_since: float | None = None
        self._cap, self._cap_ticks = math.inf, 0

    # -- the tick --------------------------------------------------------------------------------------------------
    def step(self, signals: dict[str, float], r: float, t: float) -> tuple[float, list[float], float, int]:
        """This tick's command, the policy's observation (for the log), the compute time (the policy's and the
        monitor's, s) and who is in control."""
        perf = time.perf_counter
        self._track_reference(r, t, signals[self.output])
        builder = self.builder
        flew = self.in_control  # who flies this tick (a hand-back is from the next one on)
        if flew == RECOVERY:
            held, builder.hold_integral = builder.hold_integral, True  # (the policy's integral waits, as over a gap)
            obs = builder.build(signals, r, t)
            builder.hold_integral = held
            c0 = perf()
            u = float(self.recovery.act(self.rec_builder.build(signals, r, t)))
            self._recovering(signals, r, t, u, obs)
            compute = perf() - c0
        else:
            obs = builder.build(signals, r, t)
            c0 = perf()
            u = float(self.policy.act(obs))
            compute = perf() - c0
            m0 = perf()
            why = self._check(signals, r, t, u, compute)
            if why is not None:
                u, flew = self._hand_over(signals, r, t, u, why), RECOVERY
            monitor = perf() - m0
            self.stats.monitor_s.append(monitor)
            compute += monitor
        self._advance_rotor(u, t)
        if flew == RECOVERY:
            self.stats.recovery_ticks += 1
        else:
            self.stats.policy_ticks += 1
        return u, obs, compute, flew

    def summary(self) -> dict[str, Any]:
        """What metrics.json records: the hand-overs, the share of the ticks under recovery, the monitor's cost (its
        prediction's time per tick, p50 and p99 in microseconds) and its settings."""
        cost_us = np.asarray(self.stats.monitor_s) * 1e6
        return {**self.stats.summary(), "monitor_us_p50": percentile(cost_us, 50), "monitor_us_p99": percentile(cost_us, 99),
                "recovery": self.recovery.describe().get("algorithm", "recovery"), "settings": self.settings.manifest()}

    def band(self) -> float:
        """How far past the levels the reference goes from and to the output may go (the overshoot band)."""
        s = self.settings
        return max(s.band_share * abs(self.r_to - self.r_from), s.band_min)

    def envelope(self) -> Envelope:
        """The band around the levels the reference goes from and to (run on over the horizon where it ramps: the
        prediction holds the reference where it is), within the geofence and the speed bound."""
        s = self.settings
        lo, hi = sorted((self.r_from, self.r_to))
        band = self.band()
        ahead = self.r_rate * s.horizon_s
        low = lo - band + min(ahead, 0.0)
        if lo - 2.0 * band <= s.floor:  # a step from (or down to) near the floor: resting on it is inside
            low = min(low, s.floor)
        return Envelope(low, min(hi + band + max(ahead, 0.0), s.high), s.max_speed, s.floor)

    # -- what it sees, what it predicts ------------------------------------------------------------------------------
    def _check(self, signals: dict[str, float], r: float, t: float, u: float, compute: float) -> str | None:
        s = self.settings
        if not math.isfinite(u):
            return f"the policy's command is {u!r}"
        if compute > s.deadline_s:
            return f"the policy took {compute * 1e3:.2f} ms, over its {s.deadline_s * 1e3:g} ms deadline"
        at_bound = u <= self.u_low + 1e-9 * self.u_span or u >= self.u_high - 1e-9 * self.u_span
        self.saturated_since = (self.saturated_since if self.saturated_since is not None else t) if at_bound else None
        if self.saturated_since is not None and t - self.saturated_since >= s.max_saturated_s:
            return f"the policy's command has been at its bound for {t - self.saturated_since:.2f} s (limit {s.max_saturated_s:g} s)"
        if self.t_last is not None and math.isfinite(self.u_last) and t > self.t_last:
            rate = abs(u - self.u_last) / (t - self.t_last)
            self.fast_ticks = self.fast_ticks + 1 if rate > s.max_rate_per_s else 0
            if self.fast_ticks >= s.rate_ticks:
                return f"the policy's command moves at {rate:.3g}/s, over the limit {s.max_rate_per_s:g}/s for {self.fast_ticks} ticks"
            why = self._oscillation(u, t)
            if why is not None:
                return why
        if self.t_last is None:  # the first tick in control: one reference seen, a ramp's rate not yet known
            return None
        x = self._state(signals)
        margin, when = self._predict(x, r, u)
        if margin < 0.0:
            env = self.envelope()
            y, v = self.predictor.worst_state
            return (f"taking over after this command, the recovery is predicted {-margin:.3f} outside the envelope "
                    f"{when:.2f} s ahead, at the worst bias (y = {y:.3f} against [{env.low:.3f}, {env.high:.3f}], "
                    f"speed {v:+.3f})")
        return None

    def _oscillation(self, u: float, t: float) -> str | None:
        """A sustained oscillation: the command reversing by more than a share of its range, often, within a window."""
        s = self.settings
        if not math.isfinite(self.u_turn):
            self.u_turn = u
        du = u - self.u_last
        sign = (du > 0) - (du < 0)
        if sign and sign != self.du_sign:
            if self.du_sign and abs(self.u_last - self.u_turn) >= s.oscillation_share * self.u_span:
                self.reversals.append(t)
            self.u_turn, self.du_sign = self.u_last, sign
        while self.reversals and t - self.reversals[0] > s.oscillation_window_s:
            self.reversals.popleft()
        if len(self.reversals) >= s.oscillation_reversals:
            return (f"the policy's command reversed {len(self.reversals)} times by over {s.oscillation_share:.0%} of its range "
                    f"within {s.oscillation_window_s:g} s")
        return None

    def _hand_over(self, signals: dict[str, float], r: float, t: float, u_policy: float, why: str) -> float:
        """The recovery from this tick, its first command the policy's last applied one (bumpless)."""
        x = self._state(signals)
        u_from = self.u_last if math.isfinite(self.u_last) else 0.0
        b = self.rec_builder
        b.reset()
        b.integral, b.hold_integral = self.predictor.bumpless_integral(x, r, u_from), True  # (this tick: as set)
        u = float(self.recovery.act(b.build(signals, r, t)))
        b.hold_integral = False
        margin, _ = self._predict(x, r, math.nan)
        self.in_control, self.calm_since = RECOVERY, None
        self.stats.handovers += 1
        self.stats.events.append(Event(t, "handover", f"{why}; the recovery flies (predicted margin {margin:+.3f} m)",
                                       "recovery"))
        return u

    def _recovering(self, signals: dict[str, float], r: float, t: float, u: float, obs: list[float]) -> None:
        s = self.settings
        if s.latch:
            return
        error = abs(r - signals[self.output])
        speed = abs(signals.get("vz", 0.0))
        calm = error <= s.hand_back_error_share * self.band() and speed <= s.hand_back_speed
        if not calm:
            self.calm_since = None
            return
        self.calm_since = t if self.calm_since is None else self.calm_since
        if t - self.calm_since < s.hand_back_s:
            return
        # Calm long enough: the policy has it back if what it would do now (its integral as it was) is predicted to
        # leave the recovery well inside the envelope (half the band to spare), else the recovery keeps it.
        proposed = float(self.policy.act(obs))
        if not math.isfinite(proposed):
            return
        x = self._state(signals)
        margin, _ = self._predict(x, r, proposed)
        if margin >= s.hand_back_margin_share * self.band():
            self.in_control = POLICY
            self.builder.skip_gap()
            self.saturated_since, self.fast_ticks, self.du_sign = None, 0, 0
            self.reversals.clear()
            self.u_last, self.u_turn = u, math.nan
            self.stats.hand_backs += 1
            self.stats.events.append(Event(t, "hand_back", f"well inside the envelope for {t - self.calm_since:.2f} s "
                                           f"(|e| = {error:.3f} m, |vz| = {speed:.3f} m/s): the policy flies again", "policy"))

    # -- the model's state ----------------------------------------------------------------------------------------
    def _predict(self, x: list[float], r: float, u_next: float) -> tuple[float, float]:
        """The recovery's worst margin and when (``Predictor.worst``); where the safety layer caps the thrust
        (``thrust_cap``) and the margin is under half the band, again with the cap (it costs more than the prediction, and
        only a recovery near the edge of the envelope, braking hard, meets it)."""
        envelope = self.envelope()
        margin, when = self.predictor.worst(x, self.rotor, r, u_next, envelope)
        if self.thrust_cap is not None and margin < 0.5 * self.band():
            if self._cap_ticks <= 0:  # (computed again every CAP_TICKS ticks: it moves slowly, and costs)
                self._cap, self._cap_ticks = self.thrust_cap(x, self.rotor), CAP_TICKS
            self._cap_ticks -= 1
            margin, when = self.predictor.worst(x, self.rotor, r, u_next, envelope, self._cap)
        return margin, when

    def _state(self, signals: dict[str, float]) -> list[float]:
        return [float(signals[name]) for name in self.state_names]

    def _advance_rotor(self, u: float, t: float) -> None:
        """The model's input lag, carried on with the command applied."""
        lag = self.settings.lag_s
        if math.isfinite(u):
            dt = self.period_s if self.t_last is None else max(t - self.t_last, 0.0)
            self.rotor += (u - self.rotor) * ((1.0 - math.exp(-dt / lag)) if lag > 0.0 else 1.0)
        self.u_last, self.t_last = u, t

    def _track_reference(self, r: float, t: float, y: float) -> None:
        """The levels the reference goes from and to: a step's, or a ramp's (a change every tick) from where it began
        (the first: from where the output is), and a ramp's rate (0: none)."""
        ramping, self.r_moved = self.r_moved, False
        if self.r_to is None:
            self.r_from, self.r_to = (y if math.isfinite(y) else r), r
        elif abs(r - self.r_to) > 1e-9:
            rate = (r - self.r_to) / (t - self.t_last) if self.t_last is not None and t > self.t_last else 0.0
            self.r_from = self.r_from if ramping else self.r_to
            # a change within the band is a ramp's tick, a larger one a step's (which the band covers: no rate)
            self.r_rate = rate if ramping or abs(r - self.r_to) <= self.settings.band_min else 0.0
            self.r_to, self.r_moved = r, True
        else:
            self.r_rate = 0.0
