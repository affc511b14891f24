"""TD-MPC2's agent: the world model, its optimisers, acting by planning, and one update from a batch.

One update, as published: TD targets ``r + gamma * min(Q_i, Q_j)(z', pi(z'))``
from the slowly updated target Q-ensemble (two heads drawn at random); a
latent rollout with consistency to the encoded next observations; the reward
and the Q-ensemble regressed on two-hot targets; the policy prior trained to
maximise Q scaled by its running 5-95 % range, with a small entropy bonus;
then the target ensemble moves towards the ensemble by ``tau``.

A warm start (``cfdeploy train --warm-start lqi``) replaces the prior's step
by behaviour cloning (``update(..., clone=labels)``): the prior's mean action
on the detached encoded observations fitted to a controller's commands by
least squares, while the model, the reward and the Q-ensemble learn as
published.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from cfdeploy.training.tdmpc2.config import TdMpc2Sizes, TdMpc2Training
from cfdeploy.training.tdmpc2.planner import Planner, noise_shapes
from cfdeploy.training.tdmpc2.two_hot import soft_ce
from cfdeploy.training.tdmpc2.world_model import WorldModel


class RunningScale(nn.Module):
    """The 5-95 % percentile range of Q, tracked with an exponential average (the policy loss's scale)."""

    def __init__(self, tau: float):
        super().__init__()
        self.tau = tau
        self.register_buffer("value", torch.ones(1))

    @torch.no_grad()
    def update(self, q: torch.Tensor) -> None:
        flat = q.detach().reshape(-1)
        spread = torch.quantile(flat, 0.95) - torch.quantile(flat, 0.05)
        self.value.lerp_(spread.reshape(1), self.tau)

    def __call__(self, q: torch.Tensor) -> torch.Tensor:
        return q / torch.clamp(self.value, min=1.0)


class Agent:
    """The world model, its optimisers and one update from a batch of sub-trajectories.

    Parameters
    ----------
    obs_dim, action_dim : int
        Sizes of the scaled observation and of the normalised action.
    sizes : TdMpc2Sizes
        The model's and the planner's sizes.
    opt : TdMpc2Training
        The optimisation's settings (a checkpoint keeps both records, ``sizes`` and ``opt``).

    Notes
    -----
    The planner's noise and the exploration noise of :meth:`act` come from
    ``self.generator``, seeded by :meth:`seed`. The update's draws are where
    they have always been (moving them would change every training): the
    policy noise of the TD target and of the prior's loss, and dropout, from
    torch's global generator (:meth:`seed` seeds it too); the pair of target
    heads from numpy's global generator.
    """

    def __init__(self, obs_dim: int, action_dim: int, sizes: TdMpc2Sizes, opt: TdMpc2Training):
        self.sizes, self.opt = sizes, opt
        self.model = WorldModel(obs_dim, action_dim, sizes, dropout=opt.dropout)
        self.planner = Planner(self.model, opt.discount)
        m = self.model
        self.optim = torch.optim.Adam([
            {"params": m.encoder.parameters(), "lr": opt.lr * opt.enc_lr_scale},
            {"params": m.dynamics.parameters()}, {"params": m.reward.parameters()}, {"params": m.qs.parameters()},
        ], lr=opt.lr)
        self.pi_optim = torch.optim.Adam(m.pi.parameters(), lr=opt.lr, eps=1e-5)
        self.scale = RunningScale(opt.tau)
        self.rho = torch.tensor([opt.rho**t for t in range(sizes.horizon)]).reshape(-1, 1, 1)
        self.prev_mean = torch.zeros(sizes.horizon, action_dim)
        self.generator = torch.Generator().manual_seed(0)
        self.action_dim = action_dim

    def seed(self, seed: int) -> None:
        torch.manual_seed(seed)
        self.generator.manual_seed(seed)

    # -- acting ------------------------------------------------------------------------------------
    def noise(self) -> dict[str, torch.Tensor]:
        """One planning step's random draws (:func:`noise_shapes`), from ``self.generator``."""
        g = self.generator
        out = {}
        for name, shape in noise_shapes(self.sizes, self.action_dim).items():
            if name == "gumbel":
                u = torch.rand(shape, generator=g).clamp(1e-10, 1.0 - 1e-7)
                out[name] = -torch.log(-torch.log(u))
            else:
                out[name] = torch.randn(shape, generator=g)
        return out

    @torch.no_grad()
    def act(self, obs: np.ndarray, first: bool, explore: bool) -> np.ndarray:
        """Plan from a scaled observation; exploration adds the plan's first-step std of Gaussian noise."""
        self.model.eval()
        if first:
            self.prev_mean.zero_()
        noise = self.noise()
        obs_t = torch.as_tensor(obs, dtype=torch.float32).reshape(1, -1)
        action, mean = self.planner(obs_t, self.prev_mean, noise["pi_eps"], noise["eps"], noise["term_eps"], noise["gumbel"])
        self.prev_mean = mean
        if explore:
            action = torch.clamp(action + 0.1 * torch.randn(action.shape, generator=self.generator), -1.0, 1.0)
        self.model.train()
        return action.reshape(-1).numpy()

    # -- learning ----------------------------------------------------------------------------------
    def update(self, obs: torch.Tensor, action: torch.Tensor, reward: torch.Tensor,
               clone: torch.Tensor | None = None) -> dict[str, float]:
        """One update of the model, the policy prior and the target Q-ensemble.

        Parameters
        ----------
        obs : torch.Tensor
            (H+1, B, obs_dim) scaled observations.
        action : torch.Tensor
            (H, B, action_dim) actions in [-1, 1].
        reward : torch.Tensor
            (H, B, 1) rewards.
        clone : torch.Tensor, optional
            (H+1, B, action_dim) commands in [-1, 1] for the observations
            ``obs``: the prior is then cloned to them (:meth:`_clone_step`)
            instead of maximising Q, and the loss is ``clone`` (the mean
            squared error, normalised actions) instead of ``pi``.

        Returns
        -------
        dict
            The losses (consistency and reward per step, value per step and
            head, the prior's), the model's gradient norm before clipping and
            the Q scale.
        """
        H, num_q = action.shape[0], self.sizes.num_q
        next_z, td_target = self._td_target(obs[1:], reward)
        zs, consistency = self._latent_rollout(obs[0], action, next_z)
        reward_loss, value_loss = self._prediction_losses(zs[:-1], action, reward, td_target)
        grad_norm = self._model_step(consistency, reward_loss, value_loss, H)
        if clone is None:
            prior_name, pi_loss = "pi", self._policy_step(torch.stack(zs, 0).detach())
        else:  # the encoded observations themselves (z_0 and the encoded next observations), not the rollout
            prior_name, pi_loss = "clone", self._clone_step(torch.cat([zs[0].unsqueeze(0), next_z], 0).detach(), clone)
        self.model.soft_update(self.opt.tau)
        return {"consistency": float(consistency.detach()) / H, "reward": float(reward_loss.detach()) / H,
                "value": float(value_loss.detach()) / (H * num_q), prior_name: float(pi_loss.detach()),
                "grad_norm": float(grad_norm), "q_scale": float(self.scale.value)}

    @torch.no_grad()
    def _td_target(self, next_obs: torch.Tensor, reward: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The encoded next observations (H, B, L) and the TD targets (H, B, 1), from two target heads drawn at random."""
        m = self.model
        H, B = reward.shape[0], reward.shape[1]
        next_z = m.encode(next_obs)
        flat = next_z.reshape(H * B, -1)
        _, a_next, _ = m.policy(flat, torch.randn(H * B, self.action_dim))
        heads = tuple(np.random.choice(self.sizes.num_q, 2, replace=False).tolist())
        q_next = m.q_value(flat, a_next, heads, target=True, reduce="min").reshape(H, B, 1)
        return next_z, reward + self.opt.discount * q_next

    def _latent_rollout(self, obs0: torch.Tensor, action: torch.Tensor, next_z: torch.Tensor) -> tuple[list[torch.Tensor], torch.Tensor]:
        """The latent states z_0..z_H from the first observation, and their consistency loss to ``next_z``."""
        m = self.model
        z = m.encode(obs0)
        zs = [z]
        consistency = torch.zeros(())
        for t in range(action.shape[0]):
            z = m.next(z, action[t])
            consistency = consistency + self.opt.rho**t * F.mse_loss(z, next_z[t])
            zs.append(z)
        return zs, consistency

    def _prediction_losses(self, zs: list[torch.Tensor], action: torch.Tensor, reward: torch.Tensor,
                           td_target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The reward loss and the value loss (summed over the heads), cross-entropies weighted by rho^t."""
        m, s = self.model, self.sizes
        H, B = action.shape[0], action.shape[1]
        _zs = torch.stack(zs, 0)  # (H, B, L)
        za_flat, a_flat = _zs.reshape(H * B, -1), action.reshape(H * B, -1)
        reward_logits = m.reward_logits(za_flat, a_flat)
        q_logits = m.q_logits(za_flat, a_flat)
        rho = self.rho.reshape(H, 1, 1)
        reward_loss = (soft_ce(reward_logits, reward.reshape(H * B, 1), s).reshape(H, B, 1) * rho).mean(dim=(1, 2)).sum()
        target_flat = td_target.reshape(H * B, 1)
        value_loss = sum((soft_ce(q_logits[i], target_flat, s).reshape(H, B, 1) * rho).mean(dim=(1, 2)).sum() for i in range(s.num_q))
        return reward_loss, value_loss

    def _model_step(self, consistency: torch.Tensor, reward_loss: torch.Tensor, value_loss: torch.Tensor, H: int) -> torch.Tensor:
        """One optimiser step of the encoder, dynamics, reward and Q-ensemble; returns the gradient norm before clipping."""
        o = self.opt
        loss = (o.consistency_coef * consistency / H + o.reward_coef * reward_loss / H + o.value_coef * value_loss / (H * self.sizes.num_q))
        self.optim.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_([p for g in self.optim.param_groups for p in g["params"]], o.grad_clip_norm)
        self.optim.step()
        return grad_norm

    def _policy_step(self, zd: torch.Tensor) -> torch.Tensor:
        """The policy prior: maximise scaled Q on the (detached) latent rollout (H+1, B, L), plus a little entropy."""
        m, s, o = self.model, self.sizes, self.opt
        H, B = zd.shape[0] - 1, zd.shape[1]
        flat = zd.reshape(-1, zd.shape[-1])
        _, a, log_prob = m.policy(flat, torch.randn(flat.shape[0], self.action_dim))
        q = m.q_value(flat, a, tuple(range(min(2, s.num_q)))).reshape(H + 1, B, 1)
        self.scale.update(q[0])
        q = self.scale(q)
        rho_pi = torch.tensor([o.rho**t for t in range(H + 1)]).reshape(-1, 1)
        pi_loss = (((o.entropy_coef * log_prob.reshape(H + 1, B, 1) - q).mean(dim=(1, 2))) * rho_pi.reshape(-1)).mean()
        self.pi_optim.zero_grad(set_to_none=True)
        pi_loss.backward()
        torch.nn.utils.clip_grad_norm_(m.pi.parameters(), o.grad_clip_norm)
        self.pi_optim.step()
        for p in m.qs.parameters():  # the policy step must not move the critics
            p.grad = None
        return pi_loss

    def _clone_step(self, zd: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """The policy prior cloned: its mean action on the (detached) latents (H+1, B, L) fitted to ``target`` by least squares."""
        m = self.model
        flat = zd.reshape(-1, zd.shape[-1])
        mean, _, _ = m.policy(flat, torch.zeros(flat.shape[0], self.action_dim))
        loss = F.mse_loss(mean, target.reshape(mean.shape))
        self.pi_optim.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(m.pi.parameters(), self.opt.grad_clip_norm)
        self.pi_optim.step()
        return loss
