"""The control metrics equal their analytic values (docs/study.md, "Metrics").

Every expected value here comes from a closed form or from python-control,
never from cfdeploy's own output.
"""

from __future__ import annotations

import json
import math

import control
import numpy as np
import pytest

from cfdeploy.analysis.metrics import (
    json_safe,
    lost_stability,
    oscillation_growing,
    response_label,
    run_metrics,
    segment_bounds,
    step_info,
)


def test_first_order_rise_time_is_tau_ln9() -> None:
    tau = 0.7
    dt = 1e-4
    t = np.arange(0.0, 10.0, dt)
    y = 1.0 - np.exp(-t / tau)
    info = step_info(t, y, 0.0, 1.0)
    # Linear interpolation between samples: the error is far below one sample.
    assert info["t_r"] == pytest.approx(tau * math.log(9.0), abs=dt)
    assert info["M_p"] == pytest.approx(0.0, abs=1e-12)
    assert info["M_u"] == pytest.approx(0.0, abs=1e-12)
    # The 2 % band of a first-order lag is entered at tau ln 50.
    assert info["t_s"] == pytest.approx(tau * math.log(50.0), abs=dt)


def test_rise_time_of_a_step_down_and_of_a_scaled_step() -> None:
    tau = 0.4
    dt = 1e-4
    t = np.arange(0.0, 8.0, dt)
    down = 2.0 - 1.5 * (1.0 - np.exp(-t / tau))  # from 2.0 to 0.5
    info = step_info(t, down, 2.0, 0.5)
    assert info["t_r"] == pytest.approx(tau * math.log(9.0), abs=dt)
    assert info["M_p"] == pytest.approx(0.0, abs=1e-9)
    # A step that starts late in a run: times are relative to the segment's start.
    info = step_info(t + 17.0, down, 2.0, 0.5)
    assert info["t_r"] == pytest.approx(tau * math.log(9.0), abs=dt)
    assert info["t_s"] == pytest.approx(tau * math.log(50.0), abs=dt)


ZETA, WN = 0.3, 2.0
SECOND_ORDER = control.tf([WN**2], [1.0, 2.0 * ZETA * WN, WN**2])


def test_second_order_overshoot_and_settling_time() -> None:
    dt = 1e-3
    T = np.arange(0.0, 20.0, dt)
    response = control.step_response(SECOND_ORDER, T=T)
    t, y = np.asarray(response.time), np.ravel(response.outputs)
    info = step_info(t, y, 0.0, 1.0)
    expected_overshoot = 100.0 * math.exp(-ZETA * math.pi / math.sqrt(1.0 - ZETA**2))
    assert info["M_p"] == pytest.approx(expected_overshoot, abs=1e-3)
    # Unit DC gain and a unit reference: the band around the reference is the
    # band around the final value, so python-control's step_info must agree
    # (it takes the first sample after the last one outside; we interpolate).
    reference = control.step_info(SECOND_ORDER, T=T, SettlingTimeThreshold=0.02, RiseTimeLimits=(0.1, 0.9))
    assert info["t_s"] == pytest.approx(reference["SettlingTime"], abs=1.5 * dt)
    assert info["t_r"] == pytest.approx(reference["RiseTime"], abs=1.5 * dt)
    assert info["M_p"] == pytest.approx(reference["Overshoot"], abs=1e-3)
    assert info["settled"] is True


