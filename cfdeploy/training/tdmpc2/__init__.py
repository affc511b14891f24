"""TD-MPC2 (Hansen, Su, Wang, 2024), written from the paper for the CPU and these small plants.

The parts, as published, and the module of each:

- an encoder to a latent state normalised by **SimNorm** (softmax over groups
  of ``simnorm_dim`` entries: each group is a point on a simplex);
  :mod:`.layers` holds SimNorm, the NormedLinear layer and the MLPs;
- latent **dynamics** ``z' = d(z, a)`` (SimNorm again), a **reward** head and
  an **ensemble of Q-functions**, both regressing in **symlog space with
  discrete two-hot targets** (cross-entropy over ``num_bins`` bins):
  :mod:`.world_model`, with the regression in :mod:`.two_hot`;
- a **policy prior** (a squashed Gaussian, trained to maximise Q scaled by a
  running 5-95 % percentile range, with a small entropy bonus) and
  **TD targets** ``r + gamma * min(Q_i, Q_j)(z', pi(z'))`` from a slowly
  updated target Q-ensemble (two heads drawn at random): the updates of
  :mod:`.agent`, on sub-trajectories from :mod:`.buffer`;
- the **MPPI planner** (:mod:`.planner`): trajectories from the policy prior
  mixed with Gaussian samples around a mean warm-started from the previous
  plan, scored by the model's return plus the terminal Q, the elites
  refitted with temperature weights, and the action drawn from the elites
  by their scores.

Every network is LayerNorm + Mish (the paper's NormedLinear). What differs
from the paper, and why, is stated in :data:`SIZES_WHY` (:mod:`.config`,
with the sizes and the optimisation's settings) and goes into each model
card. The planner (:class:`Planner`) takes every random draw as an input, so
the same module trains (torch noise) and exports (noise from the runtime's
seeded generator), and the ONNX graph can be checked against it on the same
numbers. :mod:`.train` trains on a plant's environment and :mod:`.export`
writes the two graphs (the prior and the planner) with their cards; those
two are not imported here (they need the environments and onnx).
"""

from cfdeploy.training.tdmpc2.agent import Agent, RunningScale
from cfdeploy.training.tdmpc2.buffer import EpisodeBuffer
from cfdeploy.training.tdmpc2.config import (
    PAPER_SIZES,
    SIZES_WHY,
    TdMpc2Sizes,
    TdMpc2Training,
    settings_record,
)
from cfdeploy.training.tdmpc2.layers import (
    NormedLinear,
    PhysicalUnits,
    QEnsemble,
    SimNorm,
    exported_activations,
    mish_from_exp,
    mlp,
)
from cfdeploy.training.tdmpc2.planner import PhysicalPlanner, Planner, noise_shapes
from cfdeploy.training.tdmpc2.two_hot import (
    bin_values,
    soft_ce,
    symexp,
    symlog,
    two_hot,
    two_hot_inv,
)
from cfdeploy.training.tdmpc2.world_model import PhysicalPrior, WorldModel

__all__ = [
    "PAPER_SIZES",
    "SIZES_WHY",
    "Agent",
    "EpisodeBuffer",
    "NormedLinear",
    "PhysicalPlanner",
    "PhysicalPrior",
    "PhysicalUnits",
    "Planner",
    "QEnsemble",
    "RunningScale",
    "SimNorm",
    "TdMpc2Sizes",
    "TdMpc2Training",
    "WorldModel",
    "bin_values",
    "exported_activations",
    "mish_from_exp",
    "mlp",
    "noise_shapes",
    "settings_record",
    "soft_ce",
    "symexp",
    "symlog",
    "two_hot",
    "two_hot_inv",
]
