"""Gain and delay margins, two ways.

(a) ``linear_margins``: from the loop transfer function broken at the plant
    input, for a controller that is linear in its observation (LQI) or, for
    any other, its Jacobian at its operating point (``policy_jacobian``). The loop is the sampled
    one the tool really runs: the plant discretised by zero-order hold at the
    control period, the observation built as ``ObservationBuilder`` builds it
    (the integral of the error accumulated with the period). Margins by
    python-control's ``stability_margins``.

(b) ``empirical_margins``: for ANY controller, black box. A gain k is
    inserted at the plant input (``sim.perturbations.InputGain``), then an
    input delay (``InputDelay``), and each is bisected in closed-loop
    simulation, through the same loop, until the loop loses stability
    (diverges, or its error swing stops shrinking).

A loop already unstable at the nominal gain has no margin: 0 dB and 0 s,
with ``reason`` saying so. A margin that does not exist for a controller
(a sampling planner's, ``cfdeploy.analysis.margin_search``) is None, never 0.

GM_dB is the upward gain margin, 20 log10(k) at the limit; where the loop
also has a lower limit (k < 1, e.g. an open-loop unstable plant) it is given
as GM_low_dB. DM_s is the delay margin in seconds: PM (rad) / w_cg for (a),
the largest stable added delay for (b). An infinite margin is +inf (written
"inf" in JSON); a margin past the search range is reported as that range
with ``*_at_limit`` true.
"""

from __future__ import annotations

import math
from typing import Any, Callable

import numpy as np

from cfdeploy.runtime.card import ObservationSpec
from sim.plants.base import LinearModel

NO_MARGIN = "the loop is unstable at the nominal gain and delay: it has no margin (0, measured, not a fallback)"


def loop_transfer(model: LinearModel, observations: tuple[ObservationSpec, ...], gain: np.ndarray, period_s: float):
    """L(z), the sampled loop broken at the plant input (negative-feedback convention), a ``control.StateSpace``.

    With the loop broken, the plant is driven by v; the controller's command
    is u = -L v, so the closed loop is stable when 1 + L has no unstable zeros.
    """
    import control  # a second of import (scipy.signal, pyplot): loaded by the runs that compute linear margins, no others

    n = model.A.shape[0]
    plant_d = control.c2d(control.ss(model.A, model.B.reshape(-1, 1), np.eye(n), np.zeros((n, 1))), period_s, method="zoh")
    C = model.C
    gain = np.asarray(gain, dtype=float).ravel()
    # u = D x + g_int s, with s = the integral before this tick (r = 0, e = -y).
    D = np.zeros((1, n))
    g_int = 0.0
    for g, obs in zip(gain, observations):
        if obs.kind == "signal":
            D += g * model.signals[obs.signal].reshape(1, -1)
        elif obs.kind == "error":
            D -= g * C
        elif obs.kind == "integral_error":
            g_int += g
            D -= g * period_s * C
        # a reference is zero in the loop
    if g_int != 0.0:
        controller = control.ss([[1.0]], -period_s * C, [[g_int]], D, period_s)
    else:
        # No integral action: a static gain. An unused integrator state would be a
        # hidden closed-loop pole at z = 1 and make every such loop look unstable.
        controller = control.ss(np.zeros((0, 0)), np.zeros((0, n)), np.zeros((1, 0)), D, period_s)
    return -(controller * plant_d)


def observation_steps(observations: tuple[ObservationSpec, ...], size: float) -> np.ndarray:
    """Finite-difference steps per observation: a thousandth of the step size (of the clip for integrals)."""
    steps = []
    for obs in observations:
        scale = obs.clip if obs.kind == "integral_error" and obs.clip else size
        steps.append(1e-3 * abs(scale or 1.0))
    return np.array(steps)


def policy_jacobian(act: Callable[[list[float]], float], point: np.ndarray, steps: np.ndarray) -> np.ndarray:
    """du/d(obs) of any controller at ``point``, by central differences (one step per observation)."""
    gain = np.zeros(len(point))
    for i, h in enumerate(steps):
        up, down = point.copy(), point.copy()
        up[i] += h
        down[i] -= h
        gain[i] = (act(up.tolist()) - act(down.tolist())) / (2.0 * h)
    return gain


