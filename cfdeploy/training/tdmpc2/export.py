"""Export a trained TD-MPC2: the policy prior and the MPPI planner, each an ONNX graph with its card.

Two graphs ship per plant:

- ``tdmpc2.onnx``: the policy prior, a controller like any other
  (physical observation in, physical command out), which ``--no-plan`` runs;
- ``tdmpc2.planner.onnx``: one MPPI planning step with fixed shapes, every
  random draw and the warm start passed in, the plan's mean passed out. Its
  card names it as the planner of ``tdmpc2.onnx``.

Parity gates: the prior against torch on 10,000 observations, the planner
against the torch planner on the same inputs and noise, the prior to 1e-5 and the planner to 1e-4
(``PLANNER_PARITY_TOLERANCE``).
"""

from __future__ import annotations

import json
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import torch

from cfdeploy.controllers.onnx_io import OPSET, attach_card
from cfdeploy.runtime.card import ActionSpec, ModelCard
from cfdeploy.training.envs import EnvOptions, PlantEnv
from cfdeploy.training.export import (
    ExportFailed,
    onnx_graph,
    parity_gate,
    parity_observations,
    parity_session,
)
from cfdeploy.training.tdmpc2.agent import Agent
from cfdeploy.training.tdmpc2.config import TdMpc2Sizes, TdMpc2Training
from cfdeploy.training.tdmpc2.layers import exported_activations
from cfdeploy.training.tdmpc2.planner import PhysicalPlanner, noise_shapes
from cfdeploy.training.tdmpc2.world_model import PhysicalPrior

PRIOR_PARITY_SAMPLES = 10_000
PLANNER_PARITY_SAMPLES = 500
# A decision whose margin is under this (relative to the returns) is float32's to make: through a 3-step latent
# rollout (SimNorm, LayerNorm) and the two-hot decoding, torch's and onnxruntime's returns were seen to differ by
# nearly 2e-4 of their size; a choice between returns equal to 0.1 % is a toss-up for any planner.
NEAR_TIE = 1e-3
MAX_NEAR_TIE_FRACTION = 0.02
# The planner's mean weighs its elites by the exponential of those returns, so its float32 error grows with the
# returns' size (the cost's weights): on the study's Crazyflie weights a 300-step training's planner differed by
# 1.7e-5 of the half range with no decision near a tie. 1e-4 of the half range is 1e-5 N of a Crazyflie's thrust.
PLANNER_PARITY_TOLERANCE = 1e-4
PLANNER_INPUTS = ("obs", "prev_mean", "pi_eps", "eps", "term_eps", "gumbel")
PLANNER_OUTPUTS = ("planned_action", "planned_mean", "mean_action")  # not "mean": the exporter names nodes after torch ops


def planner_file(prior_path: Path) -> Path:
    return prior_path.with_name(prior_path.stem + ".planner.onnx")


def _modules(agent: Agent, obs_scale: np.ndarray, low: float, high: float, wide_prior: bool = False):
    """The torch modules that are exported: prior and planner, physical units at both ends.

    ``wide_prior``: only the prior, computing in float64 (see cfdeploy.training.export).
    """
    if wide_prior:
        return PhysicalPrior(agent.model, obs_scale, low, high, wide=True).eval()
    return PhysicalPrior(agent.model, obs_scale, low, high).eval(), PhysicalPlanner(agent.planner, obs_scale, low, high).eval()


def _export(module, args: tuple, input_names, output_names):
    with exported_activations():  # Mish from one Exp: onnxruntime's Softplus is slow
        return onnx_graph(module, args, input_names, output_names)


def gate_prior(agent, obs_scale: np.ndarray, low: float, high: float, prior, prior_graph, physical: np.ndarray,
               tolerance: float | None = None):
    """The prior's graph that passes the parity gate on ``physical`` observations, and what the card says of it.

    The gate of every controller (``cfdeploy.training.export.parity_gate``): a
    float32 graph that misses by rounding alone (an AUV rudder in degrees) is
    built again computing in float64 and gated against the torch prior in float64.
    """
    with torch.no_grad():
        expected = prior(torch.as_tensor(physical)).numpy().reshape(-1).astype(np.float64)

    def build_wide() -> tuple:
        wide = _modules(agent, obs_scale, low, high, wide_prior=True)
        return _export(wide, (torch.zeros(1, physical.shape[1]),), ["obs"], ["action"]), wide

    return parity_gate(prior_graph, expected, physical, high - low, build_wide, reference="the torch prior",
                       wide_reference="the torch prior in float64 (the trained weights, cast)", what=" of the prior",
                       tolerance=tolerance)


