"""The QP adapter: both solvers against closed forms, an active-set enumeration and each other."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tubempc.control.qp import SOLVERS, QPStatus, solve_qp
from tubempc.errors import InvalidInputError

INF = np.inf


def random_spd(rng: np.random.Generator, n: int) -> np.ndarray:
    L = rng.normal(size=(n, n))
    return L @ L.T + 0.5 * np.eye(n)


def enumerate_active_sets(H: np.ndarray, f: np.ndarray, G: np.ndarray,
                          h: np.ndarray) -> np.ndarray:
    """Brute-force minimiser of 1/2 z'Hz + f'z s.t. G z <= h: the best primal-feasible solution
    of the equality-constrained QPs over every set of at most n rows (exact for a convex QP)."""
    n = H.shape[0]
    best, best_cost = None, np.inf
    for k in range(n + 1):
        for rows in itertools.combinations(range(G.shape[0]), k):
            Ga = G[list(rows)]
            kkt = np.block([[H, Ga.T], [Ga, np.zeros((k, k))]])
            if np.linalg.matrix_rank(kkt) < n + k:
                continue
            z = np.linalg.solve(kkt, np.concatenate((-f, h[list(rows)])))[:n]
            if np.all(G @ z <= h + 1e-10):
                cost = 0.5 * z @ H @ z + f @ z
                if cost < best_cost:
                    best, best_cost = z, cost
    return best


def one_sided(A: np.ndarray, lo: np.ndarray, hi: np.ndarray, lb: np.ndarray,
              ub: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """lo <= A z <= hi, lb <= z <= ub as G z <= h (finite sides only)."""
    rows = np.vstack((A, np.eye(A.shape[1])))
    low, high = np.concatenate((lo, lb)), np.concatenate((hi, ub))
    G = np.vstack((rows[np.isfinite(high)], -rows[np.isfinite(low)]))
    h = np.concatenate((high[np.isfinite(high)], -low[np.isfinite(low)]))
    return G, h


@pytest.mark.parametrize("solver", SOLVERS)
def test_unconstrained_equals_closed_form(solver: str) -> None:
    """Independent check: -H^{-1} f by numpy's solve; atol 1e-10."""
    rng = np.random.default_rng(1)
    H, f = random_spd(rng, 5), rng.normal(size=5)
    res = solve_qp(H, f, np.zeros((0, 5)), np.zeros(0), np.zeros(0), np.full(5, -INF),
                   np.full(5, INF), solver=solver)
    assert res.status is QPStatus.SOLVED
    np.testing.assert_allclose(res.z, -np.linalg.solve(H, f), atol=1e-10)
    assert res.active.shape == (0,)


@pytest.mark.parametrize("solver", SOLVERS)
def test_tiny_problem_matches_active_set_enumeration(solver: str) -> None:
    """Independent check: brute-force enumeration of active sets; atol 1e-8."""
    rng = np.random.default_rng(2)
    n = 3
    H, f = random_spd(rng, n), np.array([4.0, -3.0, 2.0])
    A = rng.normal(size=(2, n))
    lo, hi = np.array([-0.5, -INF]), np.array([0.4, 0.3])
    lb, ub = np.array([-1.0, -0.2, -INF]), np.array([1.0, 0.5, 0.6])
    res = solve_qp(H, f, A, lo, hi, lb, ub, solver=solver)
    z_ref = enumerate_active_sets(H, f, *one_sided(A, lo, hi, lb, ub))
    assert res.status is QPStatus.SOLVED
    np.testing.assert_allclose(res.z, z_ref, atol=1e-8)
    Az = A @ res.z
    on_bound = np.isclose(Az, lo, atol=1e-8) | np.isclose(Az, hi, atol=1e-8)
    assert np.all(on_bound[res.active])  # a row with a multiplier is at one of its sides
    assert res.active.any()  # the problem was built with an active general row


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 8), m=st.integers(0, 12))
def test_daqp_agrees_with_quadprog(seed: int, n: int, m: int) -> None:
    """Independent check: quadprog (Goldfarb-Idnani) on random feasible QPs; atol 1e-6 scaled."""
    rng = np.random.default_rng(seed)
    H, f = random_spd(rng, n), 10.0 * rng.normal(size=n)
    A = rng.normal(size=(m, n))
    z0 = rng.uniform(-1.0, 1.0, n)  # feasible by construction
    lo = A @ z0 - rng.uniform(0.0, 1.0, m)
    hi = A @ z0 + rng.uniform(0.0, 1.0, m)
    lo[rng.random(m) < 0.3] = -INF
    hi[rng.random(m) < 0.3] = INF
    lb, ub = z0 - rng.uniform(0.0, 1.0, n), z0 + rng.uniform(0.0, 1.0, n)
    ub[rng.random(n) < 0.3] = INF
    a = solve_qp(H, f, A, lo, hi, lb, ub, solver="daqp")
    b = solve_qp(H, f, A, lo, hi, lb, ub, solver="quadprog")
    assert a.status is QPStatus.SOLVED and b.status is QPStatus.SOLVED
    np.testing.assert_allclose(a.z, b.z, atol=1e-6 * max(1.0, np.abs(b.z).max()))
    assert np.all(A @ a.z <= hi + 1e-8) and np.all(A @ a.z >= lo - 1e-8)
    assert np.all(a.z <= ub + 1e-8) and np.all(a.z >= lb - 1e-8)


