"""Gymnasium environments for the four plants, built on the loop's own plant and observation builder.

Each step holds the action for one control period on the same ``sim`` plant
the loop drives, then builds the observation with the same
``ObservationBuilder`` from the same observation spec the model card will
carry, so training, simulation and flight cannot disagree.

Reward: the plant's quadratic cost (its LQI weights, one source of truth),
in deviation coordinates from the equilibrium of the reference,

    r_k = -(x~' Q x~ + R u~^2) dt / step^2,   x~ = [x_p - x_ss(r), integral of e],  u~ = u - u_ss(r),

normalised by the benchmark step so that every plant's returns are of order
one, and capped at 10 per step so a diverging exploration does not swamp the
critic. Optionally (``shaping_discount``, ``cfdeploy train --shaping``) a
potential-based shaping term is added (Ng, Harada and Russell 1999),

    F_k = gamma Phi(s_k+1) - Phi(s_k),   Phi(s) = -x~' P x~ / step^2,

with P the value of the same quadratic cost on the nominal linear model
(the discounted LQI's Riccati solution): it leaves the optimal policy of
the cost unchanged and tells the agent at every step how its action moved
the cost-to-go, where the bare cost says it only through a slowly learnt
critic. An episode ends only by truncation (at its time limit, or early when
the output diverges past the plant's bound): never by termination, because a
time-out is not a terminal state.

Options for what makes a policy survive reality: random piecewise-constant
references (so multi-step tracking is in distribution), a spread of the
initial state, parameter randomisation, measurement noise and input delay.

The Crazyflie can also be trained on the realistic vehicle
(``vehicle="realistic"``: ``sim.plants.realistic_vehicle``, drawn anew each
episode by :mod:`cfdeploy.training.vehicle_randomisation`): the same
interface, observation and cost, on the true z and vz; its own estimator
brings the noise and the delay, so the reduced model's perturbations are not
added. Half of its episodes start on the floor (a take-off, as every flight
begins), half hovering at a height of the reference range.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

from cfdeploy.runtime.observation import ObservationBuilder
from cfdeploy.training.config import TRAINING, observation_scale, observation_spec
from cfdeploy.training.vehicle_randomisation import VEHICLES, VehicleMixture, VehicleRandomisation
from sim.perturbations import InputDelay, MeasurementNoise, compose
from sim.plants import PLANTS, make_plant
from sim.plants.equilibrium import equilibrium

ENV_IDS = {"crazyflie": "cfdeploy/Crazyflie-v0", "nmp": "cfdeploy/NMP-v0", "tms": "cfdeploy/TMS-v0", "auv": "cfdeploy/AUV-v0"}


@dataclass
class EnvOptions:
    """How an environment is randomised; the defaults come from the plant's training facts."""

    random_references: bool = True
    max_reference_changes: int = 2
    initial_spread: float = 0.05  # fraction of the state scale
    randomise_parameters: bool = True
    noise: bool = True
    delay: bool = True
    fixed_reference: float | None = None  # with random_references False: the benchmark step
    shaping_discount: float | None = None  # the agent's discount: add the potential-based shaping term (None: none)
    vehicle: str = "reduced"  # the Crazyflie: "realistic" trains on the realistic vehicle
    calibration: str | list[str | None] | None = None  # its calibration JSON (None: the Crazyflie 2.1+ defaults); a list: a mixture
    # The agent decides every action_repeat control periods and its action is held meanwhile (training only: the
    # exported policy is the same map from observation to command, and the loop runs it every period).
    action_repeat: int = 1
    extra: dict[str, Any] = field(default_factory=dict)


