"""Warm start from the LQI: the actor first imitates the baseline, the critic learns before the actor moves.

A policy trained from scratch on the study's cost explores its way to a
controller, and on the Crazyflie what it finds is high-gain and fragile
(bang-bang thrust, overshoot on a vehicle with more lag than it trained on),
although the cost's own optimum on the linear model is the LQI. A warm start
begins the training where the baseline is and lets the algorithm improve on
it, on the environment it trains on (the realistic vehicle, say), with the
same cost:

1. **Demonstrations.** The LQI flies ``episodes`` episodes of the training
   environment (its randomised vehicles and references), each with Gaussian
   noise of up to ``noise`` x half the action range added to the command it
   sends, so the data also covers states the clean LQI would not visit. Each
   transition is labelled with the LQI's clean command.
2. **Behaviour cloning.** The actor (TD3, DDPG: the deterministic tanh actor,
   its target copied from it; PPO: the Gaussian's mean) is fitted to the
   labels by least squares.
3. **The critic first.** TD3 and DDPG start with the demonstrations in their
   replay buffer and no random warm-up; PPO's value function is fitted to the
   demonstrations' discounted returns. For the first ``hold_steps`` steps of
   the training the actor's learning rate is 0, so the actor does not follow
   a critic that has not learnt yet (Adam at rate 0 leaves the weights as they
   are).

TD-MPC2 (:mod:`cfdeploy.training.tdmpc2.train`): the demonstrations are its
seed data instead of random actions; its first ``fit_steps`` model updates
are on them, with the policy prior cloned to the labels instead of
maximising Q, so that the world model, the reward and the Q-ensemble learn
the LQI's data while the prior becomes the LQI; the planner acts from the
first step, and for its first ``hold_steps`` steps the prior is still cloned.

Then the training goes on as it would (its own exploration, cost and
checkpoints). The exported policy is the network, not the LQI: where the
algorithm moves away from the baseline, the checkpoints show whether that is
better (``--select-by``; the warm start itself is measured as step 0 and
recorded, and so is every checkpoint within the hold, but none of them is a
candidate for export: their actor is the clone, untrained).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from cfdeploy.controllers.lqi import design_lqi
from cfdeploy.runtime.errors import BadInput
from sim.plants import make_plant
from sim.plants.crazyflie import FLIGHT_Q, FLIGHT_R

CONTROLLERS = ("lqi",)


@dataclass(frozen=True)
class WarmStart:
    """What ``cfdeploy train --warm-start lqi`` does before the training proper."""

    controller: str = "lqi"
    episodes: int = 40  # demonstration episodes of the training environment
    noise: float = 0.3  # the largest exploration std of a demonstration, fraction of half the action range
    fit_steps: int = 4000  # gradient steps of the behaviour cloning (batches of 256)
    hold_steps: int = 3000  # agent steps of the training with the actor held (TD-MPC2: the prior cloned) while the critic learns

    def check(self, algo: str) -> None:
        if self.controller not in CONTROLLERS:
            raise BadInput(f"--warm-start: unknown controller {self.controller!r}; choose one of {', '.join(CONTROLLERS)}")
        if algo not in ("td3", "ddpg", "ppo", "tdmpc2"):
            raise BadInput(f"--warm-start: no warm start for {algo!r}; DDPG, TD3, PPO and TD-MPC2 have one")
        for name, value in (("episodes", self.episodes), ("fit_steps", self.fit_steps)):
            if value < 1:
                raise BadInput(f"--warm-start: {name} must be at least 1, not {value}")
        if self.hold_steps < 0 or not self.noise >= 0:
            raise BadInput("--warm-start: the hold and the noise cannot be negative")


@dataclass
class Demonstrations:
    obs: np.ndarray  # scaled observations, as the networks see them
    label: np.ndarray  # the LQI's clean command, physical units
    sent: np.ndarray  # the command sent (with the exploration noise), physical units
    reward: np.ndarray
    next_obs: np.ndarray
    returns: np.ndarray  # discounted reward-to-go within the episode (PPO's value targets)
    episode: np.ndarray  # which demonstration episode each transition is of


def lqi_gains(plant: str, obs_names: list[str]) -> np.ndarray:
    """The plant's LQI as a row of gains over the learned controllers' observation (0 where the LQI does not look)."""
    if plant == "crazyflie":
        # The flight LQI: the study's weights' LQI has a delay margin of 40 ms and diverges under the training's
        # action repeat and input delay; the flight weights' flies them (and is the LQI the vehicle flies).
        lqi = design_lqi(make_plant(plant), list(FLIGHT_Q), FLIGHT_R, weights="flight")
    else:
        lqi = design_lqi(make_plant(plant))
    gains = np.zeros(len(obs_names))
    for spec, gain in zip(lqi.card.observations, lqi.linear_gain()):
        gains[obs_names.index(spec.name)] = gain
    return gains


def demonstrations(env, warm: WarmStart, gamma: float, seed: int) -> Demonstrations:
    """The LQI flown on ``env`` (a ``PlantEnv``) for ``warm.episodes`` episodes, with its commands as labels."""
    rng = np.random.default_rng(seed)
    gains = lqi_gains(env.plant_name, [o.name for o in env.obs_spec])
    low, high = env.plant_spec.u_bounds
    half = 0.5 * (high - low)
    rows: dict[str, list] = {k: [] for k in ("obs", "label", "sent", "reward", "next_obs", "returns", "episode")}
    for episode in range(warm.episodes):
        obs, _ = env.reset(seed=int(rng.integers(2**31)))
        sigma = warm.noise * half * (episode % 2) * rng.uniform()  # every other episode clean: the LQI's own states
        rewards = []
        while True:
            label = float(np.clip(gains @ (obs * env.obs_scale), low, high))
            sent = float(np.clip(label + sigma * rng.normal(), low, high))
            next_obs, reward, _, truncated, _ = env.step(np.array([sent], dtype=np.float32))
            for key, value in (("obs", obs), ("label", label), ("sent", sent), ("reward", reward), ("next_obs", next_obs)):
                rows[key].append(value)
            rows["episode"].append(episode)
            rewards.append(float(reward))
            obs = next_obs
            if truncated:
                break
        to_go, running = np.empty(len(rewards)), 0.0
        for i in range(len(rewards) - 1, -1, -1):
            running = rewards[i] + gamma * running
            to_go[i] = running
        rows["returns"].extend(to_go.tolist())
    episodes = np.asarray(rows.pop("episode"), dtype=np.int64)
    return Demonstrations(**{k: np.asarray(v, dtype=np.float32) for k, v in rows.items()}, episode=episodes)


def _fit(parameters, predict, target, steps: int, seed: int, lr: float = 1e-3) -> float:
    """Least squares of ``predict(batch indices)`` against ``target`` by Adam; the last 100 batches' mean loss."""
    import torch

    optimiser = torch.optim.Adam(parameters, lr=lr)
    generator = torch.Generator().manual_seed(seed)
    losses = []
    n = len(target)
    for _ in range(steps):
        index = torch.randint(0, n, (min(256, n),), generator=generator)
        loss = torch.mean((predict(index) - target[index]) ** 2)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        losses.append(float(loss.detach()))
    return float(np.mean(losses[-100:]))


