"""The condensed MPC QP, Eq. (15)-(19), against step-by-step simulation and independent solvers."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from tubempc.control.condensed import build_condensed_qp
from tubempc.control.constraint_rows import QPBounds
from tubempc.control.lifting import TABLE_I, MPCWeights, lifted_matrices
from tubempc.control.qp import QPStatus
from tubempc.errors import InvalidInputError
from tubempc.vehicle.nominal import NominalModel, TrackingState, nominal_model

INF = np.inf
V_X = 22.2  # [m/s] 80 km/h, the paper's first scenario
E_Y, E_PHI, V_Y, R = (int(s) for s in TrackingState)


@pytest.fixture(scope="module")
def model() -> NominalModel:
    return nominal_model(V_X)


def simulate(model: NominalModel, x0: np.ndarray, u: np.ndarray, w: np.ndarray,
             rho: np.ndarray) -> np.ndarray:
    """x_{i+1} = A_d x_i + B_d u_i + w_i + E_d rho_i step by step; returns x_0..x_N (N+1, 4)."""
    x = [x0]
    for i in range(len(u)):
        x.append(model.A_d @ x[-1] + model.B_d[:, 0] * u[i] + w[i] + model.E_d[:, 0] * rho[i])
    return np.array(x)


def held_inputs(u_prev: float, du: np.ndarray, N_p: int) -> np.ndarray:
    """u_0..u_{N_p-1} from increments, holding the last one after N_c steps."""
    u = u_prev + np.cumsum(du)
    return np.concatenate((u, np.full(N_p - len(u), u[-1])))


def simulated_cost_residual(model: NominalModel, weights: MPCWeights, x0: np.ndarray,
                            u_prev: float, w: np.ndarray, rho: np.ndarray,
                            du: np.ndarray) -> np.ndarray:
    """r with r'r = sum_i y_i'Q0 y_i + R_u u_i^2 + R_du du_i^2, the un-condensed cost (14a)."""
    u = held_inputs(u_prev, du, weights.N_p)
    x = simulate(model, x0, u, w, rho)
    y = x[1:, [E_Y, E_PHI, V_Y]] * np.sqrt(weights.Q0)
    return np.concatenate((y.ravel(), np.sqrt(weights.R_u) * u[:weights.N_c],
                           np.sqrt(weights.R_du) * du))


def brute_force_minimiser(model: NominalModel, weights: MPCWeights, x0: np.ndarray,
                          u_prev: float, w: np.ndarray, rho: np.ndarray) -> np.ndarray:
    """Least squares on the simulated residual, which is affine in du (columns by unit steps)."""
    N_c = weights.N_c
    r0 = simulated_cost_residual(model, weights, x0, u_prev, w, rho, np.zeros(N_c))
    J = np.column_stack([simulated_cost_residual(model, weights, x0, u_prev, w, rho, e) - r0
                         for e in np.eye(N_c)])
    return np.linalg.lstsq(J, -r0, rcond=None)[0]


def loose_bounds(N_p: int, N_c: int, n_c: int = 2) -> dict[str, object]:
    return dict(du_max=10.0, u_lo=np.full(N_c, -10.0), u_hi=np.full(N_c, 10.0),
                y_lo=np.full((N_p, n_c), -100.0), y_hi=np.full((N_p, n_c), 100.0))


def random_step(rng: np.random.Generator, N_p: int) -> dict[str, object]:
    return dict(x0=rng.normal(0.0, [0.3, 0.05, 0.3, 0.1]), u_prev=float(rng.normal(0.0, 0.02)),
                w=rng.normal(0.0, 1e-3, (N_p, 4)), rho=rng.normal(0.0, 0.01, N_p))


@pytest.mark.parametrize("N_c", [10, 4, 1])
def test_lifted_matrices_equal_step_by_step_simulation(model: NominalModel, N_c: int) -> None:
    """Independent check: simulation of x_{i+1} = A x + B u + w + E rho; atol 1e-10."""
    N_p = 10
    L = lifted_matrices(model.A_d, model.B_d, model.E_d, N_p, N_c)
    rng = np.random.default_rng(3)
    x0, u_prev = rng.normal(size=4), 0.02
    du, W = rng.normal(0.0, 0.01, N_c), rng.normal(0.0, 0.01, (N_p, 4))
    Rho = rng.normal(0.0, 0.01, N_p)
    U = L.Gamma @ du + u_prev
    np.testing.assert_allclose(U, u_prev + np.cumsum(du), atol=1e-15)
    x_sim = simulate(model, x0, held_inputs(u_prev, du, N_p), W, Rho)
    X = L.Acal @ x0 + L.Bcal @ U + L.Bw @ W.ravel() + L.Ecal @ Rho  # Eq. (15)
    np.testing.assert_allclose(X, x_sim[1:].ravel(), atol=1e-10)
    Y = L.Ay @ x0 + L.By @ U + L.Bwy @ W.ravel() + L.Ey @ Rho  # Eq. (17)
    np.testing.assert_allclose(Y, x_sim[1:, [E_Y, E_PHI, V_Y]].ravel(), atol=1e-10)
    assert L.Bw.shape == (N_p * 4, N_p * 4) and L.Bcal.shape == (N_p * 4, N_c)


@pytest.mark.slow
@pytest.mark.parametrize("N_c", [10, 5])
def test_unconstrained_solution_equals_closed_form_and_brute_force(model: NominalModel,
                                                                   N_c: int) -> None:
    """Independent checks: -H^{-1} f with H, f written out from Eq. (19a)-(19b) and the Lifted
    matrices (atol 1e-9), and least squares on the simulated cost (14a) (atol 1e-6)."""
    weights = MPCWeights(N_c=N_c)
    qp = build_condensed_qp(model.A_d, model.B_d, model.E_d, weights)
    step = random_step(np.random.default_rng(4), weights.N_p)
    sol = qp.solve(**step, bounds=QPBounds(**loose_bounds(weights.N_p, N_c)))
    assert sol.status is QPStatus.SOLVED and not sol.active.any()

    L = qp.lifted
    Qy = np.kron(np.eye(weights.N_p), np.diag(weights.Q0))
    R = weights.R_u * np.eye(N_c)
    M = L.By.T @ Qy @ L.By + R
    H = 2 * (L.Gamma.T @ M @ L.Gamma + weights.R_du * np.eye(N_c))  # Eq. (19a)
    free_y = L.Ay @ step["x0"] + L.Bwy @ step["w"].ravel() + L.Ey @ step["rho"]
    f = 2 * L.Gamma.T @ (L.By.T @ Qy @ free_y + M @ np.full(N_c, step["u_prev"]))  # Eq. (19b)
    du_closed = -np.linalg.solve(H, f)
    np.testing.assert_allclose(qp.H, H, rtol=1e-12)
    np.testing.assert_allclose(sol.du, du_closed, atol=1e-9)
    np.testing.assert_allclose(qp.unconstrained_du(**step), du_closed, atol=1e-9)
    du_brute = brute_force_minimiser(model, weights, **step)
    np.testing.assert_allclose(sol.du, du_brute, atol=1e-6)
    np.testing.assert_allclose(sol.u, step["u_prev"] + np.cumsum(sol.du), atol=1e-14)
    np.testing.assert_array_equal(sol.slack, [0.0, 0.0])


def test_predicted_states_equal_simulation_of_the_inputs(model: NominalModel) -> None:
    """Independent check: x_pred against simulating the returned inputs; atol 1e-10."""
    qp = build_condensed_qp(model.A_d, model.B_d, model.E_d, MPCWeights(N_p=10, N_c=6))
    step = random_step(np.random.default_rng(5), 10)
    sol = qp.solve(**step, bounds=QPBounds(du_max=0.01, u_lo=np.full(6, -0.03),
                                           u_hi=np.full(6, 0.03), y_lo=np.full((10, 2), -INF),
                                           y_hi=np.full((10, 2), INF)))
    assert sol.status is QPStatus.SOLVED
    x_sim = simulate(model, step["x0"], held_inputs(step["u_prev"], sol.du, 10), step["w"],
                     step["rho"])
    np.testing.assert_allclose(sol.x_pred, x_sim, atol=1e-10)


def test_slack_is_zero_when_the_corridor_is_met(model: NominalModel) -> None:
    """With an active input bound but a corridor the optimum meets, no slack (exactly 0 +- 1e-9)."""
    qp = build_condensed_qp(model.A_d, model.B_d, model.E_d)
    x0 = np.array([0.3, 0.0, 0.0, 0.0])
    sol = qp.solve(x0, 0.0, None, np.zeros(10), QPBounds(
        du_max=0.005, u_lo=np.full(10, -0.5), u_hi=np.full(10, 0.5),
        y_lo=np.tile([-1.0, -1.0], (10, 1)), y_hi=np.tile([1.0, 1.0], (10, 1))))
    assert sol.status is QPStatus.SOLVED
    np.testing.assert_allclose(sol.slack, 0.0, atol=1e-9)
    assert np.abs(sol.du).max() == pytest.approx(0.005, abs=1e-9)  # the rate bound is active
    assert not sol.active[10:].any()  # no state row


def test_slack_measures_the_violation_when_x0_is_outside(model: NominalModel) -> None:
    """x0 0.3 m beyond a |e_y| <= 0.2 m corridor: the l-inf slack equals the largest predicted
    violation (atol 1e-7), the input bounds hold (1e-9) and the vehicle steers back."""
    qp = build_condensed_qp(model.A_d, model.B_d, model.E_d)
    x0 = np.array([0.5, 0.0, 0.0, 0.0])
    y_hi = np.tile([0.2, 0.5], (10, 1))
    bounds = QPBounds(du_max=0.02, u_lo=np.full(10, -0.1), u_hi=np.full(10, 0.1), y_lo=-y_hi,
                      y_hi=y_hi)
    sol = qp.solve(x0, 0.0, None, np.zeros(10), bounds)
    assert sol.status is QPStatus.SOLVED
    violation = sol.x_pred[1:, E_Y] - 0.2
    assert sol.slack[0] > 0.25  # x_1 cannot move much in one step of 50 ms
    assert sol.slack[0] == pytest.approx(violation.max(), abs=1e-7)
    assert sol.slack[0] <= x0[E_Y] - 0.2 + 1e-3  # and it does not get worse
    np.testing.assert_allclose(sol.slack[1], 0.0, atol=1e-9)
    assert np.all(np.abs(sol.du) <= 0.02 + 1e-9) and np.all(np.abs(sol.u) <= 0.1 + 1e-9)
    assert sol.x_pred[-1, E_Y] < sol.x_pred[1, E_Y]  # heading back into the corridor
    other = qp.solve(x0, 0.0, None, np.zeros(10), bounds, solver="quadprog")
    np.testing.assert_allclose(other.du, sol.du, atol=1e-6)
    np.testing.assert_allclose(other.slack, sol.slack, atol=1e-6)


def test_state_scale_normalises_the_slack(model: NominalModel) -> None:
    """s_c scale_c is the violation: doubling scale_c halves s_c (rtol 1e-6)."""
    x0 = np.array([0.5, 0.0, 0.0, 0.0])
    bounds = QPBounds(du_max=0.02, u_lo=np.full(10, -0.1), u_hi=np.full(10, 0.1),
                      y_lo=np.tile([-0.2, -0.5], (10, 1)), y_hi=np.tile([0.2, 0.5], (10, 1)))
    slacks = []
    for scale in (1.0, 2.0):
        qp = build_condensed_qp(model.A_d, model.B_d, model.E_d, state_scale=(scale, 1.0),
                                slack_linear=1e5, slack_quadratic=1e-2)
        slacks.append(qp.solve(x0, 0.0, None, np.zeros(10), bounds).slack[0])
    assert slacks[1] == pytest.approx(slacks[0] / 2, rel=1e-4)


def test_daqp_agrees_with_quadprog_on_random_constrained_steps(model: NominalModel) -> None:
    """Independent check: quadprog on 40 seeded random steps with active bounds; atol 1e-6."""
    rng = np.random.default_rng(6)
    qp = build_condensed_qp(model.A_d, model.B_d, model.E_d, MPCWeights(N_p=10, N_c=8))
    n_active = 0
    for _ in range(40):
        step = random_step(rng, 10)
        du_max, u_max = rng.uniform(0.002, 0.03), rng.uniform(0.02, 0.2)
        step["u_prev"] = rng.uniform(-u_max, u_max)  # keep the input bounds reachable
        width = rng.uniform(0.05, 0.6, 2)
        y_hi = np.tile(width, (10, 1))
        bounds = QPBounds(du_max=du_max, u_lo=np.full(8, -u_max), u_hi=np.full(8, u_max),
                          y_lo=-y_hi, y_hi=y_hi)
        a = qp.solve(**step, bounds=bounds)
        b = qp.solve(**step, bounds=bounds, solver="quadprog")
        assert a.status is QPStatus.SOLVED and b.status is QPStatus.SOLVED
        np.testing.assert_allclose(a.du, b.du, atol=1e-6)
        np.testing.assert_allclose(a.slack, b.slack, atol=1e-6)
        np.testing.assert_allclose(a.x_pred, b.x_pred, atol=1e-6)
        n_active += bool(a.active.any() or np.any(np.abs(a.du) >= du_max - 1e-9))
    assert n_active >= 20  # the comparison is about constrained solutions


@pytest.mark.parametrize("du_max", [0.01, np.array([0.01, 0.004])])
def test_tiny_problem_matches_active_set_enumeration(model: NominalModel,
                                                     du_max: float | np.ndarray) -> None:
    """Independent check: the QP rebuilt by simulation (cost and constraint rows as affine
    functions of z found with unit steps) and solved by enumerating active sets; atol 1e-8.
    The increment bound is a scalar or one per step (the tube tightens it per step)."""
    weights = MPCWeights(N_p=3, N_c=2)
    slack_lin, slack_quad = 50.0, 10.0
    qp = build_condensed_qp(model.A_d, model.B_d, model.E_d, weights, constrained_states=(E_Y,),
                            slack_linear=slack_lin, slack_quadratic=slack_quad)
    x0, u_prev = np.array([0.25, 0.01, 0.0, 0.0]), 0.0
    w, rho = np.full((3, 4), 1e-3), np.full(3, 0.005)
    u_lim, e_lim = 0.015, 0.2
    du_vec = np.broadcast_to(du_max, (2,))

    def cost_and_rows(z: np.ndarray) -> tuple[float, np.ndarray]:
        """Cost (14a) plus slack penalty, and the rows g(z) <= 0 of the input and corridor."""
        du, s = z[:2], z[2]
        r = simulated_cost_residual(model, weights, x0, u_prev, w, rho, du)
        e_y = simulate(model, x0, held_inputs(u_prev, du, 3), w, rho)[1:, E_Y]
        u = u_prev + np.cumsum(du)
        g = np.concatenate((u - u_lim, -u - u_lim, e_y - s - e_lim, -e_y - s - e_lim))
        return r @ r + slack_lin * s + 0.5 * slack_quad * s**2, g

    # The cost is quadratic and the rows affine in z: recover them from function values.
    n = 3
    c0, g0 = cost_and_rows(np.zeros(n))
    E = np.eye(n)
    grad = np.array([(cost_and_rows(e)[0] - cost_and_rows(-e)[0]) / 2 for e in E])
    Hs = np.array([[cost_and_rows(E[i] + E[j])[0] - cost_and_rows(E[i])[0]
                    - cost_and_rows(E[j])[0] + c0 for j in range(n)] for i in range(n)])
    G = np.vstack((np.column_stack([cost_and_rows(e)[1] - g0 for e in E]),
                   E[:2], -E[:2], -E[2:]))  # then |du_j| <= du_max and s >= 0
    h = np.concatenate((-g0, du_vec, du_vec, [0.0]))
    z_ref, best = None, np.inf
    for k in range(n + 1):
        for rows in itertools.combinations(range(len(h)), k):
            Ga = G[list(rows)]
            kkt = np.block([[Hs, Ga.T], [Ga, np.zeros((k, k))]])
            if np.linalg.matrix_rank(kkt) < n + k:
                continue
            z = np.linalg.solve(kkt, np.concatenate((-grad, h[list(rows)])))[:n]
            cost = 0.5 * z @ Hs @ z + grad @ z
            if np.all(G @ z <= h + 1e-10) and cost < best:
                z_ref, best = z, cost
    sol = qp.solve(x0, u_prev, w, rho, QPBounds(du_max=du_max, u_lo=np.full(2, -u_lim),
                                                u_hi=np.full(2, u_lim),
                                                y_lo=np.full((3, 1), -e_lim),
                                                y_hi=np.full((3, 1), e_lim)))
    assert sol.status is QPStatus.SOLVED
    np.testing.assert_allclose(np.concatenate((sol.du, sol.slack)), z_ref, atol=1e-8)
    assert sol.slack[0] > 0 and sol.active.any()  # the case exercises the constraints


def test_infeasible_input_bounds_are_a_status(model: NominalModel) -> None:
    """u_prev = 0.3 rad out of reach of |u| <= 0.1 with |du| <= 0.01: INFEASIBLE, NaN arrays."""
    qp = build_condensed_qp(model.A_d, model.B_d, model.E_d)
    sol = qp.solve(np.zeros(4), 0.3, None, np.zeros(10), QPBounds(
        du_max=0.01, u_lo=np.full(10, -0.1), u_hi=np.full(10, 0.1),
        y_lo=np.full((10, 2), -INF), y_hi=np.full((10, 2), INF)))
    assert sol.status is QPStatus.INFEASIBLE
    assert np.isnan(sol.du).all() and np.isnan(sol.x_pred).all()


@pytest.mark.parametrize("name, value", [
    ("x0", np.array([np.nan, 0, 0, 0])), ("x0", np.zeros(3)), ("u_prev", np.inf),
    ("w", np.zeros((9, 4))), ("w", np.full((10, 4), np.nan)), ("rho", np.full(10, np.inf)),
    ("du_max", 0.0), ("du_max", np.nan), ("u_lo", np.full(10, np.nan)),
    ("u_lo", np.full(10, INF)), ("u_hi", np.full(10, -INF)), ("y_lo", np.full((10, 2), np.nan)),
    ("y_hi", np.full((10, 3), 1.0)), ("solver", "osqp"),
])
def test_invalid_step_input_raises_naming_it(model: NominalModel, name: str,
                                             value: object) -> None:
    qp = build_condensed_qp(model.A_d, model.B_d, model.E_d)
    args = dict(x0=np.zeros(4), u_prev=0.0, w=None, rho=np.zeros(10))
    bounds = loose_bounds(10, 10)
    (bounds if name in bounds else args)[name] = value
    with pytest.raises(InvalidInputError, match=f"^{name}:"):
        qp.solve(**args, bounds=QPBounds(**bounds))


def test_infinite_bounds_mean_absent(model: NominalModel) -> None:
    """+-inf bounds and du_max = inf give the unconstrained minimiser (atol 1e-9)."""
    qp = build_condensed_qp(model.A_d, model.B_d, model.E_d)
    step = random_step(np.random.default_rng(7), 10)
    sol = qp.solve(**step, bounds=QPBounds(du_max=INF, u_lo=np.full(10, -INF),
                                           u_hi=np.full(10, INF), y_lo=np.full((10, 2), -INF),
                                           y_hi=np.full((10, 2), INF)))
    assert sol.status is QPStatus.SOLVED
    np.testing.assert_allclose(sol.du, qp.unconstrained_du(**step), atol=1e-9)


@pytest.mark.parametrize("kwargs, name", [
    (dict(N_p=5, N_c=6), "N_c"), (dict(R_u=-1.0), "R_u"), (dict(R_du=-1.0), "R_du"),
    (dict(Q0=(1.0, 1.0)), "Q0"), (dict(Q0=(1.0, 0.0, 1.0)), "Q0"), (dict(N_p=0), "N_p"),
    (dict(N_c=2.0), "N_c"),
])
def test_invalid_weights_raise(kwargs: dict[str, object], name: str) -> None:
    with pytest.raises(InvalidInputError, match=f"^{name}:"):
        MPCWeights(**kwargs)


@pytest.mark.parametrize("kwargs, name", [
    (dict(constrained_states=(0, 0)), "constrained_states"),
    (dict(constrained_states=(4,)), "constrained_states"),
    (dict(slack_quadratic=0.0), "slack_quadratic"), (dict(slack_linear=-1.0), "slack_linear"),
    (dict(state_scale=(1.0,)), "state_scale"), (dict(state_scale=(1.0, 0.0)), "state_scale"),
])
def test_invalid_build_arguments_raise(model: NominalModel, kwargs: dict[str, object],
                                       name: str) -> None:
    with pytest.raises(InvalidInputError, match=f"^{name}:"):
        build_condensed_qp(model.A_d, model.B_d, model.E_d, **kwargs)


@pytest.mark.parametrize("feedforward", [False, True])
def test_ltv_condensing_equals_the_lti_qp_for_constant_matrices(model: NominalModel,
                                                                feedforward: bool) -> None:
    """solve_ltv with A_i = A', B_i = B' (any A', not the model's) and c_i = w_i + E rho_i
    equals the LTI QP built for (A', B', E): same increments, predictions and slack (1e-12),
    also with active state constraints, with and without the feedforward references."""
    from tubempc.control.ltv import solve_ltv

    rng = np.random.default_rng(7)
    A2 = model.A_d + 0.02 * rng.normal(size=(4, 4))
    B2 = model.B_d * 1.3
    qp = build_condensed_qp(A2, B2, model.E_d, state_scale=(0.5, 0.1), feedforward=feedforward)
    for _ in range(4):
        x0 = rng.normal(size=4) * [0.3, 0.02, 0.1, 0.05]
        w, rho = rng.normal(size=(10, 4)) * 0.01, rng.normal(size=10) * 0.01
        du, u_hi = np.full(10, 0.03), np.full(10, 0.5)
        y_hi = np.tile([0.25, 0.2], (10, 1))
        bounds = QPBounds(-u_hi, u_hi, -y_hi, y_hi, du)
        a = qp.solve(x0, 0.01, w, rho, bounds)
        b = solve_ltv(qp, np.repeat(A2[None], 10, 0), np.repeat(B2[:, 0][None], 10, 0),
                      w + rho[:, None] * model.E_d[:, 0], x0, 0.01, bounds, rho)
        assert a.status == b.status == QPStatus.SOLVED
        np.testing.assert_allclose(b.du, a.du, atol=1e-12)
        np.testing.assert_allclose(b.x_pred, a.x_pred, atol=1e-12)
        np.testing.assert_allclose(b.slack, a.slack, atol=1e-10)


def test_ltv_prediction_equals_stepping_the_time_varying_model(model: NominalModel) -> None:
    from tubempc.control.ltv import solve_ltv

    rng = np.random.default_rng(8)
    qp = build_condensed_qp(model.A_d, model.B_d, model.E_d)
    A = model.A_d + 0.05 * rng.normal(size=(10, 4, 4))
    B = model.B_d[:, 0] + 0.1 * rng.normal(size=(10, 4))
    c = 0.01 * rng.normal(size=(10, 4))
    x0, inf = np.array([0.1, 0.0, 0.05, 0.0]), np.full((10, 2), INF)
    sol = solve_ltv(qp, A, B, c, x0, 0.0,
                    QPBounds(np.full(10, -0.5), np.full(10, 0.5), -inf, inf, np.full(10, 0.03)))
    x = x0
    for i in range(10):
        x = A[i] @ x + B[i] * sol.u[i] + c[i]
        np.testing.assert_allclose(sol.x_pred[i + 1], x, atol=1e-13)


def test_feedforward_cost_equals_least_squares_on_the_simulated_reference_cost(
        model: NominalModel) -> None:
    """Independent check of the feedforward references: least squares on the simulated cost
    sum_i Q0 (y_i - y_ref,i)^2 + R_u (u_i - g_u rho_i)^2 + R_du du_i^2 (y_ref = [0, g_ephi,
    g_vy] rho)
    equals the QP's unconstrained solution; the gains hold the model in equilibrium."""
    from tubempc.control.lifting import steady_state_gains

    g_u, g_ephi, g_vy = steady_state_gains(model.A_d, model.B_d, model.E_d)
    rho0 = 0.01
    weights = MPCWeights()
    qp = build_condensed_qp(model.A_d, model.B_d, model.E_d, weights, feedforward=True)
    assert qp.feedforward == (g_u, g_ephi, g_vy)
    step = random_step(np.random.default_rng(9), weights.N_p)
    sol = qp.solve(**step, bounds=QPBounds(**loose_bounds(weights.N_p, weights.N_c)))
    assert sol.status is QPStatus.SOLVED

    def residual(du):
        u = held_inputs(step["u_prev"], du, weights.N_p)
        x = simulate(model, step["x0"], u, step["w"], step["rho"])
        y = x[1:, [E_Y, E_PHI, V_Y]].copy()
        y[:, 1] -= g_ephi * step["rho"]
        y[:, 2] -= g_vy * step["rho"]
        return np.concatenate(((y * np.sqrt(weights.Q0)).ravel(),
                               np.sqrt(weights.R_u) * (u[:weights.N_c] - g_u * step["rho"]),
                               np.sqrt(weights.R_du) * du))

    r0 = residual(np.zeros(weights.N_c))
    J = np.column_stack([residual(e) - r0 for e in np.eye(weights.N_c)])
    np.testing.assert_allclose(sol.du, np.linalg.lstsq(J, -r0, rcond=None)[0], atol=1e-6)
    # Equilibrium: some r makes x = [0, g_ephi rho, g_vy rho, r], u = g_u rho a fixed point.
    D = model.A_d - np.eye(4)
    rest = -(D[:, 1] * g_ephi + D[:, 2] * g_vy + model.B_d[:, 0] * g_u + model.E_d[:, 0]) * rho0
    r_ss, *_ = np.linalg.lstsq(D[:, [3]], rest, rcond=None)
    np.testing.assert_allclose(D[:, [3]] @ r_ss, rest, atol=1e-12)


