"""Export a stable-baselines3 policy to ONNX: physical observation in, physical command out.

stable-baselines3's own export recipe leaves out what ``predict()`` does
around the network: here the graph divides the observation by its scale,
runs the deterministic actor, unscales the action to the actuator's bounds
(TD3, DDPG: tanh output) and clips it (every algorithm). The export passes
only if the ONNX graph matches ``predict()`` on at least 10,000 observations
from the training distribution to 1e-5 (physical units); the error found is
recorded in the card.
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from cfdeploy.card import ActionSpec, ModelCard
from cfdeploy.errors import BadInput
from cfdeploy.onnx_io import OPSET, attach_card, strip_provenance

PARITY_SAMPLES = 10_000
PARITY_TOLERANCE = 1e-5


class ExportFailed(Exception):
    pass


def _graph_module(model, obs_scale: np.ndarray, low: float, high: float):
    import torch
    from torch import nn

    squash = hasattr(model, "actor")  # TD3 and DDPG: a deterministic tanh actor
    policy = model.policy

    class Exported(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.register_buffer("scale", torch.as_tensor(obs_scale, dtype=torch.float32).reshape(1, -1))
            self.register_buffer("low", torch.tensor([[low]], dtype=torch.float32))
            self.register_buffer("high", torch.tensor([[high]], dtype=torch.float32))
            self.actor = policy.actor if squash else None
            self.policy = None if squash else policy

        def forward(self, obs: torch.Tensor) -> torch.Tensor:
            x = obs / self.scale
            if self.actor is not None:
                a = self.actor(x)  # tanh, in [-1, 1]
                u = self.low + 0.5 * (a + 1.0) * (self.high - self.low)
            else:
                features = self.policy.extract_features(x, self.policy.pi_features_extractor)
                u = self.policy.action_net(self.policy.mlp_extractor.forward_actor(features))
            return torch.minimum(torch.maximum(u, self.low), self.high)

    return Exported().eval()


def parity_observations(act, env, n: int = PARITY_SAMPLES, seed: int = 12345) -> np.ndarray:
    """Scaled observations the policy meets in training: its own rollouts with exploration noise.

    ``act`` maps one scaled observation to an action (the exported graph
    drives the rollouts: it is fast, and only the distribution matters here).
    """
    rng = np.random.default_rng(seed)
    low, high = env.action_space.low, env.action_space.high
    obs_list = []
    obs, _ = env.reset(seed=seed)
    while len(obs_list) < n:
        obs_list.append(obs)
        action = act(obs)
        action = np.clip(action + rng.normal(0.0, 0.3 * (high - low) / 2.0, size=action.shape), low, high)
        obs, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            obs, _ = env.reset()
    return np.asarray(obs_list, dtype=np.float32)


def export_policy(model, env, path: Path, training: dict[str, Any]) -> float:
    """Export ``model`` (trained on ``env``) to ``path`` with its card; returns the parity error."""
    import onnx
    import onnxruntime as ort
    import torch

    spec = env.plant_spec
    low, high = spec.u_bounds
    obs_scale = np.asarray(env.obs_scale, dtype=np.float64)
    module = _graph_module(model, obs_scale, low, high)
    for name, tensor in module.state_dict().items():
        if not torch.all(torch.isfinite(tensor)):
            raise ExportFailed(f"the trained network holds non-finite weights ({name})")
    n_obs = len(env.obs_spec)
    dummy = torch.zeros(1, n_obs, dtype=torch.float32)
    with tempfile.TemporaryDirectory() as tmp:
        raw_path = Path(tmp) / "raw.onnx"
        torch.onnx.export(module, (dummy,), str(raw_path), input_names=["obs"], output_names=["action"],
                          opset_version=OPSET, dynamo=True, external_data=False, verbose=False)
        graph = strip_provenance(onnx.load(str(raw_path)))
    # Parity against predict() on observations from the training distribution.
    session = ort.InferenceSession(graph.SerializeToString(), providers=["CPUExecutionProvider"])
    scale32 = obs_scale.astype(np.float32)

    def act(scaled_obs: np.ndarray) -> np.ndarray:
        return session.run(None, {"obs": (scaled_obs * scale32).reshape(1, -1).astype(np.float32)})[0][0]

    physical = (parity_observations(act, env).astype(np.float64) * obs_scale).astype(np.float32)
    # predict() gets exactly what the graph feeds its network: the float32 quotient (IEEE division
    # is correctly rounded, so numpy's float32 division equals the graph's).
    scaled = physical / scale32
    expected, _ = model.predict(scaled, deterministic=True)  # batched: one call
    expected = np.asarray(expected, dtype=np.float64).reshape(-1)
    got = np.array([session.run(None, {"obs": physical[i:i + 1]})[0][0, 0] for i in range(len(physical))], dtype=np.float64)
    error = float(np.max(np.abs(got - expected)))
    if not error < PARITY_TOLERANCE:
        raise ExportFailed(f"ONNX parity error {error:.3g} exceeds {PARITY_TOLERANCE:g} on {len(physical)} observations")
    card = ModelCard(
        plant=spec.name,
        algorithm=training["algorithm"],
        period_s=env.period_s,
        observations=env.obs_spec,
        action=ActionSpec(spec.input_name, spec.input_unit, low, high),
        cost={"Q": list(spec.Q), "R": spec.R},
        training=training,
        export={
            "exporter": f"torch {torch.__version__} onnx.export (dynamo)",
            "opset": OPSET,
            "obs_scale": obs_scale.tolist(),
            "inside_graph": "obs / obs_scale -> deterministic actor -> unscale to action bounds -> clip",
            "parity_samples": int(len(physical)),
            "parity_max_abs_error": error,
            "parity_reference": "stable-baselines3 predict(deterministic=True)",
        },
    )
    attach_card(graph, card)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    onnx.save(graph, str(path))
    return error


__all__ = ["BadInput", "ExportFailed", "export_policy", "parity_observations"]
