"""Is each evaluation task feasible for the controllers' own nominal model at all?

`python -m studies.feasibility` (from the repository root) prints three markdown tables;
`--check` solves every LP with a second solver too and prints the largest disagreement.

For each evaluation scenario this asks whether ANY steering sequence exists under which the
nominal model the Std MPC plans with (`make_controller("std")`: `.nominal.model(v_x, .params)`,
at the scenario's constant speed, from the rest error x_0 = 0) keeps the state constraints for
the whole maneuver, with the input bounds |u_k| <= delta_max and |u_k - u_{k-1}| <=
delta_rate_max Ts (u_{-1} = 0, the loop's first `u_prev`) held hard. The curvature the model
sees is what the closed loop previews with the car on the path: rho_k = kappa(L_pre + k v_x Ts),
L_pre = t_pre v_x, one sample per control period, for the loop's T steps (`scenario_duration`);
the states x_1..x_T after the T inputs are constrained.

Table 1, one long-horizon LP per scenario and constraint variant: a slack s_k^j >= 0 per step k
and constrained state j, |y_k^j| <= b^j - m^j + b^j s_k^j (b^j the untightened bound, m^j a
margin; s is the violation in shares of the untightened bound), and

* L1: minimise sum_k sum_j s_k^j; reported: the minimum, and how many steps violate
  (some s_k^j > VIOLATION_TOL) under the minimiser the solver returns;
* max: minimise max_k,j s_k^j; reported: that minimum (the least worst violation);
* tail: the L1 LP with TAIL_S more seconds of straight road (rho = 0) after the maneuver,
  also constrained: can the state the maneuver ends in still be held?

Variants: `untightened` (|e_y| <= corridor, |r| <= yaw_rate_factor mu g / v_x), `tube-i1` (both
bounds less the Tube MPC's first-step margins `make_controller("tube").tube_at(v_x)
.state_margin[0]` at every step, the smallest tightening a tube controller applies),
`corridor-only` (the yaw-rate bound dropped) and `yaw-only` (the corridor dropped).

Table 2, the headroom: the least share t of a bound that some input sequence keeps for the
whole maneuver (max-norm LP with the bound at zero, inputs hard): both bounds scaled together;
|r| / r_max with the 0.5 m corridor hard; |e_y| / corridor with the yaw-rate bound hard. A share
below 1 is feasible with that much to spare; a tube margin m is affordable on its own while
m / b < 1 - t.

Table 3, what that costs in friction, since the r bound is not a friction bound of the linear
model (v_y is free): the least max over the maneuver of each axle's force over mu times its
static load, with the corridor hard (and with the r bound hard too), and of |a_y| / (mu g),
a_y = (F_yf + F_yr) / m, with the corridor hard (`friction_problem`).

Solved with SciPy's HiGHS (`linprog`, default) and cvxpy with CLARABEL (the cross-check).
About 15 s for the tables, 30 s with `--check`.
"""

from __future__ import annotations

import argparse
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
import scipy.optimize
import scipy.sparse as sp

from tubempc.control import make_controller
from tubempc.control.mpc import ConstraintSet
from tubempc.sim.scenarios import get_scenario, scenario_duration
from tubempc.vehicle.nominal import TrackingState
from tubempc.vehicle.params import GRAVITY

SCENARIOS = ("dlc-80-0.85", "dlc-100-0.3", "paper-80-0.85", "paper-100-0.3", "dlc-65-1.0",
             "dlc-115-0.2")
Variant = Literal["untightened", "tube-i1", "corridor-only", "yaw-only"]
VARIANTS: tuple[Variant, ...] = ("untightened", "tube-i1", "corridor-only", "yaw-only")
Norm = Literal["l1", "max"]
VIOLATION_TOL = 1e-6  # [-] a normalised slack above this counts as a violation
ZERO_TOL = 1e-7  # [-] an optimum below this is reported as zero (solver tolerance)
TAIL_S = 5.0  # [s] straight road appended for the tail check
# CLARABEL's settings, tried in turn until one reports "optimal": on the degenerate LPs whose
# optimum is 0 its static regularisation can stall the last digits ("almost solved", ~1e-7)
CLARABEL_RETRY: tuple[dict[str, bool], ...] = ({}, {"static_regularization_enable": False})