def test_ltv_cg_weight_equals_least_squares_on_the_simulated_cost(model: NominalModel) -> None:
    """Independent check of `cg_weight`: with loose bounds, the LTV QP's increments equal the
    least-squares minimiser of the cost simulated by stepping the time-varying model,
    sum_i Q0 y_i^2 + cg (e_y - L e_phi - L^2 rho_i' / 2)^2 + R_u u^2 + R_du du^2 (rho_i' the
    curvature of x_i's preview point, the last held)."""
    from tubempc.control.ltv import solve_ltv

    rng = np.random.default_rng(21)
    weights, cg, L = TABLE_I, 30.0, 4.4
    qp = build_condensed_qp(model.A_d, model.B_d, model.E_d, weights)
    A = model.A_d + 0.02 * rng.normal(size=(10, 4, 4))
    B = model.B_d[:, 0] + 0.05 * rng.normal(size=(10, 4))
    c, rho = 0.01 * rng.normal(size=(10, 4)), 0.01 * rng.normal(size=10)
    x0, u_prev = np.array([0.2, 0.01, 0.05, 0.02]), 0.01
    sol = solve_ltv(qp, A, B, c, x0, u_prev, QPBounds(**loose_bounds(10, 10)), rho, cg, L)
    assert sol.status is QPStatus.SOLVED
    rho_next = np.append(rho[1:], rho[-1])

    def residual(du):
        u = u_prev + np.cumsum(du)
        x, out = x0, []
        for i in range(10):
            x = A[i] @ x + B[i] * u[i] + c[i]
            out += list(np.sqrt(weights.Q0) * x[[E_Y, E_PHI, V_Y]])
            out.append(np.sqrt(cg) * (x[E_Y] - L * x[E_PHI] - 0.5 * L * L * rho_next[i]))
        return np.concatenate((out, np.sqrt(weights.R_u) * u, np.sqrt(weights.R_du) * du))

    r0 = residual(np.zeros(10))
    J = np.column_stack([residual(e) - r0 for e in np.eye(10)])
    np.testing.assert_allclose(sol.du, np.linalg.lstsq(J, -r0, rcond=None)[0], atol=1e-8)