def linear_margins(model: LinearModel, observations: tuple[ObservationSpec, ...], gain: np.ndarray, period_s: float) -> dict[str, Any]:
    import control  # as in loop_transfer

    L = loop_transfer(model, observations, gain, period_s)
    gm, pm, _, wpc, wgc, _ = control.stability_margins(L, returnall=True)
    gm, pm, wpc, wgc = (np.atleast_1d(np.asarray(v, dtype=float)) for v in (gm, pm, wpc, wgc))
    # stability_margins does not count a phase crossover exactly at the Nyquist
    # frequency (z = -1), where a sampled loop's phase often reaches -180 deg.
    at_nyquist = complex(np.squeeze(L(-1.0)))
    if abs(at_nyquist.imag) <= 1e-9 * max(1.0, abs(at_nyquist)) and at_nyquist.real < 0:
        gm = np.append(gm, -1.0 / at_nyquist.real)
        wpc = np.append(wpc, math.pi / period_s)
    closed = control.feedback(L, 1)
    stable = bool(np.all(np.abs(control.poles(closed)) < 1.0))
    up = gm[(gm > 1.0) & np.isfinite(gm)]
    down = gm[(gm < 1.0) & (gm > 0.0)]
    GM_dB = 20.0 * math.log10(float(np.min(up))) if up.size else math.inf
    GM_low_dB = 20.0 * math.log10(float(np.max(down))) if down.size else None
    pos = (wgc > 0) & np.isfinite(pm)
    if pos.any():
        pm_rad = np.deg2rad(pm[pos])
        dms = np.where(pm_rad > 0, pm_rad / wgc[pos], 0.0)
        i = int(np.argmin(dms))
        DM_s, PM_deg, w_cg = float(dms[i]), float(pm[pos][i]), float(wgc[pos][i])
    else:
        DM_s, PM_deg, w_cg = math.inf, math.inf, None
    w_pc = float(wpc[np.argmin(np.abs(gm - (10 ** (GM_dB / 20.0))))]) if up.size else None
    if not stable:
        GM_dB, GM_low_dB, DM_s = 0.0, 0.0, 0.0
    return {
        **({} if stable else {"reason": NO_MARGIN}),
        "method": "linear: sampled loop broken at the plant input, python-control stability_margins",
        "stable": stable,
        "GM_dB": GM_dB,
        "GM_low_dB": GM_low_dB,
        "PM_deg": PM_deg,
        "DM_s": DM_s,
        "w_pc_rad_s": w_pc,
        "w_cg_rad_s": w_cg,
    }


def _bisect(stable_at: Callable[[float], bool], start: float, grow: Callable[[float], float], limit: float,
            tol: Callable[[float, float], bool]) -> tuple[float, bool]:
    """The largest stable value found from ``start`` towards ``limit``; (value, at_limit)."""
    good = start
    bad = None
    probe = grow(start)
    while True:
        if (probe >= limit) if limit >= start else (probe <= limit):
            probe = limit
        if stable_at(probe):
            good = probe
            if probe == limit:
                return good, True
            probe = grow(probe)
        else:
            bad = probe
            break
    while not tol(good, bad):
        mid = 0.5 * (good + bad)
        if stable_at(mid):
            good = mid
        else:
            bad = mid
    return good, False


def empirical_margins(
    stable_with: Callable[[float, float], bool],
    gain_limit: float = 100.0,
    delay_limit_s: float = 5.0,
    period_s: float = 0.01,
) -> dict[str, Any]:
    """Bisect the gain and the delay at which ``stable_with(gain, delay_s)`` turns False.

    ``stable_with`` runs the closed loop with a gain and an added input delay
    and says whether it stayed stable. Gains are resolved to 0.1 dB and
    delays to 1 % (or a hundredth of a period, whichever is larger).
    """
    if not stable_with(1.0, 0.0):
        return {"method": "empirical", "stable": False, "GM_dB": 0.0, "GM_low_dB": 0.0, "DM_s": 0.0, "GM_at_limit": False, "DM_at_limit": False,
                "reason": NO_MARGIN}
    db_tol = 0.1
    k_up, up_limit = _bisect(
        lambda k: stable_with(k, 0.0), 1.0, lambda k: k * 2.0, gain_limit,
        lambda a, b: abs(20 * math.log10(b / a)) <= db_tol,
    )
    k_down, down_limit = _bisect(
        lambda k: stable_with(k, 0.0), 1.0, lambda k: k / 2.0, 1.0 / gain_limit,
        lambda a, b: abs(20 * math.log10(a / b)) <= db_tol,
    )
    min_step = max(period_s / 100.0, 1e-4)
    d_max, d_limit = _bisect(
        lambda d: stable_with(1.0, d), 0.0, lambda d: max(2.0 * d, period_s), delay_limit_s,
        lambda a, b: (b - a) <= max(0.01 * a, min_step),
    )
    return {
        "method": "empirical: bisection on a gain and on a delay at the plant input, in closed-loop simulation",
        "stable": True,
        "GM_dB": 20.0 * math.log10(k_up),
        "GM_at_limit": up_limit,
        "GM_low_dB": None if down_limit else 20.0 * math.log10(k_down),
        "DM_s": d_max,
        "DM_at_limit": d_limit,
    }