def test_undershoot_of_the_non_minimum_phase_plant_is_the_analytic_minimum() -> None:
    num, den = [-1.135, 3.199], [1.0, 4.719, 5.47]
    G = control.tf(num, den)
    dc = 3.199 / 5.47
    dt = 1e-3
    response = control.step_response(G, T=np.arange(0.0, 10.0, dt))
    t, y = np.asarray(response.time), np.ravel(response.outputs) / dc  # normalised: the step goes to 1
    # The step response is dc + sum A_i exp(p_i t); its minimum is where the
    # impulse response sum c_i exp(p_i t) vanishes (two real poles).
    p1, p2 = np.roots(den).real
    dD = np.polyder(den)
    c1, c2 = np.polyval(num, p1) / np.polyval(dD, p1), np.polyval(num, p2) / np.polyval(dD, p2)
    t_min = math.log(-c2 / c1) / (p1 - p2)
    y_min = dc + (c1 / p1) * math.exp(p1 * t_min) + (c2 / p2) * math.exp(p2 * t_min)
    assert y_min < 0.0  # the wrong way first
    info = step_info(t, y, 0.0, 1.0)
    assert info["M_u"] == pytest.approx(-100.0 * y_min / dc, rel=1e-4)
    assert info["M_p"] == pytest.approx(0.0, abs=1e-9)
    # The rise is measured on the way up, after the undershoot.
    assert info["t_r"] is not None and info["t_r"] > 0.0


