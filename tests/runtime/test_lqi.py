"""The LQI baseline: designed as docs/study.md says, and it tracks the step on every plant.

The design models are written here again from docs/study.md (transfer functions
and equations), never taken from the plants' own ``linearize()``.
"""

from __future__ import annotations

import control
import numpy as np
import pytest

from cfdeploy.analysis.metrics import run_metrics
from cfdeploy.controllers.lqi import design_lqi
from cfdeploy.runtime.errors import BadInput
from cfdeploy.session.closed_loop import closed_loop
from cfdeploy.session.simulate import SimConfig, prepare
from sim.plants import make_plant

NMP_NUM, NMP_DEN = [-1.135, 3.199], [1.0, 4.719, 5.47]


def _augment(A: np.ndarray, B: np.ndarray, C: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """[x; xi] with xi' = r - y: the integrator-augmented model (r = 0)."""
    n = A.shape[0]
    Aa = np.block([[A, np.zeros((n, 1))], [-C, np.zeros((1, 1))]])
    Ba = np.vstack([B, np.zeros((1, 1))])
    return Aa, Ba


def _sorted(values: np.ndarray) -> np.ndarray:
    values = np.asarray(values, dtype=complex)
    return values[np.lexsort((values.imag, values.real))]


def test_nmp_lqi_equals_lqr_on_the_augmented_transfer_function() -> None:
    # Any realisation of G(s): with Q = diag(0, 0, 1) only the integral of the
    # error is weighted, so the optimal closed loop does not depend on it.
    sys = control.tf2ss(control.tf(NMP_NUM, NMP_DEN))
    A, B, C = np.asarray(sys.A), np.asarray(sys.B), np.asarray(sys.C)
    Aa, Ba = _augment(A, B, C)
    K_ref, _, poles_ref = control.lqr(Aa, Ba, np.diag([0.0, 0.0, 1.0]), np.array([[1.0]]))
    K_ref = np.ravel(K_ref)

    plant = make_plant("nmp")
    controller = design_lqi(plant)
    K = controller.K
    model = plant.linearize()
    Aa_cf, Ba_cf = _augment(model.A, model.B.reshape(-1, 1), model.C)
    poles = np.linalg.eigvals(Aa_cf - Ba_cf @ K.reshape(1, -1))
    assert np.allclose(_sorted(poles), _sorted(poles_ref), atol=1e-6)
    # The integral gain does not change with the plant's state coordinates.
    assert K[-1] == pytest.approx(K_ref[-1], rel=1e-6)
    # Neither does the closed loop from r to y: same DC gain (1, integral action) and zeros.
    def r_to_y(Aa, Ba, K, C):
        Acl = Aa - Ba @ K.reshape(1, -1)
        Br = np.vstack([np.zeros((Aa.shape[0] - 1, 1)), [[1.0]]])
        return control.ss(Acl, Br, np.hstack([C, [[0.0]]]), [[0.0]])

    mine, theirs = r_to_y(Aa, Ba, K_ref, C), r_to_y(Aa_cf, Ba_cf, K, model.C)
    assert control.dcgain(theirs) == pytest.approx(1.0, abs=1e-9)
    assert np.allclose(_sorted(control.zeros(theirs)), _sorted(control.zeros(mine)), atol=1e-6)
    # What the card records is what was designed.
    recorded = np.array([complex(re, im) for re, im in controller.card.training["closed_loop_poles"]])
    assert np.allclose(_sorted(recorded), _sorted(poles_ref), atol=1e-6)


@pytest.mark.parametrize(("Q", "R"), [(None, None), ([1.0, 0.0, 50.0], 5.0)])
def test_crazyflie_lqi_gain_equals_lqr_on_the_double_integrator(Q, R) -> None:
    m = 0.027  # m z'' = thrust deviation; states (z, vz) as the card names them
    Aa, Ba = _augment(np.array([[0.0, 1.0], [0.0, 0.0]]), np.array([[0.0], [1.0 / m]]), np.array([[1.0, 0.0]]))
    controller = design_lqi(make_plant("crazyflie"), Q, R)
    Qw = controller.card.cost["Q"]
    Rw = controller.card.cost["R"]
    if Q is not None:
        assert Qw == Q and Rw == R  # the overrides are what the card says
    K_ref, _, _ = control.lqr(Aa, Ba, np.diag(Qw), np.array([[Rw]]))
    assert np.allclose(controller.K, np.ravel(K_ref), rtol=1e-6)
    # u = -K [z, vz, integral of e], clipped to the actuator's bounds.
    obs = [0.001, -0.002, 0.0005]  # inside the bounds: the study's weights give gains ten times the old ones'
    assert controller.act(obs) == pytest.approx(float(-np.ravel(K_ref) @ obs))
    assert controller.act([-100.0, 0.0, 0.0]) == controller.card.action.high
    assert np.allclose(controller.linear_gain(), -np.ravel(K_ref))


@pytest.mark.parametrize("plant", ["crazyflie", "nmp", "tms", "auv"])
def test_lqi_tracks_the_benchmark_step_on_every_plant(plant: str) -> None:
    run = prepare(SimConfig(plant=plant, margins=False))
    result = closed_loop(run, run.plant, run.profile)
    assert result.status == "complete", result.events
    t, r, y, u = (result.array(name) for name in ("t", "r", "y", "u"))
    assert len(t) == round(run.profile.duration_s * run.rate_hz)
    metrics = run_metrics(t, r, y, u, period_s=1.0 / run.rate_hz)
    assert metrics["stable"] is True
    for segment in metrics["segments"]:
        step = abs(segment["r_to"] - segment["r_from"])
        assert step > 0
        assert segment["e_ss"] < 0.02 * step
        length = segment["t_end"] - segment["t_start"]
        assert segment["t_s"] is not None and segment["t_s"] < length
    lo, hi = run.spec.u_bounds
    assert np.all((u >= lo) & (u <= hi))


@pytest.mark.parametrize(("plant", "Q"), [("nmp", [1.0, 1.0]), ("crazyflie", [1.0, 1.0, 1.0, 1.0]), ("tms", [])])
def test_q_of_the_wrong_length_is_bad_input(plant: str, Q: list[float]) -> None:
    with pytest.raises(BadInput) as info:
        design_lqi(make_plant(plant), Q=Q)
    message = str(info.value)
    assert f"got {len(Q)}" in message and plant in message
    with pytest.raises(BadInput, match="Q needs"):
        prepare(SimConfig(plant=plant, Q=Q))


def test_negative_q_or_non_positive_r_is_bad_input() -> None:
    with pytest.raises(BadInput, match="Q >= 0 and R > 0"):
        design_lqi(make_plant("nmp"), Q=[0.0, -1.0, 1.0])
    with pytest.raises(BadInput, match="Q >= 0 and R > 0"):
        design_lqi(make_plant("nmp"), R=0.0)
