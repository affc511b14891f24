"""The stable-baselines3 models cfdeploy trains: the algorithms with split actor and critic rates, a new model
on the study's settings, a saved one to go on from, and the environments they learn on.

stable-baselines3 has one learning rate per algorithm; the split actor/critic
rates are set on the optimizers here (and recorded). torch and
stable-baselines3 (the train extra) are imported inside these functions.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cfdeploy.runtime.errors import BadInput
from cfdeploy.training.settings import ALGORITHMS, TrainSettings

_CLASSES: dict[str, type] = {}


def algorithm_class(algo: str) -> type:
    """The stable-baselines3 class cfdeploy trains ``algo`` with: actor and critic at their own rates.

    stable-baselines3 has one learning rate per algorithm; these subclasses
    keep the two rates of docs/study.md (class attributes ``actor_lr`` and
    ``critic_lr``, saved with the model). ``algorithm_class("ppo").load(zip)``
    loads what ``train`` saved.
    """
    if algo in _CLASSES:
        return _CLASSES[algo]
    import torch
    from stable_baselines3 import DDPG, PPO, TD3
    from stable_baselines3.common.utils import update_learning_rate

    if algo in ("td3", "ddpg"):
        base = TD3 if algo == "td3" else DDPG

        class SplitLR(base):  # type: ignore[misc, valid-type]
            actor_lr = 1e-4
            critic_lr = 1e-3

            actor_hold_steps = 0  # a warm start's first steps: the actor held while the critic learns

            def _update_learning_rate(self, optimizers):  # stable-baselines3 hook
                rate = 0.0 if self.num_timesteps < self.actor_hold_steps else self.actor_lr
                self.logger.record("train/actor_lr", rate)
                update_learning_rate(self.actor.optimizer, rate)
                update_learning_rate(self.critic.optimizer, self.critic_lr)

        cls: type = SplitLR
    elif algo == "ppo":

        class SplitPPO(PPO):
            actor_lr = 1e-4
            critic_lr = 1e-3

            def _setup_model(self) -> None:
                super()._setup_model()
                policy = self.policy
                value_params = list(policy.mlp_extractor.value_net.parameters()) + list(policy.value_net.parameters())
                value_ids = {id(p) for p in value_params}
                actor_params = [p for p in policy.parameters() if id(p) not in value_ids]
                policy.optimizer = torch.optim.Adam(
                    [{"params": actor_params, "lr": self.actor_lr}, {"params": value_params, "lr": self.critic_lr}], eps=1e-5
                )

            actor_hold_steps = 0

            def _update_learning_rate(self, optimizers):
                groups = self.policy.optimizer.param_groups
                groups[0]["lr"] = 0.0 if self.num_timesteps < self.actor_hold_steps else self.actor_lr
                groups[1]["lr"] = self.critic_lr

        cls = SplitPPO
    else:
        raise BadInput(f"unknown algorithm {algo!r}; choose one of {', '.join(ALGORITHMS)}")
    cls.__name__ = cls.__qualname__ = {"td3": "TD3", "ddpg": "DDPG", "ppo": "PPO"}[algo]
    _CLASSES[algo] = cls
    return cls

def new_model(settings: TrainSettings, env):
    import torch
    from stable_baselines3.common.noise import NormalActionNoise, OrnsteinUhlenbeckActionNoise

    low, high = env.action_space.low, env.action_space.high
    sigma = settings.exploration_sigma * (high - low) / 2.0
    if settings.exploration_std is not None:
        sigma = np.full_like(sigma, settings.exploration_std)
    net = list(settings.hidden)
    common = dict(gamma=settings.gamma, seed=settings.seed, verbose=0, device="cpu")
    cls = algorithm_class(settings.algo)
    cls.actor_lr, cls.critic_lr = settings.actor_lr, settings.critic_lr
    if settings.algo in ("ddpg", "td3"):
        noise = (OrnsteinUhlenbeckActionNoise if settings.algo == "ddpg" else NormalActionNoise)(np.zeros(1), sigma)
        if settings.n_envs > 1:
            from stable_baselines3.common.noise import VectorizedActionNoise

            noise = VectorizedActionNoise(noise, settings.n_envs)
        kwargs = dict(
            learning_rate=settings.actor_lr, buffer_size=settings.buffer_size, batch_size=settings.resolved_batch(),
            tau=settings.tau, learning_starts=settings.learning_starts, action_noise=noise,
            policy_kwargs=dict(net_arch=net, activation_fn=torch.nn.ReLU),
        )
        kwargs.update(train_freq=(settings.train_freq, "step"), gradient_steps=settings.gradient_steps)
        if settings.algo == "td3":
            kwargs.update(policy_delay=2, target_policy_noise=settings.policy_noise, target_noise_clip=settings.noise_clip)
        return cls("MlpPolicy", env, **kwargs, **common)
    return cls(
        "MlpPolicy", env, learning_rate=settings.actor_lr, n_steps=max(1, settings.ppo_n_steps // settings.n_envs), batch_size=settings.resolved_batch(),
        clip_range=settings.ppo_clip,
        policy_kwargs=dict(net_arch=dict(pi=net, vf=net), activation_fn=torch.nn.ReLU, **_ppo_std(settings, low, high)),
        **common,
    )

def training_env(settings: TrainSettings, env_options):
    """``n_envs`` monitored environments side by side (stable-baselines3's DummyVecEnv), seeded seed, seed + 1, ..."""
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv

    from cfdeploy.training.envs import PlantEnv

    env = DummyVecEnv([lambda: Monitor(PlantEnv(settings.plant, env_options)) for _ in range(settings.n_envs)])
    env.seed(settings.seed)
    env.action_space.seed(settings.seed)
    return env

def _ppo_std(settings: TrainSettings, low, high) -> dict[str, float]:
    """PPO's initial log std where the settings give one: SB3's std of 1 is 5 times the Crazyflie's whole thrust range."""
    if settings.ppo_initial_std is None:
        return {}
    return {"log_std_init": float(np.log(settings.ppo_initial_std * float(high[0] - low[0]) / 2.0))}

def continued_model(settings: TrainSettings, env, zip_path: Path):
    """The saved model at ``zip_path``, set to go on training on ``env`` at this training's rates."""
    if not zip_path.is_file():
        raise BadInput(f"--init: no saved training at {zip_path}")
    cls = algorithm_class(settings.algo)
    cls.actor_lr, cls.critic_lr = settings.actor_lr, settings.critic_lr
    try:
        model = cls.load(str(zip_path), env=env, device="cpu")
    except Exception as exc:  # a zip that stable-baselines3 cannot read: corrupt, or another algorithm's
        raise BadInput(f"--init: stable-baselines3 cannot load {zip_path} as {settings.algo} ({exc.__class__.__name__}: {exc})") from None
    model.actor_lr, model.critic_lr = settings.actor_lr, settings.critic_lr
    return model
