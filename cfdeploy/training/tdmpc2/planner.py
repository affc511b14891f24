"""TD-MPC2's MPPI planner: one planning step over the latent model, every random draw an input.

Trajectories from the policy prior are mixed with Gaussian samples around a
mean warm-started from the previous plan, scored by the model's return plus
the terminal Q, the elites refitted with temperature weights, and the action
drawn from the elites by their scores. Because the noise comes in
(:func:`noise_shapes`), the same :class:`Planner` trains (torch noise) and
exports (noise from the runtime's seeded generator), and the ONNX graph can
be checked against it on the same numbers. :class:`PhysicalPlanner` is the
module exported as ``tdmpc2.planner.onnx``: physical units at both ends.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from cfdeploy.training.tdmpc2.config import TdMpc2Sizes
from cfdeploy.training.tdmpc2.layers import PhysicalUnits
from cfdeploy.training.tdmpc2.two_hot import two_hot_inv
from cfdeploy.training.tdmpc2.world_model import WorldModel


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


class PhysicalPlanner(PhysicalUnits):
    """One planning step in physical units: the module exported as ``tdmpc2.planner.onnx``.

    ``forward`` takes the :class:`Planner`'s inputs, ``obs`` in physical
    units, and returns ``(planned_action, planned_mean, mean_action)``: the
    drawn elite's action unscaled to the actuator's bounds, the plan's mean
    (normalised: the next step's warm start) and its first step unscaled.
    """

    def __init__(self, planner: Planner, obs_scale: np.ndarray, low: float, high: float) -> None:
        super().__init__(obs_scale, low, high)
        self.planner = planner

    def forward(self, obs, prev_mean, pi_eps, eps, term_eps, gumbel):
        a, mean = self.planner(obs / self.scale, prev_mean, pi_eps, eps, term_eps, gumbel)
        return self.unscale(a), mean, self.unscale(mean[0:1])
