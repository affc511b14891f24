"""A torch actor trained elsewhere (saved whole, or TorchScript) exported to ONNX, through our own parity gate.

The exported graph is the foreign network alone, in the network's own input
space; ``cfdeploy.controllers.foreign`` then builds the carded graph around
it from the declaration. The gate is ``parity_gate``, as for our own
exports: the ONNX graph must match the torch module on 10,000 inputs to
1e-5, or, missing only by float32 rounding, its float64 graph must. The
inputs are drawn from a standard normal in the network's input space (where
a normalising author's inputs live); torch is imported only here (the
``train`` extra).
"""

from __future__ import annotations

import copy
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from cfdeploy.controllers.onnx_io import OPSET, strip_provenance
from cfdeploy.runtime.errors import BadInput
from cfdeploy.training.export import PARITY_SAMPLES, ExportFailed, onnx_graph, parity_gate


def load_actor(path: Path):
    """The module in ``path``: TorchScript, or a module saved whole with ``torch.save(module)``."""
    import torch

    path = Path(path)
    if not path.is_file():
        raise BadInput(f"no torch file at {path}")
    try:
        return torch.jit.load(str(path), map_location="cpu").eval()
    except Exception:  # not TorchScript: try a pickled module
        pass
    try:
        module = torch.load(str(path), map_location="cpu", weights_only=False)
    except Exception as exc:
        raise BadInput(f"{path.name}: neither TorchScript nor a saved module ({type(exc).__name__}: "
                       f"{str(exc).splitlines()[0][:160] if str(exc) else ''})") from None
    if isinstance(module, dict):
        raise BadInput(f"{path.name} holds a state dict, not a module: save the module whole (torch.save(actor)) or as "
                       f"TorchScript (torch.jit.script(actor).save(...)), docs/bring_your_own_policy.md")
    if not isinstance(module, torch.nn.Module):
        raise BadInput(f"{path.name} holds a {type(module).__name__}, not a torch module")
    return module.eval()


def _graph(module, dummy, script: bool):
    """The module as ONNX: torch's dynamo exporter, or for TorchScript (``script``: dynamo cannot trace it) the TorchScript exporter."""
    import onnx
    import torch

    if not script:
        return onnx_graph(module, (dummy,))
    with tempfile.TemporaryDirectory() as tmp:
        raw = Path(tmp) / "raw.onnx"
        torch.onnx.export(module, (dummy,), str(raw), input_names=["obs"], output_names=["action"], opset_version=OPSET,
                          dynamo=False)
        return strip_provenance(onnx.load(str(raw)))


def _as_column(module, script: bool):
    """``module`` with its one action reshaped to (1, 1)."""
    import torch

    class Column(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.inner = module

        def forward(self, obs: torch.Tensor) -> torch.Tensor:
            return self.inner(obs).reshape(-1, 1)

    return torch.jit.script(Column().eval()) if script else Column().eval()


def export_actor(path: Path, n_obs: int, action_range: float, seed: int = 12345) -> tuple[Any, dict[str, Any]]:
    """The foreign actor of ``path`` as an ONNX graph (input ``obs`` (1, n), output ``action``) and its parity record."""
    import torch

    module = load_actor(path)
    script = isinstance(module, torch.jit.ScriptModule)
    dummy = torch.zeros(1, n_obs, dtype=torch.float32)
    try:
        with torch.no_grad():
            out = module(dummy)
    except Exception as exc:
        raise BadInput(f"{Path(path).name}: the module does not take a (1, {n_obs}) observation "
                       f"({' '.join(str(exc).split())[:160]})") from None
    if not isinstance(out, torch.Tensor) or out.numel() != 1:
        raise BadInput(f"{Path(path).name}: the module returns {tuple(getattr(out, 'shape', ()))}; a policy returns one action")
    if out.dim() != 2:  # (1,) or (): the graph returns (1, 1), as the runtime and the parity gate read it
        module = _as_column(module, script)
    try:
        graph = _graph(module, dummy, script)
    except Exception as exc:
        raise BadInput(f"{Path(path).name}: torch cannot export the module to ONNX ({' '.join(str(exc).split())[:200]})") from None
    inputs = np.random.default_rng(seed).standard_normal((PARITY_SAMPLES, n_obs)).astype(np.float32)
    with torch.no_grad():
        expected = np.array([module(torch.from_numpy(inputs[i:i + 1])).item() for i in range(len(inputs))])

    def build_wide() -> tuple:
        wide = copy.deepcopy(module).double()

        class Wide(torch.nn.Module):
            def __init__(self) -> None:
                super().__init__()
                self.inner = wide

            def forward(self, obs: torch.Tensor) -> torch.Tensor:
                return self.inner(obs.to(torch.float64))

        wrapped = torch.jit.script(Wide().eval()) if script else Wide().eval()
        return _graph(wrapped, dummy, script), wrapped

    try:
        graph, parity = parity_gate(graph, expected, inputs, action_range, build_wide,
                                    reference="the torch module (float32)", wide_reference="the torch module in float64")
    except ExportFailed as exc:
        raise BadInput(f"{Path(path).name}: {exc}") from None
    return graph, {**parity, "parity_samples": PARITY_SAMPLES, "exporter": f"torch {torch.__version__} onnx.export ({'TorchScript' if script else 'dynamo'})"}
