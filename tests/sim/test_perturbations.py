"""The perturbation wrappers do, physically, what their names say."""

from __future__ import annotations

import math

import control
import numpy as np
import pytest

from sim.perturbations import (
    ActuatorLimits,
    InputDelay,
    InputDynamics,
    InputGain,
    MeasurementNoise,
    PlantWrapper,
    StepDisturbance,
    compose,
)
from sim.plants import make_plant
from sim.plants.base import Plant

NMP = control.tf([-1.135, 3.199], [1.0, 4.719, 5.47])
ROHRS = control.tf([225.0], [1.0, 12.0, 225.0])


class Recorder(PlantWrapper):
    """Records what reaches the plant: (input, duration) of every advance."""

    def __init__(self, plant: Plant):
        super().__init__(plant)
        self.inputs: list[tuple[float, float]] = []

    def advance(self, u: float, duration_s: float, d: float = 0.0) -> None:
        self.inputs.append((float(u), float(duration_s)))
        self.plant.advance(u, duration_s, d)

    def describe_self(self) -> dict:
        return {"kind": "recorder"}


def _run(plant: Plant, inputs, period_s: float) -> np.ndarray:
    """True outputs at the sample times 0, T, 2T, ... for a sequence of held inputs."""
    outputs = [plant.output]
    for u in inputs:
        plant.advance(u, period_s)
        outputs.append(plant.output)
    return np.array(outputs)


# -- step disturbance ---------------------------------------------------------------------


@pytest.mark.parametrize("entry", ["input", "plant"])
def test_disturbance_switching_inside_an_interval_is_split_exactly(entry: str) -> None:
    # On at 15.05 s: inside a 0.1 s interval, on a boundary of 0.05 s intervals.
    coarse = StepDisturbance(make_plant("tms"), size=0.2, t_on_s=15.05, entry=entry)
    fine = StepDisturbance(make_plant("tms"), size=0.2, t_on_s=15.05, entry=entry)
    for _ in range(200):
        coarse.advance(0.1, 0.1)
        fine.advance(0.1, 0.05)
        fine.advance(0.1, 0.05)
    np.testing.assert_allclose(coarse.x, fine.x, rtol=1e-12, atol=1e-12)
    # and the step really did act (not a vacuous comparison)
    undisturbed = make_plant("tms")
    for _ in range(200):
        undisturbed.advance(0.1, 0.1)
    assert np.max(np.abs(coarse.x - undisturbed.x)) > 0.1


def test_disturbance_is_off_before_its_time() -> None:
    disturbed = StepDisturbance(make_plant("nmp"), size=0.2, t_on_s=15.0, entry="input")
    nominal = make_plant("nmp")
    y_d = _run(disturbed, np.ones(250), 0.1)
    y_n = _run(nominal, np.ones(250), 0.1)
    np.testing.assert_array_equal(y_d[:151], y_n[:151])
    # After it: the extra response is G's step response to 0.2, delayed by 15 s.
    T = np.arange(101) * 0.1
    extra = 0.2 * np.ravel(control.forced_response(NMP, T=T, U=np.ones_like(T)).outputs)
    np.testing.assert_allclose(y_d[150:] - y_n[150:], extra, atol=1e-9)


def test_input_entry_adds_to_the_command() -> None:
    disturbed = StepDisturbance(make_plant("nmp"), size=0.2, entry="input")
    shifted = make_plant("nmp")
    np.testing.assert_allclose(_run(disturbed, np.ones(50), 0.1), _run(shifted, np.full(50, 1.2), 0.1), atol=1e-12)