@dataclass(frozen=True)
class Problem:
    """A linear model, its disturbance sequence and the bounds of one long-horizon LP."""

    A: np.ndarray  # (n, n) x_{k+1} = A x_k + B u_k + E rho_k
    B: np.ndarray  # (n, 1)
    E: np.ndarray  # (n, 1)
    rho: np.ndarray  # (T,) disturbance (curvature [1/m]) at steps 0..T-1
    C: np.ndarray  # (n_c, n) constrained outputs y_k = C x_k + D u_{k-1}, k = 1..T
    y_hi: np.ndarray  # (n_c,) |y_k| <= y_hi + scale s_k (the tightened bound, >= 0)
    scale: np.ndarray  # (n_c,) slack normalisation (the untightened bound), > 0
    u_max: float  # [rad] |u_k| <= u_max
    du_max: float  # [rad] |u_k - u_{k-1}| <= du_max per step
    u_prev: float = 0.0  # [rad] u_{-1}
    x0: np.ndarray | None = None  # (n,) initial state (None: zero)
    soft: np.ndarray | None = field(default=None)  # (n_c,) bool, False: no slack (None: all)
    D: np.ndarray | None = None  # (n_c,) feedthrough of the step's input (None: zero)

    @property
    def T(self) -> int:
        """Number of steps (inputs u_0..u_{T-1}, constrained states x_1..x_T)."""
        return int(self.rho.size)

    @property
    def n(self) -> int:
        """State dimension."""
        return int(self.A.shape[0])

    @property
    def n_c(self) -> int:
        """Number of constrained outputs."""
        return int(self.C.shape[0])

    def initial_state(self) -> np.ndarray:
        """x_0 (n,)."""
        return np.zeros(self.n) if self.x0 is None else np.asarray(self.x0, dtype=float)

    def feedthrough(self) -> np.ndarray:
        """D (n_c,)."""
        return np.zeros(self.n_c) if self.D is None else np.asarray(self.D, dtype=float)

    def soft_mask(self) -> np.ndarray:
        """(n_c,) bool: the outputs that have a slack."""
        return np.ones(self.n_c, bool) if self.soft is None else np.asarray(self.soft, bool)


@dataclass(frozen=True)
class Solution:
    """Optimum and minimiser of one LP."""

    objective: float  # [-] sum (l1) or max (max) of the normalised slack
    slack: np.ndarray  # (T, n_c) [-] normalised slack of the minimiser
    u: np.ndarray  # (T,) [rad] its inputs
    x: np.ndarray  # (T + 1, n) its states, x_0 first

    def violating_steps(self, column: int | None = None) -> int:
        """Steps at which some (or output `column`'s) slack exceeds VIOLATION_TOL."""
        viol = self.slack > VIOLATION_TOL
        return int(np.count_nonzero(viol.any(axis=1) if column is None else viol[:, column]))


def scenario_problem(scenario_id: str, variant: Variant = "untightened", tail_s: float = 0.0,
                     constraints: ConstraintSet = ConstraintSet()) -> Problem:
    """The maneuver LP of `scenario_id` under `variant` (module docstring), with `tail_s` [s]
    of straight road after the loop's last step, for the Std MPC's nominal model and vehicle
    parameters at the scenario's speed and mu."""
    std = make_controller("std")
    scenario = get_scenario(scenario_id)
    path = scenario.path()
    v_x, Ts, t_pre = scenario.v_x, std.nominal.Ts, std.nominal.t_pre
    model = std.nominal.model(v_x, std.params)
    T = int(round(scenario_duration(scenario, path) / Ts))  # the loop's step count
    k = np.arange(T + int(round(tail_s / Ts)))
    rho = np.asarray(path.curvature(t_pre * v_x + v_x * Ts * k), dtype=float)
    rho[T:] = 0.0  # the tail is straight whatever lies beyond
    bounds = np.array([constraints.corridor, constraints.yaw_rate_bound(scenario.mu, v_x)])
    margin = (make_controller("tube").tube_at(v_x).state_margin[0] if variant == "tube-i1"
              else np.zeros(2))
    rows = {"untightened": [0, 1], "tube-i1": [0, 1], "corridor-only": [0],
            "yaw-only": [1]}[variant]
    C = np.eye(model.A_d.shape[0])[[TrackingState.E_Y, TrackingState.R]][rows]
    return Problem(np.asarray(model.A_d), np.asarray(model.B_d), np.asarray(model.E_d), rho, C,
                   np.maximum(bounds - margin, 0.0)[rows], bounds[rows],
                   float(std.params.delta_max), float(std.params.delta_rate_max * Ts))


