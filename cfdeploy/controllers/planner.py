"""TD-MPC2's planner in the loop: one MPPI planning step per tick, through onnxruntime, reproducible.

A TD-MPC2 controller ships as two graphs: ``tdmpc2.onnx``, the policy prior
(a controller like any other), and the planner its card names
(``export.planner.file``). The planner graph has fixed shapes and takes
every random draw as an input; this runtime draws them each tick from a
seeded generator (numpy's PCG64), so a run is reproducible from its seed,
and carries the plan's mean from one tick to the next (the warm start)
explicitly. ``reset()`` restarts both: a new run plans exactly as the last.

``cfdeploy.controllers.load.load_policy`` gives a model whose card names a
planner its planner, unless ``plan=False``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np

from cfdeploy.controllers.onnx_file import card_from_metadata, read_onnx
from cfdeploy.controllers.onnx_policy import OnnxController, direct_run, latency_session
from cfdeploy.runtime.card import check_card
from cfdeploy.runtime.errors import BadInput
from sim.plants.base import PlantSpec

NOISE_INPUTS = ("pi_eps", "eps", "term_eps", "gumbel")
# Which of the plan's actions is applied: the refitted mean's first step, or (the paper) an elite drawn by its score.
PLANNER_ACTIONS = ("mean", "elite")


class PlannerController:
    """The MPPI planner of a TD-MPC2 model; ``prior`` is the model's policy prior (an :class:`OnnxController`)."""

    def __init__(self, prior: OnnxController, spec: PlantSpec, seed: int = 0, action: str = "mean"):
        info = prior.card.export.get("planner")
        if not isinstance(info, dict) or not isinstance(info.get("file"), str):
            raise BadInput(f"{prior.path.name}: its card names no planner (export.planner.file)")
        path = prior.path.with_name(Path(info["file"]).name)
        if not path.is_file():
            raise BadInput(f"{prior.path.name}: its planner {path.name} is missing beside it (or run with --no-plan)")
        model = read_onnx(path)
        card = check_card(card_from_metadata(model.metadata, path.name), spec)
        if card.export.get("role") != "planner" or card.observations != prior.card.observations or card.period_s != prior.card.period_s:
            raise BadInput(f"{path.name} is not the planner of {prior.path.name} (its card differs: role, observations or period)")
        session = latency_session(model, path.name)
        declared = {name: tuple(shape) for name, shape in info.get("inputs", {}).items()}
        inputs = {i.name: i for i in session.get_inputs()}
        if action not in PLANNER_ACTIONS:
            raise BadInput(f"--planner-action must be one of {', '.join(PLANNER_ACTIONS)}, not {action!r}")
        outputs = [o.name for o in session.get_outputs()]
        if outputs != ["planned_action", "planned_mean", "mean_action"]:
            raise BadInput(f"{path.name}: the planner returns {', '.join(outputs)}; expected planned_action, planned_mean, mean_action")
        expected = ("obs", "prev_mean", *NOISE_INPUTS)
        if set(inputs) != set(expected):
            raise BadInput(f"{path.name}: the planner takes {', '.join(sorted(inputs))}; expected {', '.join(expected)}")
        for name in expected:
            shape = tuple(inputs[name].shape)
            if any(not isinstance(d, int) for d in shape) or declared.get(name) != shape:
                raise BadInput(f"{path.name}: input {name} has shape {list(shape)}, its card says {list(declared.get(name, ()))}")
        if tuple(inputs["obs"].shape) != (1, len(card.observations)):
            raise BadInput(f"{path.name}: input obs has shape {list(inputs['obs'].shape)}, expected [1, {len(card.observations)}]")
        self.prior = prior
        self.card = prior.card
        self.path = prior.path
        self.planner_path = path
        self.session = session
        self.seed = int(seed)
        self._buffers = {name: np.zeros(inputs[name].shape, dtype=np.float32) for name in expected}
        self._obs_row = self._buffers["obs"][0]
        self.action = action
        self._outputs = ["planned_action" if action == "elite" else "mean_action", "planned_mean"]
        self._sizes = info.get("sizes") or card.training.get("settings", {}).get("sizes", {})
        self._run = direct_run(session)
        self.reset()

    def reset(self) -> None:
        self._rng = np.random.Generator(np.random.PCG64(self.seed))
        self._buffers["prev_mean"][:] = 0.0

    def _draw(self) -> None:
        rng, b = self._rng, self._buffers
        for name in ("pi_eps", "eps", "term_eps"):
            rng.standard_normal(dtype=np.float32, out=b[name])
        u = rng.random(b["gumbel"].shape)
        b["gumbel"][:] = -np.log(-np.log(np.clip(u, 1e-10, 1.0 - 1e-7)))

    def act(self, obs: Sequence[float]) -> float:
        self._obs_row[:] = obs
        self._draw()
        action, mean = self._run(self._outputs, self._buffers)
        self._buffers["prev_mean"][:] = mean
        return float(action[0, 0])

    def linear_gain(self) -> np.ndarray | None:
        return None

    @property
    def smooth_policy(self) -> OnnxController:
        """What a Jacobian can be taken of (the planner samples): the policy prior."""
        return self.prior

    def describe(self) -> dict[str, Any]:
        applied = "the refitted mean's first step" if self.action == "mean" else "an elite drawn by its score (the paper)"
        return {**self.prior.describe(), "runs": "planner (MPPI)", "planner": self.planner_path.name, "planner_seed": self.seed,
                "planner_action": f"{self.action}: {applied}",
                "planner_sizes": {k: self._sizes.get(k) for k in ("latent_dim", "hidden_dim", "horizon", "iterations", "num_samples",
                                                                     "num_elites", "num_pi_trajs") if k in self._sizes}}
