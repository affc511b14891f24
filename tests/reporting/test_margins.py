"""Gain and delay margins equal what the sampled loop's algebra says.

Reference loops are built here by hand (zero-order hold, the integral as the
loop accumulates it) and measured with python-control or closed forms; the
empirical margins are checked against loops whose margins are known exactly.
"""

from __future__ import annotations

import math

import control
import numpy as np
import pytest
from repo_paths import ROOT

from cfdeploy.analysis.margins import empirical_margins, linear_margins
from cfdeploy.analysis.metrics import oscillation_growing
from cfdeploy.runtime.card import ActionSpec, ModelCard, ObservationSpec
from cfdeploy.runtime.clock import SimulatedClock
from cfdeploy.runtime.loop import DivergenceMonitor, run_loop
from cfdeploy.runtime.observation import ObservationBuilder
from cfdeploy.runtime.profiles import Profile
from cfdeploy.session.closed_loop import margin_tests
from cfdeploy.session.simulate import SimConfig, prepare
from cfdeploy.vehicles.plant import PlantBackend
from sim.perturbations import InputDelay, InputGain, compose
from sim.plants.base import LinearModel, LinearPlant, PlantSpec, signal_rows
from sim.plants.crazyflie import FLIGHT_Q, FLIGHT_R

ERROR_ONLY = (ObservationSpec("e", "error", "-"),)


def _first_order(a: float) -> LinearModel:
    """a / (s + a)."""
    return LinearModel(A=np.array([[-a]]), B=np.array([a]), E=np.array([0.0]), signals={"x": np.array([1.0]), "y": np.array([1.0])})


def _stable(num: np.ndarray, den: np.ndarray, gain: float) -> bool:
    """Is 1 + gain L(z) = 0 free of roots on or outside the unit circle (L = num / den)?"""
    n = len(den) - len(num)
    char = np.polyadd(den, gain * np.concatenate([np.zeros(max(n, 0)), num]))
    return bool(np.all(np.abs(np.roots(char)) < 1.0))


# --- a first-order plant under proportional control: everything in closed form


A_POLE, T_S, K_P = 1.0, 0.1, 3.0


def test_linear_margins_of_sampled_first_order_loop_equal_the_closed_form() -> None:
    p = math.exp(-A_POLE * T_S)  # ZOH: G(z) = (1 - p) / (z - p)
    # Closed-loop pole p - k (1 - p) reaches -1 at k = (1 + p) / (1 - p).
    k_crit = (1.0 + p) / (1.0 - p)
    # |L| = 1 where cos(wT) = (1 + p^2 - k^2 (1 - p)^2) / (2 p); phase of L is -arg(e^{jwT} - p).
    theta = math.acos((1.0 + p * p - (K_P * (1.0 - p)) ** 2) / (2.0 * p))
    w_cg = theta / T_S
    pm = math.pi - float(np.angle(np.exp(1j * theta) - p))
    result = linear_margins(_first_order(A_POLE), ERROR_ONLY, np.array([K_P]), T_S)
    assert result["stable"] is True
    assert result["GM_dB"] == pytest.approx(20.0 * math.log10(k_crit / K_P), abs=1e-6)
    assert result["w_pc_rad_s"] == pytest.approx(math.pi / T_S)  # the crossover is at z = -1
    assert result["PM_deg"] == pytest.approx(math.degrees(pm), abs=1e-6)
    assert result["w_cg_rad_s"] == pytest.approx(w_cg, rel=1e-6)
    assert result["DM_s"] == pytest.approx(pm / w_cg, rel=1e-6)
    # And python-control on the loop written as a transfer function here.
    L = control.tf([K_P * (1.0 - p)], [1.0, -p], T_S)
    _, pm_pc, _, _, wgc_pc, _ = control.stability_margins(L)
    assert result["PM_deg"] == pytest.approx(pm_pc, abs=1e-6)
    assert result["w_cg_rad_s"] == pytest.approx(wgc_pc, rel=1e-6)


def test_loop_unstable_at_gain_one_is_reported_unstable_with_zero_margins() -> None:
    p = math.exp(-A_POLE * T_S)
    k = 1.2 * (1.0 + p) / (1.0 - p)  # past the sampled loop's critical gain
    result = linear_margins(_first_order(A_POLE), ERROR_ONLY, np.array([k]), T_S)
    assert result["stable"] is False
    assert result["GM_dB"] == 0.0
    assert result["DM_s"] == 0.0
    calls = []
    empirical = empirical_margins(lambda g, d: calls.append((g, d)) or False)
    assert empirical["stable"] is False
    assert empirical["GM_dB"] == 0.0 and empirical["DM_s"] == 0.0
    assert calls == [(1.0, 0.0)]  # nothing to bisect
    # 0 here is a measurement (the loop is past its limit), and both say so.
    assert "unstable at the nominal gain" in result["reason"] and empirical["reason"] == result["reason"]


