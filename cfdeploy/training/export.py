"""Export a stable-baselines3 policy to ONNX: physical observation in, physical command out.

stable-baselines3's own export recipe leaves out what ``predict()`` does
around the network: here the graph divides the observation by its scale
(folded into the first layer's weights), runs the deterministic actor,
unscales the action to the actuator's bounds (TD3, DDPG: tanh output) and
clips it (every algorithm). The export passes
only if the ONNX graph matches ``predict()`` on at least 10,000 observations
from the training distribution to 1e-5 (physical units); the error found is
recorded in the card.

Where the float32 graph misses 1e-5 only by float32 rounding (an AUV rudder
of 20 degrees has a float32 resolution of 2e-6, and a wide actor sums
enough roundings to reach 3e-5), the graph is built again computing in
float64 (float32 in, as every controller; float64 out) and gated against the
same torch module run in float64, to 1e-5. "Only by rounding" is checked: the
float32 graph must still match ``predict()`` to 1e-4 of the action range, or
the export fails as before. The card records the precision and both errors.
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any, Callable

import numpy as np

from cfdeploy.controllers.onnx_io import OPSET, attach_card, strip_provenance
from cfdeploy.controllers.onnx_policy import latency_session_options
from cfdeploy.runtime.card import ActionSpec, ModelCard
from cfdeploy.runtime.errors import BadInput

PARITY_SAMPLES = 10_000
PARITY_TOLERANCE = 1e-5
ROUNDING_SHARE = 1e-4  # of the action range: a float32 graph further than this from predict() is wrong, not imprecise


class ExportFailed(Exception):
    pass


def _actor_layers(model) -> list:
    """The deterministic actor as a sequence of layers, first Linear first (the feature extractor only flattens)."""
    policy = model.policy
    if hasattr(model, "actor"):  # TD3 and DDPG: Linear, activation, ..., Linear, Tanh
        return list(policy.actor.mu)
    return [*policy.mlp_extractor.policy_net, policy.action_net]  # PPO: the Gaussian's mean


def _graph_module(model, obs_scale: np.ndarray, low: float, high: float, dtype: str = "float32"):
    """The exported function as a torch module: float32 observation in, command out.

    On a copy of the actor (the trained model is left as it is): the
    observation's scale is folded into the first layer's weights, and the
    unscaling of a tanh actor is one multiply and one add, so the graph has
    the fewest nodes onnxruntime must step through (each costs about half a
    microsecond). ``dtype="float64"`` computes in float64 and returns the
    command in float64.
    """
    import copy

    import torch
    from torch import nn

    wide = dtype == "float64"
    dt = torch.float64 if wide else torch.float32
    squash = hasattr(model, "actor")  # TD3 and DDPG: a deterministic tanh actor
    layers = [copy.deepcopy(layer) for layer in _actor_layers(model)]
    net = nn.Sequential(*layers).to(dt)
    first = net[0]
    if not isinstance(first, nn.Linear) or first.in_features != len(obs_scale):
        raise ExportFailed(f"the actor does not start with a linear layer over the {len(obs_scale)} observations")
    with torch.no_grad():
        first.weight.div_(torch.as_tensor(obs_scale, dtype=dt).reshape(1, -1))
    half = 0.5 * (high - low)

    class Exported(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.net = net
            self.register_buffer("gain", torch.tensor([[half]], dtype=dt))
            self.register_buffer("offset", torch.tensor([[low + half]], dtype=dt))
            self.register_buffer("low", torch.tensor([[low]], dtype=dt))
            self.register_buffer("high", torch.tensor([[high]], dtype=dt))

        def forward(self, obs: torch.Tensor) -> torch.Tensor:
            u = self.net(obs.to(torch.float64) if wide else obs)
            if squash:
                u = u * self.gain + self.offset  # tanh in [-1, 1] to [low, high]
            return torch.minimum(torch.maximum(u, self.low), self.high)

    return Exported().eval()


def onnx_graph(module, args: tuple, input_names=("obs",), output_names=("action",)):
    """``module`` exported by torch's dynamo exporter, provenance stripped (no paths of this machine)."""
    import logging

    import onnx
    import torch

    # The exporter warns, once per export, of torchvision's operators it skips: nothing of ours uses them.
    logging.getLogger("torch.onnx._internal.exporter._registration").setLevel(logging.ERROR)
    with tempfile.TemporaryDirectory() as tmp:
        raw_path = Path(tmp) / "raw.onnx"
        torch.onnx.export(module, args, str(raw_path), input_names=list(input_names), output_names=list(output_names),
                          opset_version=OPSET, dynamo=True, external_data=False, verbose=False)
        return strip_provenance(onnx.load(str(raw_path)))