class PlantEnv(gym.Env):
    metadata = {"render_modes": []}

    def __init__(self, plant: str = "crazyflie", options: EnvOptions | None = None, period_s: float | None = None):
        if plant not in PLANTS:
            raise ValueError(f"unknown plant {plant!r}")
        self.plant_name = plant
        self.plant_spec = PLANTS[plant].spec
        self.training = TRAINING[plant]
        self.options = options or EnvOptions()
        self.period_s = period_s or self.plant_spec.period_s
        self.obs_spec = observation_spec(self.plant_spec)
        self.obs_scale = np.asarray(observation_scale(self.plant_spec), dtype=np.float64)
        self.builder = ObservationBuilder(self.obs_spec, "y", self.period_s)
        self.n_steps = int(round(self.training.episode_s / self.period_s))
        low, high = self.plant_spec.u_bounds
        self.action_space = gym.spaces.Box(low=np.float32(low), high=np.float32(high), shape=(1,), dtype=np.float32)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(len(self.obs_spec),), dtype=np.float32)
        Q = np.asarray(self.plant_spec.Q, dtype=float)
        self._Qp, self._Qi, self._R = Q[:-1], float(Q[-1]), float(self.plant_spec.R)
        self._x_ss_unit, self._u_ss_unit = equilibrium(plant, 1.0)  # linear in the reference
        self._reward_norm = self.period_s / self.plant_spec.step_reference**2
        self._states = self.plant_spec.states
        if self.options.action_repeat < 1:
            raise ValueError(f"action_repeat must be at least 1, not {self.options.action_repeat}")
        decision_s = self.period_s * self.options.action_repeat  # the agent's discount is per decision
        self._P = None if self.options.shaping_discount is None else shaping_matrix(plant, self.options.shaping_discount, decision_s)
        self.randomisation = None  # the realistic vehicle's draw (cfdeploy.training.vehicle_randomisation)
        if self.options.vehicle != "reduced":
            self.randomisation = _vehicle_randomisation(plant, self.options)

    # -- episode set-up -----------------------------------------------------
    def _references(self) -> np.ndarray:
        rng = self.np_random
        refs = np.empty(self.n_steps)
        if not self.options.random_references:
            refs[:] = self.plant_spec.step_reference if self.options.fixed_reference is None else self.options.fixed_reference
            return refs
        low, high = self.training.reference_range
        changes = int(rng.integers(0, self.options.max_reference_changes + 1))
        cuts = np.sort(rng.integers(int(0.15 * self.n_steps), int(0.85 * self.n_steps), size=changes))
        starts = [0, *cuts.tolist(), self.n_steps]
        for a, b in zip(starts[:-1], starts[1:]):
            refs[a:b] = rng.uniform(low, high)
        return refs

    def _make_plant(self):
        rng = self.np_random
        if self.randomisation is not None:
            vehicle, drawn = self.randomisation.vehicle(rng, seed=int(rng.integers(2**31)))
            self.episode_info = {"vehicle": drawn, "perturbations": []}
            return vehicle
        scale = {}
        if self.options.randomise_parameters:
            for name, spread in self.training.param_spread.items():
                scale[name] = float(rng.uniform(1.0 - spread, 1.0 + spread))
        wrappers = []
        if self.options.delay and self.training.max_delay_s > 0:
            wrappers.append((InputDelay, {"delay_s": float(rng.uniform(0.0, self.training.max_delay_s))}))
        if self.options.noise and self.training.noise_sigma > 0:
            wrappers.append((MeasurementNoise, {"sigma": self.training.noise_sigma, "seed": int(rng.integers(2**31))}))
        plant = compose(make_plant(self.plant_name, scale=scale), wrappers)
        self.episode_info = {"scale": scale, "perturbations": [w[0].__name__ for w in wrappers]}
        return plant

    def _initial_state(self) -> np.ndarray:
        """The reduced plant's start: a small spread about rest."""
        return self.np_random.normal(0.0, 1.0, size=len(self._states)) * self.options.initial_spread * np.asarray(self.training.state_scale)

    def _vehicle_start(self) -> np.ndarray | None:
        """The realistic vehicle's start: on the floor (None), or hovering at a height of the reference range."""
        rng = self.np_random
        if rng.uniform() < 0.5:
            return None
        low, high = self.training.reference_range
        z0 = float(rng.uniform(low, high))
        vz0 = float(rng.normal(0.0, self.options.initial_spread * self.training.state_scale[1]))
        return np.array([z0, vz0, self.randomisation.calibration.weight_n])

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.plant = self._make_plant()
        if self.randomisation is not None:
            self.plant.reset(self._vehicle_start())
        else:
            self.plant.reset(self._initial_state())
        self.refs = self._references()
        self.k = 0
        self.builder.reset()
        obs = self.builder.build(self.plant.signals(), float(self.refs[0]), 0.0)
        self._phi = self._potential(float(self.refs[0]))
        return self._scaled(obs), {}

    def _potential(self, r: float) -> float:
        """Phi of the present state for reference ``r`` (0 without shaping)."""
        if self._P is None:
            return 0.0
        x = self.plant.unwrapped.x[: len(self._states)] - self._x_ss_unit * r
        xa = np.append(x, self.builder.integral)
        return -float(xa @ self._P @ xa) / self.plant_spec.step_reference**2

    def vehicle_record(self) -> dict:
        """What the card adds of the vehicle trained on: nothing for the plant's own model."""
        return {} if self.randomisation is None else {"vehicle": self.randomisation.describe()}

    def _scaled(self, obs: list[float]) -> np.ndarray:
        return (np.asarray(obs, dtype=np.float64) / self.obs_scale).astype(np.float32)

    def step(self, action):
        """Hold the action for ``action_repeat`` control periods; the reward is the cost summed over them."""
        u = float(np.clip(np.asarray(action, dtype=np.float64).reshape(-1)[0], *self.plant_spec.u_bounds))
        reward, truncated = 0.0, False
        for _ in range(self.options.action_repeat):
            obs, tick_reward, cost, diverged = self._tick(u)
            reward += tick_reward
            truncated = self.k >= self.n_steps or diverged
            if truncated:
                break
        if self._P is not None:
            phi = self._potential(float(self.refs[min(self.k, self.n_steps - 1)]))
            if math.isfinite(phi):
                reward += self.options.shaping_discount * phi - self._phi
            self._phi = phi
        return self._scaled(obs), reward, False, truncated, {"cost": cost}

    def _tick(self, u: float) -> tuple[list[float], float, float, bool]:
        """One control period: the observation after it, its reward and cost, and whether the output diverged."""
        r = float(self.refs[self.k])
        self.plant.advance(u, self.period_s)
        self.k += 1
        t = self.k * self.period_s
        r_next = float(self.refs[min(self.k, self.n_steps - 1)])
        obs = self.builder.build(self.plant.signals(), r_next, t)
        x = self.plant.unwrapped.x[: len(self._states)]  # the realistic vehicle's third state (rotor thrust) has no weight
        x_dev = x - self._x_ss_unit * r
        u_dev = u - self._u_ss_unit * r
        cost = float(self._Qp @ (x_dev * x_dev)) + self._Qi * self.builder.integral**2 + self._R * u_dev**2
        diverged = not math.isfinite(cost) or abs(r - self.plant.output) > self.plant_spec.divergence_bound
        return obs, -min(cost * self._reward_norm, 10.0), cost, diverged