# --- the Crazyflie's LQI: the loop rebuilt by hand from docs/study.md


M_CF = 0.027


def _crazyflie_loop(K: np.ndarray, T: float) -> tuple[np.ndarray, np.ndarray]:
    """L(z) broken at the thrust input, as numerator and denominator polynomials in z.

    m z'' = u under ZOH: z(z)/u = T^2 (z + 1) / (2 m (z - 1)^2), vz(z)/u = T / (m (z - 1));
    u = -(kz z + kv vz + ki I) with I_k = T sum_{j<=k} (r - z_j), r = 0 in the loop:
    L = kz Pz + kv Pv - ki T z / (z - 1) Pz over the common denominator (z - 1)^3.
    """
    kz, kv, ki = K
    c = T * T / (2.0 * M_CF)
    num = (
        kz * c * np.polymul([1.0, 1.0], [1.0, -1.0])
        + kv * (T / M_CF) * np.polymul([1.0, -1.0], [1.0, -1.0])
        - ki * T * c * np.polymul([1.0, 0.0], [1.0, 1.0])
    )
    den = np.polymul(np.polymul([1.0, -1.0], [1.0, -1.0]), [1.0, -1.0])
    return num, den


def test_crazyflie_lqi_linear_margins_equal_the_hand_built_loop() -> None:
    run = prepare(SimConfig(plant="crazyflie", margins=False))
    K = run.controller.K  # u = -K [z, vz, integral of e]
    T = 1.0 / run.rate_hz
    result = linear_margins(run.plant.linearize(), run.controller.card.observations, run.controller.linear_gain(), T)
    num, den = _crazyflie_loop(K, T)
    L = control.tf(num, den, T)
    _, pm, _, _, wgc, _ = control.stability_margins(L)
    assert result["stable"] is True and _stable(num, den, 1.0)
    assert result["PM_deg"] == pytest.approx(pm, abs=1e-3)
    assert result["w_cg_rad_s"] == pytest.approx(wgc, rel=1e-4)
    assert result["DM_s"] == pytest.approx(math.radians(pm) / wgc, rel=1e-4)
    # A gain margin means the loop is stable just below it and unstable just above.
    k_up = 10.0 ** (result["GM_dB"] / 20.0)
    assert _stable(num, den, 0.99 * k_up) and not _stable(num, den, 1.01 * k_up)
    # The double integrator is conditionally stable: too little gain loses it too.
    k_low = 10.0 ** (result["GM_low_dB"] / 20.0)
    assert k_low < 1.0
    assert _stable(num, den, 1.01 * k_low) and not _stable(num, den, 0.99 * k_low)


@pytest.mark.slow
def test_crazyflie_lqi_linear_and_empirical_margins_agree() -> None:
    # The flight LQI's weights: on the study's its multi-step runs into the thrust bound, where no linear margin holds.
    margins = margin_tests(prepare(SimConfig(plant="crazyflie", Q=list(FLIGHT_Q), R=FLIGHT_R)))
    linear, empirical = margins["linear"], margins["empirical"]
    assert linear["stable"] and empirical["stable"]
    assert not empirical["GM_at_limit"] and not empirical["DM_at_limit"]
    assert empirical["GM_dB"] == pytest.approx(linear["GM_dB"], abs=0.5)
    assert empirical["DM_s"] == pytest.approx(linear["DM_s"], rel=0.05)
    assert margins["GM_dB"] == empirical["GM_dB"] and margins["DM_s"] == empirical["DM_s"]


# --- the bisection, and a loop whose delay margin is known exactly


def test_empirical_bisection_finds_known_limits_to_its_resolution() -> None:
    g_hi, g_lo, d_max = 3.0, 0.25, 0.25
    result = empirical_margins(lambda g, d: g_lo < g < g_hi and d < d_max, period_s=0.01)
    assert result["stable"] is True
    # Resolved to 0.1 dB and 1 %, always on the stable side.
    assert 20 * math.log10(g_hi) - 0.1 <= result["GM_dB"] < 20 * math.log10(g_hi)
    assert 20 * math.log10(g_lo) < result["GM_low_dB"] <= 20 * math.log10(g_lo) + 0.1
    assert 0.99 * d_max <= result["DM_s"] < d_max
    assert not result["GM_at_limit"] and not result["DM_at_limit"]