def _lp_matrices(p: Problem) -> tuple[sp.csc_matrix, np.ndarray, sp.csc_matrix, np.ndarray,
                                      np.ndarray, np.ndarray]:
    """A_ub, b_ub, A_eq, b_eq, lb, ub of the LP over z = [x_1..x_T, u_0..u_{T-1}, s_1..s_T]."""
    T, n, n_c = p.T, p.n, p.n_c
    nx, nu, ns = T * n, T, T * n_c
    shift = sp.diags([np.ones(T - 1)], [-1], shape=(T, T))
    # x_{k+1} - A x_k - B u_k = E rho_k, x_0 given
    A_eq = sp.hstack([sp.eye(nx) - sp.kron(shift, p.A), -sp.kron(sp.eye(T), p.B),
                      sp.csr_matrix((nx, ns))], format="csc")
    b_eq = (p.E @ p.rho[None, :]).T.reshape(-1)
    b_eq[:n] += p.A @ p.initial_state()
    # +-(C x_k + D u_{k-1}) - scale s_k <= y_hi; +-(u_k - u_{k-1}) <= du_max, u_{-1} = u_prev
    Cx, Ss = sp.kron(sp.eye(T), p.C), sp.kron(sp.eye(T), sp.diags(p.scale))
    zu = sp.kron(sp.eye(T), sp.csr_matrix(p.feedthrough()[:, None]))
    D = sp.eye(T) - shift
    zx, zs = sp.csr_matrix((T, nx)), sp.csr_matrix((T, ns))
    A_ub = sp.vstack([sp.hstack([Cx, zu, -Ss]), sp.hstack([-Cx, -zu, -Ss]),
                      sp.hstack([zx, D, zs]), sp.hstack([zx, -D, zs])], format="csc")
    first = np.zeros(T)
    first[0] = p.u_prev
    b_ub = np.concatenate([np.tile(p.y_hi, T), np.tile(p.y_hi, T), p.du_max + first,
                           p.du_max - first])
    s_hi = np.tile(np.where(p.soft_mask(), np.inf, 0.0), T)
    lb = np.concatenate([np.full(nx, -np.inf), np.full(nu, -p.u_max), np.zeros(ns)])
    ub = np.concatenate([np.full(nx, np.inf), np.full(nu, p.u_max), s_hi])
    return A_ub, b_ub, A_eq, b_eq, lb, ub


def solve_highs(problem: Problem, norm: Norm = "l1") -> Solution:
    """The LP by SciPy's HiGHS (`linprog`); for the max norm, one more variable t >= s_k^j."""
    p = problem
    T, n, n_c = p.T, p.n, p.n_c
    nx, nu, ns = T * n, T, T * n_c
    A_ub, b_ub, A_eq, b_eq, lb, ub = _lp_matrices(p)
    if norm == "l1":
        c = np.concatenate([np.zeros(nx + nu), np.ones(ns)])
    else:  # minimise t subject to s - t <= 0
        A_ub = sp.vstack([sp.hstack([A_ub, sp.csr_matrix((A_ub.shape[0], 1))]),
                          sp.hstack([sp.csr_matrix((ns, nx + nu)), sp.eye(ns),
                                     -sp.csr_matrix(np.ones((ns, 1)))])], format="csc")
        A_eq = sp.hstack([A_eq, sp.csr_matrix((nx, 1))], format="csc")
        b_ub = np.concatenate([b_ub, np.zeros(ns)])
        lb, ub = np.append(lb, 0.0), np.append(ub, np.inf)
        c = np.zeros(nx + nu + ns + 1)
        c[-1] = 1.0
    res = scipy.optimize.linprog(c, A_ub=A_ub, b_ub=b_ub, A_eq=A_eq, b_eq=b_eq,
                                 bounds=np.column_stack([lb, ub]), method="highs")
    if res.status != 0:
        raise RuntimeError(f"HiGHS: {res.message}")
    z = res.x
    x = np.vstack([p.initial_state(), z[:nx].reshape(T, n)])
    return Solution(float(res.fun), z[nx + nu:nx + nu + ns].reshape(T, n_c), z[nx:nx + nu], x)