def test_plant_entry_pushes_body_two_of_the_two_mass_spring() -> None:
    pushed = StepDisturbance(make_plant("tms"), size=0.2, entry="plant")
    input_side = StepDisturbance(make_plant("tms"), size=0.2, entry="input")
    pushed.advance(0.0, 0.1)
    input_side.advance(0.0, 0.1)
    # A force F on a free body for h seconds: velocity F h / m (the spring barely acts yet).
    x1, x2, v1, v2 = pushed.x
    assert v2 == pytest.approx(0.02, rel=1e-2) and abs(v1) < 1e-4
    assert abs(x1) < abs(x2)
    x1, x2, v1, v2 = input_side.x
    assert v1 == pytest.approx(0.02, rel=1e-2) and abs(v2) < 1e-4
    # Over longer times: exactly the response of x2'' = (k x1 - k x2 + d) / m2 from docs/study.md.
    pushed = StepDisturbance(make_plant("tms"), size=0.2, entry="plant")
    A = [[0, 0, 1, 0], [0, 0, 0, 1], [-1, 1, 0, 0], [1, -1, 0, 0]]
    force_on_body_2 = control.ss(A, [[0], [0], [0], [1]], [[0, 1, 0, 0]], [[0]])
    T = np.arange(101) * 0.1
    expected = 0.2 * np.ravel(control.forced_response(force_on_body_2, T=T, U=np.ones_like(T)).outputs)
    np.testing.assert_allclose(_run(pushed, np.zeros(100), 0.1), expected, atol=1e-9)


def test_output_entry_shifts_the_output_and_leaves_the_state() -> None:
    disturbed = StepDisturbance(make_plant("tms"), size=0.5, t_on_s=1.0, entry="output")
    nominal = make_plant("tms")
    for k in range(30):
        disturbed.advance(0.3, 0.1)
        nominal.advance(0.3, 0.1)
        np.testing.assert_array_equal(disturbed.x, nominal.x)
        shift = 0.5 if disturbed.t >= 1.0 - 1e-9 else 0.0
        assert disturbed.output == pytest.approx(nominal.output + shift, abs=1e-12)
        assert disturbed.signals()["y"] == pytest.approx(nominal.output + shift, abs=1e-12)
        assert disturbed.signals()["x2"] == pytest.approx(nominal.output + shift, abs=1e-12)


# -- measurement noise ----------------------------------------------------------------------


def _measured(plant: Plant, n: int) -> np.ndarray:
    return np.array([plant.signals()["y"] for _ in range(n)])


def test_noise_is_reproducible_from_its_seed() -> None:
    a = MeasurementNoise(make_plant("nmp"), sigma=0.2, seed=42)
    b = MeasurementNoise(make_plant("nmp"), sigma=0.2, seed=42)
    c = MeasurementNoise(make_plant("nmp"), sigma=0.2, seed=43)
    first = _measured(a, 100)
    np.testing.assert_array_equal(first, _measured(b, 100))
    assert not np.allclose(first, _measured(c, 100))
    a.reset()
    np.testing.assert_array_equal(_measured(a, 100), first)


def test_noise_has_the_stated_sigma_and_zero_mean() -> None:
    plant = MeasurementNoise(make_plant("nmp"), sigma=0.2, seed=1)
    noise = _measured(plant, 20000) - plant.output
    assert np.std(noise) == pytest.approx(0.2, rel=0.05)
    assert abs(np.mean(noise)) < 4 * 0.2 / math.sqrt(20000)


def test_noise_starts_at_its_time_and_leaves_the_true_output() -> None:
    noisy = MeasurementNoise(make_plant("auv"), sigma=0.05, t_on_s=2.0, seed=3)
    clean = make_plant("auv")
    for k in range(40):
        noisy.advance(1.0, 0.1)
        clean.advance(1.0, 0.1)
        assert noisy.output == clean.output
        assert noisy.signals_true() == clean.signals_true()
        measured = noisy.signals()
        if noisy.t < 2.0 - 1e-9:
            assert measured["psi"] == clean.output and measured["y"] == clean.output
        else:
            assert measured["psi"] != clean.output
            assert measured["y"] == measured["psi"]  # one sensor, one draw
            assert measured["r"] == clean.signals()["r"]  # only the output is measured with noise


# -- input delay ----------------------------------------------------------------------------