def parity_session(graph):
    """A session on ``graph`` set as the runtime sets one (cfdeploy.controllers.onnx_policy)."""
    import onnxruntime as ort

    return ort.InferenceSession(graph.SerializeToString(), latency_session_options(), providers=["CPUExecutionProvider"])


def _run_each(graph, physical: np.ndarray) -> np.ndarray:
    """The graph on each observation alone, as the loop runs it."""
    session = parity_session(graph)
    return np.array([session.run(None, {"obs": physical[i:i + 1]})[0][0, 0] for i in range(len(physical))], dtype=np.float64)


def parity_gate(graph, expected: np.ndarray, physical: np.ndarray, action_range: float, build_wide: Callable[[], tuple],
                reference: str, wide_reference: str, what: str = "", deviation_key: str | None = None,
                tolerance: float | None = None) -> tuple[Any, dict[str, Any]]:
    """The graph that passes the parity gate on ``physical`` observations, and what its card says of the gate.

    ``graph`` must match ``expected`` (the reference's commands) within
    ``tolerance`` (default ``PARITY_TOLERANCE``). Where it misses by float32
    rounding alone (within ``ROUNDING_SHARE`` of ``action_range``),
    ``build_wide()`` gives the float64 graph and the torch module it was
    exported from, and that graph must match the module within the tolerance.
    ``deviation_key``: where the card also keeps the float64 graph's distance
    from ``expected``. ``what`` names the graph in the error (" of the prior").
    """
    import torch

    tolerance = PARITY_TOLERANCE if tolerance is None else tolerance
    n = len(physical)
    got = _run_each(graph, physical)
    error = float(np.max(np.abs(got - expected)))
    if error < tolerance:
        return graph, {"precision": "float32", "parity_max_abs_error": error, "parity_reference": reference}
    if not error < ROUNDING_SHARE * action_range:
        raise ExportFailed(f"ONNX parity error{what} {error:.3g} exceeds {tolerance:g} on {n} observations")
    wide_graph, wide = build_wide()
    with torch.no_grad():
        expected64 = wide(torch.from_numpy(physical)).numpy().reshape(-1)
    got64 = _run_each(wide_graph, physical)
    error64 = float(np.max(np.abs(got64 - expected64)))
    if not error64 < tolerance:
        raise ExportFailed(f"ONNX parity error{what} {error:.3g} (float32) and {error64:.3g} (float64) exceed {tolerance:g} "
                           f"on {n} observations")
    parity = {"precision": "float64", "parity_max_abs_error": error64, "float32_graph_parity_max_abs_error": error,
              "parity_reference": wide_reference}
    if deviation_key is not None:
        parity[deviation_key] = float(np.max(np.abs(got64 - expected)))
    return wide_graph, parity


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
    import torch

    spec = env.plant_spec
    low, high = spec.u_bounds
    obs_scale = np.asarray(env.obs_scale, dtype=np.float64)
    module = _graph_module(model, obs_scale, low, high)
    for name, tensor in module.state_dict().items():
        if not torch.all(torch.isfinite(tensor)):
            raise ExportFailed(f"the trained network holds non-finite weights ({name})")
    n_obs = len(env.obs_spec)
    dummy = (torch.zeros(1, n_obs, dtype=torch.float32),)
    graph = onnx_graph(module, dummy)
    session = parity_session(graph)
    scale32 = obs_scale.astype(np.float32)

    def act(scaled_obs: np.ndarray) -> np.ndarray:
        return session.run(None, {"obs": (scaled_obs * scale32).reshape(1, -1).astype(np.float32)})[0][0]

    # Parity against predict() on observations from the training distribution.
    physical = (parity_observations(act, env).astype(np.float64) * obs_scale).astype(np.float32)
    # predict() gets the float32 quotient the training environment computes.
    scaled = physical / scale32
    expected, _ = model.predict(scaled, deterministic=True)  # batched: one call
    expected = np.asarray(expected, dtype=np.float64).reshape(-1)

    def build_wide() -> tuple:
        wide = _graph_module(model, obs_scale, low, high, dtype="float64")
        return onnx_graph(wide, dummy), wide

    graph, parity = parity_gate(graph, expected, physical, high - low, build_wide,
                                reference="stable-baselines3 predict(deterministic=True)",
                                wide_reference="the same torch module in float64 (the trained weights, cast)",
                                deviation_key="predict_float32_max_abs_deviation")
    error = parity["parity_max_abs_error"]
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
            "inside_graph": "obs / obs_scale (folded into the first layer) -> deterministic actor -> unscale to action bounds -> clip",
            "parity_samples": int(len(physical)),
            **parity,
        },
    )
    attach_card(graph, card)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    onnx.save(graph, str(path))
    return error


__all__ = ["BadInput", "ExportFailed", "export_policy", "onnx_graph", "parity_gate", "parity_observations", "parity_session"]
