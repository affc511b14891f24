"""Train TD-MPC2 on a plant's environment, then export it (:mod:`cfdeploy.training.tdmpc2.export`).

Same environments, reward and observation as the stable-baselines3
controllers (:mod:`cfdeploy.training.envs`). Data are collected by the
planner itself (after ``seed_steps`` of uniform random actions), one model
update per environment step, as in the paper. The training leaves
``tdmpc2.pt`` (the weights and both settings records), ``tdmpc2.train.json``
(the record, with the learning curve), ``tdmpc2.curve.png`` and the two
graphs.

A warm start (``settings.warm_start``: :mod:`cfdeploy.training.warm_start`)
seeds the buffer with the LQI's demonstrations instead of random actions and
pretrains on them for ``fit_steps`` updates with the policy prior cloned to
the LQI (``Agent.update``'s ``clone``) while the world model, the reward and
the Q-ensemble learn the LQI's data; then the planner acts from the first
step, and for the first ``hold_steps`` steps the prior is still cloned, not
moved towards a Q that has not learnt yet. The LQI is a linear map of the
observation: every state in the buffer has its label, the planner's too.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cfdeploy.runtime.errors import BadInput
from cfdeploy.training.envs import EnvOptions, PlantEnv
from cfdeploy.training.export import ExportFailed
from cfdeploy.training.provenance import TrainingFailed, code_version, plot_curve
from cfdeploy.training.tdmpc2.agent import Agent
from cfdeploy.training.tdmpc2.buffer import EpisodeBuffer
from cfdeploy.training.tdmpc2.config import TdMpc2Sizes, TdMpc2Training, settings_record
from cfdeploy.training.tdmpc2.export import export_tdmpc2, planner_file
from cfdeploy.training.warm_start import WarmStart, demonstrations, lqi_gains


@dataclass
class TdMpc2Result:
    """What a training wrote (the prior, its planner, the record, the learning curve) and its figures."""

    onnx_path: Path
    planner_path: Path
    config_path: Path
    curve_path: Path
    wall_time_s: float
    parity_error: float
    planner_parity_error: float


def _previous_record(checkpoint: Path) -> dict[str, Any]:
    record_path = checkpoint.with_suffix(".train.json")
    if not record_path.is_file():
        return {}
    record = json.loads(record_path.read_text())
    return {k: record.get(k) for k in ("steps", "seed", "wall_time_s", "continued_from")}


class LqiLabels:
    """The LQI's command for scaled observations, in TD-MPC2's normalised actions (the prior's clone targets).

    The LQI is a row of gains over the observation, clipped to the actuator's
    bounds; the targets are clipped inside the prior's tanh (+-0.995), as the
    TD3 warm start's are.
    """

    def __init__(self, env: PlantEnv):
        low, high = env.plant_spec.u_bounds
        self.low, self.high = float(low), float(high)
        self.mid, self.half = 0.5 * (self.high + self.low), 0.5 * (self.high - self.low)
        gains = lqi_gains(env.plant_name, [o.name for o in env.obs_spec]) * env.obs_scale
        self.gains = torch.as_tensor(gains, dtype=torch.float32).reshape(-1, 1)

    def __call__(self, obs: torch.Tensor) -> torch.Tensor:
        command = torch.clamp(obs @ self.gains, self.low, self.high)
        return torch.clamp((command - self.mid) / self.half, -0.995, 0.995)


def _warm_start(agent: Agent, buffer: EpisodeBuffer, settings, warm: WarmStart, opt: TdMpc2Training,
                labels: LqiLabels, log: Callable[[str], None] | None) -> tuple[dict[str, Any], np.ndarray]:
    """The demonstrations as the buffer's seed data and ``warm.fit_steps`` updates on them with the prior cloned.

    Returns the record (``warm_start`` of the card) and the clean episodes' scaled observations (where the
    prior is measured against the LQI as the training goes on).
    """
    demos = demonstrations(PlantEnv(settings.plant, EnvOptions(**settings.env)), warm, opt.discount, settings.seed)
    sent = ((demos.sent - labels.mid) / labels.half).reshape(-1, 1)
    for i in range(len(demos.obs)):  # the demonstrations' episodes: a sampled window never crosses from one to the next
        buffer.add(demos.obs[i], sent[i], demos.reward[i], demos.next_obs[i], int(demos.episode[i]))
    losses = []
    for k in range(warm.fit_steps):
        obs, action, reward = buffer.sample(opt.batch_size)
        losses.append(agent.update(obs, action, reward, clone=labels(obs))["clone"])
        if log is not None and (k + 1) % 500 == 0:
            log(f"warm start: update {k + 1} clone mse {np.mean(losses[-100:]):.2e}")
    record = {**asdict(warm), "transitions": int(len(demos.obs)), "fit_mse": float(np.mean(losses[-100:])),
              "demonstration_mean_return": float(np.sum(demos.reward) / warm.episodes)}
    clean = demos.obs[demos.episode % 2 == 0]  # the clean episodes: the states the LQI itself visits
    return record, clean[:: max(1, len(clean) // 2000)]


def _prior_gap(agent: Agent, labels: LqiLabels, obs: np.ndarray) -> float:
    """RMS difference of the prior's mean from the LQI on ``obs``, as a fraction of the actuator's range."""
    with torch.no_grad():
        x = torch.as_tensor(obs)
        mean, _, _ = agent.model.policy(agent.model.encode(x), torch.zeros(len(obs), 1))
        return float(torch.sqrt(torch.mean((mean - labels(x)) ** 2)) / 2.0)


def train_tdmpc2(settings, out_dir: Path, progress: Callable[[int, int], None] | None = None,
                 sizes=None, opt=None, log: Callable[[str], None] | None = None, init: Path | None = None,
                 episodes: Callable[[int, float], None] | None = None) -> TdMpc2Result:
    """Train on ``settings.plant`` for ``settings.steps`` environment steps, then export (see the module doc).

    ``episodes(done, mean_return)``: at the end of every episode, the mean return of the last ten.
    """
    torch.set_num_threads(1)
    sizes = sizes or TdMpc2Sizes()
    opt = opt or TdMpc2Training(seed_steps=min(TdMpc2Training().seed_steps, max(settings.steps // 5, 10)))
    warm = None
    if settings.warm_start is not None:
        warm = WarmStart(**settings.warm_start)
        warm.check("tdmpc2")
        if init is not None:
            raise BadInput("--warm-start begins a training; --init goes on from one: give one of the two")
        opt = replace(opt, seed_steps=0)  # the demonstrations are the seed data: no uniformly random actions
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    env = PlantEnv(settings.plant, EnvOptions(**settings.env))
    low, high = float(env.action_space.low[0]), float(env.action_space.high[0])
    n_obs = env.observation_space.shape[0]
    torch.manual_seed(settings.seed)
    np_rng = np.random.default_rng(settings.seed)
    agent = Agent(n_obs, 1, sizes, opt)
    agent.seed(settings.seed)
    if init is not None:  # go on from a saved model: the seed data come from its planner, not random actions
        state = torch.load(init, weights_only=True)
        agent.model.load_state_dict(state["model"])
    buffer = EpisodeBuffer(opt.buffer_size, n_obs, 1, sizes.horizon, np_rng)
    episode, warm_record, labels, hold, hold_losses = 0, None, None, 0, []
    if warm is not None:
        t_warm = time.perf_counter()
        labels = LqiLabels(env)
        warm_record, lqi_states = _warm_start(agent, buffer, settings, warm, opt, labels, log)
        warm_record["pretraining_s"] = round(time.perf_counter() - t_warm, 1)  # not in wall_time_s, as the SB3 warm start
        gaps = [[0, round(_prior_gap(agent, labels, lqi_states), 5)]]
        episode, hold = warm.episodes, warm.hold_steps  # the training's episodes follow the demonstrations'
    t0 = time.perf_counter()
    obs, _ = env.reset(seed=settings.seed)
    first, ep_return = True, 0.0
    curve_steps: list[int] = []
    curve_returns: list[float] = []
    last_losses: dict[str, float] = {}
    for step in range(settings.steps):
        if step < opt.seed_steps and init is None:
            a = np_rng.uniform(-1.0, 1.0, size=1).astype(np.float32)
        else:
            a = agent.act(obs, first, explore=True).astype(np.float32)
        first = False
        u = low + 0.5 * (a + 1.0) * (high - low)
        next_obs, reward, terminated, truncated, _ = env.step(u)
        buffer.add(obs, a, reward, next_obs, episode)
        ep_return += float(reward)
        obs = next_obs
        if terminated or truncated:
            curve_steps.append(step + 1)
            curve_returns.append(ep_return)
            if episodes is not None:
                episodes(step + 1, float(np.mean(curve_returns[-10:])))
            if log is not None:
                log(f"episode {episode} step {step + 1} return {ep_return:.2f} {last_losses}")
            obs, _ = env.reset()
            first, episode, ep_return = True, episode + 1, 0.0
        if step + 1 >= opt.seed_steps and buffer.size > sizes.horizon + 1:
            updates = opt.seed_steps if step + 1 == opt.seed_steps else 1  # the paper pretrains on the seed data
            for _ in range(min(updates, 1000)):
                batch = buffer.sample(opt.batch_size)
                last_losses = agent.update(*batch, clone=labels(batch[0]) if labels is not None and step < hold else None)
                if step < hold:
                    hold_losses.append(last_losses["clone"])
        if warm is not None and (step + 1) % 500 == 0:
            gaps.append([step + 1, round(_prior_gap(agent, labels, lqi_states), 5)])
        if progress is not None and (step + 1) % 500 == 0:
            progress(step + 1, settings.steps)
    wall = time.perf_counter() - t0
    if progress is not None:
        progress(settings.steps, settings.steps)
    curve_path = out_dir / "tdmpc2.curve.png"
    plot_curve(curve_path, curve_steps, curve_returns, f"{settings.plant} / tdmpc2: learning curve")
    training_record = {
        "algorithm": "tdmpc2",
        "library": "cfdeploy.training.tdmpc2 (written from the paper)",
        "torch": torch.__version__,
        "steps": settings.steps,
        "seed": settings.seed,
        "wall_time_s": round(wall, 1),
        "code_version": code_version(),
        "settings": {"plant": settings.plant, "env": settings.env, **settings_record(sizes, opt)},
        "continued_from": None if init is None else {"checkpoint": Path(init).name, **_previous_record(Path(init))},
        **({} if warm_record is None else {"warm_start": {
            **warm_record, "hold_mse": float(np.mean(hold_losses[-100:])) if hold_losses else None, "prior_vs_lqi": gaps}}),
        "episodes": len(curve_returns),
        "final_mean_return": float(np.mean(curve_returns[-10:])) if curve_returns else None,
        "final_losses": last_losses,
        **env.vehicle_record(),
    }
    torch.save({"model": agent.model.state_dict(), "sizes": asdict(sizes), "opt": asdict(opt)}, out_dir / "tdmpc2.pt")
    config_path = out_dir / "tdmpc2.train.json"
    record = {**training_record, "curve": [curve_steps, curve_returns]}
    config_path.write_text(json.dumps(record, indent=1) + "\n")
    onnx_path = out_dir / "tdmpc2.onnx"
    try:
        prior_error, planner_error = export_tdmpc2(agent, PlantEnv(settings.plant, EnvOptions(**settings.env)), onnx_path, training_record)
    except ExportFailed as exc:
        raise TrainingFailed(f"export of {out_dir / 'tdmpc2.pt'} failed: {exc}") from None
    record["parity_max_abs_error"] = prior_error
    record["planner_parity_max_abs_error"] = planner_error
    config_path.write_text(json.dumps(record, indent=1) + "\n")
    return TdMpc2Result(onnx_path, planner_file(onnx_path), config_path, curve_path, wall, prior_error, planner_error)