def test_input_delay_shifts_the_response_exactly() -> None:
    # 0.25 s is not a multiple of the 0.1 s control period.
    rng = np.random.default_rng(0)
    commands = rng.uniform(-1.0, 1.0, size=100)
    delayed = _run(InputDelay(make_plant("nmp"), delay_s=0.25), commands, 0.1)
    # The undelayed plant on a 0.05 s grid (both 0.1 s and 0.25 s are multiples of it).
    undelayed = _run(make_plant("nmp"), np.repeat(commands, 2), 0.05)
    k = np.arange(len(delayed))
    index = 2 * k - 5  # t - 0.25 s on the 0.05 s grid
    expected = np.where(index >= 0, undelayed[np.clip(index, 0, None)], 0.0)
    np.testing.assert_allclose(delayed, expected, atol=1e-12)
    assert np.max(np.abs(delayed)) > 0.1


def test_zero_delay_is_no_delay() -> None:
    commands = np.sin(np.arange(50))
    np.testing.assert_allclose(
        _run(InputDelay(make_plant("nmp"), delay_s=0.0), commands, 0.1), _run(make_plant("nmp"), commands, 0.1), atol=1e-12
    )


# -- actuator limits ------------------------------------------------------------------------


def test_saturation_clips_the_command() -> None:
    recorder = Recorder(make_plant("nmp"))
    plant = ActuatorLimits(recorder, amplitude=1.0)
    for u in (5.0, -3.0, 0.5):
        plant.advance(u, 0.1)
    assert [u for u, _ in recorder.inputs] == [1.0, -1.0, 0.5]


def test_rate_limit_ramps_no_faster_than_the_rate() -> None:
    recorder = Recorder(make_plant("auv"))
    plant = ActuatorLimits(recorder, amplitude=20.0, rate_per_s=30.0)
    commands = [25.0] * 10 + [-25.0] * 20 + [5.0] * 10
    previous = 0.0
    for u in commands:
        plant.advance(u, 0.1)
        assert abs(plant.position - previous) <= 30.0 * 0.1 + 1e-9
        assert abs(plant.position) <= 20.0
        previous = plant.position
    fed = np.array(recorder.inputs)
    assert np.max(np.abs(fed[:, 0])) <= 20.0
    # Successive substeps feed the mean of a ramp: they differ by at most rate x (h_i + h_j) / 2.
    du = np.abs(np.diff(fed[:, 0]))
    assert np.all(du <= 30.0 * 0.5 * (fed[1:, 1] + fed[:-1, 1]) + 1e-9)
    # The actuator reaches its targets: +20 after 20/30 s, -20 after a further 40/30 s, then 5.
    assert plant.position == 5.0 and fed[-1, 0] == 5.0


def test_rate_limited_ramp_delivers_the_ramps_impulse() -> None:
    # A step of 1 through a rate limit of 2 per second: a 0.5 s ramp, then 1; over 1 s the
    # plant receives the integral 0.25 + 0.5 = 0.75 exactly.
    recorder = Recorder(make_plant("nmp"))
    plant = ActuatorLimits(recorder, rate_per_s=2.0)
    for _ in range(10):
        plant.advance(1.0, 0.1)
    fed = np.array(recorder.inputs)
    assert np.sum(fed[:, 0] * fed[:, 1]) == pytest.approx(0.75, abs=1e-12)
    assert np.sum(fed[:, 1]) == pytest.approx(1.0, abs=1e-12)


# -- unmodelled input dynamics ---------------------------------------------------------------


def test_rohrs_input_dynamics_have_unit_dc_gain() -> None:
    recorder = Recorder(make_plant("nmp"))
    plant = InputDynamics(recorder)
    for _ in range(50):
        plant.advance(1.0, 0.1)
    assert recorder.inputs[-1][0] == pytest.approx(1.0, abs=1e-9)
    assert max(u for u, _ in recorder.inputs) > 1.1  # damping 0.4: it overshoots on the way