def shaping_matrix(plant: str, discount: float, period_s: float) -> np.ndarray:
    """P of the shaping potential: the discounted LQ value of the plant's cost on its nominal linear model.

    The augmented model is the LQI's (state deviations and the integral of
    r - y); a discount of ``discount`` per period is the rate rho = -ln(discount) / period_s,
    which shifts A by -rho / 2.
    """
    from scipy.linalg import solve_continuous_are

    spec = PLANTS[plant].spec
    model = make_plant(plant).linearize()
    n = model.A.shape[0]
    Aa = np.block([[model.A, np.zeros((n, 1))], [-model.C.reshape(1, -1), np.zeros((1, 1))]])
    Ba = np.append(model.B, 0.0).reshape(-1, 1)
    rho = -math.log(discount) / period_s
    return solve_continuous_are(Aa - 0.5 * rho * np.eye(n + 1), Ba, np.diag(spec.Q), np.array([[spec.R]]))


def _vehicle_randomisation(plant: str, options: EnvOptions):
    if options.vehicle not in VEHICLES:
        raise ValueError(f"unknown vehicle {options.vehicle!r}; choose one of {', '.join(VEHICLES)}")
    if plant != "crazyflie":
        raise ValueError(f"--vehicle realistic is the Crazyflie's; the {plant} plant has one model")
    if isinstance(options.calibration, (list, tuple)):
        return VehicleMixture.from_files(list(options.calibration), randomise=options.randomise_parameters)
    return VehicleRandomisation.from_file(options.calibration, randomise=options.randomise_parameters)


def register_envs() -> None:
    for plant, env_id in ENV_IDS.items():
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=PlantEnv, kwargs={"plant": plant})


register_envs()