def _decay_run(tau: float, T_end: float, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    t = np.arange(0.0, T_end, dt)
    r = np.ones_like(t)
    y = 1.0 - np.exp(-t / tau)  # e = exp(-t / tau)
    return t, r, y


def test_ise_and_itae_of_an_exponential_error() -> None:
    tau = 0.5
    t, r, y = _decay_run(tau, 20.0 * tau, 1e-4)
    m = run_metrics(t, r, y, np.zeros_like(t), period_s=1e-4)
    # integral of exp(-2t/tau) = tau/2; integral of t exp(-t/tau) = tau^2 (tails below 1e-8).
    assert m["overall"]["ISE"] == pytest.approx(tau / 2.0, rel=1e-5)
    assert m["overall"]["ITAE"] == pytest.approx(tau**2, rel=1e-5)
    (segment,) = m["segments"]
    assert segment["ISE"] == pytest.approx(tau / 2.0, rel=1e-5)
    assert segment["ITAE"] == pytest.approx(tau**2, rel=1e-5)


def test_iace_of_a_constant_command_is_u_times_duration() -> None:
    dt, n = 0.01, 1000  # 10 s of a command held at -0.3
    t = np.arange(n) * dt
    u = np.full(n, -0.3)
    m = run_metrics(t, np.ones(n), np.ones(n), u, period_s=dt)
    assert m["overall"]["IACE"] == pytest.approx(0.3 * n * dt, rel=1e-12)
    assert m["overall"]["IACER"] == pytest.approx(0.0, abs=1e-15)
    assert m["overall"]["u_max"] == pytest.approx(0.3)


def test_iacer_of_a_square_wave_is_the_sum_of_its_jumps() -> None:
    dt, n, half = 0.01, 2000, 50  # +-0.5, switching every 0.5 s
    t = np.arange(n) * dt
    u = np.where((np.arange(n) // half) % 2 == 0, 0.5, -0.5)
    jumps = n // half - 1
    m = run_metrics(t, np.ones(n), np.ones(n), u, period_s=dt)
    assert m["overall"]["IACER"] == pytest.approx(jumps * 1.0, rel=1e-12)
    assert m["overall"]["IACE"] == pytest.approx(0.5 * n * dt, rel=1e-12)
    assert m["overall"]["u_max"] == pytest.approx(0.5)


@pytest.mark.parametrize("final", [0.97, 1.05])
def test_steady_state_error_of_a_constant_offset(final: float) -> None:
    t = np.arange(0.0, 30.0, 0.01)
    y = final * (1.0 - np.exp(-t))
    info = step_info(t, y, 0.0, 1.0)
    assert info["e_ss"] == pytest.approx(abs(1.0 - final), abs=1e-9)


def test_response_that_never_settles_has_no_settling_time() -> None:
    t = np.arange(0.0, 10.5 + 1e-9, 1e-3)
    y = 1.0 - np.cos(2.0 * math.pi * t)  # undamped: swings between 0 and 2, ends at 2
    info = step_info(t, y, 0.0, 1.0)
    assert info["t_s"] is None
    assert info["settled"] is False
    assert info["M_p"] == pytest.approx(100.0, abs=1e-3)


def test_response_that_never_reaches_90_percent_has_no_rise_time() -> None:
    t = np.arange(0.0, 20.0, 0.01)
    y = 0.8 * (1.0 - np.exp(-t))
    info = step_info(t, y, 0.0, 1.0)
    assert info["t_r"] is None
    assert info["t_s"] is None
    m = run_metrics(t, np.ones_like(t), y, np.zeros_like(t))
    assert m["overall"]["t_r"] is None
    assert m["overall"]["t_s"] is None
    assert m["overall"]["e_ss"] == pytest.approx(0.2, abs=1e-6)


def test_settling_band_is_around_the_reference_not_the_final_value() -> None:
    t = np.arange(0.0, 30.0, 0.01)
    y = 1.05 * (1.0 - np.exp(-t))  # settles, but 5 % off the reference
    info = step_info(t, y, 0.0, 1.0)
    assert info["t_s"] is None
    assert info["settled"] is False
    # The study's (and python-control's) band around the final value calls it settled.
    around_final = control.step_info(y, T=t, SettlingTimeThreshold=0.02)
    assert math.isfinite(around_final["SettlingTime"])
    # Within the band (1 % off): settled, entering the band around 1.0 where
    # |1 - 1.01 (1 - exp(-t))| = 0.02, i.e. t = ln(1.01 / 0.03).
    y = 1.01 * (1.0 - np.exp(-t))
    info = step_info(t, y, 0.0, 1.0)
    assert info["settled"] is True
    assert info["t_s"] == pytest.approx(math.log(1.01 / 0.03), abs=0.01)


def _multistep(dt: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(0.0, 30.0, dt)
    r = np.where(t < 10.0 - 1e-9, 0.5, np.where(t < 20.0 - 1e-9, 1.0, 0.5))
    return t, r


def test_segments_split_at_reference_changes_from_output_then_previous_reference() -> None:
    t, r = _multistep()
    y = np.full_like(t, 0.1)  # an output that never moves: y at each switch is 0.1
    m = run_metrics(t, r, y, np.zeros_like(t), period_s=0.01)
    assert segment_bounds(r) == [(0, 1000), (1000, 2000), (2000, 3000)]
    segments = m["segments"]
    assert [s["t_start"] for s in segments] == pytest.approx([0.0, 10.0, 20.0])
    assert [s["r_to"] for s in segments] == [0.5, 1.0, 0.5]
    # The first step starts where the output is; later ones at the previous reference.
    assert [s["r_from"] for s in segments] == [0.1, 0.5, 1.0]
    assert all(s["settled"] is False for s in segments)


def test_each_segment_is_measured_as_its_own_step() -> None:
    tau, dt = 0.5, 1e-3
    t, r = _multistep(dt)
    y = np.empty_like(t)
    level = 0.0
    for i0, i1 in segment_bounds(r):
        target = r[i0]
        tau_rel = t[i0:i1] - t[i0]
        y[i0:i1] = target + (level - target) * np.exp(-tau_rel / tau)
        level = y[i1 - 1]
    m = run_metrics(t, r, y, np.zeros_like(t), period_s=dt)
    for segment in m["segments"]:
        assert segment["t_r"] == pytest.approx(tau * math.log(9.0), abs=dt)
        assert segment["t_s"] == pytest.approx(tau * math.log(50.0), abs=2 * dt)
        assert segment["M_p"] == pytest.approx(0.0, abs=1e-6)
    assert m["overall"]["t_r"] == pytest.approx(tau * math.log(9.0), abs=dt)
    # Each step has its own ISE: (step size)^2 tau / 2.
    sizes = [0.5, 0.5, 0.5]
    for segment, size in zip(m["segments"], sizes):
        # Only this step's error: the next step's jump is not smeared into it.
        assert segment["ISE"] == pytest.approx(size**2 * tau / 2.0, rel=1e-4)
    assert m["overall"]["ISE"] == pytest.approx(sum(size**2 for size in sizes) * tau / 2.0, rel=1e-4)


def test_json_safe_writes_nan_as_null_and_infinity_as_a_string() -> None:
    data = {"a": float("nan"), "b": math.inf, "c": -math.inf, "d": [np.float64("nan"), 1.5], "e": np.int64(3), "f": np.bool_(True),
            "g": (np.float32(2.5), None)}
    safe = json_safe(data)
    assert safe == {"a": None, "b": "inf", "c": "-inf", "d": [None, 1.5], "e": 3, "f": True, "g": [2.5, None]}
    json.dumps(safe, allow_nan=False)  # strict JSON
    t = np.arange(0.0, 5.0, 0.01)
    json.dumps(json_safe(run_metrics(t, np.ones_like(t), np.zeros_like(t), np.zeros_like(t), margins={"GM_dB": math.inf, "DM_s": 0.1})),
               allow_nan=False)


T_OSC = np.arange(0.0, 40.0, 0.01)


@pytest.mark.parametrize(
    ("label", "e", "growing"),
    [
        ("decaying", np.exp(-0.1 * T_OSC) * np.sin(2.0 * T_OSC), False),
        ("decaying around an offset", 0.3 + np.exp(-0.1 * T_OSC) * np.sin(2.0 * T_OSC), False),
        ("sustained", np.sin(2.0 * T_OSC), True),
        ("growing", np.exp(0.05 * T_OSC) * np.sin(2.0 * T_OSC), True),
        ("constant offset", np.full_like(T_OSC, 0.3), False),
        ("offset approached from below", 0.3 * (1.0 - np.exp(-T_OSC)), False),
    ],
)
def test_oscillation_growing_tells_decay_from_sustained_and_growing(label: str, e: np.ndarray, growing: bool) -> None:
    assert oscillation_growing(T_OSC, e, floor=0.01) is growing, label


def test_a_swing_below_the_floor_is_not_growth() -> None:
    e = 1e-4 * np.sin(2.0 * T_OSC)
    assert oscillation_growing(T_OSC, e, floor=1e-3) is False
    assert oscillation_growing(T_OSC, e, floor=1e-5) is True


def test_run_is_unstable_when_the_error_keeps_swinging() -> None:
    t = T_OSC
    r = np.ones_like(t)
    decaying = 1.0 - np.exp(-0.3 * t) * np.cos(2.0 * t)
    growing = 1.0 - np.exp(0.05 * t) * np.cos(2.0 * t)
    assert run_metrics(t, r, decaying, np.zeros_like(t))["stable"] is True
    assert run_metrics(t, r, growing, np.zeros_like(t))["stable"] is False


def test_noise_after_the_step_has_settled_is_not_a_loss_of_stability() -> None:
    # A first-order step response, then from 80 % of the run a jitter of +-10 % of the step (never inside the band):
    # bounded and smaller than what the step made, so stable; out of the band at the end, so not settled.
    t = T_OSC
    y = 1.0 - np.exp(-t)
    late = t >= 32.0
    y[late] += 0.1 * np.where(np.random.default_rng(0).standard_normal(int(np.sum(late))) > 0, 1.0, -1.0)
    result = run_metrics(t, np.ones_like(t), y, np.zeros_like(t))
    assert lost_stability(1.0 - y, 1.0) is None
    assert result["stable"] is True and result["settled"] is False and result["instability"] is None
    assert response_label("complete", result["stable"], result["settled"]) == "not settled"


def test_an_oscillation_as_wide_as_the_step_that_never_dies_down_is_a_loss_of_stability() -> None:
    t = T_OSC
    assert lost_stability(np.cos(0.5 * t), 1.0) == "sustained"  # a limit cycle the size of the step
    assert lost_stability(np.exp(0.05 * t) * np.cos(2.0 * t), 1.0) == "growing"
    assert lost_stability(np.exp(-0.1 * t) * np.cos(2.0 * t), 1.0) is None  # decaying
    result = run_metrics(t, np.ones_like(t), 1.0 - np.cos(0.5 * t), np.zeros_like(t))
    assert result["stable"] is False and "sustained" in result["instability"]
    assert response_label("complete", result["stable"], result["settled"]) == "unstable"
    assert response_label("unstable", True, True) == "unstable"  # diverged past the bound, whatever the rest says
    assert response_label("complete", True, True) == "settled"