def test_empirical_margins_past_the_search_range_are_reported_at_the_limit() -> None:
    result = empirical_margins(lambda g, d: True, gain_limit=100.0, delay_limit_s=5.0)
    assert result["GM_dB"] == pytest.approx(40.0) and result["GM_at_limit"] is True
    assert result["GM_low_dB"] is None
    assert result["DM_s"] == pytest.approx(5.0) and result["DM_at_limit"] is True


B_INT = 2.0  # plant x' = b u: with u = e the loop crosses over at b rad/s
T_INT = 0.05

INTEGRATOR_SPEC = PlantSpec(
    name="integrator", title="x' = b u", states=("x",), output="x", input_name="u", input_unit="-",
    units={"x": "-", "y": "-", "u": "-"}, u_bounds=(-1e6, 1e6), period_s=T_INT, episode_s=40.0,
    step_reference=1.0, reference_range=(-10.0, 10.0), Q=(0.0, 1.0), R=1.0, divergence_bound=100.0,
)


class Integrator(LinearPlant):
    spec = INTEGRATOR_SPEC

    def __init__(self, params: float = B_INT, step_s: float = 0.005):
        super().__init__(params, step_s)

    def linearize(self) -> LinearModel:
        return LinearModel(A=np.zeros((1, 1)), B=np.array([self.params]), E=np.zeros(1), signals=signal_rows(("x",), output="x"))

    def parameters(self) -> dict[str, float]:
        return {"b": self.params}


class Proportional:
    """u = e."""

    def __init__(self) -> None:
        self.card = ModelCard("integrator", "p", T_INT, ERROR_ONLY, ActionSpec("u", "-", -1e6, 1e6), {"Q": [0.0, 1.0], "R": 1.0})

    def reset(self) -> None:
        pass

    def act(self, obs) -> float:
        return float(obs[0])

    def linear_gain(self) -> np.ndarray:
        return np.array([1.0])

    def describe(self) -> dict:
        return {"algorithm": "p"}


def _integrator_stable(gain: float, delay_s: float) -> bool:
    """The closed loop through cfdeploy's loop, with a gain and a delay at the plant input."""
    extra = [(InputGain, {"gain": gain})] + ([(InputDelay, {"delay_s": delay_s})] if delay_s > 0 else [])
    plant = compose(Integrator(), extra)
    controller = Proportional()
    builder = ObservationBuilder(controller.card.observations, "y", T_INT)
    with PlantBackend(plant) as backend:
        result = run_loop(backend, controller, builder, Profile("step", (0.0,), (1.0,), 40.0), SimulatedClock(), 1.0 / T_INT, "y",
                          monitor=DivergenceMonitor(INTEGRATOR_SPEC.divergence_bound))
    if result.status != "complete":
        return False
    return not oscillation_growing(result.array("t"), result.array("r") - result.array("y"), 0.002)


