"""Dense convex QP adapter: minimise 1/2 z'Hz + f'z  s.t.  lo <= A z <= hi,  lb <= z <= ub.

DAQP (dual active set, the hot-path solver) and quadprog (Goldfarb-Idnani, a cross-check) behind
one call. Absent bound sides are +-inf. A solver failure is reported in `QPResult.status`, never
raised; only invalid inputs raise `InvalidInputError` (in `solve_qp`, not in the unchecked path).
"""

from __future__ import annotations

import enum
import logging
import math
import time
from dataclasses import dataclass
from typing import Literal

import daqp
import numpy as np

from tubempc.errors import NumericalError, require

_log = logging.getLogger(__name__)

Solver = Literal["daqp", "quadprog"]
SOLVERS = ("daqp", "quadprog")

DAQP_INF = 1e30  # DAQP's own infinity (DAQP_INF in constants.h): bounds at or beyond it are absent
DAQP_PRIMAL_TOL = 1e-9  # its default 1e-6 left 1e-4 errors on the MPC QPs (FINDINGS.md, Speed)
_DAQP_OPTIMAL = 1  # DAQP_EXIT_OPTIMAL
_DAQP_INFEASIBLE = -1  # DAQP_EXIT_INFEASIBLE
_QUADPROG_INCONSISTENT = "constraints are inconsistent"  # quadprog's ValueError when infeasible


class QPStatus(enum.IntEnum):
    """Outcome of one QP solve."""

    SOLVED = 0
    INFEASIBLE = 1
    FAILED = 2  # iteration limit, non-convexity, numerical trouble or a non-finite solution


@dataclass(frozen=True, eq=False)
class QPResult:
    """Solution of one QP; `z` is NaN unless `status` is SOLVED."""

    z: np.ndarray  # (n,) minimiser
    status: QPStatus
    iterations: int  # active-set iterations reported by the solver
    active: np.ndarray  # (m,) bool: general row i has a non-zero multiplier at the solution
    solve_time_s: float  # [s] wall time of the solver call alone


def solve_qp(H: np.ndarray, f: np.ndarray, A: np.ndarray, lo: np.ndarray, hi: np.ndarray,
             lb: np.ndarray, ub: np.ndarray, solver: Solver = "daqp") -> QPResult:
    """Validate and solve the QP; H (n, n) symmetric positive definite, f (n,), A (m, n),
    lo/hi (m,), lb/ub (n,) with +-inf for absent sides.

    Raises `InvalidInputError` naming a non-finite or misshapen argument.
    """
    require(solver in SOLVERS, "solver", f"must be one of {SOLVERS}, got {solver!r}")
    H = _finite_array(H, "H", 2)
    n = H.shape[0]
    require(H.shape == (n, n), "H", f"must be square, got shape {H.shape}")
    f = _finite_array(f, "f", 1, (n,))
    if np.size(A) == 0:  # no general rows: accept [] or any empty array as (0, n)
        A = np.zeros((0, n))
    A = _finite_array(A, "A", 2)
    require(A.shape[1] == n, "A", f"must have {n} columns, got shape {A.shape}")
    m = A.shape[0]
    lo, hi = _bound_pair(lo, hi, "lo", "hi", m)
    lb, ub = _bound_pair(lb, ub, "lb", "ub", n)
    b = np.concatenate((ub, hi, lb, lo))
    np.clip(b, -DAQP_INF, DAQP_INF, out=b)
    return solve_qp_stacked(H if H.flags.writeable else H.copy(), f,
                            A if A.flags.writeable else A.copy(), b[:n + m], b[n + m:], solver)


def solve_qp_stacked(H: np.ndarray, f: np.ndarray, A: np.ndarray, upper: np.ndarray,
                     lower: np.ndarray, solver: Solver = "daqp") -> QPResult:
    """`solve_qp` in DAQP's layout, without validation, for callers that built the arrays.

    upper = [ub (n), hi (m)], lower = [lb (n), lo (m)], every entry within +-DAQP_INF (a side at
    DAQP_INF is absent). Preconditions: C-contiguous float64 arrays, H and A writable (DAQP's
    memoryviews refuse read-only buffers; neither solver writes to them), H, f, A finite,
    no NaN bound, `solver` in SOLVERS.
    """
    if solver == "daqp":
        return _solve_daqp(H, f, A, upper, lower)
    return _solve_quadprog(H, f, A, upper, lower)


class DAQPWorkspace:
    """A DAQP model set up once for a fixed H (n, n) and A (m, n), for the hot path.

    `solve(f, upper, lower)` (layout of `solve_qp_stacked`) reuses the factorisation of H made
    at set-up and starts every solve from the empty active set, so the result does not depend
    on earlier solves and equals `solve_qp_stacked(..., "daqp")` to rounding. Mutable solver
    state: one workspace per QP and thread.
    """

    def __init__(self, H: np.ndarray, A: np.ndarray) -> None:
        n, m = H.shape[0], A.shape[0]
        self.H, self.A = H, A  # kept for reference (e.g. cross-checks); not to be changed
        self._n, self._m = n, m
        self._cold = np.zeros(n + m, dtype=np.int32)  # sense 0: inactive inequality
        self._model = daqp.Model()
        upper = np.full(n + m, DAQP_INF)
        exitflag, _ = self._model.setup(H, np.zeros(n), A, upper, -upper)
        if exitflag < 0:
            raise NumericalError(f"DAQP set-up failed (exit flag {exitflag}): H must be "
                                 "symmetric positive definite")
        self._model.settings = {"primal_tol": DAQP_PRIMAL_TOL}

    def solve(self, f: np.ndarray, upper: np.ndarray, lower: np.ndarray) -> QPResult:
        """Solve with new f (n,) and bounds (n + m,); preconditions of `solve_qp_stacked`."""
        n, m = self._n, self._m
        t0 = time.perf_counter()
        if (lower > upper).any():  # a fresh solve's presolve reports this; the model's does not
            return _unsolved(n, m, QPStatus.INFEASIBLE, 0, time.perf_counter() - t0)
        try:
            self._model.update(f=f, bupper=upper, blower=lower, sense=self._cold)
            z, _, exitflag, info = self._model.solve()
        except Exception as exc:  # a solver error is a status, not an exception
            _log.debug("daqp raised %r", exc)
            return _unsolved(n, m, QPStatus.FAILED, 0, time.perf_counter() - t0)
        return _daqp_result(z, exitflag, info, n, m, time.perf_counter() - t0)


