"""TD-MPC2's world model: encoder, latent dynamics, reward, policy prior and the Q-ensemble with its target copy.

:class:`PhysicalPrior` is the policy prior as the exported ``tdmpc2.onnx``
computes it: physical observation in, physical command out.
"""

from __future__ import annotations

import copy
import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from cfdeploy.training.tdmpc2.config import TdMpc2Sizes
from cfdeploy.training.tdmpc2.layers import PhysicalUnits, QEnsemble, SimNorm, mlp
from cfdeploy.training.tdmpc2.two_hot import bin_values, two_hot_inv


class WorldModel(nn.Module):
    """Encoder, latent dynamics, reward, policy prior and the Q-ensemble with its target copy.

    Observations come in scaled (order one); actions are normalised to [-1, 1].
    """

    def __init__(self, obs_dim: int, action_dim: int, sizes: TdMpc2Sizes, dropout: float = 0.01):
        super().__init__()
        s = sizes
        self.sizes = s
        self.action_dim = action_dim
        self.encoder = mlp(obs_dim, s.hidden_dim, s.latent_dim, out_act=SimNorm(s.simnorm_dim))
        self.dynamics = mlp(s.latent_dim + action_dim, s.hidden_dim, s.latent_dim, out_act=SimNorm(s.simnorm_dim))
        self.reward = mlp(s.latent_dim + action_dim, s.hidden_dim, s.num_bins)
        self.pi = mlp(s.latent_dim, s.hidden_dim, 2 * action_dim)
        self.qs = QEnsemble(s.num_q, s.latent_dim + action_dim, s.hidden_dim, s.num_bins, dropout=dropout)
        self.target_qs = QEnsemble(s.num_q, s.latent_dim + action_dim, s.hidden_dim, s.num_bins, dropout=dropout)
        # Zero-initialised reward output, as in the paper (the Q heads' are zero already): estimates start at 0.
        nn.init.zeros_(self.reward[-1].weight)
        nn.init.zeros_(self.reward[-1].bias)
        self.target_qs.load_state_dict(self.qs.state_dict())
        for p in self.target_qs.parameters():
            p.requires_grad_(False)
        self.register_buffer("bins", bin_values(s))

    def encode(self, obs: torch.Tensor) -> torch.Tensor:
        return self.encoder(obs)

    def next(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return self.dynamics(torch.cat([z, a], dim=-1))

    def reward_logits(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return self.reward(torch.cat([z, a], dim=-1))

    def policy(self, z: torch.Tensor, eps: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(mean action, sampled action, log-probability), squashed by tanh; ``eps`` is standard normal noise."""
        s = self.sizes
        mu, log_std = self.pi(z).chunk(2, dim=-1)
        log_std = s.log_std_min + 0.5 * (s.log_std_max - s.log_std_min) * (torch.tanh(log_std) + 1.0)
        pre = mu + eps * torch.exp(log_std)
        log_prob = (-0.5 * eps.pow(2) - log_std - 0.5 * math.log(2 * math.pi)).sum(-1, keepdim=True)
        action = torch.tanh(pre)
        log_prob = log_prob - torch.log(F.relu(1.0 - action.pow(2)) + 1e-6).sum(-1, keepdim=True)
        return torch.tanh(mu), action, log_prob

    def q_logits(self, z: torch.Tensor, a: torch.Tensor, target: bool = False) -> torch.Tensor:
        """(num_q, N, num_bins) logits of every head."""
        return (self.target_qs if target else self.qs)(torch.cat([z, a], dim=-1))

    def q_value(self, z: torch.Tensor, a: torch.Tensor, heads: tuple[int, ...], target: bool = False, reduce: str = "avg") -> torch.Tensor:
        """(N, 1): the average (or the minimum) of the chosen heads' values."""
        values = two_hot_inv((self.target_qs if target else self.qs)(torch.cat([z, a], dim=-1), heads), self.bins)
        return values.min(0).values if reduce == "min" else values.mean(0)

    @torch.no_grad()
    def soft_update(self, tau: float) -> None:
        for p, tp in zip(self.qs.parameters(), self.target_qs.parameters()):
            tp.lerp_(p, tau)


class PhysicalPrior(PhysicalUnits):
    """The policy prior's mean in physical units: the module exported as ``tdmpc2.onnx``.

    ``wide``: computing in float64 from the float32 quotient on (on a copy of
    the weights), the prior's graph when float32 misses the parity gate by
    rounding alone (see :mod:`cfdeploy.training.export`).
    """

    def __init__(self, model: WorldModel, obs_scale: np.ndarray, low: float, high: float, wide: bool = False) -> None:
        super().__init__(obs_scale, low, high)
        self.wide = wide
        self.model = copy.deepcopy(model).to(torch.float64) if wide else model
        if wide:
            self.low, self.high = self.low.to(torch.float64), self.high.to(torch.float64)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        x = obs / self.scale
        z = self.model.encode(x.to(torch.float64) if self.wide else x)
        mean, _, _ = self.model.policy(z, torch.zeros(z.shape[0], 1, dtype=z.dtype))
        return self.unscale(mean)
