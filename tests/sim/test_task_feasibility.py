"""The maneuver-feasibility LPs of `studies.feasibility`: a hand-solved integrator, the two
solvers on one small random problem, and the conventional evaluation task needing no slack."""

import numpy as np
import pytest
from studies.feasibility import Problem, scenario_problem, solve_cvxpy, solve_highs


def integrator(T: int, bound: float, du_max: float) -> Problem:
    """x_{k+1} = x_k + u_k + 1, x_0 = 0, |u| <= 0.5, |u_k - u_{k-1}| <= du_max, u_{-1} = 0,
    |x_k| <= bound, slack in shares of `bound`."""
    one = np.ones((1, 1))
    return Problem(one, one, one, np.ones(T), one, np.array([bound]), np.array([bound]),
                   u_max=0.5, du_max=du_max)


def hand_solution(T: int, bound: float, du_max: float) -> np.ndarray:
    """Normalised violations (T,) of the sequence u_j = max(-0.5, -du_max (j + 1)): each u_j is
    at the lowest value any feasible sequence allows, so every x_k = k + sum_{j<k} u_j (> 0) is
    at its minimum at once, and this one sequence minimises the L1 and the max norm alike."""
    u = np.maximum(-0.5, -du_max * (np.arange(T) + 1.0))
    x = np.arange(1, T + 1) + np.cumsum(u)
    return np.maximum(x - bound, 0.0) / bound


@pytest.mark.parametrize(("bound", "du_max", "total", "steps", "worst"), [
    (1.0, 10.0, 5.0, 4, 2.0),  # x_k = k / 2: violations 0, 0, 0.5, 1, 1.5, 2
    (2.0, 10.0, 0.75, 2, 0.5),  # the same over a bound of 2: 0.5 / 2, 1 / 2 at k = 5, 6
    (1.0, 0.1, 9.6, 5, 3.0),  # rate-limited: x = 0.9, 1.7, 2.4, 3.0, 3.5, 4.0
])
@pytest.mark.parametrize("solve", [solve_highs, solve_cvxpy])
def test_integrator_matches_hand_solution(bound, du_max, total, steps, worst, solve):
    p = integrator(6, bound, du_max)
    hand = hand_solution(6, bound, du_max)
    assert hand.sum() == pytest.approx(total) and hand.max() == pytest.approx(worst)
    l1 = solve(p, "l1")
    assert l1.objective == pytest.approx(total, abs=1e-6)
    np.testing.assert_allclose(l1.slack[:, 0], hand, atol=1e-6)
    assert l1.violating_steps() == steps
    assert solve(p, "max").objective == pytest.approx(worst, abs=1e-6)


def test_nothing_to_violate_without_disturbance():
    p = integrator(6, 1.0, 10.0)
    p = Problem(p.A, p.B, p.E, np.zeros(6), p.C, p.y_hi, p.scale, p.u_max, p.du_max)
    assert solve_highs(p, "l1").objective == pytest.approx(0.0, abs=1e-9)


def test_solvers_agree_on_a_random_problem_with_feedthrough_and_hard_rows():
    """HiGHS and CLARABEL on a stable 3-state model, two outputs (one with input feedthrough),
    bounds tight enough to need slack; once with the second output held hard."""
    rng = np.random.default_rng(3)
    A = 0.9 * np.linalg.qr(rng.normal(size=(3, 3)))[0]
    B, E = rng.normal(size=(3, 1)), rng.normal(size=(3, 1))
    C = rng.normal(size=(2, 3))
    base = Problem(A, B, E, rng.normal(size=25), C, np.array([0.3, 2.0]), np.array([0.5, 2.0]),
                   u_max=0.4, du_max=0.15, u_prev=0.1, x0=rng.normal(size=3),
                   D=np.array([0.0, 0.7]))
    hard = Problem(**{**base.__dict__, "soft": np.array([True, False])})
    for p in (base, hard):
        for norm in ("l1", "max"):
            a, b = solve_highs(p, norm).objective, solve_cvxpy(p, norm).objective
            assert a > 1e-3  # the bounds do bind
            assert a == pytest.approx(b, abs=1e-6)


@pytest.mark.parametrize("variant", ["untightened", "tube-i1"])
def test_conventional_task_needs_no_slack(variant):
    """dlc-80-0.85 (severity 0.7): the nominal model can keep the corridor and the yaw-rate
    bound at every step of the loop's maneuver, untightened or less the tube's i = 1 margins."""
    p = scenario_problem("dlc-80-0.85", variant)
    assert p.T == 158 and p.n_c == 2
    for norm in ("l1", "max"):
        sol = solve_highs(p, norm)
        assert sol.objective == pytest.approx(0.0, abs=1e-7)
        assert sol.violating_steps() == 0
    x, u = sol.x, sol.u  # the minimiser obeys the model and the hard input bounds
    np.testing.assert_allclose(x[1:], x[:-1] @ p.A.T + u[:, None] @ p.B.T
                               + p.rho[:, None] @ p.E.T, atol=1e-9)
    assert np.abs(u).max() <= p.u_max + 1e-9
    assert np.abs(np.diff(np.concatenate([[0.0], u]))).max() <= p.du_max + 1e-9
    assert np.abs(x[1:, 0]).max() <= p.y_hi[0] + 1e-7 and np.abs(x[1:, 3]).max() <= (
        p.y_hi[1] + 1e-7)
