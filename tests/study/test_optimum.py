"""J*, the lowest training cost of a plant's nominal test: the optimum the formulation finds is the one the
cost as measured admits.

The references are built here independently of cfdeploy.criteria.optimum: the plant's map from inputs to
states from unit pulses through the plant's own integration (a linear plant's response is the sum of its
pulse responses), the cost as a least squares over that map, solved by the normal equations (bounds
inactive) or scipy's lsq_linear (bounds active); and the optimal input replayed through the real loop,
measured by training_cost.
"""

from __future__ import annotations

import contextlib
import io
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest
from cli_helpers import assert_one_line_error
from repo_paths import ROOT
from scipy.optimize import lsq_linear

from cfdeploy.analysis.metrics import SETTLING_BAND
from cfdeploy.criteria.optimum import ResponseBound, main, optimum
from cfdeploy.criteria.training_cost import training_cost
from cfdeploy.runtime.card import ActionSpec, ModelCard, ObservationSpec
from cfdeploy.runtime.clock import SimulatedClock
from cfdeploy.runtime.loop import DivergenceMonitor, run_loop
from cfdeploy.runtime.observation import ObservationBuilder
from cfdeploy.runtime.profiles import default_profile, load_profile
from cfdeploy.vehicles.plant import PlantBackend
from sim.plants import PLANTS, make_plant
from sim.plants.equilibrium import equilibrium

PLANT_CASES = ["nmp", "tms", "crazyflie", pytest.param("auv", marks=pytest.mark.slow)]  # the AUV's NLP: about 2 s


def cost_as_least_squares(plant: str) -> tuple[np.ndarray, np.ndarray, float]:
    """(A, b, dt) with J(u) = || A u - b ||^2 on a linear plant's nominal step, from the plant's own pulse response."""
    spec = PLANTS[plant].spec
    dt, n = spec.period_s, len(spec.states)
    profile = load_profile(default_profile(plant), spec)
    N = int(round(profile.duration_s / dt))
    r = np.array([profile.reference(k * dt) for k in range(N)])
    pulse, sim = np.zeros((N, n)), make_plant(plant)  # x_k after a unit input held over the first tick
    for k in range(N):
        pulse[k] = sim.x
        sim.advance(1.0 if k == 0 else 0.0, dt)
    G = np.zeros((N, n, N))  # G[k, :, j]: x_k per unit u_j, the pulse response shifted (time-invariant)
    for j in range(N):
        G[j:, :, j] = pulse[: N - j]
    C = make_plant(plant).linearize().C.ravel()
    Y = np.einsum("i,kij->kj", C, G)
    L = np.tril(np.ones((N, N))) * dt  # the integral as the log sums it: cumsum(r - y) dt
    Q, R = np.asarray(spec.Q, dtype=float), float(spec.R)
    x_ss, u_ss = equilibrium(plant, 1.0)
    blocks, targets = [np.sqrt(dt * Q[n]) * (-L @ Y)], [np.sqrt(dt * Q[n]) * (-L @ r)]
    for i in np.nonzero(Q[:n])[0]:
        blocks.append(np.sqrt(dt * Q[i]) * G[:, i, :])
        targets.append(np.sqrt(dt * Q[i]) * x_ss[i] * r)
    blocks.append(np.sqrt(dt * R) * np.eye(N))
    targets.append(np.sqrt(dt * R) * u_ss * r)
    return np.vstack(blocks), np.concatenate(targets), dt


def with_spec(monkeypatch, plant: str, **fields) -> None:
    """The plant's spec with some fields replaced, wherever it is read (the optimum, training_cost)."""
    cls = PLANTS[plant]
    monkeypatch.setattr(cls, "spec", replace(cls.spec, **fields))


