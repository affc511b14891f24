"""Train DDPG, TD3 or PPO (stable-baselines3) on a plant's environment, then export it to ONNX with its card.

Defaults are the study's settings (docs/study.md): 200k steps, batch 256 (PPO
64), discount 0.99, tau 0.005, actor/critic learning rates 1e-4/1e-3, [64, 64]
ReLU networks with a tanh output, OU noise for DDPG, Gaussian for TD3 with
policy noise 0.2, clip 0.5 and delay 2, a 100k buffer, PPO clip 0.2.
stable-baselines3 has one learning rate per algorithm; the split
actor/critic rates are set on the optimizers here (and recorded).
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from cfdeploy.runtime.errors import BadInput
from cfdeploy.training.config import TRAINING
from cfdeploy.training.records import TrainingFailed, code_version, plot_curve
from cfdeploy.training.selection import Evaluation, Selection

ALGORITHMS = ("ddpg", "td3", "ppo", "tdmpc2")  # tdmpc2: cfdeploy.training.tdmpc2.train


@dataclass
class TrainSettings:
    plant: str
    algo: str
    steps: int = 200_000
    seed: int = 0
    gamma: float = 0.99
    tau: float = 0.005
    actor_lr: float = 1e-4
    critic_lr: float = 1e-3
    batch_size: int | None = None  # 256, PPO 64
    buffer_size: int = 100_000
    learning_starts: int = 1000
    hidden: tuple[int, ...] = (64, 64)
    exploration_sigma: float = 0.1  # fraction of the action range
    # stable-baselines3 adds the noise in its scaled action space [-1, 1], so exploration_sigma x half the range is
    # exploration_sigma only where the range is +-1 (the Crazyflie's +-0.2 N gets 1 %): exploration_std, where given,
    # is the std as a fraction of half the range, in that scaled space (what it says, whatever the range).
    exploration_std: float | None = None
    policy_noise: float = 0.2
    noise_clip: float = 0.5
    ppo_clip: float = 0.2
    ppo_n_steps: int = 2048
    ppo_initial_std: float | None = None  # PPO's initial action std, fraction of half the action range (None: 1, SB3's)
    # Speed (docs/training.md): environments stepped side by side, and for TD3/DDPG how often the agent learns.
    # n_envs environments give n_envs transitions per collection step; every train_freq collection steps the
    # agent takes gradient_steps gradient steps (stable-baselines3's own two knobs). The study's setting is
    # n_envs 1, train_freq 1, gradient_steps 1: one gradient step per environment step.
    n_envs: int = 1
    train_freq: int = 1
    gradient_steps: int = 1
    env: dict[str, Any] = field(default_factory=dict)
    # Begin where the LQI is (cfdeploy.training.warm_start.WarmStart's fields; None: from scratch, as the study).
    warm_start: dict[str, Any] | None = None

    def resolved_batch(self) -> int:
        return self.batch_size or (64 if self.algo == "ppo" else 256)


@dataclass(frozen=True)
class FastPreset:
    """``cfdeploy train --fast``: the settings that train in minutes what the study's take tens of minutes for.

    Within the study's cost and networks, five changes (docs/training.md): the agent decides every
    ``decision_s`` (a whole number of control periods, its action held between; the exported policy still
    runs every period), the potential-based shaping of the same cost (``--shaping``), and exploration wide enough to
    find the thrust that holds a height (TD3, DDPG; PPO's initial std likewise); and TD3 and DDPG take a
    gradient step every second decision. Fewer decisions, each worth more, so ``steps`` agent steps
    (``action_repeat`` times as many control periods). What the settings already say wins over the preset.
    """

    steps: int = 30_000
    decision_s: float = 0.04  # the agent's decision period: 4 of the Crazyflie's 10 ms periods, 1 of the others' 100 ms
    exploration_std: float = 0.3
    ppo_initial_std: float = 0.3
    train_freq: int = 2  # TD3, DDPG: a gradient step every second decision

    def action_repeat(self, plant: str) -> int:
        from sim.plants import PLANTS

        if plant not in PLANTS:
            raise BadInput(f"unknown plant {plant!r}; choose one of {', '.join(PLANTS)}")
        return max(1, round(self.decision_s / PLANTS[plant].spec.period_s))

    def apply(self, settings: TrainSettings, steps: int | None = None) -> TrainSettings:
        """``settings`` with the preset's; ``steps`` given by the user wins over the preset's."""
        from dataclasses import replace

        env = {"action_repeat": self.action_repeat(settings.plant), "shaping_discount": settings.gamma, **settings.env}
        changes: dict[str, Any] = {"env": env, "steps": steps or self.steps}
        if settings.algo in ("td3", "ddpg"):
            if settings.exploration_std is None:
                changes["exploration_std"] = self.exploration_std
            if settings.train_freq == 1:
                changes["train_freq"] = self.train_freq
        if settings.algo == "ppo" and settings.ppo_initial_std is None:
            changes["ppo_initial_std"] = self.ppo_initial_std
        return replace(settings, **changes)


FAST = FastPreset()

_CLASSES: dict[str, type] = {}


def algorithm_class(algo: str) -> type:
    """The stable-baselines3 class cfdeploy trains ``algo`` with: actor and critic at their own rates.

    stable-baselines3 has one learning rate per algorithm; these subclasses
    keep the two rates of docs/study.md (class attributes ``actor_lr`` and
    ``critic_lr``, saved with the model). ``algorithm_class("ppo").load(zip)``
    loads what ``train`` saved.
    """
    if algo in _CLASSES:
        return _CLASSES[algo]
    import torch
    from stable_baselines3 import DDPG, PPO, TD3
    from stable_baselines3.common.utils import update_learning_rate

    if algo in ("td3", "ddpg"):
        base = TD3 if algo == "td3" else DDPG

        class SplitLR(base):  # type: ignore[misc, valid-type]
            actor_lr = 1e-4
            critic_lr = 1e-3

            actor_hold_steps = 0  # a warm start's first steps: the actor held while the critic learns

            def _update_learning_rate(self, optimizers):  # stable-baselines3 hook
                rate = 0.0 if self.num_timesteps < self.actor_hold_steps else self.actor_lr
                self.logger.record("train/actor_lr", rate)
                update_learning_rate(self.actor.optimizer, rate)
                update_learning_rate(self.critic.optimizer, self.critic_lr)

        cls: type = SplitLR
    elif algo == "ppo":

        class SplitPPO(PPO):
            actor_lr = 1e-4
            critic_lr = 1e-3

            def _setup_model(self) -> None:
                super()._setup_model()
                policy = self.policy
                value_params = list(policy.mlp_extractor.value_net.parameters()) + list(policy.value_net.parameters())
                value_ids = {id(p) for p in value_params}
                actor_params = [p for p in policy.parameters() if id(p) not in value_ids]
                policy.optimizer = torch.optim.Adam(
                    [{"params": actor_params, "lr": self.actor_lr}, {"params": value_params, "lr": self.critic_lr}], eps=1e-5
                )

            actor_hold_steps = 0

            def _update_learning_rate(self, optimizers):
                groups = self.policy.optimizer.param_groups
                groups[0]["lr"] = 0.0 if self.num_timesteps < self.actor_hold_steps else self.actor_lr
                groups[1]["lr"] = self.critic_lr

        cls = SplitPPO
    else:
        raise BadInput(f"unknown algorithm {algo!r}; choose one of {', '.join(ALGORITHMS)}")
    cls.__name__ = cls.__qualname__ = {"td3": "TD3", "ddpg": "DDPG", "ppo": "PPO"}[algo]
    _CLASSES[algo] = cls
    return cls


def _make_model(settings: TrainSettings, env):
    import torch
    from stable_baselines3.common.noise import NormalActionNoise, OrnsteinUhlenbeckActionNoise

    low, high = env.action_space.low, env.action_space.high
    sigma = settings.exploration_sigma * (high - low) / 2.0
    if settings.exploration_std is not None:
        sigma = np.full_like(sigma, settings.exploration_std)
    net = list(settings.hidden)
    common = dict(gamma=settings.gamma, seed=settings.seed, verbose=0, device="cpu")
    cls = algorithm_class(settings.algo)
    cls.actor_lr, cls.critic_lr = settings.actor_lr, settings.critic_lr
    if settings.algo in ("ddpg", "td3"):
        noise = (OrnsteinUhlenbeckActionNoise if settings.algo == "ddpg" else NormalActionNoise)(np.zeros(1), sigma)
        if settings.n_envs > 1:
            from stable_baselines3.common.noise import VectorizedActionNoise

            noise = VectorizedActionNoise(noise, settings.n_envs)
        kwargs = dict(
            learning_rate=settings.actor_lr, buffer_size=settings.buffer_size, batch_size=settings.resolved_batch(),
            tau=settings.tau, learning_starts=settings.learning_starts, action_noise=noise,
            policy_kwargs=dict(net_arch=net, activation_fn=torch.nn.ReLU),
        )
        kwargs.update(train_freq=(settings.train_freq, "step"), gradient_steps=settings.gradient_steps)
        if settings.algo == "td3":
            kwargs.update(policy_delay=2, target_policy_noise=settings.policy_noise, target_noise_clip=settings.noise_clip)
        return cls("MlpPolicy", env, **kwargs, **common)
    return cls(
        "MlpPolicy", env, learning_rate=settings.actor_lr, n_steps=max(1, settings.ppo_n_steps // settings.n_envs), batch_size=settings.resolved_batch(),
        clip_range=settings.ppo_clip,
        policy_kwargs=dict(net_arch=dict(pi=net, vf=net), activation_fn=torch.nn.ReLU, **_ppo_std(settings, low, high)),
        **common,
    )


def _training_env(settings: TrainSettings, env_options):
    """``n_envs`` monitored environments side by side (stable-baselines3's DummyVecEnv), seeded seed, seed + 1, ..."""
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv

    from cfdeploy.training.envs import PlantEnv

    env = DummyVecEnv([lambda: Monitor(PlantEnv(settings.plant, env_options)) for _ in range(settings.n_envs)])
    env.seed(settings.seed)
    env.action_space.seed(settings.seed)
    return env


def _ppo_std(settings: TrainSettings, low, high) -> dict[str, float]:
    """PPO's initial log std where the settings give one: SB3's std of 1 is 5 times the Crazyflie's whole thrust range."""
    if settings.ppo_initial_std is None:
        return {}
    return {"log_std_init": float(np.log(settings.ppo_initial_std * float(high[0] - low[0]) / 2.0))}


def _continued_model(settings: TrainSettings, env, zip_path: Path):
    """The saved model at ``zip_path``, set to go on training on ``env`` at this training's rates."""
    if not zip_path.is_file():
        raise BadInput(f"--init: no saved training at {zip_path}")
    cls = algorithm_class(settings.algo)
    cls.actor_lr, cls.critic_lr = settings.actor_lr, settings.critic_lr
    try:
        model = cls.load(str(zip_path), env=env, device="cpu")
    except Exception as exc:  # a zip that stable-baselines3 cannot read: corrupt, or another algorithm's
        raise BadInput(f"--init: stable-baselines3 cannot load {zip_path} as {settings.algo} ({exc.__class__.__name__}: {exc})") from None
    model.actor_lr, model.critic_lr = settings.actor_lr, settings.critic_lr
    return model


def _previous_record(zip_path: Path) -> dict[str, Any]:
    """What the model table shows of the training gone on from: its steps, seed and wall time."""
    record_path = zip_path.with_suffix(".train.json")
    record = json.loads(record_path.read_text()) if record_path.is_file() else {}
    return {"checkpoint": zip_path.name, **{k: record.get(k) for k in ("steps", "seed", "wall_time_s", "continued_from")}}


@dataclass
class TrainResult:
    onnx_path: Path
    config_path: Path
    curve_path: Path
    wall_time_s: float
    parity_error: float


def train(settings: TrainSettings, out_dir: Path, progress: Callable[[int, int], None] | None = None,
          init: Path | None = None, episodes: Callable[[int, float], None] | None = None,
          selection: Selection | None = None,
          checkpoint: Callable[[Evaluation, Evaluation], None] | None = None) -> TrainResult:
    """Train, save the learning curve and the config, export to ONNX with parity gate; returns the paths.

    ``init``: a training saved by this function (its ``<algo>.zip``) to go on
    from, on this training's environment; the record says so (``continued_from``).
    ``progress(done, total)``: every 500 steps; ``episodes(done, mean_return)``: at
    the end of every episode, with the mean return of the last ten (what a
    sweep's early stopping reads).
    ``selection``: measure the policy every ``selection.every`` steps and at
    the end, and export the best (:mod:`cfdeploy.training.selection`);
    ``checkpoint(measured, best)`` after each.
    """
    if settings.plant not in TRAINING:
        raise BadInput(f"unknown plant {settings.plant!r}; choose one of {', '.join(TRAINING)}")
    if settings.algo not in ALGORITHMS:
        raise BadInput(f"unknown algorithm {settings.algo!r}; choose one of {', '.join(ALGORITHMS)}")
    if settings.steps < 1:
        raise BadInput("--steps must be at least 1")
    for option, value in (("--envs", settings.n_envs), ("--train-freq", settings.train_freq), ("--gradient-steps", settings.gradient_steps)):
        if value < 1:
            raise BadInput(f"{option} must be at least 1, not {value}")
    if settings.algo == "tdmpc2" and (settings.n_envs, settings.train_freq, settings.gradient_steps) != (1, 1, 1):
        raise BadInput("--envs, --train-freq and --gradient-steps are stable-baselines3's (DDPG, TD3, PPO); TD-MPC2 has its own loop")
    if selection is not None:
        selection.check(settings.plant, settings.algo)
    warm = None
    if settings.warm_start is not None:
        from cfdeploy.training.warm_start import WarmStart

        try:
            warm = WarmStart(**settings.warm_start)
        except TypeError as exc:
            raise BadInput(f"--warm-start: {exc}") from None
        warm.check(settings.algo)
        if init is not None:
            raise BadInput("--warm-start begins a training; --init goes on from one: give one of the two")
        if selection is not None and warm.hold_steps >= settings.steps:
            raise BadInput(f"--warm-start-hold {warm.hold_steps} holds the actor for the whole training ({settings.steps} steps): "
                           "--select-by would have no checkpoint of a trained actor to export")
    if settings.algo == "tdmpc2":
        from cfdeploy.training.tdmpc2.train import train_tdmpc2

        result = train_tdmpc2(settings, out_dir, progress=progress, init=init, episodes=episodes)
        return TrainResult(result.onnx_path, result.config_path, result.curve_path, result.wall_time_s, result.parity_error)
    import stable_baselines3
    import torch
    from stable_baselines3.common.callbacks import BaseCallback

    from cfdeploy.training.envs import EnvOptions, PlantEnv
    from cfdeploy.training.export import ExportFailed, export_policy

    torch.set_num_threads(1)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    env_options = EnvOptions(**settings.env)
    env = _training_env(settings, env_options)
    model = _make_model(settings, env) if init is None else _continued_model(settings, env, Path(init))
    curve_steps: list[int] = []
    curve_returns: list[float] = []
    algo = settings.algo
    stopped_at: list[int] = []  # --until-met: the step the training stopped at
    export_env = PlantEnv(settings.plant, env_options)  # every export's parity rollouts (each reseeds it)

    def measure_checkpoint(step: int) -> bool:
        """Export the policy as it is now, measure it, and keep its model where it is the best so far.

        A warm start's policy, before the training has moved its actor (step 0 and the hold), is measured and
        recorded but is not a candidate: what is exported is what the algorithm made of it.
        """
        assert selection is not None
        candidate = warm is None or step > warm.hold_steps
        folder = out_dir / "checkpoints"
        folder.mkdir(exist_ok=True)
        path = folder / f"{algo}-{step:07d}.onnx"
        try:
            export_policy(model, export_env, path, {"algorithm": algo, "checkpoint_step": step})
        except ExportFailed:
            return False  # a checkpoint that does not export is not a candidate
        measured = selection.measure(path, settings.plant, algo, step, candidate=candidate)
        best = selection.best()
        if best is measured:
            model.save(out_dir / f"{algo}.zip")
        if checkpoint is not None:
            checkpoint(measured, best)
        return measured.meets

    warm_record = None
    if warm is not None:
        from cfdeploy.training.warm_start import warm_start

        t_warm = time.perf_counter()
        warm_record = warm_start(model, PlantEnv(settings.plant, env_options), warm, algo, settings.gamma, settings.seed)
        warm_record["pretraining_s"] = round(time.perf_counter() - t_warm, 1)  # not in wall_time_s (the training proper)
        if selection is not None:
            measure_checkpoint(0)  # what the training begins from: recorded, never exported

    class Record(BaseCallback):
        reported = 0
        next_checkpoint = selection.every if selection is not None else None

        def _on_step(self) -> bool:
            for info in self.locals.get("infos", []):
                if "episode" in info:
                    curve_steps.append(self.num_timesteps)
                    curve_returns.append(float(info["episode"]["r"]))
                    if episodes is not None:
                        episodes(self.num_timesteps, float(np.mean(curve_returns[-10:])))
            if progress is not None and self.num_timesteps // 500 > self.reported:
                self.reported = self.num_timesteps // 500
                progress(self.num_timesteps, settings.steps)
            if self.next_checkpoint is not None and self.num_timesteps >= self.next_checkpoint and self.num_timesteps < settings.steps:
                self.next_checkpoint += selection.every
                if measure_checkpoint(self.num_timesteps) and selection.until_met:
                    stopped_at.append(self.num_timesteps)
                    return False  # --until-met: this one will do
            return True

    t0 = time.perf_counter()
    model.learn(total_timesteps=settings.steps, callback=Record())
    wall = time.perf_counter() - t0
    if progress is not None:
        progress(stopped_at[0] if stopped_at else settings.steps, settings.steps)
    curve_path = out_dir / f"{algo}.curve.png"
    plot_curve(curve_path, curve_steps, curve_returns, f"{settings.plant} / {algo}: learning curve")
    training_record = {
        "algorithm": algo,
        "library": f"stable-baselines3 {stable_baselines3.__version__}",
        "torch": torch.__version__,
        "steps": stopped_at[0] if stopped_at else settings.steps,
        "seed": settings.seed,
        "wall_time_s": round(wall, 1),
        "code_version": code_version(),
        **({} if init is None else {"continued_from": _previous_record(Path(init))}),
        **({} if warm_record is None else {"warm_start": warm_record}),
        "settings": {**asdict(settings), "batch_size": settings.resolved_batch(), "hidden": list(settings.hidden)},
        "episodes": len(curve_returns),
        "final_mean_return": float(np.mean(curve_returns[-10:])) if curve_returns else None,
        **env.envs[0].unwrapped.vehicle_record(),
    }
    config_path = out_dir / f"{algo}.train.json"
    if selection is None:
        # Save the trained model first: a failed export must not lose the training.
        model.save(out_dir / f"{algo}.zip")
    else:
        model.save(out_dir / f"{algo}.last.zip")  # the last policy is a candidate as well
        if not stopped_at:
            measure_checkpoint(settings.steps)
        best = selection.best()
        if best is None:
            raise TrainingFailed(f"no checkpoint of {out_dir} could be exported; the last model is {out_dir / (algo + '.last.zip')}")
        training_record["selection"] = {**selection.record(), "stopped_at": stopped_at[0] if stopped_at else None}
        if best.step != (stopped_at[0] if stopped_at else settings.steps):
            model = algorithm_class(algo).load(str(out_dir / f"{algo}.zip"), device="cpu")
    record = {**training_record, "curve": [curve_steps, curve_returns]}
    config_path.write_text(json.dumps(record, indent=1) + "\n")
    onnx_path = out_dir / f"{algo}.onnx"
    try:
        parity = export_policy(model, export_env, onnx_path, training_record)
    except ExportFailed as exc:
        raise TrainingFailed(f"export of {out_dir / (algo + '.zip')} failed: {exc}") from None
    record["parity_max_abs_error"] = parity
    config_path.write_text(json.dumps(record, indent=1) + "\n")
    return TrainResult(onnx_path, config_path, curve_path, wall, parity)


def export_saved(zip_path: Path) -> TrainResult:
    """Export a training saved by :func:`train` again (its ``<algo>.zip`` and ``<algo>.train.json``), beside it.

    A training whose export failed keeps its model; this exports it once the
    cause is mended, with the card the training would have written.
    """
    zip_path = Path(zip_path)
    config_path = zip_path.with_suffix(".train.json")
    if not zip_path.is_file():
        raise BadInput(f"{zip_path}: no such saved training")
    try:
        record = json.loads(config_path.read_text())
        algo, settings = record["algorithm"], record["settings"]
        plant, env = settings["plant"], settings.get("env", {})
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise BadInput(f"{config_path}: not the training record of {zip_path.name} ({exc.__class__.__name__}: {exc})") from None
    if algo not in ALGORITHMS or algo == "tdmpc2":
        raise BadInput(f"{config_path}: algorithm {algo!r} is not a stable-baselines3 training")
    from cfdeploy.training.envs import EnvOptions, PlantEnv
    from cfdeploy.training.export import ExportFailed, export_policy

    try:
        model = algorithm_class(algo).load(str(zip_path), device="cpu")
    except Exception as exc:  # a zip that stable-baselines3 cannot read: corrupt, or another library's
        raise BadInput(f"{zip_path}: stable-baselines3 cannot load it ({exc.__class__.__name__}: {exc})") from None
    training_record = {k: v for k, v in record.items() if k not in ("curve", "parity_max_abs_error")}
    onnx_path = zip_path.with_suffix(".onnx")
    try:
        parity = export_policy(model, PlantEnv(plant, EnvOptions(**env)), onnx_path, training_record)
    except ExportFailed as exc:
        raise TrainingFailed(f"export of {zip_path} failed: {exc}") from None
    record["parity_max_abs_error"] = parity
    config_path.write_text(json.dumps(record, indent=1) + "\n")
    curve_path = zip_path.with_suffix(".curve.png")
    return TrainResult(onnx_path, config_path, curve_path, float(record.get("wall_time_s", 0.0)), parity)