def export_tdmpc2(agent: Agent, env: PlantEnv, path: Path, training: dict[str, Any], rng_seed: int = 12345) -> tuple[float, float]:
    """Write ``path`` (the prior) and its planner beside it, both with cards; returns both parity errors."""
    spec = env.plant_spec
    low, high = spec.u_bounds
    sizes = agent.sizes
    obs_scale = np.asarray(env.obs_scale, dtype=np.float64)
    prior, planner = _modules(agent, obs_scale, low, high)
    for name, tensor in agent.model.state_dict().items():
        if tensor.is_floating_point() and not torch.all(torch.isfinite(tensor)):
            raise ExportFailed(f"the trained network holds non-finite weights ({name})")
    n_obs = len(env.obs_spec)
    shapes = noise_shapes(sizes, 1)
    rng = np.random.default_rng(rng_seed)

    def noise() -> dict[str, np.ndarray]:
        out = {k: rng.standard_normal(v).astype(np.float32) for k, v in shapes.items() if k != "gumbel"}
        out["gumbel"] = rng.gumbel(size=shapes["gumbel"]).astype(np.float32)
        return out

    prior_graph = _export(prior, (torch.zeros(1, n_obs),), ["obs"], ["action"])
    example = noise()
    plan_args = (torch.zeros(1, n_obs), torch.zeros(sizes.horizon, 1), *(torch.as_tensor(example[k]) for k in PLANNER_INPUTS[2:]))
    planner_graph = _export(planner, plan_args, PLANNER_INPUTS, PLANNER_OUTPUTS)

    prior_sess, planner_sess = parity_session(prior_graph), parity_session(planner_graph)
    scale32 = obs_scale.astype(np.float32)
    low_high = np.array([low, high], dtype=np.float32)

    def act_scaled(scaled_obs: np.ndarray) -> np.ndarray:
        u = prior_sess.run(None, {"obs": (scaled_obs * scale32).reshape(1, -1).astype(np.float32)})[0][0]
        return u

    physical = (parity_observations(act_scaled, env, n=PRIOR_PARITY_SAMPLES).astype(np.float64) * obs_scale).astype(np.float32)
    prior_graph, prior_parity = gate_prior(agent, obs_scale, low, high, prior, prior_graph, physical)
    prior_error = prior_parity["parity_max_abs_error"]

    # The planner on the same observations, warm starts and noise, in torch and in onnxruntime. Its
    # elites and its draw are discrete: where torch's own call was a near-tie (two returns equal to
    # float32 resolution), float32 rounding in either runtime may decide it the other way. Such steps
    # are counted, not failed; any other difference fails the export.
    picks = rng.choice(len(physical), size=PLANNER_PARITY_SAMPLES, replace=False)
    planner_error, near_ties, worst_tie = 0.0, 0, 0.0
    half_range = float(low_high[1] - low_high[0]) / 2.0  # actions compared in normalised units, as the mean
    inner = planner.planner
    for i in picks:
        feed = {"obs": physical[i:i + 1], "prev_mean": rng.uniform(-1, 1, size=(sizes.horizon, 1)).astype(np.float32), **noise()}
        inner.decision_gaps = []
        with torch.no_grad():
            a_t, m_t, u_t = planner(*(torch.as_tensor(feed[k]) for k in PLANNER_INPUTS))
        gaps, inner.decision_gaps = inner.decision_gaps, None
        a_o, m_o, u_o = planner_sess.run(list(PLANNER_OUTPUTS), feed)
        error = max(float(np.max(np.abs(a_o - a_t.numpy()))) / half_range, float(np.max(np.abs(u_o - u_t.numpy()))) / half_range,
                    float(np.max(np.abs(m_o - m_t.numpy()))))
        if error < PLANNER_PARITY_TOLERANCE:
            planner_error = max(planner_error, error)
        elif min(gaps) < NEAR_TIE:
            near_ties, worst_tie = near_ties + 1, max(worst_tie, error)
        else:
            raise ExportFailed(f"ONNX parity error of the planner {error:.3g} exceeds {PLANNER_PARITY_TOLERANCE:g} "
                               f"where no decision was a near-tie (smallest margin {min(gaps):.2g})")
    if near_ties > MAX_NEAR_TIE_FRACTION * len(picks):
        raise ExportFailed(f"the planner's decisions differ at {near_ties} of {len(picks)} steps (near-ties), over "
                           f"{MAX_NEAR_TIE_FRACTION:.0%}")

    path = Path(path)
    plan_path = planner_file(path)
    common = dict(
        plant=spec.name, algorithm="tdmpc2", period_s=env.period_s, observations=env.obs_spec,
        action=ActionSpec(spec.input_name, spec.input_unit, low, high), cost={"Q": list(spec.Q), "R": spec.R}, training=training,
    )
    planner_info = {
        "file": plan_path.name,
        "sizes": {k: v for k, v in asdict(sizes).items() if k in ("latent_dim", "hidden_dim", "horizon", "iterations", "num_samples",
                                                                    "num_elites", "num_pi_trajs", "min_std", "max_std", "temperature")},
        "inputs": {"obs": [1, n_obs], "prev_mean": [sizes.horizon, 1], **{k: list(v) for k, v in shapes.items()}},
        "outputs": {"planned_action": [1, 1], "planned_mean": [sizes.horizon, 1], "mean_action": [1, 1]},
        "actions": {
            "mean_action": "the first step of the refitted mean, in physical units (cfdeploy's default: at 100 Hz a fresh "
                           "elite drawn every tick chatters the command; the mean of the same plan halves that)",
            "planned_action": "the first action of an elite drawn by its score, in physical units (the paper's choice)",
        },
        "noise": "pi_eps, eps, term_eps: standard normal; gumbel: standard Gumbel; drawn per tick by the runtime's seeded generator",
        "warm_start": "prev_mean: the previous step's planned_mean (zeros at the start of a run), in normalised actions [-1, 1]",
        "parity_samples": PLANNER_PARITY_SAMPLES,
        "parity_max_abs_error": planner_error,
        "parity_near_ties": near_ties,
        "parity_near_tie_max_error": worst_tie,
        "parity_note": ("actions in normalised units and the plan's mean, ONNX against the torch planner on the same inputs and "
                        f"noise: within the error at every step but the near_ties, where torch's own elite boundary or draw "
                        f"was decided by less than {NEAR_TIE:g} of the returns' size and float32 rounding decided it otherwise"),
    }
    export_common = {"exporter": f"torch {torch.__version__} onnx.export (dynamo)", "opset": OPSET, "obs_scale": obs_scale.tolist(),
                     "activations": "Mish exported as x n / (n + 2), n = e^x (e^x + 2): one Exp (onnxruntime's Softplus is slow); "
                                    "parity is against torch's Mish",
                     "planner": planner_info}
    prior_card = ModelCard(**common, export={
        **export_common, "role": "prior",
        "inside_graph": "obs / obs_scale -> encoder (SimNorm) -> policy prior mean (tanh) -> unscale to action bounds -> clip",
        "parity_samples": PRIOR_PARITY_SAMPLES, **prior_parity,
    })
    planner_card = ModelCard(**common, export={
        **export_common, "role": "planner",
        "inside_graph": "obs / obs_scale -> MPPI over the latent model (prior trajectories + Gaussian samples) -> "
                        "elite drawn by score -> first action unscaled to bounds -> clip",
        "parity_samples": PLANNER_PARITY_SAMPLES, "parity_max_abs_error": planner_error, "parity_reference": "the torch planner",
    })
    attach_card(prior_graph, prior_card)
    attach_card(planner_graph, planner_card)
    path.parent.mkdir(parents=True, exist_ok=True)
    onnx.save(prior_graph, str(path))
    onnx.save(planner_graph, str(plan_path))
    return prior_error, planner_error