def solve_cvxpy(problem: Problem, norm: Norm = "l1", solver: str = "CLARABEL") -> Solution:
    """The same LP by cvxpy with `solver` (default CLARABEL, an interior-point solver; its
    CLARABEL_RETRY settings in turn until one reports optimal)."""
    import cvxpy as cp

    p = problem
    T, n, n_c = p.T, p.n, p.n_c
    x = cp.Variable((T + 1, n))
    u = cp.Variable(T)
    s = cp.Variable((T, n_c), nonneg=True)
    du = u - cp.hstack([cp.Constant(np.array([p.u_prev])), u[:-1]])
    cons = [x[0] == p.initial_state(),
            x[1:] == x[:-1] @ p.A.T + cp.reshape(u, (T, 1), order="C") @ p.B.T
            + p.rho[:, None] @ p.E.T,
            cp.abs(x[1:] @ p.C.T + cp.reshape(u, (T, 1), order="C") @ p.feedthrough()[None, :])
            <= p.y_hi[None, :] + cp.multiply(s, p.scale[None, :]),
            cp.abs(u) <= p.u_max, cp.abs(du) <= p.du_max]
    hard = np.flatnonzero(~p.soft_mask())
    if hard.size:
        cons.append(s[:, hard] == 0)
    prob = cp.Problem(cp.Minimize(cp.sum(s) if norm == "l1" else cp.max(s)), cons)
    for settings in CLARABEL_RETRY if solver == "CLARABEL" else ({},):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # "may be inaccurate": retried
            prob.solve(solver=solver, **settings)
        if prob.status == cp.OPTIMAL:
            break
    else:
        raise RuntimeError(f"{solver}: {prob.status}")
    return Solution(float(prob.value), np.asarray(s.value), np.asarray(u.value),
                    np.asarray(x.value))


def least_share(problem: Problem, soft: Sequence[bool], solve: str = "highs") -> float:
    """The least share t [-] of the bounds `scale` of the `soft` outputs that some input
    sequence keeps at every step (the other outputs held hard at `y_hi`): the max-norm LP with
    the soft outputs' bounds at zero."""
    mask = np.asarray(soft, bool)
    p = replace(problem, y_hi=np.where(mask, 0.0, problem.y_hi), soft=mask)
    sol = solve_highs(p, "max") if solve == "highs" else solve_cvxpy(p, "max")
    return sol.objective


def friction_problem(scenario_id: str) -> Problem:
    """The untightened maneuver LP with three more outputs, the friction the nominal model's
    linear tires use: front and rear axle force over mu times its static load, F_yf / (mu F_zf)
    and F_yr / (mu F_zr), and the lateral acceleration (F_yf + F_yr) / m over mu g, each
    evaluated at the end of the step's interval (x_k, u_{k-1}); their bound and scale 1."""
    base = scenario_problem(scenario_id)
    std = make_controller("std")
    q, mu, v = std.params, get_scenario(scenario_id).mu, get_scenario(scenario_id).v_x
    F_zf, F_zr = (q.m * GRAVITY * q.l_r / (q.l_f + q.l_r),
                  q.m * GRAVITY * q.l_f / (q.l_f + q.l_r))
    # F_yf = C_f ((v_y + l_f r) / v_x - delta), F_yr = C_r (v_y - l_r r) / v_x
    front_x = q.C_f / v * np.array([0.0, 0.0, 1.0, q.l_f])
    rear_x = q.C_r / v * np.array([0.0, 0.0, 1.0, -q.l_r])
    C = np.vstack([base.C, front_x / (mu * F_zf), rear_x / (mu * F_zr),
                   (front_x + rear_x) / (q.m * mu * GRAVITY)])
    D = np.array([0.0, 0.0, -q.C_f / (mu * F_zf), 0.0, -q.C_f / (q.m * mu * GRAVITY)])
    return replace(base, C=C, D=D, y_hi=np.concatenate([base.y_hi, np.ones(3)]),
                   scale=np.concatenate([base.scale, np.ones(3)]))


