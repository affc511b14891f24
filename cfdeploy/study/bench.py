"""The benchmark study in one command: every shipped controller, every plant's tests, tables like a paper's.

What runs (``bench_tests``), per plant:

- crazyflie: the multi-step profile (0 -> 0.5 -> 1.0 -> 0.5 m) nominal and
  perturbed on the reduced model, and nominal on the realistic vehicle
  (``sim.plants.realistic_vehicle.RealisticVehicle``: thrust lag, drag, ground effect, floor, a noisy and
  delayed estimate, the battery, behind the same thrust law a flight uses; the flight's take-off first,
  measured as a flight is, over the profile);
- nmp, tms: the unit step, nominal and perturbed;
- auv: the step, nominal, perturbed and the operational test.

Each plant's nominal table is followed by the study's own figures beside
ours, with a verdict against the bound of "as good as the study's"
(``cfdeploy.study.study_tables``, ``cfdeploy.study.bench_rows``); every
table says how each test's runs ended (settled, not settled, unstable). The
report itself is ``cfdeploy.study.bench_report``.

Every shipped controller (trained_models/<plant>/*.onnx: LQI, DDPG, TD3, PPO,
TD-MPC2, as far as each is shipped) runs every test of its plant through the
one loop (``cfdeploy.session.simulate``); where the Crazyflie ships an
algorithm's study controller (``ppo_study.onnx``: the reduced model, the
study's weights) beside its flight controller (``ppo.onnx``), the study one
runs the reduced model's tests and the flight one the realistic vehicle's
(``runs_test``). A test with noise (measurement noise, or
the realistic vehicle's estimator) runs once per seed and is reported as mean
and sample standard deviation; a noise-free test runs once.

GM_dB and DM_s are the empirical margins (``cfdeploy.analysis.margins``), computed once
per controller and plant: on the nominal reduced model (exactly what
``cfdeploy sim`` and trained_models/README.md report) and on the noise-free
realistic vehicle. They are the loop's, not the test's, so every table of a
plant repeats them; ``test_margins`` computes them per test instead, with the
test's structural perturbations (its delay, actuator limits and dynamics),
which costs minutes for the AUV's operational test.

Jobs run in a process pool (``jobs`` workers, one per CPU by default), the
longest first; or, given ``address``, as Ray tasks on that cluster
(``cfdeploy.study.ray_engine``, the sweep extra). Each job is deterministic
(its seed is its own), and the results are kept in the plan's order, so the
figures do not depend on where or in which order the jobs ran.
"""

from __future__ import annotations

import datetime as _dt
import math
import time
from collections.abc import Collection
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable

from cfdeploy.controllers.load import read_card
from cfdeploy.criteria.judgement import cached_optimum, study_bound
from cfdeploy.criteria.optimum import check_defined
from cfdeploy.criteria.study_figures import LEARNED, figure_name, study_nominal, twin_of
from cfdeploy.criteria.training_cost import training_cost
from cfdeploy.runtime.errors import BadInput
from cfdeploy.session.closed_loop import closed_loop, margin_tests
from cfdeploy.session.simulate import SimConfig, default_profile, measure_run, prepare
from cfdeploy.study.bench_rows import margin_summary
from cfdeploy.study.model_table import ALGORITHM_ORDER, on_study_weights, order_key, shipped_models, shipped_twins
from cfdeploy.study.ray_engine import cpu_count, ray_session, run_tasks
from sim.perturbations import MeasurementNoise
from sim.plants import PLANTS
from sim.plants.crazyflie_calibration import default_calibration
from sim.scenarios import SCENARIOS