def _solve_daqp(H: np.ndarray, f: np.ndarray, A: np.ndarray, upper: np.ndarray,
                lower: np.ndarray) -> QPResult:
    n, m = f.shape[0], A.shape[0]
    t0 = time.perf_counter()
    try:
        z, _, exitflag, info = daqp.solve(H, f, A, upper, lower, primal_tol=DAQP_PRIMAL_TOL)
    except Exception as exc:  # a solver error is a status, not an exception
        _log.debug("daqp raised %r", exc)
        return _unsolved(n, m, QPStatus.FAILED, 0, time.perf_counter() - t0)
    return _daqp_result(z, exitflag, info, n, m, time.perf_counter() - t0)


def _daqp_result(z: np.ndarray, exitflag: int, info: dict, n: int, m: int,
                 elapsed: float) -> QPResult:
    iterations = info["iterations"]
    if exitflag != _DAQP_OPTIMAL:
        status = QPStatus.INFEASIBLE if exitflag == _DAQP_INFEASIBLE else QPStatus.FAILED
        return _unsolved(n, m, status, iterations, elapsed)
    if not math.isfinite(z @ z):  # NaN or inf anywhere (or |z| > 1e154: no sane solution)
        return _unsolved(n, m, QPStatus.FAILED, iterations, elapsed)
    return QPResult(z, QPStatus.SOLVED, iterations, info["lam"][n:] != 0.0, elapsed)


def _solve_quadprog(H: np.ndarray, f: np.ndarray, A: np.ndarray, upper: np.ndarray,
                    lower: np.ndarray) -> QPResult:
    import quadprog  # optional (dev extra): the cross-check solver only

    n, m = f.shape[0], A.shape[0]
    rows = np.vstack((np.eye(n), A))
    origin = np.arange(n + m) - n  # general row index of each row (< 0 for a simple bound)
    # quadprog's form is C'z >= b with the first `meq` columns equalities.
    eq = lower == upper
    up, down = ~eq & (upper < DAQP_INF), ~eq & (lower > -DAQP_INF)
    C = np.vstack((rows[eq], -rows[up], rows[down])).T
    bvec = np.concatenate((lower[eq], -upper[up], lower[down]))
    col_origin = np.concatenate((origin[eq], origin[up], origin[down]))
    t0 = time.perf_counter()
    try:
        if C.shape[1] == 0:
            out = quadprog.solve_qp(H, -f)
        else:
            out = quadprog.solve_qp(H, -f, C, bvec, int(eq.sum()))
    except ValueError as exc:
        status = (QPStatus.INFEASIBLE if _QUADPROG_INCONSISTENT in str(exc)
                  else QPStatus.FAILED)
        return _unsolved(n, m, status, 0, time.perf_counter() - t0)
    except Exception as exc:  # a solver error is a status, not an exception
        _log.debug("quadprog raised %r", exc)
        return _unsolved(n, m, QPStatus.FAILED, 0, time.perf_counter() - t0)
    elapsed = time.perf_counter() - t0
    z, iterations, lagrangian, iact = out[0], int(out[3][0]), out[4], out[5]
    if not np.isfinite(z).all():
        return _unsolved(n, m, QPStatus.FAILED, iterations, elapsed)
    cols = iact[iact > 0] - 1  # 1-based column indices of the active set
    general = col_origin[cols[lagrangian[cols] != 0.0]]
    active = np.zeros(m, dtype=bool)
    active[general[general >= 0]] = True
    return QPResult(z, QPStatus.SOLVED, iterations, active, elapsed)


def _unsolved(n: int, m: int, status: QPStatus, iterations: int, elapsed: float) -> QPResult:
    return QPResult(np.full(n, np.nan), status, iterations, np.zeros(m, dtype=bool), elapsed)


def _finite_array(x: np.ndarray, name: str, ndim: int,
                  shape: tuple[int, ...] | None = None) -> np.ndarray:
    a = np.ascontiguousarray(x, dtype=np.float64)
    require(a.ndim == ndim, name, f"must be {ndim}-D, got shape {a.shape}")
    require(shape is None or a.shape == shape, name, f"must have shape {shape}, got {a.shape}")
    require(bool(np.isfinite(a).all()), name, "must be finite (no NaN or inf)")
    return a


def _bound_pair(lo: np.ndarray, hi: np.ndarray, lo_name: str, hi_name: str,
                size: int) -> tuple[np.ndarray, np.ndarray]:
    lo_a = np.ascontiguousarray(lo, dtype=np.float64)
    hi_a = np.ascontiguousarray(hi, dtype=np.float64)
    require(lo_a.shape == (size,), lo_name, f"must have shape ({size},), got {lo_a.shape}")
    require(hi_a.shape == (size,), hi_name, f"must have shape ({size},), got {hi_a.shape}")
    require(bool((lo_a < np.inf).all()), lo_name, "must not be NaN or +inf (use -inf if absent)")
    require(bool((hi_a > -np.inf).all()), hi_name, "must not be NaN or -inf (use +inf if absent)")
    return lo_a, hi_a
