"""J*, the lowest training cost any input sequence achieves on a plant's nominal test, and the response that pays it.

The training cost J (``cfdeploy.criteria.training_cost``) is measured on a run's log, one row a tick: tick k
at t_k = k dt logs x_k (the state before its command), y_k = C x_k, the reference r_k and the command u_k,
which the plant then holds until t_{k+1}. With x~ = x - x_ss r and u~ = u - u_ss r (the equilibrium of
the reference, ``sim.plants.equilibrium``) and I_k = dt sum_{j<=k} (r_j - y_j), the integral of the
error as it is, that cost is

    J = dt sum_{k=0}^{N-1} ( x~_k' Q_p x~_k + Q_I I_k^2 + R u~_k^2 ),   x_0 = 0 (the plant at rest)

over the test's N ticks. J* is its minimum over every sequence u_0 .. u_{N-1} within ``spec.u_bounds``
(the nominal tests have no rate limit), with (Q, R) read from the plant's spec. J*_bound adds a bound on
the response as ``cfdeploy.analysis.metrics`` measures it, step by step of the profile (from r_from to
r_to, band 2 % of the step):

- overshoot M_p <= a %: sign (y_k - r_to) <= a/100 |step| for every sample of the step. Only the
  overshoot: the nmp plant's undershoot (the wrong way first) is M_u and is left free.
- settling t_s <= b s: |y_k - r_to| <= 2 % |step| for every sample later than b into the step, and the
  straight line between the two samples about b within the band at b. The metrics interpolate the last
  entry into the band between samples, so this is exactly t_s <= b, not b rounded up to the next tick.

Both are linear in the states, and a hair tighter than the bound (``BOUND_MARGIN``), so that the
solver's tolerance does not leave a sample on the band's edge a rounding outside it.

The formulation: multiple shooting. The states, the integral and the input of every tick are the
decision variables, tied by one equality per tick: x_{k+1} = F(x_k, u_k) and I_k = I_{k-1} + dt (r_k -
y_k). F is the plant's own interval map. For the linear plants (nmp, tms, the reduced Crazyflie) it is
the exact zero-order hold, Phi and Gamma from the matrix exponential of the augmented system as
``sim.plants.base.LinearPlant`` computes them, and the problem is a convex QP. For the AUV it is the
plant's RK4 in its substeps, written over the plant's own derivative evaluated on CasADi symbols, and
the problem is a nonlinear programme, started from the optimum of its linearisation (a local optimum:
the cost is not convex there). Every Hessian and Jacobian is banded, one block a tick, so the work grows
with the number of ticks, not its square: the Crazyflie's multistep (3,000 ticks) solves in under a
second (a dense least squares over the same inputs takes minutes). The dynamics are met to 1e-14: the
AUV's linearisation has an unstable sway-yaw mode (+1.0 /s), and over its 25 s test it multiplies
whatever the solver leaves by e^25, which the replay below would show (``replay_gap``).

The solver: IPOPT through CasADi (3.8.2, the ``optimum`` extra; imported only here). One sparse
formulation with exact derivatives serves all four plants, the QPs and the AUV's programme alike, and
the bound's rows are plain linear constraints. scipy's lsq_linear solves the linear plants' J* (a
box-bounded least squares on the dense ZOH matrices: the tests check J* against it) but takes no
general linear constraint (the bound) and no nonlinear plant, and its dense matrices are N x N (3,000
x 3,000 and more on the Crazyflie); SLSQP is dense too, and slow past a few hundred variables.

The result carries the optimal response as the plant produces it: the input sequence replayed through
the plant's own ``advance`` (the real integration), and J measured on it by ``training_cost``, the
definition itself, beside the solver's objective (``J_measured`` and ``J`` agree to the solver's
tolerance: that is the check that the formulation is the measurement).

``python -m cfdeploy.criteria.optimum --plant nmp [--max-overshoot 5.1 --max-settling 3.63]`` prints
J*, J*_bound and the responses' metrics (docs/optimum.md).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.linalg import expm

from cfdeploy.analysis.metrics import MIN_STEP, SETTLING_BAND, run_metrics, segment_bounds
from cfdeploy.criteria.training_cost import training_cost
from cfdeploy.runtime.errors import BadInput
from cfdeploy.runtime.loop import LoopResult
from cfdeploy.runtime.profiles import Profile, default_profile, load_profile
from sim.plants import PLANTS, make_plant
from sim.plants.base import LinearModel, NonlinearPlant, Plant, PlantSpec
from sim.plants.equilibrium import equilibrium

OPTIMUM_EXTRA = "pip install -e '.[optimum]'"
# How much tighter than the bound the constraints are, as a fraction of the step: the solver meets its
# constraints to about 1e-8, and a sample a rounding outside the band would move t_s by a whole segment.
BOUND_MARGIN = 1e-5
TESTS = ("nominal",)  # the tests with an optimum: a perturbed test's noise is random, an operational's actuator has states


@dataclass(frozen=True)
class ResponseBound:
    """The bound of J*_bound: every step's overshoot M_p <= ``max_overshoot_pct`` and settling t_s <= ``max_settling_s``.

    Either may be None (no bound on it); M_p in percent of the step, t_s in seconds from the step.
    """

    max_overshoot_pct: float | None = None
    max_settling_s: float | None = None

    def check(self) -> None:
        """BadInput naming the bad field: M_p a finite percentage >= 0, t_s a finite time > 0, at least one given."""
        if self.max_overshoot_pct is None and self.max_settling_s is None:
            raise BadInput("a bound needs --max-overshoot (M_p, %) or --max-settling (t_s, s), or both")
        if self.max_overshoot_pct is not None and not (math.isfinite(self.max_overshoot_pct) and self.max_overshoot_pct >= 0):
            raise BadInput(f"--max-overshoot must be a finite percentage >= 0, not {self.max_overshoot_pct:g}")
        if self.max_settling_s is not None and not (math.isfinite(self.max_settling_s) and self.max_settling_s > 0):
            raise BadInput(f"--max-settling must be a finite number of seconds > 0, not {self.max_settling_s:g}")

    def describe(self) -> str:
        parts = ([f"M_p <= {self.max_overshoot_pct:g} %"] if self.max_overshoot_pct is not None else []) + (
            [f"t_s <= {self.max_settling_s:g} s"] if self.max_settling_s is not None else [])
        return ", ".join(parts)


@dataclass(frozen=True)
class SolverStatus:
    """What IPOPT said: ``success`` (solved, or solved to its acceptable level), its return status, iterations, times."""

    success: bool
    message: str  # IPOPT's return status: Solve_Succeeded, Infeasible_Problem_Detected, ...
    iterations: int
    solve_s: float  # the solver's wall time
    build_s: float  # building the programme (and, on a nonlinear plant, its linearisation's optimum to start from)


@dataclass(frozen=True)
class Optimum:
    """J* (or J*_bound, where ``bound`` is set) of one plant's test, with the response that pays it.

    Arrays, one entry a tick (the loop's): t (s), r and y (output unit), u (input unit), x (N x states,
    interface units): the input replayed through the plant, as a run of the loop would log it. ``J`` is
    the solver's objective; ``J_measured`` is ``training_cost`` on the replayed response;
    ``integral_e_end`` the integral of the error at the end (output unit x s).
    """

    plant: str
    profile: str
    bound: ResponseBound | None
    J: float
    J_measured: float
    integral_e_end: float
    t: np.ndarray
    r: np.ndarray
    y: np.ndarray
    u: np.ndarray
    x: np.ndarray
    status: SolverStatus
    replay_gap: float  # the largest |y| between the replayed response and the programme's own: the solver's residuals, as the plant grows them

    def metrics(self) -> dict[str, Any]:
        """The response's metrics, as a run's metrics.json holds them (``cfdeploy.analysis.metrics.run_metrics``)."""
        return run_metrics(self.t, self.r, self.y, self.u, period_s=PLANTS[self.plant].spec.period_s)

    def log(self) -> LoopResult:
        """The response as a loop's log (t, r, y, u and the states as obs.*): what ``training_cost`` and a report read."""
        return response_log(PLANTS[self.plant].spec, self.t, self.r, self.y, self.u, self.x)