DEFAULT_SEEDS = 5
DEFAULT_JOBS = cpu_count()
TRACE_POINTS = 1500  # samples kept of each seed-0 run for the figures
# -- what runs -----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class BenchTest:
    plant: str
    scenario: str
    profile: str
    vehicle: str = "reduced"  # "realistic": the Crazyflie's realistic vehicle (RealisticVehicle)

    @property
    def key(self) -> str:
        return f"{self.plant}/{self.scenario}/{self.profile}" + ("/realistic" if self.vehicle == "realistic" else "")

    @property
    def noisy(self) -> bool:
        if self.vehicle == "realistic":
            return True  # the estimator's noise
        return any(cls is MeasurementNoise for cls, _ in SCENARIOS[self.plant][self.scenario].perturbations)

    @property
    def title(self) -> str:
        where = "realistic vehicle" if self.vehicle == "realistic" else ("reduced model" if self.plant == "crazyflie" else "")
        return f"{self.scenario}, {self.profile} profile" + (f", {where}" if where else "")

    @property
    def description(self) -> str:
        if self.vehicle == "realistic":
            cal = default_calibration()
            return (f"the realistic vehicle {cal.name} ({cal.mass_kg * 1e3:g} g, thrust lag {cal.thrust_tau_s:g} s, drag, "
                    f"ground effect, the floor, estimate noise {cal.estimate_noise_z_m:g} m and delay "
                    f"{cal.estimate_delay_s * 1e3:g} ms) behind the flight's thrust law; the flight's take-off from the floor "
                    "(a ramp to the first level), then the profile, measured as a flight is")
        return SCENARIOS[self.plant][self.scenario].description

    @property
    def margin_key(self) -> tuple[str, str]:
        return (self.plant, "realistic" if self.vehicle == "realistic" else "reduced")


def bench_tests(plant: str) -> list[BenchTest]:
    """The benchmark's tests of a plant, in the order of its tables."""
    profile = default_profile(plant)
    tests = [BenchTest(plant, scenario, profile) for scenario in SCENARIOS[plant]]
    if plant == "crazyflie":
        tests.append(BenchTest(plant, "nominal", profile, vehicle="realistic"))
    return tests


def runs_test(controller: str, test: BenchTest, twins: Collection[str]) -> bool:
    """Whether ``controller`` runs ``test``: every one runs every test of its plant, except the two of an algorithm in
    ``twins`` (``shipped_twins``: the Crazyflie's that ship a study controller, ``ppo_study``, beside the flight one,
    ``ppo``): the study controller runs the reduced model's tests (the study's), and the flight controller the realistic
    vehicle's (a flight's dry run)."""
    if twin_of(controller) is not None:
        return test.vehicle == "reduced"
    if controller in twins:
        return test.vehicle == "realistic"
    return True


def optimum_bounds(plant: str, controllers: list[str], twins: Collection[str] = ()) -> dict[str, Any]:
    """The bounds the bench solves ``plant``'s optimum within: None (J*, under ""), and the study bound of each learned
    algorithm of ``controllers`` set beside the study's figures (``figure_name``: ppo_study's is the PPO's), under its
    algorithm's name."""
    table = study_nominal()
    bounds: dict[str, Any] = {"": None}
    for name in controllers:
        algorithm = figure_name(name, twins)
        figure = table.figure(plant, algorithm) if algorithm in LEARNED else None
        if figure is not None:
            bounds[algorithm] = study_bound(figure, table)
    return bounds


@dataclass(frozen=True)
class Job:
    kind: str  # "run", "margins", or "optimum" (J* of the plant's nominal test, or J*_bound within ``bound``)
    test: BenchTest
    controller: str
    model: str  # the ONNX file
    seed: int = 0
    trace: bool = False
    per_test: bool = False  # margins with the test's structural perturbations
    cost: float = 1.0  # a rough estimate of its seconds, to start the longest first
    bound: Any = None  # an optimum job's ResponseBound (None: J*)


def _estimated_cost(job: Job) -> float:
    if job.kind == "optimum":  # the AUV's is a nonlinear programme (about 3 s), the others QPs
        return {"auv": 3.5, "crazyflie": 1.0}.get(job.test.plant, 0.2)
    operational = job.test.scenario == "operational"
    realistic = job.test.vehicle == "realistic"
    if job.kind == "margins":
        if operational and job.per_test:
            return 120.0
        return 15.0 if realistic else (3.0 if job.test.plant in ("crazyflie", "auv") else 1.2)
    if operational:
        return 4.0 if job.controller == "lqi" else 1.5
    return 0.6 if realistic else 0.15


@dataclass
class BenchConfig:
    plants: list[str] | None = None  # None: every plant with a shipped controller
    controllers: list[str] | None = None  # None: every shipped controller
    seeds: int = DEFAULT_SEEDS
    jobs: int = DEFAULT_JOBS
    test_margins: bool = False
    models_root: Path | None = None
    address: str | None = None  # a Ray cluster's head (HOST:PORT): the jobs run there as Ray tasks


