"""`cfdeploy sweep` on Ray Tune (a local instance, and a head on 127.0.0.1 started here), and `cfdeploy bench --address`.

The sweeps are CI-sized (600 steps: they test the pipeline, not the policy). The
head is a real `ray start --head` on the loopback, in a session of its own, torn
down by ending that session's processes (never `ray stop`, which would end every
Ray instance of the user on this machine).
"""

from __future__ import annotations

import contextlib
import importlib.util
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
from cli_helpers import assert_one_line_error, cfdeploy
from repo_paths import MODELS, ROOT
from virtual_vehicles import free_tcp_port

from cfdeploy.controllers.load import read_card
from cfdeploy.study.bench import Job, bench_tests, run_job

pytestmark = pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason="the sweep extra is not installed")
PNG = b"\x89PNG\r\n\x1a\n"
RAY = Path(sys.executable).with_name("ray")
HEAD_START_S = 120


def _wait_for_port(port: int, proc: subprocess.Popen, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"ray start exited with {proc.returncode}")
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=1):
                return
        except OSError:
            time.sleep(0.5)
    raise TimeoutError(f"no Ray head on 127.0.0.1:{port} after {timeout_s} s")


def _descendants(pid: int) -> list[int]:
    """Every process started by ``pid``, and by those, from /proc."""
    children: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        children.setdefault(int(fields[1]), []).append(int(stat.parent.name))
    found, todo = [], [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            found.append(child)
            todo.append(child)
    return found


@pytest.fixture(scope="module")
def ray_head():
    """A Ray head on 127.0.0.1 with 2 CPUs, offline, in a private temp dir; its address."""
    if not RAY.is_file():
        pytest.skip("no ray command beside this Python")
    port = free_tcp_port()
    temp = tempfile.mkdtemp(prefix="ray", dir="/tmp")  # short: Ray's unix sockets live under it
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0", "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0",  # 0: every port on 127.0.0.1
           "PYTHONPATH": os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH", "")) if p)}
    proc = subprocess.Popen([str(RAY), "start", "--head", "--block", "--node-ip-address=127.0.0.1", f"--port={port}",
                             "--include-dashboard=false", "--disable-usage-stats", "--num-cpus=2", f"--temp-dir={temp}"],
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        _wait_for_port(port, proc, HEAD_START_S)
        yield f"127.0.0.1:{port}"
    finally:
        # This head's processes only (its session, and whatever they started): `ray stop` would end every Ray of the user.
        for pid in [*_descendants(proc.pid), proc.pid]:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        proc.wait(timeout=30)
        shutil.rmtree(temp, ignore_errors=True)


def _sweep(out: Path, *args) -> tuple[subprocess.CompletedProcess, dict]:
    proc = cfdeploy("sweep", "--plant", "nmp", "--algo", "td3", "--steps", "600", "--eval-seeds", "1", "--jobs", "2",
                    "--out", out, *args)
    assert proc.returncode == 0, (proc.stdout[-3000:], proc.stderr[-3000:])
    return proc, json.loads((out / "sweep.json").read_text())


def _check_trial(item: dict) -> None:
    trial = Path(item["dir"])
    assert item["status"] == "done", item
    assert (trial / "td3.curve.png").read_bytes()[:8] == PNG
    record = json.loads((trial / "td3.train.json").read_text())
    assert record["steps"] == 600 and record["seed"] == item["seed"]
    card = read_card(trial / "td3.onnx")
    assert card.plant == "nmp" and card.training["seed"] == item["seed"]


@pytest.mark.train
@pytest.mark.timeout(300)
def test_a_local_sweep_trains_every_seed_and_exports_the_best_by_the_bench(tmp_path):
    out = tmp_path / "sweep"
    proc, record = _sweep(out, "--seeds", "2", "--early-stop", "none")
    trials = record["trials"]
    assert sorted(t["seed"] for t in trials) == [0, 1]
    for item in trials:
        _check_trial(item)
        assert set(item["tests"]) == {t.key for t in bench_tests("nmp")}
    best = max(trials, key=lambda t: (t["stable_fraction"], t["score"]))  # the most stable, then the highest score
    chosen = record["best"]["nmp"]["td3"]
    assert chosen["trial"] == best["trial"] and f"best nmp/td3: {best['trial']}" in proc.stdout
    exported = out / "best" / "nmp" / "td3.onnx"
    assert exported.read_bytes() == (Path(best["dir"]) / "td3.onnx").read_bytes()
    # The score is minus the mean ISE over the bench's tests, as the bench itself measures the exported policy.
    ise = [run_job(Job("run", test, "td3", str(exported), 0))["overall"]["ISE"] for test in bench_tests("nmp")]
    assert best["score"] == pytest.approx(-sum(ise) / len(ise), rel=1e-9)
    sim = cfdeploy("sim", "--plant", "nmp", "--policy", exported, "--out", tmp_path / "sim")
    assert sim.returncode == 0, sim.stderr
    assert json.loads((tmp_path / "sim" / "metrics.json").read_text())["status"] == "complete"


@pytest.mark.train
@pytest.mark.timeout(300)
def test_a_sweep_runs_on_the_ray_head_at_its_address(tmp_path, ray_head):
    out = tmp_path / "sweep"
    _, record = _sweep(out, "--seeds", "1", "--address", ray_head)  # ASHA, the default early stopping
    (item,) = record["trials"]
    _check_trial(item)
    assert item["ray"]["cluster"] == ray_head  # the trial ran on that cluster, not a local instance
    assert (out / "best" / "nmp" / "td3.onnx").is_file() and record["config"]["address"] == ray_head


@pytest.mark.train
@pytest.mark.timeout(300)
def test_an_optuna_search_draws_each_trial_within_its_space_and_exports_the_best(tmp_path):
    out = tmp_path / "optuna"
    proc, record = _sweep(out, "--search", "optuna", "--trials", "2", "--space", "tau=0.001:0.02:log",
                          "--space", "actor_lr=1e-5:1e-3:log", "--early-stop", "none")
    trials = record["trials"]
    assert len(trials) == 2 and record["config"]["search"] == "optuna"
    drawn = []
    for item in trials:
        _check_trial(item)
        settings = json.loads((Path(item["dir"]) / "td3.train.json").read_text())["settings"]
        assert 0.001 <= settings["tau"] <= 0.02 and 1e-5 <= settings["actor_lr"] <= 1e-3
        assert settings["tau"] == pytest.approx(item["hyperparameters"]["tau"])  # what Optuna drew is what trained
        drawn.append((settings["tau"], settings["actor_lr"]))
    assert drawn[0] != drawn[1]  # the searcher proposes, it does not repeat
    # The sweep's ranking: the most stable, the highest score, then the lowest seed and trial (600 steps train
    # nothing yet, learning starts at 1000: the two policies may tie).
    best = min(trials, key=lambda t: (-t["stable_fraction"], -t["score"], t["seed"], t["trial"]))
    assert record["best"]["nmp"]["td3"]["trial"] == best["trial"]
    assert (out / "best" / "nmp" / "td3.onnx").read_bytes() == (Path(best["dir"]) / "td3.onnx").read_bytes()


@pytest.mark.train
@pytest.mark.timeout(300)
def test_a_fast_sweep_exports_each_trials_best_checkpoint_and_ranks_by_it(tmp_path):
    out = tmp_path / "selected"
    proc, record = _sweep(out, "--seeds", "1", "--fast", "--select-by", "acceptance", "--select-every", "300",
                          "--early-stop", "none")
    (item,) = record["trials"]
    train_record = json.loads((Path(item["dir"]) / "td3.train.json").read_text())
    settings = train_record["settings"]
    assert settings["exploration_std"] == pytest.approx(0.3) and settings["env"]["shaping_discount"] == pytest.approx(0.99)
    selection = train_record["selection"]
    assert [c["step"] for c in selection["checkpoints"]] == [300, 600]
    assert item["selection"]["step"] == selection["best_step"] and item["selection"]["criterion"] == "acceptance"
    assert record["best"]["nmp"]["td3"]["selection"] == item["selection"]
    assert "--select-by acceptance: step" in proc.stdout


@pytest.mark.train
@pytest.mark.timeout(600)
def test_a_sweep_trains_td_mpc2_and_exports_its_planner(tmp_path):
    out = tmp_path / "tdmpc2"
    proc = cfdeploy("sweep", "--plant", "nmp", "--algo", "tdmpc2", "--steps", "400", "--eval-seeds", "1", "--jobs", "1",
                    "--early-stop", "none", "--out", out)
    assert proc.returncode == 0, (proc.stdout[-3000:], proc.stderr[-3000:])
    record = json.loads((out / "sweep.json").read_text())
    (item,) = record["trials"]
    assert item["status"] == "done" and item["score"] is not None, item
    card = read_card(out / "best" / "nmp" / "tdmpc2.onnx")
    assert card.plant == "nmp" and card.algorithm == "tdmpc2"
    sim = cfdeploy("sim", "--plant", "nmp", "--policy", out / "best" / "nmp" / "tdmpc2.onnx", "--out", tmp_path / "sim")
    assert sim.returncode == 0, sim.stderr


@pytest.mark.slow  # imports Ray
def test_early_stopping_judges_each_plant_and_algorithm_against_its_own_trials():
    from ray.tune.experiment import Trial

    from cfdeploy.study.sweep.config import SweepConfig
    from cfdeploy.study.sweep.driver import _per_group_scheduler

    config = SweepConfig(plants=["nmp", "tms"], algos=["td3"], out=Path("unused"), steps=3000, seeds=3)
    scheduler = _per_group_scheduler(config)

    def trial(plant: str, i: int) -> Trial:
        made = Trial("run_trial", config={"plant": plant, "algo": "td3"}, stub=True, trial_id=f"{plant}{i}")
        scheduler.on_trial_add(None, made)
        return made

    def at_grace(made: Trial, mean_return: float) -> str:  # the first rung: a quarter of the steps
        return scheduler.on_trial_result(None, made, {"timesteps": 750, "mean_return": mean_return})

    nmp_first, tms_first, nmp_second = trial("nmp", 0), trial("tms", 0), trial("nmp", 1)
    assert at_grace(nmp_first, -100.0) == "CONTINUE"
    assert at_grace(tms_first, -1000.0) == "CONTINUE"  # far worse than nmp's, but the first of its kind
    assert at_grace(nmp_second, -200.0) == "STOP"  # below the nmp trials' median at that rung
    assert scheduler.on_trial_result(None, trial("nmp", 2), {"timesteps": 600, "mean_return": -900.0}) == "CONTINUE"  # before grace
    config.seeds = 2  # a pair of trials per plant and algorithm: neither is stopped for starting slower
    assert type(_per_group_scheduler(config)).__name__ == "FIFOScheduler"


def _figures(path: Path) -> dict:
    data = json.loads(path.read_text())
    results = [{k: v for k, v in item.items() if k != "wall_s"} for item in data["results"]]
    for item in results:  # an optimum's solve time is timing, as a job's wall time
        if "optimum" in item:
            item["optimum"] = {k: v for k, v in item["optimum"].items() if k != "solve_s"}
    return {"summary": data["summary"], "results": results, "notes": data["notes"]}


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_bench_on_ray_gives_the_figures_of_the_process_pool(tmp_path, ray_head):
    common = ("bench", "--plant", "nmp", "--controllers", "lqi,td3", "--seeds", "2")
    on_ray = cfdeploy(*common, "--address", ray_head, "--out", tmp_path / "ray")
    pooled = cfdeploy(*common, "--jobs", "2", "--out", tmp_path / "pool")
    assert on_ray.returncode == 0 and pooled.returncode == 0, (on_ray.stderr, pooled.stderr)
    assert f"as Ray tasks on {ray_head}" in on_ray.stderr and "on 2 worker process(es)" in pooled.stderr
    ray_figures, pool_figures = _figures(tmp_path / "ray" / "bench.json"), _figures(tmp_path / "pool" / "bench.json")
    assert len(ray_figures["results"]) == 10  # 2 controllers: nominal, perturbed x 2 seeds, margins; J*, TD3's J*_bound
    assert ray_figures == pool_figures


@pytest.mark.slow
def test_nothing_that_flies_imports_ray_or_torch(tmp_path):
    code = ("import sys\n"
            "import cfdeploy.cli, cfdeploy.vehicles, cfdeploy.session.flight, cfdeploy.session.flight_loop, cfdeploy.safety\n"
            "from cfdeploy.cli.app import main\n"
            f"args = ['sim', '--plant', 'nmp', '--policy', {str(MODELS / 'nmp' / 'td3.onnx')!r}, '--no-margins']\n"
            f"assert main(args + ['--out', {str(tmp_path / 'run')!r}]) == 0\n"
            "print(sorted(m for m in ('ray', 'torch', 'optuna', 'stable_baselines3') if m in sys.modules))\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip().splitlines()[-1] == "[]"


@pytest.mark.parametrize(
    "args, words",
    [
        (["--plant", "boat", "--algo", "td3"], ["unknown plant 'boat'"]),
        (["--plant", "nmp", "--algo", "sac"], ["unknown algorithm 'sac'"]),
        (["--plant", "nmp", "--algo", "td3", "--grid", "actor_lr=fast"], ["actor_lr", "'fast'"]),
        (["--plant", "nmp", "--algo", "td3", "--grid", "wings=2"], ["unknown hyperparameter 'wings'", "actor_lr"]),
        (["--plant", "nmp", "--algo", "td3", "--grid", "actor_lr"], ["NAME=V1,V2"]),
        (["--plant", "nmp", "--algo", "td3", "--search", "optuna"], ["--space"]),
        (["--plant", "nmp", "--algo", "td3", "--space", "tau=0.001:0.02"], ["--search optuna"]),
        (["--plant", "nmp", "--algo", "td3", "--search", "optuna", "--space", "tau=0.02:0.001"], ["LOW", "HIGH"]),
        (["--plant", "nmp", "--algo", "td3", "--early-stop", "soon"], ["--early-stop", "asha"]),
        (["--plant", "nmp", "--algo", "td3", "--select", "GM_dB"], ["--select", "ISE"]),
        (["--plant", "nmp", "--algo", "td3", "--address", "nowhere"], ["--address", "HOST:PORT"]),
    ],
)
def test_bad_sweep_options_are_one_line(tmp_path, args, words):
    proc = cfdeploy("sweep", *args, "--out", tmp_path / "s")
    assert_one_line_error(proc, *words)
    assert not (tmp_path / "s").exists()


@pytest.mark.parametrize("command", [["sweep", "--plant", "nmp", "--algo", "td3"], ["bench", "--plant", "nmp", "--controllers", "lqi"]])
def test_an_unreachable_address_is_one_line(tmp_path, command):
    port = free_tcp_port()  # nothing listens there
    proc = cfdeploy(*command, "--address", f"127.0.0.1:{port}", "--out", tmp_path / "s")
    assert_one_line_error(proc, f"no Ray head answers at 127.0.0.1:{port}")
    assert not (tmp_path / "s").exists()


@pytest.mark.parametrize("command", [["sweep", "--plant", "nmp", "--algo", "td3"], ["bench", "--plant", "nmp", "--address", "127.0.0.1:6379"]])
def test_without_the_sweep_extra_it_says_which_extra_to_install(tmp_path, monkeypatch, command):
    monkeypatch.setitem(sys.modules, "ray", None)  # "import ray" now fails as if it were not installed
    proc = cfdeploy(*command, "--out", tmp_path / "s")
    assert_one_line_error(proc, "pip install -e '.[sweep]'", "ray is missing")
    assert not (tmp_path / "s").exists()
