"""The network pieces of TD-MPC2: SimNorm, the NormedLinear layer (LayerNorm + Mish), the MLPs and the Q-ensemble.

Every network is LayerNorm + Mish (the paper's NormedLinear). Within
:func:`exported_activations` Mish is computed from one exponential
(:func:`mish_from_exp`), the form the exported graphs carry.
:class:`PhysicalUnits` is what both exported graphs add at their ends: the
observation divided by its scale, the action unscaled to the actuator's
bounds and clipped.
"""

from __future__ import annotations

import contextlib
import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn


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
    """Two NormedLinear layers of ``hidden`` units, then a Linear to ``n_out`` (a NormedLinear with ``out_act`` if given)."""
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


class PhysicalUnits(nn.Module):
    """The physical units at an exported graph's ends.

    ``scale`` (1, obs_dim) divides the observation; :meth:`unscale` maps an
    action in [-1, 1] to the actuator's bounds [low, high] (its physical
    unit) and clips it there.
    """

    def __init__(self, obs_scale: np.ndarray, low: float, high: float) -> None:
        super().__init__()
        self.register_buffer("scale", torch.as_tensor(obs_scale, dtype=torch.float32).reshape(1, -1))
        self.register_buffer("low", torch.tensor([[low]], dtype=torch.float32))
        self.register_buffer("high", torch.tensor([[high]], dtype=torch.float32))

    def unscale(self, a: torch.Tensor) -> torch.Tensor:
        u = self.low + 0.5 * (a + 1.0) * (self.high - self.low)
        return torch.minimum(torch.maximum(u, self.low), self.high)