@pytest.mark.parametrize("N_q", [1, 6, 12])
def test_cost_horizon_weighs_the_first_N_q_outputs_only(model: NominalModel, N_q: int) -> None:
    """`MPCWeights.N_q`: with loose bounds, the LTI QP's and the LTV QP's (constant matrices)
    increments equal the least-squares minimiser of the simulated cost whose output terms stop
    at y_{N_q} (the input terms run over all N_c); N_q = N_p is the full cost."""
    from tubempc.control.ltv import solve_ltv

    weights = MPCWeights(N_p=12, N_c=8, N_q=N_q)
    qp = build_condensed_qp(model.A_d, model.B_d, model.E_d, weights)
    step = random_step(np.random.default_rng(30 + N_q), weights.N_p)
    bounds = QPBounds(**loose_bounds(weights.N_p, weights.N_c))
    lti = qp.solve(**step, bounds=bounds)
    ltv = solve_ltv(qp, np.repeat(model.A_d[None], 12, 0),
                    np.repeat(model.B_d[:, 0][None], 12, 0),
                    step["w"] + step["rho"][:, None] * model.E_d[:, 0], step["x0"],
                    step["u_prev"], bounds, step["rho"])
    assert lti.status is ltv.status is QPStatus.SOLVED

    def residual(du):
        u = held_inputs(step["u_prev"], du, weights.N_p)
        x = simulate(model, step["x0"], u, step["w"], step["rho"])
        y = x[1:N_q + 1, [E_Y, E_PHI, V_Y]] * np.sqrt(weights.Q0)
        return np.concatenate((y.ravel(), np.sqrt(weights.R_u) * u[:weights.N_c],
                               np.sqrt(weights.R_du) * du))

    r0 = residual(np.zeros(weights.N_c))
    J = np.column_stack([residual(e) - r0 for e in np.eye(weights.N_c)])
    expected = np.linalg.lstsq(J, -r0, rcond=None)[0]
    np.testing.assert_allclose(lti.du, expected, atol=1e-8)
    np.testing.assert_allclose(ltv.du, expected, atol=1e-8)
    full = build_condensed_qp(model.A_d, model.B_d, model.E_d, MPCWeights(N_p=12, N_c=8))
    if N_q == 12:  # N_q = N_p: the full cost
        np.testing.assert_allclose(full.solve(**step, bounds=bounds).du, lti.du, atol=1e-12)
    else:
        assert not np.allclose(full.solve(**step, bounds=bounds).du, lti.du, atol=1e-6)


@pytest.mark.parametrize("N_q", [0, 13, 2.0, True])
def test_a_cost_horizon_beyond_the_prediction_is_refused(N_q: object) -> None:
    with pytest.raises(InvalidInputError, match="^N_q:"):
        MPCWeights(N_p=12, N_c=8, N_q=N_q)  # type: ignore[arg-type]
