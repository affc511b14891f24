"""A realistic Crazyflie 2.1+ altitude plant, driven in firmware thrust units.

Beside the study's reduced model (``sim.plants.crazyflie``, the training
default), this is the vehicle a flight meets: the input is the thrust command
the firmware hands its motors (0..65535, after the firmware's own low-thrust
cut and 60000 clip, which live in the virtual firmware, not here), and the
plant adds what the reduced model leaves out:

- the firmware's thrust map (2025.12 and later, battery compensated): each
  motor makes ``motor_thrust_full_n * (cmd / 65535)^p`` newtons (p =
  ``thrust_exponent``, 1 by default: the firmware's linear map), as long as the
  battery can deliver it; with a sagging battery the compensated motors
  saturate at ``cmd / 65535 = vbat / vbat_compensation_v``;
- the thrust gain's drift as the battery sags beyond what the firmware
  compensates (``thrust_drift_per_s``: the fraction lost per second of
  hover-load drawn, 0 by default), optionally along a discharge curve: with
  ``thrust_drift_knot_s`` K > 0 the loss rate is piecewise constant in the
  load drawn, ``thrust_drift_per_s`` over the first K hover-seconds,
  ``thrust_drift_2_per_s`` to ``thrust_drift_4_per_s`` over the next three,
  and ``thrust_drift_5_per_s`` from 4 K on (a LiPo's voltage is not linear
  in the charge drawn: it falls fast from full, flattens, and falls fast
  again towards empty); past ``thrust_drift_until_s`` hover-seconds (where
  it is > 0: ``cfdeploy calibrate`` sets it to the load its logs reach) the
  gain is held;
- the firmware's battery compensation reading a low-passed voltage
  (``vbat_compensation_lag_s``, 0 by default: the voltage under the present
  load): the motors get the command scaled by vbat / vbat_read, so a change of
  load, which moves vbat at once through the internal resistance, moves the
  thrust until the reading catches up;
- a pure delay of the command (``command_delay_s``, 0 by default) and a
  first-order thrust lag (time constant ``thrust_tau_s``);
- linear vertical drag;
- ground effect, a smooth fit through +27 % at 4 cm, +4 % at 10 cm and +1 % at
  20 cm (``ground_effect_gain``; the fit: ``sim.plants.ground_effect_fit``);
- the floor at z = 0: no penetration, the velocity is reset on contact, and the
  vehicle rests there while its thrust does not carry its weight;
- a state estimate with white noise (seeded) that arrives through a delay line;
- a battery whose voltage falls with load (internal resistance), discharges
  slowly, and can be made to sag further (fault injection).

Model, with T the lagged rotor thrust (N), x = [z, vz, T]::

    T'  = (T_cmd - T) / tau
    T_cmd = N F_motor G(E) min(cmd(t - D) / 65535 * vbat / V_read, vbat / V_comp)^p
    G(E) = 1 - k_drift E                            (K = 0; else the integral of the
                                                     piecewise rates k_1..k_5 up to E)
    E' = T / (m g)                                  (hover-seconds of load drawn)
    V_read' = (vbat - V_read) / tau_c               (V_read = vbat when tau_c = 0)
    m z'' = T (1 + g(z)) - m g - c vz + d          (d: external force, N)
    g(z) = G0 / (1 + (z / z_h)^n)                   (ground effect)
    vbat = V_rest - (R_drop + sag) T / T_full,   V_rest' = -k_dis T / T_full

All parameters come from a calibration (``sim.plants.crazyflie_calibration``:
``CrazyflieCalibration`` and its file), one JSON file per vehicle
(``sim/plants/calibrations/cf21plus_default.json`` holds the defaults of
docs/crazyflie.md); docs/plants/crazyflie_realistic.md says where each comes from.
This plant is not in the ``PLANTS`` registry: it is what the virtual
Crazyflie flies, and what a dry run of a flight can be simulated against.
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque
from typing import Any

import numpy as np

from sim.plants.base import LinearModel, Plant, PlantSpec, signal_rows
from sim.plants.crazyflie import FLIGHT_Q, FLIGHT_R
from sim.plants.crazyflie_calibration import CMD_FULL, CrazyflieCalibration, calibration_from_dict, default_calibration

# The three ground-effect points of docs/crazyflie.md: height (m) -> extra thrust fraction.
DESIGN_GROUND_EFFECT = ((0.04, 0.27), (0.10, 0.04), (0.20, 0.01))


# -- ground effect -------------------------------------------------------------------
def ground_effect_gain(z_m: float, floor: float, height_m: float, exponent: float) -> float:
    """Extra thrust fraction at height ``z_m``: g(z) = floor / (1 + (z / height)^exponent).

    Smooth, monotone, finite on the floor (g(0) = floor) and falling like
    z^-exponent far from it.
    """
    if floor == 0.0:
        return 0.0
    z = z_m if z_m > 0.0 else 0.0
    return floor / (1.0 + (z / height_m) ** exponent)


# -- the plant -------------------------------------------------------------------------
_DEFAULT = default_calibration()

SPEC = PlantSpec(
    name="crazyflie_realistic",
    title="Crazyflie 2.1+ altitude (realistic: thrust map, lag, drag, ground effect, floor, estimator, battery)",
    states=("z", "vz", "thrust_n"),
    output="z",
    input_name="thrust",
    input_unit="cmd",
    units={"z": "m", "vz": "m/s", "thrust_n": "N", "y": "m", "vbat": "V", "thrust": "cmd"},
    u_bounds=(0.0, 60000.0),  # the firmware's clip
    period_s=0.01,
    episode_s=15.0,
    step_reference=1.0,
    reference_range=(0.0, 2.5),
    # The flight weights (sim.plants.crazyflie.FLIGHT_Q, FLIGHT_R), with R carried from N^2 to cmd^2 through the
    # default map.
    Q=(FLIGHT_Q[0], FLIGHT_Q[1], 0.0, FLIGHT_Q[2]),
    R=FLIGHT_R * _DEFAULT.newtons_per_cmd**2,
    divergence_bound=10.0,
)

_NOISE_BLOCK = 4096


class CrazyflieRealistic(Plant):
    """The realistic altitude plant; input in firmware thrust units (cmd).

    Parameters
    ----------
    params : the vehicle calibration (default: ``default_calibration()``).
    step_s : the integration substep (RK4); the estimator is sampled at every
        substep, so it is also the resolution of the estimate's delay.
    seed : seed of the estimator's noise.

    ``signals()`` gives what the vehicle's estimator and power monitor report:
    "z" and "vz" (the delayed, noisy estimate), "y" (= estimated z) and
    "vbat" (V, under load). ``signals_true()`` gives the true states.
    """

    spec = SPEC

    def __init__(self, params: CrazyflieCalibration | None = None, step_s: float = 0.001, seed: int = 0):
        self.seed = int(seed)
        super().__init__(params or _DEFAULT, step_s)
        self.reset()

    # -- state --------------------------------------------------------------------
    @property
    def x(self) -> np.ndarray:  # type: ignore[override]
        return np.array([self._z, self._vz, self._thrust])

    @x.setter
    def x(self, value: np.ndarray) -> None:
        z, vz, thrust = (float(v) for v in np.asarray(value, dtype=float).ravel())
        self._z, self._vz, self._thrust = max(z, 0.0), vz, thrust

    def reset(self, x0: np.ndarray | None = None) -> None:
        """Back to t = 0: on the floor (or at ``x0``), full battery, fresh estimator."""
        p = self.params
        self.t = 0.0
        self.x = np.zeros(3) if x0 is None else x0
        self.vbat_rest_v = p.vbat_full_v
        self.sag_v = p.vbat_sag_v
        self.load_drawn_s = 0.0  # hover-seconds of load drawn since the reset (the drift's clock)
        self._gain = 1.0  # thrust_gain(load_drawn_s)
        self.vbat_read_v = self.vbat_for(0.0)  # what the firmware's compensation reads (the motors at rest)
        self._pending: deque[tuple[float, float]] = deque()  # (time it acts, command) behind the command delay
        self._acting_cmd = 0.0  # the command the motors act on now (delayed)
        self._cache_ground_effect()
        self._rng = np.random.default_rng(self.seed)
        self._noise = self._rng.standard_normal((_NOISE_BLOCK, 2))
        self._noise_i = 0
        self._estimates: deque[tuple[float, float, float]] = deque()
        self._push_estimate()

    def set_battery_sag(self, sag_v: float) -> None:
        """Fault injection: an extra battery drop of ``sag_v`` volts at full thrust, from now on."""
        if not sag_v >= 0.0 or not math.isfinite(sag_v):
            raise ValueError(f"battery sag must be a finite number >= 0 V, not {sag_v}")
        self.sag_v = float(sag_v)

    def _cache_ground_effect(self) -> None:
        p = self.params
        self._ge = (p.ground_effect_floor, p.ground_effect_height_m, p.ground_effect_exponent)

    # -- physics --------------------------------------------------------------------
    def vbat_for(self, thrust_n: float) -> float:
        """Battery voltage under the load of rotor thrust ``thrust_n``."""
        p = self.params
        return self.vbat_rest_v - (p.vbat_drop_full_v + self.sag_v) * max(thrust_n, 0.0) / p.thrust_full_n

    def thrust_target_n(self, cmd: float, thrust_n: float | None = None) -> float:
        """What the motors settle to for command ``cmd``: the map (with its drift so far), capped by the battery."""
        p = self.params
        ratio = min(max(cmd / CMD_FULL, 0.0), 1.0)
        vbat = self.vbat_for(self._thrust if thrust_n is None else thrust_n)
        available = max(vbat, 0.0) / p.vbat_compensation_v
        if p.vbat_compensation_lag_s > 0.0 and self.vbat_read_v > 0.0:  # compensated by a reading that lags the load
            ratio *= max(vbat, 0.0) / self.vbat_read_v
        if p.thrust_exponent == 1.0 and self._gain == 1.0:
            return p.thrust_full_n * min(ratio, available)
        return p.thrust_full_n * self._gain * min(ratio, available) ** p.thrust_exponent

    def _derivative(self, z: float, vz: float, thrust: float, cmd: float, d: float) -> tuple[float, float, float]:
        p = self.params
        floor, height, exponent = self._ge
        ge = floor / (1.0 + ((z if z > 0.0 else 0.0) / height) ** exponent) if floor else 0.0
        force = thrust * (1.0 + ge) - p.mass_kg * p.gravity_mps2 - p.drag_n_per_mps * vz + d
        dthrust = (self.thrust_target_n(cmd, thrust) - thrust) / p.thrust_tau_s
        if z <= 0.0 and vz <= 0.0 and force <= 0.0:
            return 0.0, 0.0, dthrust  # resting on the floor: the floor carries the rest
        return vz, force / p.mass_kg, dthrust

    def advance(self, u: float, duration_s: float, d: float = 0.0) -> None:
        """Hold thrust command ``u`` (cmd) and external force ``d`` (N) for ``duration_s``.

        RK4 in substeps of ``step_s`` over ``_derivative`` and ``thrust_target_n``
        written out with what they read of the plant as locals: the same
        operations in the same order (the same numbers to the last bit,
        ``test_crazyflie_realistic``), without a method call or a property
        per stage.
        """
        if duration_s <= 0.0:
            return
        p = self.params
        n = max(1, int(math.ceil(duration_s / self.step_s - 1e-9)))
        h = duration_s / n
        u = float(u)
        delayed = p.command_delay_s > 0.0
        if delayed:  # the motors act on u a delay after it is given, and on the earlier commands till then
            self._pending.append((self.t + p.command_delay_s, u))
        z, vz, thrust = self._z, self._vz, self._thrust
        discharge = p.vbat_discharge_v_per_s / p.thrust_full_n
        drifting, per_weight = p.drifting, 1.0 / p.weight_n
        lagged = p.vbat_compensation_lag_s > 0.0
        read_follows = 1.0 - math.exp(-h / p.vbat_compensation_lag_s) if lagged else 0.0  # per substep of h
        floor, height, exponent = self._ge
        mass, weight, drag, tau = p.mass_kg, p.mass_kg * p.gravity_mps2, p.drag_n_per_mps, p.thrust_tau_s
        full, drop, compensation_v = p.thrust_full_n, p.vbat_drop_full_v + self.sag_v, p.vbat_compensation_v
        linear_map, power, empty_v = p.thrust_exponent == 1.0, p.thrust_exponent, p.vbat_empty_v
        vbat_rest, vbat_read, gain, drawn = self.vbat_rest_v, self.vbat_read_v, self._gain, self.load_drawn_s

        def rates(z: float, vz: float, thrust: float, ratio: float) -> tuple[float, float, float]:
            vbat = vbat_rest - drop * max(thrust, 0.0) / full  # vbat_for
            available = max(vbat, 0.0) / compensation_v
            if lagged and vbat_read > 0.0:
                ratio *= max(vbat, 0.0) / vbat_read
            if linear_map and gain == 1.0:
                target = full * min(ratio, available)
            else:
                target = full * gain * min(ratio, available) ** power
            ge = floor / (1.0 + ((z if z > 0.0 else 0.0) / height) ** exponent) if floor else 0.0
            force = thrust * (1.0 + ge) - weight - drag * vz + d
            dthrust = (target - thrust) / tau
            if z <= 0.0 and vz <= 0.0 and force <= 0.0:
                return 0.0, 0.0, dthrust  # resting on the floor: the floor carries the rest
            return vz, force / mass, dthrust

        half, sixth = 0.5 * h, h / 6.0
        t0 = self.t
        for i in range(n):
            if delayed:
                due = t0 + i * h + 1e-9
                while self._pending and self._pending[0][0] <= due:
                    self._acting_cmd = self._pending.popleft()[1]
                u = self._acting_cmd
            ratio = min(max(u / CMD_FULL, 0.0), 1.0)
            a1, b1, c1 = rates(z, vz, thrust, ratio)
            a2, b2, c2 = rates(z + half * a1, vz + half * b1, thrust + half * c1, ratio)
            a3, b3, c3 = rates(z + half * a2, vz + half * b2, thrust + half * c2, ratio)
            a4, b4, c4 = rates(z + h * a3, vz + h * b3, thrust + h * c3, ratio)
            z += sixth * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
            vz += sixth * (b1 + 2.0 * b2 + 2.0 * b3 + b4)
            thrust += sixth * (c1 + 2.0 * c2 + 2.0 * c3 + c4)
            if z <= 0.0:  # the floor: no penetration, an inelastic contact
                z = 0.0
                if vz < 0.0:
                    vz = 0.0
            # The battery's rest voltage falls slowly with the charge drawn (Euler is plenty).
            vbat_rest = max(empty_v, vbat_rest - discharge * max(thrust, 0.0) * h)
            if drifting:  # the gain the firmware's compensation leaves uncorrected drifts with the load drawn
                drawn += max(thrust, 0.0) * per_weight * h
                gain = p.thrust_gain(drawn)
            if lagged:  # the compensation's reading follows the voltage under load
                vbat_read += (vbat_rest - drop * max(thrust, 0.0) / full - vbat_read) * read_follows
            self._z, self._vz, self._thrust = z, vz, thrust
            self.t = t0 + (i + 1) * h
            self._push_estimate()
        self.vbat_rest_v, self.vbat_read_v, self._gain, self.load_drawn_s = vbat_rest, vbat_read, gain, drawn

    # -- the estimator ---------------------------------------------------------------
    def _push_estimate(self) -> None:
        p = self.params
        if self._noise_i >= _NOISE_BLOCK:
            self._noise = self._rng.standard_normal((_NOISE_BLOCK, 2))
            self._noise_i = 0
        nz, nvz = self._noise[self._noise_i].tolist()
        self._noise_i += 1
        estimates = self._estimates
        estimates.append((self.t, self._z + p.estimate_noise_z_m * nz, self._vz + p.estimate_noise_vz_mps * nvz))
        due = self.t - p.estimate_delay_s + 1e-9
        while len(estimates) > 1 and estimates[1][0] <= due:
            estimates.popleft()

    def estimate(self) -> tuple[float, float, float]:
        """(time the estimate describes, z, vz): the newest sample at least the delay old."""
        return self._estimates[0]

    # -- what the tool reads -------------------------------------------------------------
    @property
    def output(self) -> float:
        return self._z

    @property
    def vbat(self) -> float:
        """Battery voltage under the present load (V)."""
        return self.vbat_for(self._thrust)

    def ground_effect(self, z_m: float | None = None) -> float:
        """Extra thrust fraction g(z) at ``z_m`` (default: the present height)."""
        return ground_effect_gain(self._z if z_m is None else z_m, *self._ge)

    def signals_true(self) -> dict[str, float]:
        return {"z": self._z, "vz": self._vz, "thrust_n": self._thrust, "y": self._z, "vbat": self.vbat}

    def signals(self) -> dict[str, float]:
        _, z, vz = self._estimates[0]
        return {"z": z, "vz": vz, "y": z, "vbat": self.vbat}

    def linearize(self) -> LinearModel:
        """The linearisation about hover out of ground effect.

        States and input are deviations from hover (z, vz, thrust_n - m g; cmd -
        hover cmd); ground effect, the floor, battery saturation, the command
        delay and the drift are left out.
        """
        p = self.params
        A = np.array([[0.0, 1.0, 0.0], [0.0, -p.drag_n_per_mps / p.mass_kg, 1.0 / p.mass_kg], [0.0, 0.0, -1.0 / p.thrust_tau_s]])
        # The map's local slope at hover: the secant newtons_per_cmd times the exponent (1 for the linear map).
        B = np.array([0.0, 0.0, p.thrust_exponent * p.newtons_per_cmd / p.thrust_tau_s])
        E = np.array([0.0, 1.0 / p.mass_kg, 0.0])
        return LinearModel(A=A, B=B, E=E, signals=signal_rows(SPEC.states, output="z"))

    def parameters(self) -> dict[str, float]:
        return self.params.numbers()

    def with_parameters(self, **values: float) -> "CrazyflieRealistic":
        unknown = set(values) - set(self.parameters())
        if unknown:
            raise KeyError(
                f"plant {self.spec.name!r} has no parameter {sorted(unknown)[0]!r}; "
                f"it has {', '.join(sorted(self.parameters()))}"
            )
        merged = {**dataclasses.asdict(self.params), **values}
        return type(self)(calibration_from_dict(merged, source=self.params.name), step_s=self.step_s, seed=self.seed)

    def describe(self) -> dict[str, Any]:
        return {
            "name": self.spec.name,
            "calibration": self.params.name,
            "parameters": self.parameters(),
            "step_s": self.step_s,
            "seed": self.seed,
        }


__all__ = [
    "DESIGN_GROUND_EFFECT",
    "CrazyflieRealistic",
    "SPEC",
    "ground_effect_gain",
]