def optimum(plant: str, profile: str | None = None, bound: ResponseBound | None = None, test: str = "nominal") -> Optimum:
    """J* of ``plant``'s ``test`` on ``profile`` (None: the plant's benchmark profile), or J*_bound within ``bound``.

    Raises BadInput for an unknown plant, a test without an optimum, a bad profile or bound, or CasADi
    missing. An infeasible bound is a result: ``status.success`` is False and says why.
    """
    check_defined(plant, test)
    if bound is not None:
        bound.check()
    spec = PLANTS[plant].spec
    shaped = load_profile(profile or default_profile(plant), spec)
    try:
        import casadi  # noqa: F401 - the optimum's extra, imported only here
    except ImportError as exc:
        raise BadInput(f"the optimum needs CasADi, the optimum extra ({OPTIMUM_EXTRA}): {exc.name} is missing") from None
    return _solve(spec, shaped, bound)


def check_defined(plant: str, test: str = "nominal") -> None:
    """BadInput (one line) unless ``plant``'s ``test`` has an optimum: a known plant, and a test in ``TESTS``."""
    if plant not in PLANTS:
        raise BadInput(f"no optimum for plant {plant!r}: the plants are {', '.join(PLANTS)}")
    if test not in TESTS:
        raise BadInput(f"no optimum for the {test!r} test: only {', '.join(TESTS)} (a perturbed test's noise is random)")


