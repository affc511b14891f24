"""TD-MPC2's settings: the model's and the planner's sizes, the optimisation's, and the record of both.

What differs from the paper, and why, is stated in :data:`SIZES_WHY`; it
goes into every model card with the settings (:func:`settings_record`).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any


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


def settings_record(sizes: TdMpc2Sizes, opt: TdMpc2Training) -> dict[str, Any]:
    """The settings as the training record and the model card keep them, with :data:`SIZES_WHY`."""
    return {"sizes": asdict(sizes), "optimisation": asdict(opt), "sizes_why": SIZES_WHY}