@pytest.mark.parametrize("solver", SOLVERS)
@pytest.mark.parametrize("case", ["row lo > hi", "row against box", "lb > ub"])
def test_infeasible_problem_is_reported(solver: str, case: str) -> None:
    """Independent check: problems infeasible by construction; status INFEASIBLE, z NaN."""
    H, f = np.eye(2), np.array([1.0, -1.0])
    A = np.array([[1.0, 1.0]])
    lo, hi = np.array([-INF]), np.array([INF])
    lb, ub = np.full(2, -INF), np.full(2, INF)
    if case == "row lo > hi":
        lo, hi = np.array([1.0]), np.array([0.0])
    elif case == "row against box":
        lo, lb, ub = np.array([3.0]), np.full(2, -1.0), np.full(2, 1.0)
    else:
        lb, ub = np.array([0.5, -1.0]), np.array([0.0, 1.0])
    res = solve_qp(H, f, A, lo, hi, lb, ub, solver=solver)
    assert res.status is QPStatus.INFEASIBLE
    assert np.isnan(res.z).all() and not res.active.any()


@pytest.mark.parametrize("solver", SOLVERS)
def test_nonconvex_problem_fails_without_raising(solver: str) -> None:
    """An indefinite H is a solver failure reported as FAILED, never an exception."""
    res = solve_qp(-np.eye(2), np.ones(2), np.ones((1, 2)), np.array([-1.0]), np.array([1.0]),
                   np.full(2, -1.0), np.full(2, 1.0), solver=solver)
    assert res.status is QPStatus.FAILED
    assert np.isnan(res.z).all()


def test_read_only_inputs_are_accepted() -> None:
    """Read-only arrays (as `nominal_model` returns) must not reach the solvers' memoryviews."""
    H, A = np.eye(2), np.ones((1, 2))
    H.setflags(write=False)
    A.setflags(write=False)
    for solver in SOLVERS:
        res = solve_qp(H, np.array([-1.0, -1.0]), A, np.array([-INF]), np.array([1.0]),
                       np.full(2, -INF), np.full(2, INF), solver=solver)
        assert res.status is QPStatus.SOLVED
        np.testing.assert_allclose(res.z, [0.5, 0.5], atol=1e-10)  # by hand: z1 = z2, sum 1


@pytest.mark.parametrize("name, bad", [
    ("H", np.nan), ("f", np.inf), ("A", np.nan), ("lo", np.nan), ("lo", INF), ("hi", -INF),
    ("lb", np.nan), ("ub", -INF),
])
def test_non_finite_input_raises_naming_it(name: str, bad: float) -> None:
    args = {"H": np.eye(2), "f": np.zeros(2), "A": np.ones((1, 2)), "lo": np.array([-1.0]),
            "hi": np.array([1.0]), "lb": np.full(2, -1.0), "ub": np.full(2, 1.0)}
    args[name] = args[name].copy()
    args[name].flat[0] = bad
    with pytest.raises(InvalidInputError, match=f"^{name}:"):
        solve_qp(**args)


def test_misshapen_input_and_unknown_solver_raise() -> None:
    good = dict(H=np.eye(2), f=np.zeros(2), A=np.ones((1, 2)), lo=np.array([-1.0]),
                hi=np.array([1.0]), lb=np.full(2, -1.0), ub=np.full(2, 1.0))
    with pytest.raises(InvalidInputError, match="^f:"):
        solve_qp(**{**good, "f": np.zeros(3)})
    with pytest.raises(InvalidInputError, match="^hi:"):
        solve_qp(**{**good, "hi": np.ones(2)})
    with pytest.raises(InvalidInputError, match="^solver:"):
        solve_qp(**good, solver="osqp")