def test_with_its_bounds_inactive_j_star_is_the_least_squares_optimum_of_the_normal_equations(monkeypatch):
    # Weights other than the plant's own: the optimum reads them from the spec.
    with_spec(monkeypatch, "nmp", u_bounds=(-1e4, 1e4), Q=(0.5, 0.2, 2.0), R=0.3)
    A, b, _ = cost_as_least_squares("nmp")
    u = np.linalg.solve(A.T @ A, A.T @ b)
    best = optimum("nmp")
    assert best.status.success
    assert np.max(np.abs(best.u)) < 100.0  # far inside the bounds: they are inactive
    assert best.J == pytest.approx(float(np.sum((A @ u - b) ** 2)), rel=1e-7)
    np.testing.assert_allclose(best.u, u, atol=1e-5 * np.max(np.abs(u)))


def test_nmp_j_star_is_the_bounded_least_squares_optimum_and_the_known_figure():
    A, b, _ = cost_as_least_squares("nmp")
    low, high = PLANTS["nmp"].spec.u_bounds
    reference = lsq_linear(A, b, bounds=(low, high), method="trf", tol=1e-12)
    best = optimum("nmp")
    assert best.J == pytest.approx(2 * reference.cost, rel=1e-2)  # lsq_linear's cost is half the sum of squares
    assert best.J <= 2 * reference.cost * (1 + 1e-6)
    overall = best.metrics()["overall"]
    assert best.J == pytest.approx(3.07, abs=0.01)
    assert overall["M_p"] == pytest.approx(32.0, abs=0.5) and overall["t_s"] == pytest.approx(7.35, abs=0.02)
    assert abs(best.integral_e_end) < 1e-3  # the optimum brings the integral of the error back to zero


@pytest.mark.parametrize("plant", PLANT_CASES)
def test_the_optimal_input_is_within_the_plants_bounds(plant):
    best = optimum(plant)
    low, high = PLANTS[plant].spec.u_bounds
    assert best.status.success, best.status
    assert np.all(best.u >= low) and np.all(best.u <= high)
    assert len(best.u) == len(best.t) == len(best.y) == len(best.r)
    assert best.replay_gap < 1e-4 * np.max(np.abs(best.r))  # the input replayed through the plant makes the programme's response


class InputSequence:
    """A controller that plays a fixed input sequence, one entry a tick, whatever it observes."""

    def __init__(self, plant: str, u: np.ndarray):
        spec = PLANTS[plant].spec
        observations = tuple(ObservationSpec(name=s, kind="signal", unit=spec.units[s], signal=s) for s in spec.states)
        self.card = ModelCard(plant, "replay", spec.period_s, observations + (ObservationSpec("integral_e", "integral_error", "-"),),
                              ActionSpec(spec.input_name, spec.input_unit, *spec.u_bounds), {"Q": list(spec.Q), "R": spec.R})
        self.u = u
        self.k = 0

    def reset(self) -> None:
        self.k = 0

    def act(self, obs) -> float:
        self.k += 1
        return float(self.u[self.k - 1])

    def linear_gain(self):
        return None

    def describe(self) -> dict:
        return {"kind": "replay"}


@pytest.mark.parametrize("plant", PLANT_CASES)
def test_the_optimal_input_replayed_through_the_loop_costs_j_star_as_training_cost_measures_it(plant):
    best = optimum(plant)
    spec = PLANTS[plant].spec
    controller = InputSequence(plant, best.u)
    builder = ObservationBuilder(controller.card.observations, "y", spec.period_s)
    with PlantBackend(make_plant(plant)) as backend:
        result = run_loop(backend, controller, builder, load_profile(default_profile(plant), spec), SimulatedClock(),
                          1.0 / spec.period_s, "y", monitor=DivergenceMonitor(spec.divergence_bound))
    assert result.status == "complete" and len(result.rows) == len(best.u)
    measured = training_cost(plant, result)
    assert measured.J == pytest.approx(best.J, rel=1e-6)
    np.testing.assert_allclose(result.array("y"), best.y, atol=1e-9 * max(1.0, np.max(np.abs(best.y))))


def within_bound(result, bound: ResponseBound) -> None:
    for segment in result.metrics()["segments"]:
        if segment["r_from"] == segment["r_to"]:
            continue
        assert segment["M_p"] <= bound.max_overshoot_pct + 1e-9, segment
        assert segment["t_s"] is not None and segment["t_s"] <= bound.max_settling_s + 1e-9, segment


