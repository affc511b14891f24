"""What a stable-baselines3 or TD-MPC2 training is asked to do: its settings, their checks, and the ``--fast`` preset.

Defaults are the study's settings (docs/study.md): 200k steps, batch 256 (PPO
64), discount 0.99, tau 0.005, actor/critic learning rates 1e-4/1e-3, [64, 64]
ReLU networks with a tanh output, OU noise for DDPG, Gaussian for TD3 with
policy noise 0.2, clip 0.5 and delay 2, a 100k buffer, PPO clip 0.2.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

from cfdeploy.runtime.errors import BadInput
from cfdeploy.training.config import TRAINING
from sim.plants import PLANTS

ALGORITHMS = ("ddpg", "td3", "ppo", "tdmpc2")  # tdmpc2: cfdeploy.training.tdmpc2.train


@dataclass
class TrainSettings:
    plant: str
    algo: str
    steps: int = 200_000
    seed: int = 0
    gamma: float = 0.99
    tau: float = 0.005
    actor_lr: float = 1e-4
    critic_lr: float = 1e-3
    batch_size: int | None = None  # 256, PPO 64
    buffer_size: int = 100_000
    learning_starts: int = 1000
    hidden: tuple[int, ...] = (64, 64)
    exploration_sigma: float = 0.1  # fraction of the action range
    # stable-baselines3 adds the noise in its scaled action space [-1, 1], so exploration_sigma x half the range is
    # exploration_sigma only where the range is +-1 (the Crazyflie's +-0.2 N gets 1 %): exploration_std, where given,
    # is the std as a fraction of half the range, in that scaled space (what it says, whatever the range).
    exploration_std: float | None = None
    policy_noise: float = 0.2
    noise_clip: float = 0.5
    ppo_clip: float = 0.2
    ppo_n_steps: int = 2048
    ppo_initial_std: float | None = None  # PPO's initial action std, fraction of half the action range (None: 1, SB3's)
    # Speed (docs/training.md): environments stepped side by side, and for TD3/DDPG how often the agent learns.
    # n_envs environments give n_envs transitions per collection step; every train_freq collection steps the
    # agent takes gradient_steps gradient steps (stable-baselines3's own two knobs). The study's setting is
    # n_envs 1, train_freq 1, gradient_steps 1: one gradient step per environment step.
    n_envs: int = 1
    train_freq: int = 1
    gradient_steps: int = 1
    env: dict[str, Any] = field(default_factory=dict)
    # Begin where the LQI is (cfdeploy.training.warm_start.WarmStart's fields; None: from scratch, as the study).
    warm_start: dict[str, Any] | None = None

    def resolved_batch(self) -> int:
        return self.batch_size or (64 if self.algo == "ppo" else 256)

    def check(self) -> None:
        """BadInput for settings that cannot train, before anything is written."""
        if self.plant not in TRAINING:
            raise BadInput(f"unknown plant {self.plant!r}; choose one of {', '.join(TRAINING)}")
        if self.algo not in ALGORITHMS:
            raise BadInput(f"unknown algorithm {self.algo!r}; choose one of {', '.join(ALGORITHMS)}")
        if self.steps < 1:
            raise BadInput("--steps must be at least 1")
        for option, value in (("--envs", self.n_envs), ("--train-freq", self.train_freq), ("--gradient-steps", self.gradient_steps)):
            if value < 1:
                raise BadInput(f"{option} must be at least 1, not {value}")
        if self.algo == "tdmpc2" and (self.n_envs, self.train_freq, self.gradient_steps) != (1, 1, 1):
            raise BadInput("--envs, --train-freq and --gradient-steps are stable-baselines3's (DDPG, TD3, PPO); TD-MPC2 has its own loop")


@dataclass(frozen=True)
class FastPreset:
    """``cfdeploy train --fast``: the settings that train in minutes what the study's take tens of minutes for.

    Within the study's cost and networks, five changes (docs/training.md): the agent decides every
    ``decision_s`` (a whole number of control periods, its action held between; the exported policy still
    runs every period), the potential-based shaping of the same cost (``--shaping``), and exploration wide enough to
    find the thrust that holds a height (TD3, DDPG; PPO's initial std likewise); and TD3 and DDPG take a
    gradient step every second decision. Fewer decisions, each worth more, so ``steps`` agent steps
    (``action_repeat`` times as many control periods). What the settings already say wins over the preset.
    """

    steps: int = 30_000
    decision_s: float = 0.04  # the agent's decision period: 4 of the Crazyflie's 10 ms periods, 1 of the others' 100 ms
    exploration_std: float = 0.3
    ppo_initial_std: float = 0.3
    train_freq: int = 2  # TD3, DDPG: a gradient step every second decision

    def action_repeat(self, plant: str) -> int:
        if plant not in PLANTS:
            raise BadInput(f"unknown plant {plant!r}; choose one of {', '.join(PLANTS)}")
        return max(1, round(self.decision_s / PLANTS[plant].spec.period_s))

    def apply(self, settings: TrainSettings, steps: int | None = None) -> TrainSettings:
        """``settings`` with the preset's; ``steps`` given by the user wins over the preset's."""
        env = {"action_repeat": self.action_repeat(settings.plant), "shaping_discount": settings.gamma, **settings.env}
        changes: dict[str, Any] = {"env": env, "steps": steps or self.steps}
        if settings.algo in ("td3", "ddpg"):
            if settings.exploration_std is None:
                changes["exploration_std"] = self.exploration_std
            if settings.train_freq == 1:
                changes["train_freq"] = self.train_freq
        if settings.algo == "ppo" and settings.ppo_initial_std is None:
            changes["ppo_initial_std"] = self.ppo_initial_std
        return replace(settings, **changes)


FAST = FastPreset()