def _exact_delay_margin(a: float, T: float) -> float:
    """The largest input delay tau = m T + delta keeping x_{k+1} = x_k - a (delta x_{k-m-1} + (T - delta) x_{k-m}) stable.

    Characteristic polynomial: z^{m+2} - z^{m+1} + a (T - delta) z + a delta.
    """

    def stable(tau: float) -> bool:
        m = int(tau // T)
        delta = tau - m * T
        char = np.zeros(m + 3)
        char[0], char[1] = 1.0, -1.0
        char[-2] += a * (T - delta)
        char[-1] += a * delta
        return bool(np.all(np.abs(np.roots(char)) < 1.0))

    grid = np.arange(0.0, 2.0, 0.001)
    first_bad = next(tau for tau in grid if not stable(tau))
    good, bad = first_bad - 0.001, first_bad
    while bad - good > 1e-7:
        mid = 0.5 * (good + bad)
        good, bad = (mid, bad) if stable(mid) else (good, mid)
    return good


# python-control's stability_margins evaluates the loop at its own integrator pole (z = 1) on the way.
@pytest.mark.filterwarnings("ignore:divide by zero:RuntimeWarning", "ignore:invalid value:RuntimeWarning")
def test_empirical_margins_of_a_loop_with_known_margins() -> None:
    dm_exact = _exact_delay_margin(B_INT, T_INT)
    # Close to the continuous loop's pi / (2 b), less about half a period for the hold.
    assert dm_exact == pytest.approx(math.pi / (2.0 * B_INT) - T_INT / 2.0, abs=0.01)
    gm_exact_db = 20.0 * math.log10(2.0 / (B_INT * T_INT))  # the pole 1 - g b T reaches -1
    result = empirical_margins(_integrator_stable, period_s=T_INT)
    assert result["stable"] is True
    assert result["DM_s"] == pytest.approx(dm_exact, rel=0.02)
    assert result["GM_dB"] == pytest.approx(gm_exact_db, abs=0.2)
    assert not result["DM_at_limit"] and not result["GM_at_limit"]
    # An integrator under P control stays stable at any lower gain.
    assert result["GM_low_dB"] is None
    # The linear margins of the same loop, to first order in the delay.
    linear = linear_margins(Integrator().linearize(), ERROR_ONLY, np.array([1.0]), T_INT)
    assert linear["stable"] is True
    assert linear["GM_dB"] == pytest.approx(gm_exact_db, abs=1e-6)
    assert linear["DM_s"] == pytest.approx(dm_exact, rel=0.02)


@pytest.mark.slow
def test_a_learned_policy_gets_linear_margins_from_its_jacobian():
    # The shipped Crazyflie TD3 is nonlinear (tanh); near its operating point it is close to linear,
    # so the Jacobian's loop margins must agree with the black-box bisection.
    from cfdeploy.session.closed_loop import margin_tests
    from cfdeploy.session.simulate import SimConfig, prepare

    run = prepare(SimConfig(policy="td3.onnx", plant="crazyflie"))
    margins = margin_tests(run)
    linear, empirical = margins["linear"], margins["empirical"]
    assert "Jacobian" in linear["note"]
    assert abs(linear["GM_dB"] - empirical["GM_dB"]) < 1.0
    assert abs(linear["DM_s"] - empirical["DM_s"]) < 0.1 * empirical["DM_s"]


def test_policy_jacobian_of_a_linear_map_is_its_gain():
    from cfdeploy.analysis.margins import policy_jacobian

    gain = np.array([0.5, -2.0, 3.0])
    jac = policy_jacobian(lambda obs: float(gain @ np.asarray(obs)), np.array([1.0, 2.0, -1.0]), np.full(3, 1e-3))
    assert np.allclose(jac, gain, atol=1e-9)


@pytest.mark.slow
def test_a_sampling_planners_margins_are_not_defined_never_zero(tmp_path):
    from cfdeploy.session.simulate import SimConfig, execute, prepare
    from cfdeploy.study.bench_rows import margin_summary, margin_text

    metrics = execute(prepare(SimConfig(plant="nmp", policy="tdmpc2", out=tmp_path / "run"))).metrics
    margins = metrics["margins"]
    assert metrics["overall"]["GM_dB"] is None and metrics["overall"]["DM_s"] is None
    assert margins["GM_dB"] is None and margins["not_defined"].startswith("not defined: a sampling planner")
    prior = margins["empirical"]["prior"]  # the policy prior, a smooth policy, has margins of its own
    assert prior["stable"] and prior["GM_dB"] > 0.0 and prior["DM_s"] > 0.0
    assert margin_text(margin_summary(margins, planner=False), "GM_dB") == "n/d"


@pytest.mark.slow
def test_a_loop_that_already_holds_a_limit_cycle_gets_the_margin_where_the_cycle_grows():
    # An AUV DDPG shipped before (tests/data/models/) is not smooth at its operating point: its nominal loop chatters a
    # little, for ever.
    from cfdeploy.runtime.profiles import Profile, builtin_profile
    from cfdeploy.session.closed_loop import closed_loop, margin_tests
    from cfdeploy.session.simulate import SimConfig, prepare
    from sim.perturbations import InputDelay, compose
    from sim.plants import make_plant

    run = prepare(SimConfig(plant="auv", policy=str(ROOT / "tests" / "data" / "models" / "auv_ddpg_limit_cycle.onnx")))
    empirical = margin_tests(run)["empirical"]
    cycle = empirical["limit_cycle"]
    assert empirical["stable"] and "limit cycle" in empirical["note"]
    assert 0.0 < cycle["e_swing"] < 0.02 * 10.0  # small: inside the settling band of the 10 deg step
    assert empirical["GM_dB"] > 0.0 and empirical["DM_s"] > 0.0  # not the 0 dB / 0 s of a test that gave up
    step = builtin_profile("step", run.spec)
    test = Profile("margin-test", step.times_s, step.references, 2.0 * step.duration_s)

    def error_swing(delay_s: float) -> float:
        result = closed_loop(run, compose(make_plant("auv"), [(InputDelay, {"delay_s": delay_s})]), test)
        e = result.array("r") - result.array("y")
        return float(np.ptp(e[-len(e) // 4:])) if result.status == "complete" else float("inf")

    # Below the delay margin the loop still holds its reference to within the band; half as much again and it swings wide.
    assert error_swing(0.9 * empirical["DM_s"]) < 0.02 * 10.0 < 100.0 * cycle["e_swing"] < error_swing(1.5 * empirical["DM_s"])
