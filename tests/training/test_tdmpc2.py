"""TD-MPC2: its parts (SimNorm, two-hot regression, the MPPI update), a short training end to end,
the exported planner against the torch planner, and the planner running in the loop.

The training here is as short as the code allows: it tests the pipeline, not the policy.
"""

from __future__ import annotations

import json
import math

import numpy as np
import onnxruntime as ort
import pandas as pd
import pytest
import torch
from cli_helpers import assert_one_line_error, cfdeploy

from cfdeploy.controllers.load import load_policy
from cfdeploy.controllers.planner import PlannerController
from cfdeploy.training.export import PARITY_TOLERANCE
from cfdeploy.training.settings import TrainSettings
from cfdeploy.training.tdmpc2 import (
    Planner,
    SimNorm,
    TdMpc2Sizes,
    TdMpc2Training,
    WorldModel,
    bin_values,
    noise_shapes,
    soft_ce,
    symexp,
    symlog,
    two_hot,
    two_hot_inv,
)
from cfdeploy.training.tdmpc2.export import NEAR_TIE, PLANNER_INPUTS, PLANNER_PARITY_TOLERANCE, planner_file
from cfdeploy.training.tdmpc2.train import train_tdmpc2
from sim.plants import PLANTS

pytestmark = pytest.mark.filterwarnings("ignore:.*LeafSpec.*:FutureWarning")
SIZES = TdMpc2Sizes()


# -- the parts ----------------------------------------------------------------------------------------


def test_simnorm_puts_each_group_on_a_simplex():
    x = torch.randn(5, 32) * 10
    y = SimNorm(8)(x)
    groups = y.reshape(5, 4, 8)
    assert y.shape == x.shape
    assert torch.all(groups >= 0)
    assert torch.allclose(groups.sum(-1), torch.ones(5, 4), atol=1e-6)
    # Within a group the order is kept (a softmax), across groups they are independent.
    assert torch.equal(groups.argmax(-1), x.reshape(5, 4, 8).argmax(-1))


def test_symlog_inverts_and_two_hot_round_trips_across_the_range():
    x = torch.tensor([[-900.0], [-37.5], [-1.0], [-0.01], [0.0], [0.3], [12.0], [500.0]])
    assert torch.allclose(symexp(symlog(x)), x, rtol=1e-5, atol=1e-6)
    target = two_hot(x, SIZES)
    assert torch.allclose(target.sum(-1), torch.ones(len(x)))
    assert int(((target > 0).sum(-1) <= 2).all())  # two adjacent bins at most
    nonzero = [torch.nonzero(row).flatten().tolist() for row in target]
    assert all(len(ix) == 1 or ix[1] - ix[0] == 1 for ix in nonzero)
    # Decoding the two-hot vector (as logits: its log) gives the value back.
    decoded = two_hot_inv(torch.log(target + 1e-30), bin_values(SIZES))
    assert torch.allclose(decoded, x, rtol=1e-4, atol=1e-4)


def test_two_hot_clips_values_beyond_the_support():
    big = torch.tensor([[1e9], [-1e9]])
    target = two_hot(big, SIZES)
    assert target[0, -1] == 1.0 and target[1, 0] == 1.0


@pytest.mark.slow
def test_soft_cross_entropy_is_smallest_at_the_target():
    logits = torch.zeros(1, SIZES.num_bins, requires_grad=True)
    target = torch.tensor([[-3.7]])
    opt = torch.optim.Adam([logits], lr=0.1)
    for _ in range(300):
        opt.zero_grad()
        soft_ce(logits, target, SIZES).sum().backward()
        opt.step()
    assert abs(float(two_hot_inv(logits.detach(), bin_values(SIZES))) - (-3.7)) < 0.05


class KnownValue(Planner):
    """MPPI over a known return: -(a_0 - 0.3)^2 - (a_1 + 0.5)^2 - (a_2 - 0.1)^2 (no networks in the score)."""

    best = torch.tensor([0.3, -0.5, 0.1]).reshape(3, 1, 1)

    def value(self, z, actions, term_eps):
        return -((actions - self.best) ** 2).sum(dim=(0, 2)).unsqueeze(1)