def test_rohrs_input_dynamics_match_the_series_connection() -> None:
    y = _run(InputDynamics(make_plant("nmp")), np.ones(100), 0.1)
    T = np.arange(101) * 0.1
    expected = np.ravel(control.forced_response(control.series(ROHRS, NMP), T=T, U=np.ones_like(T)).outputs)
    # 1 ms substeps, each feeding the actuator's mean output, are good to about 1e-6 here.
    np.testing.assert_allclose(y, expected, atol=1e-5)
    # and it is not the plant without them
    nominal = np.ravel(control.forced_response(NMP, T=T, U=np.ones_like(T)).outputs)
    assert np.max(np.abs(expected - nominal)) > 1e-2


# -- composition -----------------------------------------------------------------------------

CHAIN = [
    (MeasurementNoise, {"sigma": 0.05, "t_on_s": 20.0}),
    (StepDisturbance, {"size": 2.0, "t_on_s": 15.0, "entry": "output"}),
    (InputGain, {"gain": 1.5}),
    (InputDelay, {"delay_s": 0.02}),
    (ActuatorLimits, {"amplitude": 20.0, "rate_per_s": 30.0}),
    (InputDynamics, {}),
    (StepDisturbance, {"size": 2.0, "t_on_s": 15.0, "entry": "input"}),
]
# describe() lists wrappers from the outside in: the sensor side (noise, then an output
# disturbance), then the input path from the controller to the plant.
CHAIN_KINDS = [
    ("measurement_noise", None),
    ("step_disturbance", "output"),
    ("input_gain", None),
    ("input_delay", None),
    ("actuator_limits", None),
    ("input_dynamics", None),
    ("step_disturbance", "input"),
]


def _kinds(plant: Plant) -> list[tuple[str, str | None]]:
    return [(p["kind"], p.get("entry")) for p in plant.describe()["perturbations"]]


PERMUTATIONS = [tuple(range(7)), tuple(reversed(range(7)))] + [
    tuple(np.random.default_rng(seed).permutation(7).tolist()) for seed in range(4)
]


@pytest.mark.parametrize("permutation", PERMUTATIONS, ids=lambda p: "".join(map(str, p)))
def test_compose_orders_wrappers_physically(permutation: tuple[int, ...]) -> None:
    plant = compose(make_plant("auv"), [CHAIN[i] for i in permutation])
    assert _kinds(plant) == CHAIN_KINDS
    assert plant.unwrapped.spec.name == "auv"


def test_input_disturbance_enters_after_the_actuator_saturates() -> None:
    # Whatever the list order, a load disturbance is not clipped by the actuator's limit.
    for wrappers in (
        [(ActuatorLimits, {"amplitude": 1.0}), (StepDisturbance, {"size": 0.5, "entry": "input"})],
        [(StepDisturbance, {"size": 0.5, "entry": "input"}), (ActuatorLimits, {"amplitude": 1.0})],
    ):
        recorder = Recorder(make_plant("nmp"))
        plant = compose(recorder, wrappers)
        plant.advance(5.0, 0.1)
        assert recorder.inputs == [(1.5, 0.1)]


# -- bad values ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "make, field",
    [
        pytest.param(lambda p: InputDelay(p, delay_s=-0.1), "delay", id="negative delay"),
        pytest.param(lambda p: InputDelay(p, delay_s=math.nan), "delay", id="nan delay"),
        pytest.param(lambda p: MeasurementNoise(p, sigma=-0.1), "sigma", id="negative sigma"),
        pytest.param(lambda p: ActuatorLimits(p, rate_per_s=0.0), "rate", id="zero rate"),
        pytest.param(lambda p: ActuatorLimits(p, amplitude=-1.0), "amplitude", id="negative amplitude"),
        pytest.param(lambda p: StepDisturbance(p, size=1.0, entry="sensor"), "entry", id="unknown entry"),
        pytest.param(lambda p: InputDynamics(p, num=(1.0, 0.0, 0.0), den=(1.0, 1.0)), "proper", id="improper Gu"),
    ],
)
def test_bad_values_are_refused_with_a_clear_message(make, field: str) -> None:
    with pytest.raises(ValueError, match=field):
        make(make_plant("nmp"))
