"""TD-MPC2 (Hansen, Su, Wang, 2024), written from the paper for the CPU and these small plants.

The parts, as published:

- an encoder to a latent state normalised by **SimNorm** (softmax over groups
  of ``simnorm_dim`` entries: each group is a point on a simplex);
- latent **dynamics** ``z' = d(z, a)`` (SimNorm again), a **reward** head and
  an **ensemble of Q-functions**, both regressing in **symlog space with
  discrete two-hot targets** (cross-entropy over ``num_bins`` bins);
- a **policy prior** (a squashed Gaussian, trained to maximise Q scaled by a
  running 5-95 % percentile range, with a small entropy bonus);
- **TD targets** ``r + gamma * min(Q_i, Q_j)(z', pi(z'))`` from a slowly
  updated target Q-ensemble (two heads drawn at random);
- the **MPPI planner**: trajectories from the policy prior mixed with
  Gaussian samples around a mean warm-started from the previous plan, scored
  by the model's return plus the terminal Q, the elites refitted with
  temperature weights, and the action drawn from the elites by their scores.

Every network is LayerNorm + Mish (the paper's NormedLinear). What differs
from the paper, and why, is stated in :data:`SIZES_WHY` and goes into each
model card. The planner (:class:`Planner`) takes every random draw as an
input, so the same module trains (torch noise) and exports (noise from the
runtime's seeded generator), and the ONNX graph can be checked against it
on the same numbers.
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn


@dataclass(frozen=True)
class TdMpc2Sizes:
    """The model's and the planner's sizes (paper defaults in the comments)."""

    latent_dim: int = 32  # 512
    hidden_dim: int = 64  # 512 (mlp_dim), 256 (enc_dim)
    simnorm_dim: int = 8  # 8
    num_q: int = 5  # 5
    num_bins: int = 101  # 101
    vmin: float = -10.0  # -10 (symlog space)
    vmax: float = 10.0  # +10
    horizon: int = 3  # 3
    iterations: int = 2  # 6
    num_samples: int = 64  # 512
    num_elites: int = 16  # 64 (of 512); the shipped models were trained planning with 8 and plan with 16
    num_pi_trajs: int = 8  # 24
    min_std: float = 0.05  # 0.05
    max_std: float = 2.0  # 2
    temperature: float = 0.5  # 0.5
    log_std_min: float = -10.0  # -10
    log_std_max: float = 2.0  # 2
    planner_q_heads: int = 2  # the paper averages 2 heads drawn at random; the planner uses the first 2


PAPER_SIZES = TdMpc2Sizes(latent_dim=512, hidden_dim=512, horizon=3, iterations=6, num_samples=512, num_elites=64, num_pi_trajs=24)

SIZES_WHY = (
    "Scaled down from the paper (latent 512, MLPs 512, 512 samples, 6 iterations) so that one planning step "
    "fits a 100 Hz loop on 2 CPU cores with room to spare (p99 < 5 ms): these plants have 2 to 4 states and "
    "one input, so a 32-dimensional latent (4 SimNorm groups of 8) and 64-unit MLPs are ample; horizon 3 as "
    "published; 64 samples with 16 elites (a quarter, the paper's 64 of 512 is an eighth: more elites average "
    "out the sampling noise a 100 Hz command otherwise carries) and 8 prior trajectories over 2 iterations, "
    "warm-started from the previous plan. The planner averages Q-heads 0 and 1 (the paper draws 2 at random per step: a fixed pair "
    "keeps the exported graph deterministic; the heads are exchangeable)."
)


@dataclass(frozen=True)
class TdMpc2Training:
    """Optimisation settings (paper defaults)."""

    lr: float = 3e-4
    enc_lr_scale: float = 0.3
    grad_clip_norm: float = 20.0
    rho: float = 0.5
    consistency_coef: float = 20.0
    reward_coef: float = 0.1
    value_coef: float = 0.1
    entropy_coef: float = 1e-4
    tau: float = 0.01
    discount: float = 0.99
    batch_size: int = 128  # 256: halved so that an update (five Q-heads, horizon 3) takes ~20 ms on one CPU core
    buffer_size: int = 100_000
    seed_steps: int = 2000
    dropout: float = 0.01


# -- symlog and two-hot ---------------------------------------------------------------------------
def symlog(x: torch.Tensor) -> torch.Tensor:
    return torch.sign(x) * torch.log1p(torch.abs(x))


def symexp(x: torch.Tensor) -> torch.Tensor:
    return torch.sign(x) * (torch.exp(torch.abs(x)) - 1.0)


def two_hot(x: torch.Tensor, sizes: TdMpc2Sizes) -> torch.Tensor:
    """(B, 1) values to (B, num_bins) two-hot vectors over bins evenly spaced in symlog space."""
    n = sizes.num_bins
    width = (sizes.vmax - sizes.vmin) / (n - 1)
    y = torch.clamp(symlog(x), sizes.vmin, sizes.vmax).squeeze(-1)
    position = (y - sizes.vmin) / width
    low = torch.clamp(torch.floor(position), 0, n - 1)
    frac = position - low
    high = torch.clamp(low + 1, 0, n - 1)
    target = torch.zeros(y.shape[0], n, dtype=x.dtype, device=x.device)
    target.scatter_add_(1, low.long().unsqueeze(1), (1.0 - frac).unsqueeze(1))
    target.scatter_add_(1, high.long().unsqueeze(1), frac.unsqueeze(1))
    return target


def bin_values(sizes: TdMpc2Sizes) -> torch.Tensor:
    return torch.linspace(sizes.vmin, sizes.vmax, sizes.num_bins)


def two_hot_inv(logits: torch.Tensor, bins: torch.Tensor) -> torch.Tensor:
    """(..., num_bins) logits to (..., 1) values: symexp of the expected bin."""
    return symexp(torch.sum(F.softmax(logits, dim=-1) * bins, dim=-1, keepdim=True))


def soft_ce(logits: torch.Tensor, target: torch.Tensor, sizes: TdMpc2Sizes) -> torch.Tensor:
    """Cross-entropy of (B, num_bins) logits against the two-hot encoding of (B, 1) targets; (B, 1)."""
    return -(two_hot(target, sizes) * F.log_softmax(logits, dim=-1)).sum(-1, keepdim=True)


# -- networks ---------------------------------------------------------------------------------------
class SimNorm(nn.Module):
    """Simplicial normalisation: a softmax over each group of ``dim`` consecutive entries."""

    def __init__(self, dim: int):
        super().__init__()
        self.dim = dim

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        shape = x.shape
        x = x.reshape(*shape[:-1], shape[-1] // self.dim, self.dim)
        return F.softmax(x, dim=-1).reshape(shape)


def mish_from_exp(x: torch.Tensor) -> torch.Tensor:
    """Mish from one exponential: x tanh(softplus(x)) = x n / (n + 2), with n = e^x (e^x + 2).

    The same function (float32 rounding apart). onnxruntime runs Mish as
    Softplus, Tanh and Mul, and its Softplus is slow: in the planner graph it
    was 40 % of the time. The exported graphs use this form; their parity is
    checked against torch's own Mish. Above x = 20, n / (n + 2) is 1 in float32.
    """
    e = torch.exp(torch.clamp(x, max=20.0))
    n = e * (e + 2.0)
    return x * n / (n + 2.0)


_MISH = [F.mish]  # what _mish runs: torch's Mish, or mish_from_exp while a graph is exported


def _mish(x: torch.Tensor) -> torch.Tensor:
    return _MISH[0](x)


@contextlib.contextmanager
def exported_activations():
    """Within: the networks compute Mish by :func:`mish_from_exp` (for ``torch.onnx.export``)."""
    _MISH[0] = mish_from_exp
    try:
        yield
    finally:
        _MISH[0] = F.mish


class NormedLinear(nn.Module):
    """Linear, optional dropout, LayerNorm, then Mish (or a given activation)."""

    def __init__(self, n_in: int, n_out: int, dropout: float = 0.0, act: nn.Module | None = None):
        super().__init__()
        self.linear = nn.Linear(n_in, n_out)
        self.dropout = nn.Dropout(dropout) if dropout else None
        self.norm = nn.LayerNorm(n_out)
        self.act = act

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.linear(x)
        if self.dropout is not None:
            x = self.dropout(x)
        x = self.norm(x)
        return self.act(x) if self.act is not None else _mish(x)


def mlp(n_in: int, hidden: int, n_out: int, out_act: nn.Module | None = None, dropout: float = 0.0) -> nn.Sequential:
    layers: list[nn.Module] = [NormedLinear(n_in, hidden, dropout=dropout), NormedLinear(hidden, hidden)]
    if out_act is None:
        layers.append(nn.Linear(hidden, n_out))
    else:
        layers.append(NormedLinear(hidden, n_out, act=out_act))
    return nn.Sequential(*layers)


class QEnsemble(nn.Module):
    """``num_q`` Q-networks (each NormedLinear, NormedLinear, Linear) evaluated as one batched network.

    Batching the heads' matrix products keeps an update of five heads near
    the cost of two on the CPU; ``heads`` picks a subset (the planner's pair).
    """

    def __init__(self, num_q: int, n_in: int, hidden: int, n_out: int, dropout: float = 0.0):
        super().__init__()
        def linear(a: int, b: int) -> tuple[nn.Parameter, nn.Parameter]:
            bound = 1.0 / math.sqrt(a)
            return (nn.Parameter(torch.empty(num_q, a, b).uniform_(-bound, bound)),
                    nn.Parameter(torch.empty(num_q, 1, b).uniform_(-bound, bound)))

        self.w1, self.b1 = linear(n_in, hidden)
        self.w2, self.b2 = linear(hidden, hidden)
        self.w3 = nn.Parameter(torch.zeros(num_q, hidden, n_out))  # zero-initialised output, as in the paper
        self.b3 = nn.Parameter(torch.zeros(num_q, 1, n_out))
        self.g1, self.c1 = nn.Parameter(torch.ones(num_q, 1, hidden)), nn.Parameter(torch.zeros(num_q, 1, hidden))
        self.g2, self.c2 = nn.Parameter(torch.ones(num_q, 1, hidden)), nn.Parameter(torch.zeros(num_q, 1, hidden))
        self.dropout = nn.Dropout(dropout) if dropout else None
        self.num_q, self.hidden = num_q, hidden

    def forward(self, x: torch.Tensor, heads: tuple[int, ...] | None = None) -> torch.Tensor:
        """(N, n_in) to (len(heads), N, n_out) logits."""
        p = [self.w1, self.b1, self.g1, self.c1, self.w2, self.b2, self.g2, self.c2, self.w3, self.b3]
        if heads is not None and tuple(heads) != tuple(range(self.num_q)):
            if tuple(heads) == tuple(range(len(heads))):
                p = [t[: len(heads)] for t in p]
            else:
                idx = torch.tensor(heads, dtype=torch.long)
                p = [t.index_select(0, idx) for t in p]
        w1, b1, g1, c1, w2, b2, g2, c2, w3, b3 = p
        h = torch.matmul(x.unsqueeze(0), w1) + b1
        if self.dropout is not None:
            h = self.dropout(h)
        h = _mish(F.layer_norm(h, (self.hidden,)) * g1 + c1)
        h = _mish(F.layer_norm(torch.matmul(h, w2) + b2, (self.hidden,)) * g2 + c2)
        return torch.matmul(h, w3) + b3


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


# -- the planner -----------------------------------------------------------------------------------
def noise_shapes(sizes: TdMpc2Sizes, action_dim: int = 1) -> dict[str, tuple[int, ...]]:
    """Every random draw of one planning step, by name: standard normal, except ``gumbel``."""
    s = sizes
    return {
        "pi_eps": (s.horizon, s.num_pi_trajs, action_dim),  # the prior's own trajectories
        "eps": (s.iterations, s.horizon, s.num_samples - s.num_pi_trajs, action_dim),  # Gaussian samples
        "term_eps": (s.iterations, s.num_samples, action_dim),  # the prior's action at the horizon
        "gumbel": (s.num_elites,),  # which elite's first action is applied
    }


def _elites(value: torch.Tensor, actions: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``k`` best samples, best first, ties to the lower index: (k,) values and (H, k, A) actions.

    Ranked by pairwise comparison, not ``torch.topk``: samples clamped to the
    same bounds tie exactly, topk breaks ties as it likes, and the exported
    graph must choose exactly the elites this module chooses.
    """
    n = value.shape[0]
    index = torch.arange(n)
    above = (value.unsqueeze(0) > value.unsqueeze(1)) | ((value.unsqueeze(0) == value.unsqueeze(1)) & (index.unsqueeze(0) < index.unsqueeze(1)))
    rank = above.sum(1)  # rank[i]: how many samples come before sample i
    pick = (rank.unsqueeze(1) == torch.arange(k).unsqueeze(0)).to(value.dtype)  # (N, k), one 1 per column
    return value @ pick, torch.einsum("hna,nk->hka", actions, pick)


class Planner(nn.Module):
    """One MPPI planning step, every random draw an input.

    ``forward(obs, prev_mean, pi_eps, eps, term_eps, gumbel)`` with ``obs``
    (1, obs_dim) scaled, ``prev_mean`` (horizon, action_dim), the noise shaped
    as :func:`noise_shapes` (``gumbel`` standard Gumbel): returns the action
    in [-1, 1] (1, action_dim) and the plan's mean (horizon, action_dim), the
    warm start of the next step.
    """

    def __init__(self, model: WorldModel, discount: float):
        super().__init__()
        self.model = model
        self.discount = float(discount)
        s = model.sizes
        self.heads = tuple(range(min(s.planner_q_heads, s.num_q)))
        # When a list: each discrete decision's margin (elite boundary, elite draw), relative to the values' size.
        self.decision_gaps: list[float] | None = None

    def value(self, z: torch.Tensor, actions: torch.Tensor, term_eps: torch.Tensor) -> torch.Tensor:
        """Model return over the horizon plus the discounted terminal Q; (N, 1)."""
        m = self.model
        g = torch.zeros(z.shape[0], 1, dtype=z.dtype)
        discount = 1.0
        for t in range(actions.shape[0]):
            g = g + discount * two_hot_inv(m.reward_logits(z, actions[t]), m.bins)
            z = m.next(z, actions[t])
            discount *= self.discount
        _, a, _ = m.policy(z, term_eps)
        return g + discount * m.q_value(z, a, self.heads)

    def forward(self, obs, prev_mean, pi_eps, eps, term_eps, gumbel):
        m, s = self.model, self.model.sizes
        z0 = m.encode(obs)  # (1, L)
        # The prior's trajectories.
        zp = z0.expand(s.num_pi_trajs, -1)
        pi_actions = []
        for t in range(s.horizon):
            _, a, _ = m.policy(zp, pi_eps[t])
            pi_actions.append(a)
            if t < s.horizon - 1:
                zp = m.next(zp, a)
        pi_actions_t = torch.stack(pi_actions, 0)  # (H, P, A)
        z = z0.expand(s.num_samples, -1)
        # Warm start: the previous plan shifted by one step, zero at its end.
        mean = torch.cat([prev_mean[1:], torch.zeros_like(prev_mean[:1])], 0)
        std = torch.full_like(mean, s.max_std)
        score = elite_actions = None
        for i in range(s.iterations):
            sampled = torch.clamp(mean.unsqueeze(1) + std.unsqueeze(1) * eps[i], -1.0, 1.0)  # (H, N-P, A)
            actions = torch.cat([pi_actions_t, sampled], 1)  # (H, N, A)
            value = self.value(z, actions, term_eps[i]).squeeze(1)  # (N,)
            value = torch.where(torch.isnan(value), torch.zeros_like(value), value)  # as the paper's nan_to_num, without its +-inf constants
            elite_value, elite_actions = _elites(value, actions, s.num_elites)
            if self.decision_gaps is not None:  # parity checks only (never while exporting): how close was the call?
                ranked = torch.sort(value.detach(), descending=True).values
                last_in, first_out = float(ranked[s.num_elites - 1]), float(ranked[s.num_elites])
                self.decision_gaps.append((last_in - first_out) / max(abs(last_in), 1.0))
            score = torch.exp(s.temperature * (elite_value - elite_value.max()))
            score = score / score.sum()
            w = score.reshape(1, -1, 1)
            mean = (w * elite_actions).sum(1) / (score.sum() + 1e-9)
            std = torch.sqrt((w * (elite_actions - mean.unsqueeze(1)) ** 2).sum(1) / (score.sum() + 1e-9))
            std = torch.clamp(std, s.min_std, s.max_std)
        # Draw the elite whose first action is applied, by its score (Gumbel-max).
        choice = torch.argmax(torch.log(score + 1e-20) + gumbel)
        if self.decision_gaps is not None:
            drawn = torch.sort((torch.log(score + 1e-20) + gumbel).detach(), descending=True).values
            self.decision_gaps.append(float(drawn[0] - drawn[1]) / max(abs(float(drawn[0])), 1.0))
        action = elite_actions[0].index_select(0, choice.reshape(1))  # (1, A)
        return torch.clamp(action, -1.0, 1.0), mean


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


# -- learning ---------------------------------------------------------------------------------------
class Agent:
    """The world model, its optimisers and one update from a batch of sub-trajectories."""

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

    def noise(self) -> dict[str, torch.Tensor]:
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

    def update(self, obs: torch.Tensor, action: torch.Tensor, reward: torch.Tensor) -> dict[str, float]:
        """obs (H+1, B, n), action (H, B, A) in [-1, 1], reward (H, B, 1)."""
        m, s, o = self.model, self.sizes, self.opt
        H, B = action.shape[0], action.shape[1]
        with torch.no_grad():
            next_z = m.encode(obs[1:])
            flat = next_z.reshape(H * B, -1)
            _, a_next, _ = m.policy(flat, torch.randn(H * B, self.action_dim))
            heads = tuple(np.random.choice(s.num_q, 2, replace=False).tolist())
            q_next = m.q_value(flat, a_next, heads, target=True, reduce="min").reshape(H, B, 1)
            td_target = reward + o.discount * q_next
        # Latent rollout with consistency to the encoded next observations.
        z = m.encode(obs[0])
        zs = [z]
        consistency = torch.zeros(())
        for t in range(H):
            z = m.next(z, action[t])
            consistency = consistency + o.rho**t * F.mse_loss(z, next_z[t])
            zs.append(z)
        _zs = torch.stack(zs[:-1], 0)  # (H, B, L)
        za_flat, a_flat = _zs.reshape(H * B, -1), action.reshape(H * B, -1)
        reward_logits = m.reward_logits(za_flat, a_flat)
        q_logits = m.q_logits(za_flat, a_flat)
        rho = self.rho.reshape(H, 1, 1)
        reward_loss = (soft_ce(reward_logits, reward.reshape(H * B, 1), s).reshape(H, B, 1) * rho).mean(dim=(1, 2)).sum()
        target_flat = td_target.reshape(H * B, 1)
        value_loss = sum((soft_ce(q_logits[i], target_flat, s).reshape(H, B, 1) * rho).mean(dim=(1, 2)).sum() for i in range(s.num_q))
        loss = (o.consistency_coef * consistency / H + o.reward_coef * reward_loss / H + o.value_coef * value_loss / (H * s.num_q))
        self.optim.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_([p for g in self.optim.param_groups for p in g["params"]], o.grad_clip_norm)
        self.optim.step()
        # The policy prior: maximise scaled Q on the (detached) latent rollout, plus a little entropy.
        zd = torch.stack(zs, 0).detach()  # (H+1, B, L)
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
        m.soft_update(o.tau)
        return {"consistency": float(consistency.detach()) / H, "reward": float(reward_loss.detach()) / H,
                "value": float(value_loss.detach()) / (H * s.num_q), "pi": float(pi_loss.detach()), "grad_norm": float(grad_norm),
                "q_scale": float(self.scale.value)}


class EpisodeBuffer:
    """Transitions kept in order with their episode, sampled as sub-trajectories that stay inside one episode."""

    def __init__(self, capacity: int, obs_dim: int, action_dim: int, horizon: int, rng: np.random.Generator):
        self.obs = np.zeros((capacity, obs_dim), np.float32)  # obs before the action
        self.next_obs = np.zeros((capacity, obs_dim), np.float32)
        self.action = np.zeros((capacity, action_dim), np.float32)
        self.reward = np.zeros((capacity, 1), np.float32)
        self.episode = np.zeros(capacity, np.int64)
        self.capacity, self.horizon, self.rng = capacity, horizon, rng
        self.size = 0
        self.head = 0

    def add(self, obs, action, reward, next_obs, episode: int) -> None:
        i = self.head
        self.obs[i], self.action[i], self.reward[i], self.next_obs[i], self.episode[i] = obs, action, reward, next_obs, episode
        self.head = (self.head + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, batch: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        H = self.horizon
        starts = []
        while len(starts) < batch:
            idx = self.rng.integers(0, self.size, size=2 * batch)
            if self.size == self.capacity:  # the oldest data starts at head; a window must not wrap through it
                offset = (idx - self.head) % self.capacity
                ok = offset + H <= self.capacity - 1
            else:
                ok = idx + H <= self.size - 1
            idx = idx[ok]
            window = (idx[:, None] + np.arange(H)[None, :]) % self.capacity
            same = (self.episode[window] == self.episode[idx][:, None]).all(axis=1)
            starts.extend(idx[same].tolist())
        starts = np.asarray(starts[:batch])
        window = (starts[:, None] + np.arange(H)[None, :]) % self.capacity  # (B, H)
        obs = np.concatenate([self.obs[window], self.next_obs[window[:, -1:]]], axis=1)  # (B, H+1, n)
        return (torch.as_tensor(obs).transpose(0, 1).contiguous(), torch.as_tensor(self.action[window]).transpose(0, 1).contiguous(),
                torch.as_tensor(self.reward[window]).transpose(0, 1).contiguous())


def settings_record(sizes: TdMpc2Sizes, opt: TdMpc2Training) -> dict[str, Any]:
    return {"sizes": asdict(sizes), "optimisation": asdict(opt), "sizes_why": SIZES_WHY}