def _noise(sizes: TdMpc2Sizes, seed: int) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    out = {k: torch.randn(v, generator=g) for k, v in noise_shapes(sizes).items() if k != "gumbel"}
    out["gumbel"] = -torch.log(-torch.log(torch.rand(noise_shapes(sizes)["gumbel"], generator=g).clamp(1e-10, 1 - 1e-7)))
    return out


def test_mppi_refits_the_mean_towards_the_best_trajectory_and_narrows():
    sizes = TdMpc2Sizes(iterations=6, num_samples=256, num_elites=32, num_pi_trajs=0)
    planner = KnownValue(WorldModel(3, 1, sizes), 0.99).eval()
    noise = _noise(sizes, 0)
    with torch.no_grad():
        action, mean = planner(torch.zeros(1, 3), torch.zeros(3, 1), noise["pi_eps"], noise["eps"], noise["term_eps"], noise["gumbel"])
    assert torch.allclose(mean, KnownValue.best.reshape(3, 1), atol=0.08), mean
    assert abs(float(action) - 0.3) < 0.15


def test_mppi_warm_start_is_the_previous_plan_shifted_by_one_step():
    sizes = TdMpc2Sizes(iterations=1, num_samples=64, num_elites=64, num_pi_trajs=0, min_std=1e-6, max_std=1e-6)
    planner = KnownValue(WorldModel(3, 1, sizes), 0.99).eval()
    noise = _noise(sizes, 1)
    prev = torch.tensor([[0.9], [-0.4], [0.7]])
    with torch.no_grad():
        _, mean = planner(torch.zeros(1, 3), prev, noise["pi_eps"], noise["eps"], noise["term_eps"], noise["gumbel"])
    # With (almost) no spread every sample is the warm start itself: [prev_1, prev_2, 0].
    assert torch.allclose(mean, torch.tensor([[-0.4], [0.7], [0.0]]), atol=1e-4)


# -- a short training, exported, planning in the loop ---------------------------------------------


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    out = tmp_path_factory.mktemp("tdmpc2")
    settings = TrainSettings(plant="nmp", algo="tdmpc2", steps=300, seed=3)
    result = train_tdmpc2(settings, out, opt=TdMpc2Training(seed_steps=100, batch_size=32))
    return result


@pytest.mark.train
def test_training_writes_the_prior_the_planner_the_curve_and_the_config(trained):
    assert trained.onnx_path.name == "tdmpc2.onnx" and trained.planner_path == planner_file(trained.onnx_path)
    assert trained.planner_path.is_file() and trained.curve_path.is_file()
    record = json.loads(trained.config_path.read_text())
    assert record["algorithm"] == "tdmpc2" and record["steps"] == 300 and record["seed"] == 3
    assert record["settings"]["sizes"]["horizon"] == SIZES.horizon and "sizes_why" in record["settings"]
    assert record["parity_max_abs_error"] < PARITY_TOLERANCE and record["planner_parity_max_abs_error"] < PLANNER_PARITY_TOLERANCE
    assert math.isfinite(record["final_losses"]["consistency"])


@pytest.mark.train
def test_the_card_names_the_planner_and_states_the_sizes(trained):
    proc = cfdeploy("inspect", trained.onnx_path)
    assert proc.returncode == 0, proc.stderr
    assert "tdmpc2.planner.onnx" in proc.stdout and "latent_dim" in proc.stdout