def test_ticks(spec: PlantSpec, profile: Profile) -> tuple[np.ndarray, np.ndarray]:
    """The loop's ticks of ``profile`` at the plant's period and the reference of each, as the loop makes them (t_k = k dt)."""
    rate_hz = 1.0 / spec.period_s
    dt, n = 1.0 / rate_hz, int(round(profile.duration_s * rate_hz))
    return np.arange(n) * dt, np.array([profile.reference(k * dt) for k in range(n)])


def zero_order_hold(model: LinearModel, period_s: float) -> tuple[np.ndarray, np.ndarray]:
    """(Phi, Gamma) of x_{k+1} = Phi x_k + Gamma u_k: the exact interval map of a linear model, by the augmented exponential."""
    A, B = np.asarray(model.A, dtype=float), np.asarray(model.B, dtype=float).ravel()
    n = A.shape[0]
    M = np.zeros((n + 1, n + 1))
    M[:n, :n], M[:n, n] = A, B
    F = expm(M * period_s)
    return F[:n, :n], F[:n, n]


def replay(plant: Plant, u: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The states and outputs of ``plant`` from rest under ``u`` at ticks ``t``: x_k and y_k before u_k is applied.

    Each u_k is held from t_k to t_{k+1}, as the loop's plant backend advances it (the same intervals to the last bit:
    the AUV's unstable sway-yaw mode turns a rounding into 1e-6 deg by the end of its 25 s).
    """
    plant.reset()
    x, y = np.zeros((len(u), len(plant.spec.states))), np.zeros(len(u))
    for k, uk in enumerate(u):
        x[k], y[k] = plant.x, plant.output
        if k + 1 < len(u):
            plant.advance(float(uk), float(t[k + 1] - t[k]))
    return x, y


def response_log(spec: PlantSpec, t: np.ndarray, r: np.ndarray, y: np.ndarray, u: np.ndarray, x: np.ndarray) -> LoopResult:
    """A response as a loop's log: the columns ``training_cost`` and the metrics read."""
    columns = ["t", "r", "y", "u", *(f"obs.{name}" for name in spec.states)]
    return LoopResult(columns, [(tk, rk, yk, uk, *xk) for tk, rk, yk, uk, xk in zip(t.tolist(), r.tolist(), y.tolist(), u.tolist(), x.tolist())])


Row = tuple[dict[int, float], float, float]  # a linear constraint on the sampled output: {tick: coefficient}, low, high


def bound_rows(t: np.ndarray, r: np.ndarray, bound: ResponseBound, period_s: float) -> list[Row]:
    """The bound as linear rows over the sampled output y_k, step by step of the profile (the module's docstring)."""
    rows: list[Row] = []
    r_from = 0.0  # the first step is from the output at the first sample: the plant at rest
    for i0, i1 in segment_bounds(r):
        r_to = float(r[i0])
        step, r_from = r_to - r_from, r_to
        if abs(step) < MIN_STEP:
            continue
        size, margin = abs(step), BOUND_MARGIN * abs(step)
        if bound.max_overshoot_pct is not None:
            reach = bound.max_overshoot_pct / 100.0 * size - margin
            rows += [({k: 1.0}, -math.inf, r_to + reach) if step > 0 else ({k: 1.0}, r_to - reach, math.inf) for k in range(i0, i1)]
        if bound.max_settling_s is not None:
            band = SETTLING_BAND * size - margin
            tau = t[i0:i1] - t[i0]
            j = int(np.searchsorted(tau, bound.max_settling_s + 1e-9, side="right")) - 1  # the last sample at or before b
            if j >= i1 - i0 - 1:  # b at or past the step's last sample: settled means in the band at its end
                rows.append(({i1 - 1: 1.0}, r_to - band, r_to + band))
                continue
            theta = (bound.max_settling_s - tau[j]) / period_s
            at_b = {i0 + j: 1.0 - theta, i0 + j + 1: theta} if theta > 1e-12 else {i0 + j: 1.0}
            rows.append((at_b, r_to - band, r_to + band))
            rows += [({k: 1.0}, r_to - band, r_to + band) for k in range(i0 + j + 1, i1)]
    return rows


def _solve(spec: PlantSpec, profile: Profile, bound: ResponseBound | None) -> Optimum:
    import casadi as ca

    t0 = time.perf_counter()
    plant = make_plant(spec.name)
    model = plant.linearize()
    dt = spec.period_s
    t, r = test_ticks(spec, profile)
    N, n = len(t), len(spec.states)
    Q, R = np.asarray(spec.Q, dtype=float), float(spec.R)
    x_ss, u_ss = equilibrium(spec.name, 1.0)  # linear in the reference, as training_cost takes it
    C = np.asarray(model.C, dtype=float).ravel()
    rows = bound_rows(t, r, bound, dt) if bound is not None else []

    # The decision variables: W = [x; integral of e; u], one column a tick (flattened by columns: the KKT matrix is banded).
    W = ca.MX.sym("w", n + 2, N)
    X, E, U = W[:n, :], W[n, :], W[n + 1, :]  # E: the integral of the error
    Y = ca.mtimes(ca.DM(C).T, X)
    ref = ca.DM(r).T
    cost = Q[n] * ca.sumsqr(E) + R * ca.sumsqr(U - u_ss * ref)
    for i in range(n):
        if Q[i] != 0.0:
            cost += Q[i] * ca.sumsqr(X[i, :] - x_ss[i] * ref)
    integral = ca.vec(E - ca.horzcat(ca.DM.zeros(1, 1), E[:, :-1]) - dt * (ref - Y))
    entries = [(i, k, c) for i, (line, _, _) in enumerate(rows) for k, c in line.items()]
    rows_matrix = ca.DM.triplet([i for i, _, _ in entries], [k for _, k, _ in entries], [c for _, _, c in entries], len(rows), N)
    output_rows = [ca.mtimes(rows_matrix, Y.T)] if rows else []
    lbg = np.concatenate([np.zeros(n * (N - 1) + N), [low for _, low, _ in rows]])
    ubg = np.concatenate([np.zeros(n * (N - 1) + N), [high for _, _, high in rows]])
    lbw, ubw = np.full((n + 2, N), -np.inf), np.full((n + 2, N), np.inf)
    lbw[:n, 0] = ubw[:n, 0] = 0.0  # from rest
    lbw[n + 1, :], ubw[n + 1, :] = spec.u_bounds
    lbw, ubw = lbw.ravel(order="F"), ubw.ravel(order="F")

    def solve(step, linear: bool, w0: np.ndarray) -> tuple[np.ndarray, float, dict, float]:
        dynamics = ca.vec(X[:, 1:] - step(X[:, :-1], U[:, :-1]))
        nlp = {"x": ca.vec(W), "f": dt * cost, "g": ca.vertcat(dynamics, integral, *output_rows)}
        # The dynamics to 1e-14: the AUV's unstable sway-yaw mode (+1.0 /s) multiplies a residual by e^25 over its
        # test, and its input replayed through the plant would drift off the optimum's response (replay_gap).
        options = {"print_time": False, "ipopt.print_level": 0, "ipopt.sb": "yes", "ipopt.tol": 1e-10, "ipopt.constr_viol_tol": 1e-14,
                   "ipopt.max_iter": 1000}
        if linear:  # a QP: one Hessian and one Jacobian for every iteration
            options.update({"ipopt.hessian_constant": "yes", "ipopt.jac_c_constant": "yes", "ipopt.jac_d_constant": "yes"})
        solver = ca.nlpsol("optimum", "ipopt", nlp, options)
        s0 = time.perf_counter()
        out = solver(x0=w0, lbx=lbw, ubx=ubw, lbg=lbg, ubg=ubg)
        return np.asarray(out["x"]).ravel(), float(out["f"]), solver.stats(), time.perf_counter() - s0

    Phi, Gam = zero_order_hold(model, dt)  # a nonlinear plant's linearisation: its optimum is where the NLP starts
    w, J, stats, solve_s = solve(lambda Xk, Uk: ca.mtimes(ca.DM(Phi), Xk) + ca.mtimes(ca.DM(Gam), Uk), True, np.zeros(len(lbw)))
    if isinstance(plant, NonlinearPlant):
        w, J, stats, solve_s = solve(rk4_interval(plant, dt), False, w)
    build_s = time.perf_counter() - t0 - solve_s
    solution = w.reshape((n + 2, N), order="F")
    u = np.clip(solution[n + 1], *spec.u_bounds)
    x, y = replay(make_plant(spec.name), u, t)
    measured = training_cost(spec.name, response_log(spec, t, r, y, u, x))
    status = SolverStatus(bool(stats["success"]), str(stats["return_status"]), int(stats.get("iter_count", -1)), solve_s, build_s)
    gap = float(np.max(np.abs(y - C @ solution[:n])))
    return Optimum(spec.name, profile.name, bound, J, measured.J, measured.integral_e_end, t, r, y, u, x, status, gap)


def rk4_interval(plant: NonlinearPlant, period_s: float):
    """The plant's interval map over columns of states and inputs, as CasADi expressions: its RK4 in its substeps.

    The substeps as ``NonlinearPlant.advance`` takes them (n = ceil(period / step_s), h = period / n); the
    derivative is the plant's own ``_derivative``, evaluated on CasADi symbols (abs becomes fabs).
    """
    import casadi as ca

    x, u = ca.SX.sym("x", len(plant.spec.states)), ca.SX.sym("u")
    substeps = max(1, int(math.ceil(period_s / plant.step_s - 1e-9)))
    h = period_s / substeps

    def f(state):
        return ca.vertcat(*plant._derivative(state, u, 0.0))

    state = x
    for _ in range(substeps):
        k1 = f(state)
        k2 = f(state + 0.5 * h * k1)
        k3 = f(state + 0.5 * h * k2)
        k4 = f(state + h * k3)
        state = state + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    interval = ca.Function("interval", [x, u], [state])
    return lambda Xk, Uk: interval.map(Xk.shape[1])(Xk, Uk)


# -- python -m cfdeploy.criteria.optimum -----------------------------------------------------------------------------


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line and exit code 2, as every user error of the project
        raise BadInput(message)


def _cell(value: float | None, unit: str = "") -> str:
    return "-" if value is None else f"{value:.4g}{unit}"


def describe_response(result: Optimum) -> str:
    """One line of the response's metrics (the worst step's, as a run's overall metrics)."""
    overall = result.metrics()["overall"]
    return (f"M_p {_cell(overall['M_p'], ' %')}, M_u {_cell(overall['M_u'], ' %')}, t_s {_cell(overall['t_s'], ' s')}, "
            f"t_r {_cell(overall['t_r'], ' s')}, e_ss {_cell(overall['e_ss'])}, ISE {_cell(overall['ISE'])}, "
            f"IACE {_cell(overall['IACE'])}, IACER {_cell(overall['IACER'])}, u_max {_cell(overall['u_max'])}, "
            f"integral of e at the end {result.integral_e_end:.3g}")


def describe_solution(result: Optimum) -> str:
    status = result.status
    return (f"{result.J:.4g} (J measured on its replay {result.J_measured:.4g}, y within {result.replay_gap:.1g} of the programme's; "
            f"IPOPT {status.message}, {status.iterations} "
            f"iterations, {status.solve_s:.2f} s to solve, {status.build_s:.2f} s to build)")


def main(argv: list[str] | None = None) -> int:
    """Print J* of a plant's nominal test (and J*_bound where a bound is given) with the responses' metrics."""
    parser = _Parser(prog="python -m cfdeploy.criteria.optimum", description=main.__doc__)
    parser.add_argument("--plant", required=True, help=f"one of {', '.join(PLANTS)}")
    parser.add_argument("--profile", default=None, help="step, multistep or a CSV file (default: the plant's benchmark test)")
    parser.add_argument("--max-overshoot", type=float, default=None, help="the bound's M_p, percent of the step")
    parser.add_argument("--max-settling", type=float, default=None, help="the bound's t_s, seconds from the step")
    try:
        args = parser.parse_args(argv)
        bound = None
        if args.max_overshoot is not None or args.max_settling is not None:
            bound = ResponseBound(args.max_overshoot, args.max_settling)
            bound.check()
        best = optimum(args.plant, args.profile, None)
        bounded = optimum(args.plant, args.profile, bound) if bound is not None else None
    except BadInput as exc:
        print(f"cfdeploy: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    spec = PLANTS[best.plant].spec
    low, high = spec.u_bounds
    print(f"{best.plant}, nominal test, {best.profile} profile ({len(best.t)} ticks of {spec.period_s:g} s; "
          f"{spec.input_name} in [{low:g}, {high:g}] {spec.input_unit})")
    if not best.status.success:
        print(f"cfdeploy: error: IPOPT found no optimum ({best.status.message})", file=sys.stderr)
        return 1
    print(f"J* = {describe_solution(best)}")
    print(f"  optimal response: {describe_response(best)}")
    if bounded is not None:
        if not bounded.status.success:
            print(f"cfdeploy: error: no input within the plant's bounds meets {bound.describe()} (IPOPT {bounded.status.message})",
                  file=sys.stderr)
            return 2
        print(f"J*_bound ({bound.describe()}) = {describe_solution(bounded)}")
        print(f"  its response: {describe_response(bounded)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
