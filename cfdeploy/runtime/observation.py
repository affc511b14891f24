"""Observation building, from the model card: the same code for design, training, simulation and flight."""

from __future__ import annotations

from cfdeploy.runtime.card import ObservationSpec

_SIGNAL, _ERROR, _INTEGRAL, _REFERENCE = range(4)
_CODES = {"signal": _SIGNAL, "error": _ERROR, "integral_error": _INTEGRAL, "reference": _REFERENCE}


class ObservationBuilder:
    """Turns a measurement and a reference into the controller's observation.

    The integral of the error uses each tick's actual time step (the tick's
    start minus the previous tick's start), not the nominal period, so a late
    tick integrates what really elapsed. The first tick integrates one
    nominal period.

    ``hold_integral`` (set between ticks by whoever knows the vehicle's state:
    a flight's supervisor) keeps the integral where it is for the ticks it is
    True: the error still goes into the observation, but not into the
    integral. A vehicle the floor holds (its motors spooling up, its land
    detector) cannot follow the reference, and an integral that grows then
    throws it past the reference once it lifts.
    """

    def __init__(self, spec: tuple[ObservationSpec, ...], output: str, period_s: float):
        self.spec = spec
        self.output = output
        self.period_s = float(period_s)
        self._plan = [(_CODES[o.kind], o.signal, o.clip) for o in spec]
        self.obs = [0.0] * len(spec)
        self.hold_integral = False
        self.reset()

    def reset(self) -> None:
        self.integral = 0.0
        self._t_prev: float | None = None
        self.obs = [0.0] * len(self.spec)

    def skip_gap(self) -> None:
        """The next tick integrates one nominal period, not the time since the last one: over a gap the controller
        was not asked (a flight's telemetry gap), and its integral goes on from where it was."""
        self._t_prev = None

    def build(self, signals: dict[str, float], reference: float, t: float) -> list[float]:
        """The observation at tick time ``t`` (s), as a list of floats; also updates the integral state.

        The list is reused from tick to tick: copy it to keep it.
        """
        dt = self.period_s if self._t_prev is None else t - self._t_prev
        self._t_prev = t
        error = reference - signals[self.output]
        integral = self.integral if self.hold_integral else self.integral + error * dt
        obs = self.obs
        for i, (code, name, clip) in enumerate(self._plan):
            if code == _SIGNAL:
                obs[i] = signals[name]
            elif code == _ERROR:
                obs[i] = error
            elif code == _INTEGRAL:
                if clip is not None:
                    integral = min(max(integral, -clip), clip)
                obs[i] = integral
            else:
                obs[i] = reference
        self.integral = integral
        return obs