@pytest.mark.train
def test_onnx_planner_matches_the_torch_planner_on_the_same_inputs_and_noise(trained):
    controller = load_policy(trained.onnx_path, PLANTS["nmp"].spec)
    assert isinstance(controller, PlannerController)
    n_obs = len(controller.card.observations)
    state = torch.load(trained.onnx_path.with_suffix(".pt"), weights_only=True)
    model = WorldModel(n_obs, 1, TdMpc2Sizes(**state["sizes"]))
    model.load_state_dict(state["model"])
    planner = Planner(model, 0.99).eval()
    scale = torch.tensor(controller.card.export["obs_scale"], dtype=torch.float32).reshape(1, -1)
    low, high = controller.card.action.low, controller.card.action.high
    session = ort.InferenceSession(str(trained.planner_path), providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(0)
    worst, ties = 0.0, 0
    for _ in range(200):
        obs = (rng.normal(size=(1, n_obs)) * scale.numpy()).astype(np.float32)
        feed = {"obs": obs, "prev_mean": rng.uniform(-1, 1, (SIZES.horizon, 1)).astype(np.float32),
                **{k: v.numpy() for k, v in _noise(SIZES, int(rng.integers(1 << 30))).items()}}
        with torch.no_grad():
            planner.decision_gaps = []
            a, mean = planner(torch.as_tensor(obs) / scale, *(torch.as_tensor(feed[k]) for k in PLANNER_INPUTS[1:]))
            gaps, planner.decision_gaps = planner.decision_gaps, None
        u_torch = low + 0.5 * (float(a) + 1.0) * (high - low)
        u_onnx, mean_onnx, u_mean_onnx = session.run(["planned_action", "planned_mean", "mean_action"], feed)
        u_mean_torch = low + 0.5 * (float(mean[0, 0]) + 1.0) * (high - low)
        error = max(abs(float(u_onnx[0, 0]) - u_torch) / (high - low), float(np.max(np.abs(mean_onnx - mean.numpy()))),
                    abs(float(u_mean_onnx[0, 0]) - u_mean_torch) / (high - low))
        if error < PLANNER_PARITY_TOLERANCE:
            worst = max(worst, error)
        else:  # only where torch's own elite boundary or draw was a near-tie may float32 decide it otherwise
            assert min(gaps) < NEAR_TIE, (error, min(gaps))
            ties += 1
    assert worst < PLANNER_PARITY_TOLERANCE and ties <= 0.02 * 200


@pytest.mark.train
def test_a_prior_missing_the_gate_by_float32_rounding_is_exported_in_float64(trained):
    """An AUV rudder in degrees misses 1e-5 by float32 rounding alone; the prior is then built in float64."""
    from cfdeploy.training.envs import EnvOptions, PlantEnv
    from cfdeploy.training.export import ExportFailed
    from cfdeploy.training.tdmpc2 import Agent, TdMpc2Sizes, TdMpc2Training
    from cfdeploy.training.tdmpc2.export import _export, _modules, gate_prior

    state = torch.load(trained.onnx_path.with_suffix(".pt"), weights_only=True)
    env = PlantEnv("nmp", EnvOptions())
    agent = Agent(env.observation_space.shape[0], 1, TdMpc2Sizes(**state["sizes"]), TdMpc2Training(**state["opt"]))
    agent.model.load_state_dict(state["model"])
    low, high = env.plant_spec.u_bounds
    scale = np.asarray(env.obs_scale, dtype=np.float64)
    prior, _ = _modules(agent, scale, low, high)
    graph = _export(prior, (torch.zeros(1, len(scale)),), ["obs"], ["action"])
    physical = (np.random.default_rng(2).normal(0.0, 1.0, size=(2000, len(scale))) * scale).astype(np.float32)
    _, passed = gate_prior(agent, scale, low, high, prior, graph, physical)
    float32_error = passed["parity_max_abs_error"]
    assert passed["precision"] == "float32" and 0.0 < float32_error < PARITY_TOLERANCE

    wide_graph, wide = gate_prior(agent, scale, low, high, prior, graph, physical, tolerance=float32_error)
    assert wide["precision"] == "float64" and wide["float32_graph_parity_max_abs_error"] == float32_error
    assert wide["parity_max_abs_error"] < float32_error / 100
    session = ort.InferenceSession(wide_graph.SerializeToString(), providers=["CPUExecutionProvider"])
    got = np.array([session.run(None, {"obs": row[None]})[0][0, 0] for row in physical[:200]])
    with torch.no_grad():
        assert np.max(np.abs(got - prior(torch.as_tensor(physical[:200])).numpy().reshape(-1))) <= 2 * float32_error
    other, _ = _modules(agent, scale * 2.0, low, high)  # a graph that computes something else is wrong, not imprecise
    with pytest.raises(ExportFailed, match="parity error of the prior"):
        gate_prior(agent, scale, low, high, other, graph, physical, tolerance=float32_error)


def _sim(policy, out, *extra):
    proc = cfdeploy("sim", "--plant", "nmp", "--policy", policy, "--no-margins", "--duration", "8", "--out", out, *extra)
    assert proc.returncode == 0, proc.stderr
    log = pd.read_csv(out / "log.csv")
    manifest = json.loads((out / "manifest.json").read_text())
    return log, manifest


@pytest.mark.train
def test_the_loop_runs_the_planner_reproducibly_from_its_seed(trained, tmp_path):
    log_a, manifest = _sim(trained.onnx_path, tmp_path / "a")
    log_b, _ = _sim(trained.onnx_path, tmp_path / "b")
    log_c, _ = _sim(trained.onnx_path, tmp_path / "c", "--seed", "7")
    u = [c for c in log_a.columns if c.startswith("u ")][0]
    assert manifest["controller"]["runs"] == "planner (MPPI)"
    assert manifest["controller"]["planner"] == "tdmpc2.planner.onnx"
    assert np.array_equal(log_a[u].to_numpy(), log_b[u].to_numpy())  # same seed: the same run, tick for tick
    assert not np.array_equal(log_a[u].to_numpy(), log_c[u].to_numpy())  # the planner samples: another seed, another run


@pytest.mark.train
def test_the_paper_s_elite_draw_is_an_option_and_the_manifest_says_which_action_ran(trained, tmp_path):
    log_mean, manifest_mean = _sim(trained.onnx_path, tmp_path / "mean")
    log_elite, manifest_elite = _sim(trained.onnx_path, tmp_path / "elite", "--planner-action", "elite")
    u = [c for c in log_mean.columns if c.startswith("u ")][0]
    assert manifest_mean["controller"]["planner_action"].startswith("mean")
    assert manifest_elite["controller"]["planner_action"].startswith("elite")
    assert not np.array_equal(log_mean[u].to_numpy(), log_elite[u].to_numpy())
    proc = cfdeploy("sim", "--plant", "nmp", "--policy", trained.onnx_path, "--planner-action", "best", "--out", tmp_path / "bad")
    assert_one_line_error(proc, "--planner-action", match_case=True)


@pytest.mark.train
def test_no_plan_runs_the_prior_alone_and_says_so(trained, tmp_path):
    log_plan, _ = _sim(trained.onnx_path, tmp_path / "plan")
    log_prior, manifest = _sim(trained.onnx_path, tmp_path / "prior", "--no-plan")
    u = [c for c in log_plan.columns if c.startswith("u ")][0]
    assert manifest["controller"]["runs"] == "policy prior only (--no-plan)"
    assert not np.allclose(log_plan[u].to_numpy(), log_prior[u].to_numpy())


@pytest.mark.train
def test_a_missing_planner_is_one_line(trained, tmp_path):
    lonely = tmp_path / "tdmpc2.onnx"
    lonely.write_bytes(trained.onnx_path.read_bytes())
    proc = cfdeploy("sim", "--plant", "nmp", "--policy", lonely, "--no-margins", "--out", tmp_path / "run")
    assert_one_line_error(proc, "tdmpc2.planner.onnx is missing", match_case=True)
    assert cfdeploy("sim", "--plant", "nmp", "--policy", lonely, "--no-margins", "--no-plan", "--duration", "2",
                    "--out", tmp_path / "prior").returncode == 0


@pytest.mark.train
def test_the_planner_graph_given_as_the_policy_is_one_line(trained, tmp_path):
    proc = cfdeploy("sim", "--plant", "nmp", "--policy", trained.planner_path, "--no-margins", "--out", tmp_path / "run")
    assert_one_line_error(proc, "is a planner graph", match_case=True)