def export_checkpoint(checkpoint: Path, plant: str, onnx_path: Path, env_options: dict[str, Any] | None = None,
                      planner: dict[str, Any] | None = None) -> tuple[float, float]:
    """Export a saved ``tdmpc2.pt`` again (with the training record beside it, ``tdmpc2.train.json``).

    ``planner`` overrides the planner's own sizes (iterations, num_samples, num_elites, num_pi_trajs,
    min_std, temperature): they hold no weights, so a model can plan wider than it was trained to.
    """
    checkpoint = Path(checkpoint)
    state = torch.load(checkpoint, weights_only=True)
    record = json.loads(checkpoint.with_suffix(".train.json").read_text())
    record.pop("curve", None)
    env = PlantEnv(plant, EnvOptions(**(env_options or {})))
    sizes = TdMpc2Sizes(**state["sizes"])
    if planner:
        allowed = {"iterations", "num_samples", "num_elites", "num_pi_trajs", "min_std", "max_std", "temperature"}
        if set(planner) - allowed:
            raise ValueError(f"only the planner's sizes can change at export: {sorted(set(planner) - allowed)}")
        sizes = replace(sizes, **planner)
        record.setdefault("settings", {})["planner_sizes_at_export"] = dict(planner)
    agent = Agent(env.observation_space.shape[0], 1, sizes, TdMpc2Training(**state["opt"]))
    agent.model.load_state_dict(state["model"])
    training = {k: v for k, v in record.items() if k not in ("parity_max_abs_error", "planner_parity_max_abs_error")}
    return export_tdmpc2(agent, env, onnx_path, training)