def warm_start(model, env, warm: WarmStart, algo: str, gamma: float, seed: int) -> dict[str, Any]:
    """Fit ``model`` (stable-baselines3, before ``learn``) to the LQI on ``env``'s demonstrations; the card's record."""
    import torch

    demos = demonstrations(env, warm, gamma, seed)
    low, high = env.plant_spec.u_bounds
    half, mid = 0.5 * (high - low), 0.5 * (high + low)
    obs = torch.as_tensor(demos.obs)
    policy = model.policy
    record: dict[str, Any] = {**asdict(warm), "transitions": int(len(demos.obs))}
    if algo in ("td3", "ddpg"):
        target = torch.as_tensor(np.clip((demos.label - mid) / half, -0.995, 0.995)).reshape(-1, 1)
        record["fit_mse"] = _fit(policy.actor.parameters(), lambda i: policy.actor(obs[i]), target, warm.fit_steps, seed)
        policy.actor_target.load_state_dict(policy.actor.state_dict())
        _fill_buffer(model, demos, mid, half)
        model.learning_starts = 0  # the buffer holds the demonstrations: no uniformly random warm-up
    else:
        target = torch.as_tensor(demos.label).reshape(-1, 1)

        def mean(i):
            return policy.get_distribution(obs[i]).distribution.mean

        actor = [p for name, p in policy.named_parameters() if "value" not in name and name != "log_std"]
        record["fit_mse"] = _fit(actor, lambda i: mean(i) / half, target / half, warm.fit_steps, seed)
        returns = torch.as_tensor(demos.returns).reshape(-1, 1)
        value = [p for name, p in policy.named_parameters() if "value" in name]
        record["value_fit_mse"] = _fit(value, lambda i: policy.predict_values(obs[i]), returns, warm.fit_steps, seed + 1)
    model.actor_hold_steps = warm.hold_steps
    record["demonstration_mean_return"] = float(np.sum(demos.reward) / warm.episodes)
    return record


def _fill_buffer(model, demos: Demonstrations, mid: float, half: float) -> None:
    """The demonstrations in TD3's or DDPG's replay buffer (actions in its scaled space; never a terminal state)."""
    buffer = model.replay_buffer
    n_envs = buffer.n_envs
    sent = ((demos.sent - mid) / half).reshape(-1, 1)
    usable = len(demos.obs) - len(demos.obs) % n_envs
    for i in range(0, usable, n_envs):
        j = slice(i, i + n_envs)
        buffer.add(demos.obs[j], demos.next_obs[j], sent[j], demos.reward[j], np.zeros(n_envs), [{} for _ in range(n_envs)])
