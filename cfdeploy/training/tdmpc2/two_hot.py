"""Rewards and values regressed in symlog space as two-hot targets (cross-entropy over ``num_bins`` bins).

A value ``x`` is encoded as ``symlog(x)`` spread over the two nearest of
``num_bins`` bins evenly spaced on ``[vmin, vmax]`` (beyond them: the end
bin), and decoded as ``symexp`` of the expected bin under the softmax of the
logits.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from cfdeploy.training.tdmpc2.config import TdMpc2Sizes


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
    """The (num_bins,) bin centres, in symlog space."""
    return torch.linspace(sizes.vmin, sizes.vmax, sizes.num_bins)


def two_hot_inv(logits: torch.Tensor, bins: torch.Tensor) -> torch.Tensor:
    """(..., num_bins) logits to (..., 1) values: symexp of the expected bin."""
    return symexp(torch.sum(F.softmax(logits, dim=-1) * bins, dim=-1, keepdim=True))


def soft_ce(logits: torch.Tensor, target: torch.Tensor, sizes: TdMpc2Sizes) -> torch.Tensor:
    """Cross-entropy of (B, num_bins) logits against the two-hot encoding of (B, 1) targets; (B, 1)."""
    return -(two_hot(target, sizes) * F.log_softmax(logits, dim=-1)).sum(-1, keepdim=True)