def test_nmp_j_star_bound_of_the_td3_bound_costs_more_and_its_response_keeps_the_bound():
    bound = ResponseBound(max_overshoot_pct=5.1, max_settling_s=3.63)
    best, bounded = optimum("nmp"), optimum("nmp", bound=bound)
    assert bounded.status.success, bounded.status
    assert bounded.J >= best.J
    assert bounded.J == pytest.approx(9.6, abs=0.1)
    assert bounded.J_measured == pytest.approx(bounded.J, rel=1e-6)
    within_bound(bounded, bound)
    assert bounded.metrics()["overall"]["M_u"] > 5.0  # the undershoot is not overshoot: left free


@pytest.mark.slow  # the AUV's NLP: about 3 s
def test_auv_j_star_bound_holds_the_bound_on_the_replayed_response():
    # The study's TD3 bound: the optimum holds the heading at the band's edge, an unstable equilibrium of the
    # open loop (its sway-yaw mode), so only an input met to the solver's last digits keeps the replay on it.
    bound = ResponseBound(max_overshoot_pct=13.6, max_settling_s=3.08)
    bounded = optimum("auv", bound=bound)
    assert bounded.status.success, bounded.status
    assert bounded.J >= optimum("auv").J
    assert bounded.J_measured == pytest.approx(bounded.J, rel=1e-6) and bounded.replay_gap < 1e-3
    within_bound(bounded, bound)


@pytest.mark.slow  # two programmes of 3,000 ticks: about 4 s
def test_crazyflie_j_star_bound_holds_every_step_of_the_multistep():
    bound = ResponseBound(max_overshoot_pct=10.0, max_settling_s=1.5)
    best, bounded = optimum("crazyflie"), optimum("crazyflie", bound=bound)
    assert bounded.status.success, bounded.status
    assert bounded.J >= best.J
    within_bound(bounded, bound)
    # The band is 2 % of each step (0.5 m) from t_s on, to the step's end.
    band = SETTLING_BAND * 0.5
    late = (bounded.t % 10.0) >= 1.5
    assert np.all(np.abs(bounded.y[late] - bounded.r[late]) <= band)


def run_main(*args: str) -> subprocess.CompletedProcess:
    stdout, stderr = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        code = main(list(args))
    return subprocess.CompletedProcess(["optimum", *args], code, stdout.getvalue(), stderr.getvalue())


def test_the_entry_prints_j_star_j_star_bound_and_their_metrics():
    proc = run_main("--plant", "nmp", "--max-overshoot", "5.1", "--max-settling", "3.63")
    assert proc.returncode == 0, proc.stderr
    assert "J* = 3.066" in proc.stdout and "J*_bound (M_p <= 5.1 %, t_s <= 3.63 s) = 9.55" in proc.stdout
    assert "M_p 31.85 %" in proc.stdout and "t_s 7.349 s" in proc.stdout


@pytest.mark.parametrize("args, words", [
    (("--plant", "nope"), ("nope", "nmp")),
    (("--plant", "nmp", "--max-overshoot", "-1"), ("--max-overshoot",)),
    (("--plant", "nmp", "--max-settling", "inf"), ("--max-settling",)),
    (("--plant", "nmp", "--max-overshoot", "five"), ("--max-overshoot",)),
    (("--plant", "nmp", "--profile", "no_such_profile.csv"), ("no_such_profile.csv",)),
    (("--plant", "nmp", "--max-overshoot", "0", "--max-settling", "0.5"), ("M_p <= 0 %", "t_s <= 0.5 s")),
])
def test_bad_input_is_one_line_and_exit_code_2(args, words):
    assert_one_line_error(run_main(*args), *words)


def test_python_m_with_an_unknown_plant_is_one_line_and_exit_code_2():
    proc = subprocess.run([sys.executable, "-m", "cfdeploy.criteria.optimum", "--plant", "nope"], capture_output=True, text=True,
                          timeout=60, cwd=ROOT)
    assert_one_line_error(proc, "nope")