@dataclass
class Plan:
    tests: list[BenchTest]
    controllers: dict[str, list[tuple[str, str]]]  # plant -> [(controller, model path)]
    jobs: list[Job]
    notes: list[str] = field(default_factory=list)


def plan(config: BenchConfig) -> Plan:
    """Every job of the bench; ``BadInput`` for an unknown plant or controller, or nothing to run."""
    if config.seeds < 1:
        raise BadInput(f"--seeds must be 1 or more, not {config.seeds}")
    if config.jobs < 1:
        raise BadInput(f"--jobs must be 1 or more, not {config.jobs}")
    shipped = shipped_models(config.models_root)
    plants = config.plants or list(PLANTS)
    for plant in plants:
        if plant not in PLANTS:
            raise BadInput(f"unknown plant {plant!r}; choose one of {', '.join(PLANTS)}")
    known = sorted({p.stem for paths in shipped.values() for p in paths}, key=order_key)
    if config.controllers:
        for name in config.controllers:
            if name not in known:
                raise BadInput(f"no shipped controller {name!r}; the shipped ones are {', '.join(known)}")
    notes: list[str] = []
    tests: list[BenchTest] = []
    controllers: dict[str, list[tuple[str, str]]] = {}
    jobs: list[Job] = []
    for plant in plants:
        check_defined(plant)  # J* of its nominal test: a plant without one is refused before anything runs
    for plant in plants:
        paths = [p for p in shipped.get(plant, []) if not config.controllers or p.stem in config.controllers
                 or twin_of(p.stem) in config.controllers]  # ppo: both of a plant's PPOs, the flight and the study one
        missing = [a for a in ALGORITHM_ORDER if a not in {p.stem for p in shipped.get(plant, [])}]
        if missing:
            notes.append(f"{plant}: not shipped: {', '.join(missing)}")
        if not paths:
            notes.append(f"{plant}: none of the controllers asked for is shipped; left out")
            continue
        controllers[plant] = [(p.stem, str(p)) for p in paths]
        twins = shipped_twins(shipped.get(plant, []))
        notes += [f"{plant}: {p.name} is a study controller, but its card is not on the study's weights (its cost's Q, R)"
                  for p in paths if twin_of(p.stem) is not None and not on_study_weights(p)]
        plant_tests = bench_tests(plant)
        tests += plant_tests
        nominal = next(t for t in plant_tests if t.scenario == "nominal" and t.vehicle == "reduced")
        for name, bound in optimum_bounds(plant, [c for c, _ in controllers[plant]], twins).items():
            jobs.append(Job("optimum", nominal, name, "", bound=bound))
        for name, model in controllers[plant]:
            margin_done: set[tuple] = set()
            for test in plant_tests:
                if not runs_test(name, test, twins):
                    continue
                seeds = range(config.seeds) if test.noisy else range(1)
                for seed in seeds:
                    jobs.append(Job("run", test, name, model, seed, trace=seed == 0))
                key = (test.key,) if config.test_margins else test.margin_key
                if key not in margin_done:
                    margin_done.add(key)
                    jobs.append(Job("margins", test, name, model, per_test=config.test_margins))
    if not jobs:
        raise BadInput("nothing to run: " + "; ".join(notes))
    jobs = [replace(job, cost=_estimated_cost(job)) for job in jobs]
    jobs.sort(key=lambda job: -job.cost)
    return Plan(tests, controllers, jobs, notes)


# -- one job (in a worker process) ---------------------------------------------------------------------


def _sim_run(job: Job, seed: int = 0, margins: bool = False, plan: bool = True):
    test = job.test
    config = SimConfig(plant=test.plant, policy=job.model, scenario=test.scenario, profile=test.profile, seed=seed, margins=margins,
                       plan=plan, vehicle=test.vehicle)
    return prepare(config)


def _has_planner(model: str | None) -> bool:
    if model is None:
        return False
    return "planner" in read_card(Path(model)).export


def _trace(result: Any) -> dict[str, list[float]]:
    t = result.array("t")
    step = max(1, int(math.ceil(len(t) / TRACE_POINTS)))
    return {name: result.array(name)[::step].tolist() for name in ("t", "r", "y", "u")}


