"""Per-step latency of the controllers on recorded states, the parts of a Tube-DNN-MPC step, the
raw floor, and the checks that the fast paths equal the plain ones.

Every timed pass replays the observations recorded from closed-loop runs of the evaluation
scenarios, episode by episode from `reset()`, so each controller sees the states it visits.
The passes of all contenders are interleaved round by round: drift of the shared machine hits
them alike, and the ratios compare like with like.
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field

import daqp
import numpy as np

from benchmarks.typical import TypicalTubeDNN
from tubempc.control import Observation, controller_names, make_controller, tube_dnn
from tubempc.control.interface import Command, Controller, Preparable
from tubempc.control.qp import DAQP_PRIMAL_TOL, DAQPWorkspace, solve_qp_stacked
from tubempc.control.tube_dnn import TubeDNNMPC
from tubempc.learning.residual import filter_horizon, horizon_features, mlp_forward32
from tubempc.sim.closed_loop import simulate
from tubempc.sim.scenarios import EVALUATION_SCENARIOS, get_scenario

CONTROLLERS = ("std", "tube", "tube-dnn")  # the paper's three, and the parts of tube-dnn
PAPER_MEAN_MS = 24.02  # the paper's Tube-DNN-MPC, mean time per step (Table III)
TYPICAL_SOLVERS = ("OSQP", "CLARABEL")
Episodes = list[list[Observation]]
_XI_ARG = 11  # position of the feature buffer among residual_sequence_kernel's arguments


_TUBE_ATTRIBUTES = ("tube_for", "tube_at")  # what `HasTube` asks of a controller


class _Recorder:
    """A controller that keeps the observations it is given (everything else delegated but
    its tube: the loop then skips the tube's metrics, whose exact containment test of a tube
    that follows the plan costs more than the recording)."""

    def __init__(self, inner: Controller) -> None:
        self.inner = inner
        self.observations: list[Observation] = []

    def __getattr__(self, name: str) -> object:
        if name in _TUBE_ATTRIBUTES:
            raise AttributeError(name)
        return getattr(self.inner, name)

    def step(self, obs: Observation) -> Command:
        self.observations.append(obs)
        return self.inner.step(obs)


def record(name: str, max_steps: int | None) -> Episodes:
    """The observations of controller `name` in closed loop on both evaluation scenarios (the
    first `max_steps` of each)."""
    episodes = []
    for scenario in EVALUATION_SCENARIOS:
        rec = _Recorder(make_controller(name))
        duration = None if max_steps is None else max_steps * rec.inner.sample_time
        simulate(rec, get_scenario(scenario), duration=duration)  # type: ignore[arg-type]
        episodes.append(rec.observations[:max_steps])
    return episodes


def stats(seconds: Sequence[float]) -> dict[str, float]:
    """p50, p99, max and mean [us] of per-step times [s], and their number."""
    us = 1e6 * np.asarray(seconds)
    return {"p50_us": float(np.median(us)), "p99_us": float(np.percentile(us, 99)),
            "max_us": float(us.max()), "mean_us": float(us.mean()), "n": int(us.size)}


@dataclass
class _Contender:
    """One timed thing: `run(episodes, times)` replays and appends per-step seconds."""

    run: Callable[[list[float]], None]
    times: list[float] = field(default_factory=list)


def _replay(step: Callable[[Observation], object], reset: Callable[[], None],
            episodes: Episodes, times: list[float]) -> list[object]:
    out = []
    clock = time.perf_counter
    for episode in episodes:
        reset()
        for obs in episode:
            t0 = clock()
            result = step(obs)
            times.append(clock() - t0)
            out.append(result)
    return out


@contextlib.contextmanager
def _captured(calls: list[tuple]) -> Iterator[None]:
    """Record what the Tube-DNN steps pass to the residual kernel and to the solver workspace
    (for the floor and the checks); restores both on exit."""
    real_solve, real_kernel = DAQPWorkspace.solve, tube_dnn.residual_sequence_kernel

    def solve(ws: DAQPWorkspace, f: np.ndarray, upper: np.ndarray, lower: np.ndarray):
        result = real_solve(ws, f, upper, lower)
        calls.append(("qp", ws, f.copy(), upper.copy(), lower.copy(), result.z.copy()))
        return result

    def kernel(*args):  # the kernel's signature
        w_f = real_kernel(*args)
        copied = tuple(np.array(a) if isinstance(a, np.ndarray) else a for a in args)
        calls.append(("residual", copied, w_f.copy()))  # copied[_XI_ARG]: the features built
        return w_f

    DAQPWorkspace.solve, tube_dnn.residual_sequence_kernel = solve, kernel  # type: ignore[method-assign]
    try:
        yield
    finally:
        DAQPWorkspace.solve = real_solve  # type: ignore[method-assign]
        tube_dnn.residual_sequence_kernel = real_kernel


def _check(name: str, error: float, tolerance: float, what: str) -> dict[str, object]:
    return {"check": name, "max_abs_error": float(error), "tolerance": tolerance,
            "ok": bool(error <= tolerance), "what": what}


def measure(min_steps: int, max_steps_per_episode: int | None,
            paced_steps: int, pace_s: float) -> dict[str, object]:
    """Step latency (`step`, every registered controller), Tube-DNN parts, typical, floor,
    paced latency and the checks."""
    names = (*CONTROLLERS, *(n for n in controller_names() if n not in CONTROLLERS))
    episodes = {name: record(name, max_steps_per_episode) for name in names}
    ctrls = {name: make_controller(name) for name in names}
    for name, ctrl in ctrls.items():  # what `simulate` does before its loop
        if isinstance(ctrl, Preparable):
            speeds = [o.v_x for ep in episodes[name] for o in ep]
            ctrl.prepare(min(speeds) - 0.5, max(speeds) + 0.5)
    dnn: TubeDNNMPC = ctrls["tube-dnn"]  # type: ignore[assignment]
    dnn_eps = episodes["tube-dnn"]
    typical = {s: TypicalTubeDNN(dnn, s) for s in TYPICAL_SOLVERS}

    # Warm-up passes (untimed by the statistics): build caches, capture our problems.
    calls: list[tuple] = []
    for name, ctrl in ctrls.items():
        if name == "tube-dnn":
            with _captured(calls):
                ours = _replay(ctrl.step, ctrl.reset, dnn_eps, [])
        else:
            _replay(ctrl.step, ctrl.reset, episodes[name], [])
    ours_u = [c.diagnostics.u_plan for c in ours]  # type: ignore[attr-defined]
    typical_u = {s: _replay(t.step, t.reset, dnn_eps, []) for s, t in typical.items()}
    problems = [c for c in calls if c[0] == "qp"]
    residuals = [c for c in calls if c[0] == "residual"]
    checks, deviations = _checks(dnn, dnn_eps, problems, residuals, ours_u, typical_u)

    floor_models = {}
    for _, ws, f, upper, lower, _ in problems:
        if id(ws) not in floor_models:
            m = daqp.Model()
            m.setup(ws.H, f, ws.A, upper, lower)
            m.settings = {"primal_tol": DAQP_PRIMAL_TOL}
            floor_models[id(ws)] = m
    cold = np.zeros(problems[0][3].size, dtype=np.int32)
    weights, biases = dnn.config.model.kernel_layers
    floor_inputs = [(r[1][_XI_ARG], floor_models[id(p[1])], p[2], p[3], p[4])
                    for r, p in zip(residuals, problems, strict=True)]

    def floor_pass(times: list[float]) -> None:
        clock = time.perf_counter
        for x32, m, f, upper, lower in floor_inputs:
            t0 = clock()
            mlp_forward32(x32, weights, biases)
            m.update(f=f, bupper=upper, blower=lower, sense=cold)
            m.solve()
            times.append(clock() - t0)

    forward_t: list[float] = []
    solve_t: list[float] = []
    build_t: list[float] = []

    def parts_pass(times: list[float]) -> None:
        clock = time.perf_counter
        for episode in dnn_eps:
            dnn.reset()
            for obs in episode:
                t0 = clock()
                w = dnn.residual_sequence(obs)
                t1 = clock()
                cmd = dnn.solve_tube(obs, w)
                t2 = clock()
                solve = cmd.diagnostics.solve_time_s
                forward_t.append(t1 - t0)
                solve_t.append(solve)
                build_t.append(t2 - t1 - solve)
                times.append(t2 - t0)

    contenders = {name: _Contender(lambda t, c=ctrl, e=episodes[name]: _replay(
        c.step, c.reset, e, t)) for name, ctrl in ctrls.items()}
    contenders["parts"] = _Contender(parts_pass)
    for s, t in typical.items():
        contenders[f"typical-{s}"] = _Contender(lambda ts, t=t: _replay(t.step, t.reset,
                                                                          dnn_eps, ts))
    contenders["floor"] = _Contender(floor_pass)
    per_pass = sum(len(e) for e in dnn_eps)
    rounds = max(1, math.ceil(min_steps / per_pass))
    for _ in range(rounds):
        for contender in contenders.values():
            contender.run(contender.times)

    paced: list[float] = []  # the controller idles between steps, as in a real 20-Hz loop
    flat = [o for ep in dnn_eps for o in ep]
    dnn.reset()
    for obs in (flat * (paced_steps // len(flat) + 1))[:paced_steps]:
        time.sleep(pace_s)
        t0 = time.perf_counter()
        dnn.step(obs)
        paced.append(time.perf_counter() - t0)

    step = {name: stats(contenders[name].times) for name in names}
    floor = stats(contenders["floor"].times)
    typical_stats = {s: stats(contenders[f"typical-{s}"].times) for s in TYPICAL_SOLVERS}
    ours = step["tube-dnn"]["p50_us"]
    return {
        "step": step,
        "parts": {"tube-dnn": {"forward_p50_us": float(np.median(forward_t)) * 1e6,
                               "build_p50_us": float(np.median(build_t)) * 1e6,
                               "solve_p50_us": float(np.median(solve_t)) * 1e6,
                               "total_p50_us": stats(contenders["parts"].times)["p50_us"]}},
        "typical": {**typical_stats["OSQP"], "solver": "OSQP",
                    "failures": typical["OSQP"].failures},
        "typical_clarabel": {**typical_stats["CLARABEL"], "solver": "CLARABEL",
                             "failures": typical["CLARABEL"].failures},
        "floor": floor,
        "speedup_vs_typical": typical_stats["OSQP"]["p50_us"] / ours,
        "speedup_vs_typical_clarabel": typical_stats["CLARABEL"]["p50_us"] / ours,
        "overhead_vs_floor": ours / floor["p50_us"],
        "speedup_vs_paper_mean": 1e3 * PAPER_MEAN_MS / step["tube-dnn"]["mean_us"],
        "speedup_vs_nmpc": step["nmpc"]["p50_us"] / ours,
        "speedup_vs_acados_nmpc": step["acados-nmpc"]["p50_us"] / ours,
        "step_paced": {"tube-dnn": stats(paced), "sleep_ms": 1e3 * pace_s},
        "rounds": rounds,
        "checks": checks,
        "typical_deviation": deviations,
    }


def _checks(dnn: TubeDNNMPC, episodes: Episodes, problems: list[tuple], residuals: list[tuple],
            ours_u: list[np.ndarray | None], typical_u: dict[str, list[np.ndarray]]
            ) -> tuple[list[dict[str, object]], dict[str, float]]:
    """The fast paths against the plain ones, on what the recorded steps actually solved, and
    the typical ADMM peer's largest plan deviation [rad] (reported, not checked)."""
    cold_err, qp_err = 0.0, 0.0
    for _, ws, f, upper, lower, z in problems:
        cold = solve_qp_stacked(ws.H, f, ws.A, upper, lower, "daqp").z
        slow = solve_qp_stacked(ws.H, f, ws.A, upper, lower, "quadprog").z
        cold_err = max(cold_err, float(np.abs(z - cold).max()))
        qp_err = max(qp_err, float(np.abs(z - slow).max()))
    model = dnn.config.model
    kernel_err, f32_err, scale = 0.0, 0.0, 0.0
    for _, args, w_f in residuals:
        x, plan_x, plan_u, age, u_prev, v_x, mu, previous, alpha = args[:9]
        xi = horizon_features(x, plan_x if len(plan_x) else None, plan_u if len(plan_u) else None,
                              age, u_prev, v_x, mu, len(w_f))
        exact = model.predict(xi)
        plain = filter_horizon(previous if len(previous) else None, model.predict32(xi), alpha)
        kernel_err = max(kernel_err, float(np.abs(w_f - plain).max()))
        f32_err = max(f32_err, float(np.abs(model.predict32(xi) - exact).max()))
        scale = max(scale, float(np.abs(exact).max()))
    bound_err = 0.0
    for obs in (o for ep in episodes for o in ep):
        point = dnn.point_for(obs)  # the point the step plans with
        fast = dnn.bounds(obs, point)
        plain = dnn.tightened_bounds(obs, point.tube)  # type: ignore[arg-type]
        for name in ("u_lo", "u_hi", "y_lo", "y_hi", "du_max"):  # the arrays of QPBounds
            bound_err = max(bound_err, float(np.abs(np.asarray(getattr(fast, name))
                                                    - np.asarray(getattr(plain, name))).max()))
        bound_err = max(bound_err, float(fast.floored != plain.floored))
    out = [
        _check("qp_workspace_vs_cold_daqp", cold_err, 1e-9,
               "dU, s: DAQP workspace (H factorised once) vs a fresh daqp.solve per step"),
        _check("qp_workspace_vs_quadprog", qp_err, 1e-7,
               "dU, s: DAQP workspace vs quadprog (Goldfarb-Idnani), a second solver"),
        _check("residual_kernel_vs_plain", kernel_err, 1e-8,
               "W_f: compiled features + forward + filter vs the NumPy functions"),
        _check("forward_f32_vs_f64", f32_err / max(scale, 1e-300), 1e-5,
               "float32 forward vs float64, relative to the largest |w_hat|"),
        _check("cached_bounds_vs_plain", bound_err, 0.0,
               "per-speed cached tightened bounds vs computing them per step"),
    ]
    deviations: dict[str, float] = {}
    # The interior-point peer (Clarabel, 1e-8 gaps) is the independent solver the plans must
    # agree with; OSQP (ADMM) is the typical implementation's speed, and its deviation is
    # reported (`typical_deviation`), not checked: on steps whose tightened corridor is
    # exhausted (a point, met with slack) it stops 1e-3 rad away at eps 1e-7 and fails to
    # converge at 1e-9.
    for solver, us in typical_u.items():
        err = max((float(np.abs(a - b).max()) for a, b in zip(ours_u, us, strict=True)
                   if a is not None and b is not None and np.isfinite(a).all()),
                  default=math.inf)  # nothing comparable: the check fails
        if solver == "CLARABEL":
            out.append(_check(f"typical_{solver.lower()}_vs_ours", err, 1e-4,
                              f"planned inputs [rad]: cvxpy + {solver} + torch vs ours"))
        else:
            deviations[f"{solver.lower()}_max_abs_rad"] = err
    return out, deviations