def friction_use(scenario_id: str, solve: str = "highs") -> tuple[float, float, float]:
    """Table 3 for `scenario_id`: the least max axle friction use [-] with the corridor hard,
    the same with the corridor and the yaw-rate bound hard, and the least max |a_y| / (mu g)
    with the corridor hard (`friction_problem`)."""
    p = friction_problem(scenario_id)
    axles = replace(p, C=p.C[:4], D=p.feedthrough()[:4], y_hi=p.y_hi[:4], scale=p.scale[:4])
    lateral = replace(p, C=p.C[[0, 4]], D=p.feedthrough()[[0, 4]], y_hi=p.y_hi[[0, 4]],
                      scale=p.scale[[0, 4]])
    free_r = replace(axles, C=axles.C[[0, 2, 3]], D=axles.feedthrough()[[0, 2, 3]],
                     y_hi=axles.y_hi[[0, 2, 3]], scale=axles.scale[[0, 2, 3]])
    return (least_share(free_r, (False, True, True), solve),
            least_share(axles, (False, False, True, True), solve),
            least_share(lateral, (False, True), solve))


@dataclass(frozen=True)
class Row:
    """One scenario and variant of table 1."""

    scenario: str
    variant: Variant
    steps: int  # T
    yaw_demand: float  # [-] peak |v_x rho| (path following) over the untightened r bound
    l1: Solution
    max_violation: float  # [-] optimum of the max-norm LP
    tail_l1: float  # [-] L1 optimum with TAIL_S of straight road appended


def _yaw_demand(scenario_id: str, rho: np.ndarray) -> float:
    scenario = get_scenario(scenario_id)
    return float(np.abs(scenario.v_x * rho).max()
                 / ConstraintSet().yaw_rate_bound(scenario.mu, scenario.v_x))


def study_row(scenario_id: str, variant: Variant) -> Row:
    """The L1, max-norm and tail LPs (HiGHS) of `scenario_id` under `variant`."""
    p = scenario_problem(scenario_id, variant)
    tail = solve_highs(scenario_problem(scenario_id, variant, TAIL_S), "l1")
    return Row(scenario_id, variant, p.T, _yaw_demand(scenario_id, p.rho),
               solve_highs(p, "l1"), solve_highs(p, "max").objective, tail.objective)


def headroom(scenario_id: str) -> tuple[float, float, float, np.ndarray]:
    """Table 2 for `scenario_id`: least shares [-] (both bounds together; |r| with the
    corridor hard; |e_y| with the yaw-rate bound hard) and the Tube MPC's first-step margins
    as shares of the bounds (2,)."""
    p = scenario_problem(scenario_id)
    margin = make_controller("tube").tube_at(get_scenario(scenario_id).v_x).state_margin[0]
    return (least_share(p, (True, True)), least_share(p, (False, True)),
            least_share(p, (True, False)), np.asarray(margin) / p.scale)


def _num(value: float) -> str:
    return "0" if value <= ZERO_TOL else f"{value:.4g}"


def feasibility_table(rows: Sequence[Row]) -> str:
    """Table 1 in markdown (slack in shares of the untightened bound)."""
    lines = ["| scenario | variant | T | path's peak v rho / r_max | L1 min total slack | "
             "violating steps (L1 minimiser): any / e_y / r | max-norm min violation | "
             f"L1 min, +{TAIL_S:g} s straight |", "|" + "---|" * 8]
    for r in rows:
        names = {"untightened": ("e_y", "r"), "tube-i1": ("e_y", "r"),
                 "corridor-only": ("e_y",), "yaw-only": ("r",)}[r.variant]
        per = {name: str(r.l1.violating_steps(j)) for j, name in enumerate(names)}
        split = f"{r.l1.violating_steps()} / {per.get('e_y', '-')} / {per.get('r', '-')}"
        lines.append(f"| {r.scenario} | {r.variant} | {r.steps} | {r.yaw_demand:.3f} | "
                     f"{_num(r.l1.objective)} | {split} | {_num(r.max_violation)} | "
                     f"{_num(r.tail_l1)} |")
    return "\n".join(lines)


