"""The plant models behave as their equations (docs/study.md) say.

Reference responses are built here, independently, from the transfer
functions and equations of docs/study.md with python-control, never from the
plant's own ``linearize()``.
"""

from __future__ import annotations

import math

import control
import numpy as np
import pytest

from sim.plants import make_plant, plant_spec
from sim.plants.auv import Auv
from sim.plants.base import NonlinearPlant

# The models of docs/study.md, written out again on purpose.
M_CF = 0.027  # kg
CRAZYFLIE = control.ss([[0.0, 1.0], [0.0, 0.0]], [[0.0], [1.0 / M_CF]], [[1.0, 0.0]], [[0.0]])  # m z'' = dT
NMP = control.tf([-1.135, 3.199], [1.0, 4.719, 5.47])
TMS = control.tf([1.0], [1.0, 0.0, 2.0, 0.0, 0.0])  # x2 / u = k / (s^2 (m1 m2 s^2 + k (m1 + m2))), m1 = m2 = k = 1

REFERENCES = {"crazyflie": (CRAZYFLIE, 3.0), "nmp": (NMP, 25.0), "tms": (TMS, 25.0)}


def _held_step(name: str, chunks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Times and true outputs of plant ``name`` with u = 1 held, advanced chunk by chunk."""
    plant = make_plant(name)
    times, outputs = [0.0], [plant.output]
    for h in chunks:
        plant.advance(1.0, float(h))
        times.append(plant.t)
        outputs.append(plant.output)
    return np.array(times), np.array(outputs)


def _reference_at(sys: control.LTI, times: np.ndarray) -> np.ndarray:
    """The unit step response of ``sys`` at arbitrary (unevenly spaced) times."""
    values = [0.0]
    for t in times[1:]:
        response = control.forced_response(sys, T=[0.0, t], U=[1.0, 1.0])
        values.append(float(np.ravel(response.outputs)[-1]))
    return np.array(values)


@pytest.mark.parametrize("name", ["crazyflie", "nmp", "tms"])
@pytest.mark.parametrize("chunk_s", ["period", 0.037])
def test_step_response_matches_python_control(name: str, chunk_s: float | str) -> None:
    sys, horizon_s = REFERENCES[name]
    h = plant_spec(name).period_s if chunk_s == "period" else chunk_s
    n = int(round(horizon_s / h))
    times, y = _held_step(name, np.full(n, h))
    T = np.arange(n + 1) * h
    assert np.allclose(times, T, rtol=0.0, atol=1e-9)
    expected = np.ravel(control.forced_response(sys, T=T, U=np.ones_like(T)).outputs)
    np.testing.assert_allclose(y, expected, rtol=0.0, atol=1e-6)


@pytest.mark.parametrize("name", ["crazyflie", "nmp", "tms"])
def test_step_response_independent_of_how_the_interval_is_split(name: str) -> None:
    sys, horizon_s = REFERENCES[name]
    rng = np.random.default_rng(7)
    chunks = rng.uniform(0.001, 0.3, size=40)
    chunks *= min(1.0, horizon_s / chunks.sum())
    times, y = _held_step(name, chunks)
    expected = _reference_at(sys, times)
    np.testing.assert_allclose(y, expected, rtol=0.0, atol=1e-6)


def test_nmp_step_response_undershoots_first() -> None:
    times, y = _held_step("nmp", np.full(250, 0.1))
    _, fine_y = _held_step("nmp", np.full(100, 0.01))
    # It moves the wrong way first (right-half-plane zero at s = 2.818) ...
    assert fine_y[1] < 0.0
    assert np.min(fine_y) < -0.05
    # ... then settles at the DC gain 3.199 / 5.47.
    assert y[-1] == pytest.approx(3.199 / 5.47, rel=1e-6)
    assert np.min(y) < 0.0 < y[-1]


def test_tms_conserves_energy_where_forward_euler_does_not() -> None:
    x0 = np.array([0.3, -0.2, 0.1, 0.4])
    plant = make_plant("tms")
    plant.reset(x0)
    e0 = plant.energy()
    assert e0 > 0.0
    for _ in range(250):  # 25 s in 0.1 s control periods, no input
        plant.advance(0.0, 0.1)
    assert abs(plant.energy() - e0) / e0 < 1e-9

    # The same 25 s with forward Euler at 0.1 s (what the study's code did):
    # energy grows, so the check above has teeth.
    A = np.array([[0, 0, 1, 0], [0, 0, 0, 1], [-1, 1, 0, 0], [1, -1, 0, 0]], dtype=float)

    def energy(x: np.ndarray) -> float:
        return 0.5 * x[2] ** 2 + 0.5 * x[3] ** 2 + 0.5 * (x[0] - x[1]) ** 2

    x = x0.copy()
    for _ in range(250):
        x = x + 0.1 * (A @ x)
    assert (energy(x) - e0) / e0 > 0.5


def test_auv_linearisation_is_the_jacobian_of_the_nonlinear_model() -> None:
    plant = Auv()
    model = plant.linearize()
    x0 = np.zeros(3)
    eps = 1e-9  # tiny: the |v| v terms make a larger central difference biased by O(eps)
    J = np.zeros((3, 3))
    for i in range(3):
        dx = np.zeros(3)
        dx[i] = eps
        J[:, i] = (plant._derivative(x0 + dx, 0.0, 0.0) - plant._derivative(x0 - dx, 0.0, 0.0)) / (2 * eps)
    Ju = (plant._derivative(x0, eps, 0.0) - plant._derivative(x0, -eps, 0.0)) / (2 * eps)
    np.testing.assert_allclose(J, model.A, rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(Ju, model.B, rtol=1e-6, atol=1e-12)


def test_auv_linearisation_has_the_unstable_sway_yaw_mode() -> None:
    eigenvalues = np.sort(np.linalg.eigvals(Auv().linearize().A).real)
    np.testing.assert_allclose(eigenvalues, [-2.274, 0.0, 0.996], atol=1e-3)


def test_auv_result_does_not_depend_on_the_integration_step() -> None:
    final = []
    for step_s in (0.005, 0.001):
        plant = make_plant("auv", step_s=step_s)
        for k in range(250):  # 25 s, a rudder sequence that excites the sway-yaw mode
            plant.advance(2.0 * math.sin(0.3 * k), 0.1)
        final.append(plant.x.copy())
    assert np.max(np.abs(final[0])) > 1.0
    np.testing.assert_allclose(final[0], final[1], rtol=1e-6, atol=1e-9)


def test_auv_written_out_rk4_is_the_textbook_rk4_to_the_last_bit() -> None:
    """Auv.advance (its derivative written out over floats, for speed) is NonlinearPlant's RK4 over _derivative, bit for bit."""
    fast, textbook = make_plant("auv"), make_plant("auv")
    rng = np.random.default_rng(3)
    for k in range(400):
        u, d, dt = float(rng.uniform(-20.0, 20.0)), float(rng.normal()) * (k % 3 == 0), float(rng.choice([0.1, 0.0123, 0.3]))
        fast.advance(u, dt, d)
        NonlinearPlant.advance(textbook, u, dt, d)
        assert fast.x.tolist() == textbook.x.tolist()
    assert np.max(np.abs(fast.x)) > 1.0


def test_auv_heading_keeps_turning_under_a_constant_rudder() -> None:
    plant = make_plant("auv")
    headings, rates = [], []
    for _ in range(5):  # 5 x 10 s with 1 deg of rudder held
        for _ in range(100):
            plant.advance(1.0, 0.1)
        headings.append(plant.signals()["psi"])
        rates.append(plant.signals()["r"])
    # The sway-yaw dynamics settle into a steady turn (nonlinear damping) ...
    assert rates[-1] == pytest.approx(rates[-2], rel=1e-6)
    assert abs(rates[-1]) > 1.0  # deg/s
    # ... and the heading integrates it without bound: more than a full circle, still going.
    assert abs(headings[-1]) > 360.0
    steps = np.diff(headings)
    assert np.all(np.sign(steps) == np.sign(rates[-1]))
    assert steps[-1] == pytest.approx(10.0 * rates[-1], rel=1e-6)


def test_crazyflie_mass_scaling_changes_the_acceleration() -> None:
    u_n, t_s = 0.1, 1.0
    for factor in (1.0, 1.2):
        plant = make_plant("crazyflie", scale={"m": factor})
        assert plant.parameters()["m"] == pytest.approx(M_CF * factor)
        for _ in range(100):
            plant.advance(u_n, 0.01)
        a = u_n / (factor * M_CF)
        assert plant.signals()["vz"] == pytest.approx(a * t_s, rel=1e-9)
        assert plant.output == pytest.approx(0.5 * a * t_s**2, rel=1e-9)


def test_tms_spring_scaling_changes_the_flexible_mode() -> None:
    # From x1 = -x2 (zero momentum) the deflection x1 - x2 is cos(w t), w = sqrt(k (1/m1 + 1/m2)).
    for factor in (1.0, 2.0):
        plant = make_plant("tms", scale={"k": factor})
        plant.reset(np.array([0.5, -0.5, 0.0, 0.0]))
        w = math.sqrt(2.0 * factor)
        half_period_s = math.pi / w
        plant.advance(0.0, half_period_s)
        x1, x2, _, _ = plant.x
        assert x1 - x2 == pytest.approx(-1.0, abs=1e-9)


def test_unknown_parameter_is_named_in_the_error() -> None:
    with pytest.raises(KeyError, match="'mass'"):
        make_plant("crazyflie", scale={"mass": 1.2})
    with pytest.raises(KeyError, match="'quadrotor'"):
        make_plant("quadrotor")