def run_job(job: Job) -> dict[str, Any]:
    """Run one job; what it measured (plain data, so it crosses processes)."""
    started = time.perf_counter()
    out: dict[str, Any] = {"kind": job.kind, "test": job.test.key, "controller": job.controller, "seed": job.seed}
    if job.kind == "optimum":
        out["optimum"] = optimum_summary(job.test.plant, job.bound)
    elif job.kind == "margins":
        # A sampling planner's margins are not defined (cfdeploy.analysis.margin_search.PLANNER_NOT_DEFINED): its policy
        # prior's are measured instead (the prior runs alone, without the planner) and reported beside, as the prior's.
        plan = not _has_planner(job.model)
        scenario_job = job if job.per_test else replace(job, test=replace(job.test, scenario="nominal"))
        margins = margin_tests(_sim_run(scenario_job, plan=plan))  # the realistic vehicle's own, on it
        out["margins"] = margin_summary(margins, planner=not plan)
    else:
        run = _sim_run(job, seed=job.seed)
        result = closed_loop(run, run.plant, run.profile)
        metrics = measure_run(run, result, margins=False)
        measured = metrics.measured
        out.update({"status": metrics.status, "stable": metrics.stable, "settled": metrics.settled,
                    "instability": metrics.instability, "overall": metrics.overall,
                    "segments": metrics.segments if measured else None})
        if job.test.scenario == "nominal" and job.test.vehicle == "reduced":  # the test the training cost's J* is of
            cost = training_cost(job.test.plant, result)
            out["J"], out["integral_e_end"] = (None, None) if cost is None else (cost.J, cost.integral_e_end)
        if job.trace:
            out["trace"] = _trace(result)
    out["wall_s"] = time.perf_counter() - started
    return out


def optimum_summary(plant: str, bound: Any) -> dict[str, Any]:
    """An optimum job's result, plain data: J (training_cost on the optimal response), its M_p, M_u and t_s, the bound
    and the solver's status; or the one line that says why there is none (CasADi missing)."""
    try:
        found = cached_optimum(plant, bound)
    except BadInput as exc:
        return {"error": " ".join(str(exc).split())}
    overall = found.metrics()["overall"]
    return {"J": found.J_measured if found.status.success else None, "M_p": overall["M_p"], "M_u": overall["M_u"],
            "t_s": overall["t_s"], "success": found.status.success, "solver": found.status.message,
            "solve_s": found.status.solve_s,
            "bound": None if bound is None else {"max_overshoot_pct": bound.max_overshoot_pct, "max_settling_s": bound.max_settling_s}}


# -- the whole bench -----------------------------------------------------------------------------------


@dataclass
class BenchResult:
    config: BenchConfig
    plan: Plan
    results: list[dict[str, Any]]
    wall_s: float
    started_utc: str


def run_bench(config: BenchConfig, progress: Callable[[int, int, str], None] | None = None) -> BenchResult:
    """Run every job of the plan: in ``config.jobs`` worker processes (in this one for jobs = 1), or as Ray tasks
    on the cluster at ``config.address``; the results in the plan's order either way."""
    the_plan = plan(config)
    started = time.perf_counter()
    stamp = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
    jobs = the_plan.jobs
    results: list[dict[str, Any] | None] = [None] * len(jobs)
    finished = 0

    def done(index: int, result: dict[str, Any]) -> None:
        nonlocal finished
        results[index], finished = result, finished + 1
        if progress:
            job = jobs[index]
            what = job.controller if job.kind != "optimum" else ("J*_bound " + job.controller if job.controller else "J*")
            progress(finished, len(jobs), f"{job.test.key} {what}")

    if config.address is not None:
        with ray_session(config.address) as ray:
            run_tasks(ray, run_job, jobs, done)
    elif config.jobs == 1:
        for i, job in enumerate(jobs):
            done(i, run_job(job))
    else:
        with ProcessPoolExecutor(max_workers=config.jobs) as pool:
            futures = {pool.submit(run_job, job): i for i, job in enumerate(jobs)}
            for future in as_completed(futures):
                done(futures[future], future.result())
    return BenchResult(config, the_plan, [r for r in results if r is not None], time.perf_counter() - started, stamp)


__all__ = ["BenchConfig", "BenchResult", "BenchTest", "bench_tests", "plan", "run_bench", "run_job"]