def headroom_table(scenario_ids: Sequence[str] = SCENARIOS) -> str:
    """Table 2 in markdown."""
    lines = ["| scenario | least share, both bounds | least \\|r\\|/r_max, corridor hard | "
             "least \\|e_y\\|/corridor, r bound hard | tube i=1 margin / bound (e_y, r) |",
             "|" + "---|" * 5]
    for sid in scenario_ids:
        both, r_share, e_share, m = headroom(sid)
        lines.append(f"| {sid} | {both:.3f} | {r_share:.3f} | {e_share:.3f} | "
                     f"{m[0]:.3f}, {m[1]:.3f} |")
    return "\n".join(lines)


def friction_table(scenario_ids: Sequence[str] = SCENARIOS) -> str:
    """Table 3 in markdown."""
    lines = ["| scenario | path's peak v^2 rho / (mu g) | least axle friction use, corridor "
             "hard | least axle friction use, corridor + r bound hard | least \\|a_y\\|/(mu g), "
             "corridor hard |", "|" + "---|" * 5]
    for sid in scenario_ids:
        scenario = get_scenario(sid)
        rho = scenario_problem(sid).rho
        peak = float(np.abs(rho).max() * scenario.v_x**2 / (scenario.mu * GRAVITY))
        axle, axle_r, a_y = friction_use(sid)
        lines.append(f"| {sid} | {peak:.3f} | {axle:.3f} | {axle_r:.3f} | {a_y:.3f} |")
    return "\n".join(lines)


def cross_check(scenario_ids: Sequence[str] = SCENARIOS,
                variants: Sequence[Variant] = VARIANTS) -> float:
    """Largest |HiGHS - CLARABEL| [-] of the L1 and max optima and of the headroom shares;
    prints each pair."""
    worst = 0.0

    def pair(label: str, a: float, b: float) -> None:
        nonlocal worst
        print(f"  {label:<44} HiGHS {a:.9f}  CLARABEL {b:.9f}  diff {abs(a - b):.1e}")
        worst = max(worst, abs(a - b))

    for sid in scenario_ids:
        for variant in variants:
            p = scenario_problem(sid, variant)
            for norm in ("l1", "max"):
                pair(f"{sid} {variant} {norm}", solve_highs(p, norm).objective,
                     solve_cvxpy(p, norm).objective)
        p = scenario_problem(sid)
        for soft, label in (((True, True), "share both"), ((False, True), "share r"),
                            ((True, False), "share e_y")):
            pair(f"{sid} {label}", least_share(p, soft), least_share(p, soft, "clarabel"))
        for label, a, b in zip(("axle use", "axle use, r hard", "a_y"), friction_use(sid),
                               friction_use(sid, "clarabel"), strict=True):
            pair(f"{sid} {label}", a, b)
    return worst


def main(argv: Sequence[str] | None = None) -> int:
    """Print the three tables; with --check, the HiGHS/CLARABEL cross-check of every LP."""
    parser = argparse.ArgumentParser(prog="python -m studies.feasibility")
    parser.add_argument("--check", action="store_true",
                        help="solve every LP with CLARABEL too and print the differences")
    args = parser.parse_args(argv)
    t0 = time.perf_counter()
    print(feasibility_table([study_row(sid, v) for sid in SCENARIOS for v in VARIANTS]))
    print(f"\nSlack in shares of the untightened bound (corridor {ConstraintSet().corridor} m, "
          f"yaw rate mu g / v_x); '0': below {ZERO_TOL:g}; a step violates where a slack "
          f"exceeds {VIOLATION_TOL:g}.\n")
    print(headroom_table())
    print()
    print(friction_table())
    if args.check:
        print("\nCross-check, HiGHS (scipy linprog) vs CLARABEL (cvxpy):")
        print(f"largest difference: {cross_check():.1e}")
    print(f"\nrun time {time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
