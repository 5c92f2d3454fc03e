"""The condensed MPC QP over input increments, Eq. (14)-(19).

Prediction (Eq. 10, 15): x_{i+1} = A_d x_i + B_d u_i + w_i + E_d rho_i, i = 0..N_p-1, with the
residual sequence W = [w_0..w_{N_p-1}] and the previewed curvature Rho fixed before the solve.
Inputs U = Gamma dU + 1 u_prev; with N_c < N_p the last input is held. The decision vector is
z = [dU (N_c,), s (n_c,)], one slack per constrained state shared over the horizon (an exact
l-infinity penalty on the largest violation of that state's corridor).

General constraint rows, in this order (the `active` masks follow it):
    N_c rows         u_lo[j] <= u_j <= u_hi[j]                     j = 0..N_c-1
    N_p*n_c rows     x_i[c] - scale_c s_c <= y_hi[i-1, c]          i = 1..N_p, c (step-major)
    N_p*n_c rows     x_i[c] + scale_c s_c >= y_lo[i-1, c]          i = 1..N_p, c (step-major)
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.linalg
from numba import njit

from tubempc.control.qp import (
    DAQP_INF,
    SOLVERS,
    DAQPWorkspace,
    QPStatus,
    Solver,
    solve_qp_stacked,
)
from tubempc.errors import InvalidInputError, require
from tubempc.vehicle.nominal import N_U, N_X, TrackingState

OUTPUT_STATES = (TrackingState.E_Y, TrackingState.E_PHI, TrackingState.V_Y)  # y = C_d x
C_D = np.eye(N_X)[list(OUTPUT_STATES)]  # (3, 4) output selection, Eq. (17)
C_D.setflags(write=False)
N_Y = len(OUTPUT_STATES)
_NO_BOUND = np.zeros(0)  # default of the bound arguments of _check_step
_NO_BOUND.setflags(write=False)
_F64 = np.dtype(np.float64)


def _check_horizons(N_p: int, N_c: int) -> None:
    for name, value in (("N_p", N_p), ("N_c", N_c)):
        require(isinstance(value, int | np.integer) and not isinstance(value, bool) and value >= 1,
                name, f"must be a positive integer, got {value!r}")
    require(N_c <= N_p, "N_c", f"must not exceed N_p = {N_p}, got {N_c}")


@dataclass(frozen=True)
class MPCWeights:
    """Cost weights and horizons of Eq. (14a), Table I."""

    Q0: tuple[float, ...] = (50.0, 50.0, 1.0)  # [-] on y = [e_y, e_phi, v_y], Q_y = I (x) Q0
    R_u: float = 1200.0  # [-] on the steering angle u, R = R_u I_{N_c}
    R_du: float = 20.0  # [-] on the increment du, R_Delta = R_du I_{N_c}
    N_p: int = 10  # [-] prediction horizon (steps)
    N_c: int = 10  # [-] control horizon (steps), N_c <= N_p; the last input is held after it

    def __post_init__(self) -> None:
        require(len(self.Q0) == N_Y, "Q0", f"must have {N_Y} entries, got {self.Q0!r}")
        object.__setattr__(self, "Q0", tuple(float(q) for q in self.Q0))
        for q in self.Q0:
            require(math.isfinite(q) and q > 0, "Q0", f"entries must be positive, got {self.Q0}")
        require(isinstance(self.R_u, int | float) and math.isfinite(self.R_u) and self.R_u >= 0,
                "R_u", f"must be a finite non-negative number, got {self.R_u!r}")
        require(isinstance(self.R_du, int | float) and math.isfinite(self.R_du) and self.R_du > 0,
                "R_du", f"must be a finite positive number (keeps H positive definite), "
                f"got {self.R_du!r}")
        _check_horizons(self.N_p, self.N_c)


@dataclass(frozen=True, eq=False)
class Lifted:
    """Stacked prediction matrices of Eq. (15)-(17); arrays are read-only.

    X = [x_1..x_{N_p}] (N_p*4,) = Acal x0 + Bcal U + Bw W + Ecal Rho, Y = Cy X,
    U = Gamma dU + 1 u_prev.
    """

    N_p: int
    N_c: int
    Acal: np.ndarray  # (N_p*4, 4) Eq. (15)
    Bcal: np.ndarray  # (N_p*4, N_c) Eq. (15), input blocking after N_c
    Bw: np.ndarray  # (N_p*4, N_p*4) Eq. (16)
    Ecal: np.ndarray  # (N_p*4, N_p) = Bw (I (x) E_d), curvature
    Gamma: np.ndarray  # (N_c, N_c) lower-triangular ones
    Cy: np.ndarray  # (N_p*3, N_p*4) = I (x) C_d, Eq. (17)
    Ay: np.ndarray  # (N_p*3, 4) = Cy Acal
    By: np.ndarray  # (N_p*3, N_c) = Cy Bcal
    Bwy: np.ndarray  # (N_p*3, N_p*4) = Cy Bw
    Ey: np.ndarray  # (N_p*3, N_p) = Cy Ecal


def lifted_matrices(A_d: np.ndarray, B_d: np.ndarray, E_d: np.ndarray, N_p: int,
                    N_c: int) -> Lifted:
    """Lift x_{i+1} = A_d x_i + B_d u_i + w_i + E_d rho_i over N_p steps, Eq. (15)-(17)."""
    A_d, B_d, E_d = _model_arrays(A_d, B_d, E_d)
    _check_horizons(N_p, N_c)
    powers = [np.eye(N_X)]
    for _ in range(N_p):
        powers.append(A_d @ powers[-1])
    Bw = np.zeros((N_p * N_X, N_p * N_X))
    for i in range(N_p):
        for j in range(i + 1):
            Bw[i * N_X:(i + 1) * N_X, j * N_X:(j + 1) * N_X] = powers[i - j]  # Eq. (16)
    Acal = np.vstack(powers[1:])
    hold = np.zeros((N_p, N_c))  # per-step input u_i = U[min(i, N_c - 1)]
    hold[np.arange(N_p), np.minimum(np.arange(N_p), N_c - 1)] = 1.0
    Bcal = Bw @ np.kron(np.eye(N_p), B_d) @ hold
    Ecal = Bw @ np.kron(np.eye(N_p), E_d)
    Gamma = np.tril(np.ones((N_c, N_c)))
    Cy = np.kron(np.eye(N_p), C_D)
    arrays = [Acal, Bcal, Bw, Ecal, Gamma, Cy, Cy @ Acal, Cy @ Bcal, Cy @ Bw, Cy @ Ecal]
    for a in arrays:
        a.setflags(write=False)
    return Lifted(N_p, N_c, *arrays)


@dataclass(frozen=True, eq=False)
class MPCSolution:
    """One solve of the condensed QP; du, u, x_pred and slack are NaN unless status is SOLVED."""

    du: np.ndarray  # (N_c,) [rad] input increments
    u: np.ndarray  # (N_c,) [rad] absolute inputs u_0..u_{N_c-1}
    x_pred: np.ndarray  # (N_p+1, 4) predicted states x_0..x_{N_p}
    slack: np.ndarray  # (n_c,) largest corridor violation per constrained state / scale_c
    status: QPStatus
    iterations: int
    active: np.ndarray  # (N_c + 2 N_p n_c,) bool mask over the general rows (module docstring)
    solve_time_s: float  # [s] solver call alone


@dataclass(frozen=True)
class _Layout:
    """Index layout of the parameter vector q and of the fused product `fused @ q`.

    q = [x0 (4), u_prev, W (N_p*4), Rho (N_p), 1, u_lo (N_c), y_lo (N_p n_c), u_hi (N_c),
         y_hi (N_p n_c), du_max (N_c)]
    fused @ q = [f_z (n_z), upper = [ub (n_z), hi (m)], lower = [lb (n_z), lo (m)],
                 x_pred free response (4 (N_p+1)), u free response (N_c)]
    """

    N_p: int
    N_c: int
    n_c: int
    n_z: int  # decision variables N_c + n_c
    n_s: int  # state rows per side N_p n_c
    m: int  # general rows N_c + 2 n_s
    one: int  # column of the constant 1; q[:one] = [x0, u_prev, W, Rho]
    u_lo: int  # first column of the lower bounds [u_lo, y_lo]
    u_hi: int  # first column of the upper bounds [u_hi, y_hi, du_max]
    du_max: int  # first of the N_c increment-bound columns
    upper: int  # first row of upper = [ub, hi]
    lower: int  # first row of lower = [lb, lo]
    tail: int  # first row of [x_pred, u]
    n_x_pred: int  # 4 (N_p + 1)


def _layout(N_p: int, N_c: int, n_c: int) -> _Layout:
    n_z, n_s = N_c + n_c, N_p * n_c
    m = N_c + 2 * n_s
    one = N_X + N_U + N_p * (N_X + 1)
    u_hi = one + 1 + N_c + n_s
    return _Layout(N_p, N_c, n_c, n_z, n_s, m, one, one + 1, u_hi, u_hi + N_c + n_s, n_z,
                   2 * n_z + m, 3 * n_z + 2 * m, N_X * (N_p + 1))


@dataclass(frozen=True, eq=False)
class CondensedQP:
    """The QP of one model (one speed), built once by `build_condensed_qp`; solve per step.

    H_z and A_z stay writable because DAQP's and quadprog's memoryviews refuse read-only buffers
    (neither writes to them); the other arrays are read-only.
    """

    weights: MPCWeights
    lifted: Lifted
    constrained_states: tuple[int, ...]
    state_scale: tuple[float, ...]  # scale_c: slack s_c is in units of constraint c / scale_c
    slack_linear: float
    slack_quadratic: float
    H: np.ndarray  # (N_c, N_c) Eq. (19a)
    H_z: np.ndarray  # (n_z, n_z) Hessian of z = [dU, s]: blockdiag(H, slack_quadratic I)
    A_z: np.ndarray  # (m, n_z) general rows, order of the module docstring
    fused: np.ndarray  # affine map of q to gradient, bounds and free response (see _Layout)
    forced: np.ndarray  # (4 (N_p+1) + N_c, n_z) response of [x_pred, u] to z
    K_unc: np.ndarray  # (N_c, one) unconstrained minimiser dU = K_unc [x0, u_prev, W, Rho]
    layout: _Layout
    workspace: DAQPWorkspace  # H_z and A_z set up once (the only mutable part: solver state)
    feedforward: tuple[float, float, float] = (0.0, 0.0, 0.0)  # (g_u, g_ephi, g_vy), 0: paper

    def solve(self, x0: np.ndarray, u_prev: float, w: np.ndarray | None, rho: np.ndarray,
              du_max: float | np.ndarray, u_lo: np.ndarray, u_hi: np.ndarray, y_lo: np.ndarray,
              y_hi: np.ndarray, solver: Solver = "daqp") -> MPCSolution:
        """Solve one step.

        x0 (4,) current nominal state, u_prev [rad] last applied input, w (N_p, 4) residual
        sequence or None (zero), rho (N_p,) [1/m] curvature, du_max [rad] bound on |du_j|,
        scalar or per step (N_c,) (may be inf), u_lo/u_hi (N_c,) [rad] input bounds,
        y_lo/y_hi (N_p, n_c) corridor of the constrained states at x_1..x_{N_p} (+-inf where
        absent). Raises `InvalidInputError` on a misshapen or non-finite argument; a solver
        failure is a status.
        """
        L = self.layout
        if solver not in SOLVERS:
            raise InvalidInputError(f"solver: must be one of {SOLVERS}, got {solver!r}")
        u_prev = float(u_prev)
        du = du_max if type(du_max) is np.ndarray else np.asarray(du_max, dtype=np.float64)
        du = _shaped(du, "du_max", (L.N_c,)) if du.ndim else np.full(L.N_c, du)
        y_shape = (L.N_p, L.n_c)
        w_flat = np.zeros(L.N_p * N_X) if w is None else _shaped(w, "w", (L.N_p, N_X)).ravel()
        out = np.empty(self.fused.shape[0])
        if not _fused_product(  # gradient Eq. (19b), bounds and free response Eq. (15) at once
                self.fused, _shaped(x0, "x0", (N_X,)), u_prev, w_flat,
                _shaped(rho, "rho", (L.N_p,)), _shaped(u_lo, "u_lo", (L.N_c,)),
                _shaped(y_lo, "y_lo", y_shape).ravel(), _shaped(u_hi, "u_hi", (L.N_c,)),
                _shaped(y_hi, "y_hi", y_shape).ravel(), du, out, DAQP_INF):
            _check_step(x0, u_prev, w, rho, u_lo, u_hi, y_lo, y_hi, du)
            raise InvalidInputError("step: the parameter vector is not finite")  # not reached
        if solver == "daqp":
            res = self.workspace.solve(out[:L.upper], out[L.upper:L.lower], out[L.lower:L.tail])
        else:
            res = solve_qp_stacked(self.H_z, out[:L.upper], self.A_z, out[L.upper:L.lower],
                                   out[L.lower:L.tail], solver)
        tail = out[L.tail:] + self.forced @ res.z
        return MPCSolution(res.z[:L.N_c], tail[L.n_x_pred:],
                           tail[:L.n_x_pred].reshape(L.N_p + 1, N_X), res.z[L.N_c:],
                           res.status, res.iterations, res.active, res.solve_time_s)

    def unconstrained_du(self, x0: np.ndarray, u_prev: float, w: np.ndarray | None,
                         rho: np.ndarray) -> np.ndarray:
        """Unconstrained minimiser dU = -H^{-1} f of Eq. (18), (N_c,); arguments as `solve`."""
        p = np.concatenate(self._dynamic_parts(x0, float(u_prev), w, rho))
        if not math.isfinite(p @ p):
            _check_step(x0, u_prev, w, rho)
        return self.K_unc @ p

    def _dynamic_parts(self, x0: np.ndarray, u_prev: float, w: np.ndarray | None,
                       rho: np.ndarray) -> tuple[np.ndarray | tuple[float], ...]:
        """Shape-checked [x0, u_prev, W, Rho] pieces of the parameter vector."""
        N_p = self.layout.N_p
        if w is None:
            w_flat = np.zeros(N_p * N_X)
        else:
            w_flat = _shaped(w, "w", (N_p, N_X)).ravel()
        return (_shaped(x0, "x0", (N_X,)), (u_prev,), w_flat,
                _shaped(rho, "rho", (N_p,)))


def build_condensed_qp(A_d: np.ndarray, B_d: np.ndarray, E_d: np.ndarray,
                       weights: MPCWeights = MPCWeights(),
                       constrained_states: Sequence[int] = (TrackingState.E_Y, TrackingState.R),
                       slack_linear: float = 1e4, slack_quadratic: float = 1e2,
                       state_scale: Sequence[float] | None = None,
                       feedforward: bool = False) -> CondensedQP:
    """Precompute everything of Eq. (15)-(19) that is fixed for one model (one speed).

    A_d (4, 4), B_d (4, 1), E_d (4, 1) from `nominal_model`; `slack_linear`/`slack_quadratic`
    weight sum(s) and 1/2 sum(s^2); `state_scale` (n_c,) normalises each constrained state
    (default ones). `feedforward` (beyond the paper): the cost penalises the steering, e_phi and
    v_y relative to their steady-state values for the previewed curvature
    (`steady_state_gains`): u_j - g_u rho_j, e_phi,i+1 - g_ephi rho_i, v_y,i+1 - g_vy rho_i.
    """
    states = tuple(int(c) for c in constrained_states)
    require(len(set(states)) == len(states) and all(0 <= c < N_X for c in states),
            "constrained_states", f"must be distinct indices in 0..{N_X - 1}, got {states}")
    n_c = len(states)
    scale = (1.0,) * n_c if state_scale is None else tuple(float(s) for s in state_scale)
    require(len(scale) == n_c and all(math.isfinite(s) and s > 0 for s in scale), "state_scale",
            f"must be {n_c} finite positive numbers, got {scale}")
    require(math.isfinite(slack_linear) and slack_linear >= 0, "slack_linear",
            f"must be finite and non-negative, got {slack_linear!r}")
    require(math.isfinite(slack_quadratic) and slack_quadratic > 0, "slack_quadratic",
            f"must be finite and positive (strictly convex QP), got {slack_quadratic!r}")
    N_p, N_c = weights.N_p, weights.N_c
    Lf = lifted_matrices(A_d, B_d, E_d, N_p, N_c)
    L = _layout(N_p, N_c, n_c)

    Qy = np.kron(np.eye(N_p), np.diag(weights.Q0))  # Q_y = I (x) Q0
    R = weights.R_u * np.eye(N_c)
    BQ = Lf.By.T @ Qy
    M = BQ @ Lf.By + R  # B_y' Q_y B_y + R
    H = 2.0 * (Lf.Gamma.T @ M @ Lf.Gamma + weights.R_du * np.eye(N_c))  # Eq. (19a)
    H = 0.5 * (H + H.T)
    ones = np.ones((N_c, 1))
    # Columns of q[:one] = [x0, u_prev, W, Rho]; Rho enters like W through Ecal.
    free = np.hstack((Lf.Acal, Lf.Bcal @ ones, Lf.Bw, Lf.Ecal))  # X at dU = 0, Eq. (15)
    gains = steady_state_gains(A_d, B_d, E_d) if feedforward else (0.0, 0.0, 0.0)
    Y_ref, U_ref = _reference_maps(N_p, N_c, *gains)  # references = (Y_ref, U_ref) @ Rho
    grad = 2.0 * Lf.Gamma.T @ np.hstack((BQ @ Lf.Ay, M @ ones, BQ @ Lf.Bwy,
                                         BQ @ (Lf.Ey - Y_ref) - R @ U_ref))  # (19b)
    sel = np.array([i * N_X + c for i in range(N_p) for c in states], dtype=np.intp)

    F = np.zeros((L.tail + L.n_x_pred + N_c, L.du_max + N_c))
    eye_c, eye_s = np.eye(N_c), np.eye(L.n_s)
    F[:N_c, :L.one] = grad
    F[N_c:L.n_z, L.one] = slack_linear
    r = L.upper  # ub = [du_max, inf], hi = [u_hi - u_prev, y_hi - x_free, inf]
    F[r:r + N_c, L.du_max:] = eye_c
    F[r + N_c:r + L.n_z, L.one] = DAQP_INF
    r += L.n_z
    F[r:r + N_c, L.u_hi:L.u_hi + N_c] = eye_c
    F[r:r + N_c, N_X] = -1.0
    F[r + N_c:r + N_c + L.n_s, L.u_hi + N_c:L.du_max] = eye_s
    F[r + N_c:r + N_c + L.n_s, :L.one] = -free[sel]
    F[r + N_c + L.n_s:r + L.m, L.one] = DAQP_INF
    r = L.lower  # lb = [-du_max, 0], lo = [u_lo - u_prev, -inf, y_lo - x_free]
    F[r:r + N_c, L.du_max:] = -eye_c
    r += L.n_z
    F[r:r + N_c, L.u_lo:L.u_lo + N_c] = eye_c
    F[r:r + N_c, N_X] = -1.0
    F[r + N_c:r + N_c + L.n_s, L.one] = -DAQP_INF
    F[r + N_c + L.n_s:r + L.m, L.u_lo + N_c:L.u_hi] = eye_s
    F[r + N_c + L.n_s:r + L.m, :L.one] = -free[sel]
    r = L.tail  # x_pred = [x0, X free], u = 1 u_prev
    F[r:r + N_X, :N_X] = np.eye(N_X)
    F[r + N_X:r + L.n_x_pred, :L.one] = free
    F[r + L.n_x_pred:, N_X] = 1.0

    BG = Lf.Bcal @ Lf.Gamma
    forced = np.zeros((L.n_x_pred + N_c, L.n_z))
    forced[N_X:L.n_x_pred, :N_c] = BG
    forced[L.n_x_pred:, :N_c] = Lf.Gamma
    slack_cols = np.kron(np.ones((N_p, 1)), np.diag(scale))  # (N_p n_c, n_c)
    A_z = np.vstack((
        np.hstack((Lf.Gamma, np.zeros((N_c, n_c)))),
        np.hstack((BG[sel], -slack_cols)),
        np.hstack((BG[sel], slack_cols)),
    ))
    H_z = scipy.linalg.block_diag(H, slack_quadratic * np.eye(n_c))
    chol = scipy.linalg.cho_factor(H)
    K_unc = -scipy.linalg.cho_solve(chol, grad)  # dU = -H^{-1} f, Eq. (18)
    for a in (H, F, forced, K_unc):
        a.setflags(write=False)
    H_z, A_z = np.ascontiguousarray(H_z), np.ascontiguousarray(A_z)
    return CondensedQP(weights, Lf, states, scale, float(slack_linear), float(slack_quadratic),
                       H, H_z, A_z, F, forced, K_unc, L, DAQPWorkspace(H_z, A_z), gains)


def steady_state_gains(A_d: np.ndarray, B_d: np.ndarray, E_d: np.ndarray
                       ) -> tuple[float, float, float]:
    """(g_u [rad m], g_ephi [rad m], g_vy [m^2/s]): the steering, heading error and lateral
    velocity that hold the nominal model in equilibrium with e_y = 0 on a constant curvature
    rho, per unit rho: the solution of (A_d - I) x + B_d u + E_d rho = 0, x = [0, e_phi, v_y, r].
    """
    M = np.hstack(((A_d - np.eye(N_X))[:, 1:], B_d))  # unknowns [e_phi, v_y, r, u]
    z = np.linalg.solve(M, -E_d[:, 0])
    return float(z[3]), float(z[0]), float(z[1])


def _reference_maps(N_p: int, N_c: int, g_u: float, g_ephi: float, g_vy: float
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Y_ref (N_p 3, N_p): [e_y, e_phi, v_y] of x_{i+1} -> [0, g_ephi, g_vy] rho_i;
    U_ref (N_c, N_p): u_j -> g_u rho_j."""
    Y_ref = np.zeros((N_p * N_Y, N_p))
    steps = np.arange(N_p)
    Y_ref[steps * N_Y + OUTPUT_STATES.index(TrackingState.E_PHI), steps] = g_ephi
    Y_ref[steps * N_Y + OUTPUT_STATES.index(TrackingState.V_Y), steps] = g_vy
    U_ref = np.zeros((N_c, N_p))
    U_ref[np.arange(N_c), np.arange(N_c)] = g_u
    return Y_ref, U_ref


def solve_ltv(qp: CondensedQP, A_seq: np.ndarray, B_seq: np.ndarray, c_seq: np.ndarray,
              x0: np.ndarray, u_prev: float, du_max: np.ndarray, u_lo: np.ndarray,
              u_hi: np.ndarray, y_lo: np.ndarray, y_hi: np.ndarray,
              rho: np.ndarray | None = None) -> MPCSolution:
    """`qp`'s problem (cost, constraints, slack) with a time-varying prediction
    x_{i+1} = A_i x_i + B_i u_i + c_i, i = 0..N_p-1: A_seq (N_p, 4, 4), B_seq (N_p, 4),
    c_seq (N_p, 4) (the affine part, curvature included); other arguments as `solve` (arrays,
    finite, no absent sides but +-inf); `rho` (N_p,) feeds `qp`'s feedforward references, if
    any. Condensed per call and solved by a fresh DAQP solve; equals `qp.solve` when A_i = A_d,
    B_i = B_d, c_i = w_i + E_d rho_i (tested)."""
    Lf, w = qp.lifted, qp.weights
    N_p, N_c, n_c, L = Lf.N_p, Lf.N_c, len(qp.constrained_states), qp.layout
    rho = np.zeros(N_p) if rho is None else rho
    for name, value in (("A_seq", A_seq), ("B_seq", B_seq), ("c_seq", c_seq)):
        require(bool(np.isfinite(value).all()), name, "must be finite (no NaN or inf)")
    _check_step(x0, u_prev, None, rho, u_lo, u_hi, y_lo, y_hi, du_max)
    # Rows of x_1..x_{N_p} as maps of [x0, c_0..c_{N_p-1}]: row_i = A_i row_{i-1} + [.., I].
    rows = np.zeros((N_p * N_X, N_X * (N_p + 1)))
    prev = np.hstack((np.eye(N_X), np.zeros((N_X, N_X * N_p))))
    for i in range(N_p):
        cur = A_seq[i] @ prev
        cur[:, N_X * (i + 1):N_X * (i + 2)] += np.eye(N_X)
        rows[N_X * i:N_X * (i + 1)] = prev = cur
    Bw = rows[:, N_X:]  # (N_p 4, N_p 4): response to c_j
    hold = np.minimum(np.arange(N_p), N_c - 1)  # u_i = U[min(i, N_c - 1)]
    Bcal = np.zeros((N_p * N_X, N_c))
    for j in range(N_p):
        Bcal[:, hold[j]] += Bw[:, N_X * j:N_X * (j + 1)] @ B_seq[j]
    free = rows[:, :N_X] @ x0 + Bw @ c_seq.ravel() + Bcal.sum(axis=1) * u_prev  # dU = 0
    BG = Bcal @ Lf.Gamma
    out_rows = np.array([i * N_X + c for i in range(N_p) for c in OUTPUT_STATES])
    q_y = np.tile(w.Q0, N_p)
    By = Bcal[out_rows]
    M = By.T @ (q_y[:, None] * By) + w.R_u * np.eye(N_c)
    H = 2.0 * (Lf.Gamma.T @ M @ Lf.Gamma + w.R_du * np.eye(N_c))  # Eq. (19a)
    Y_ref, U_ref = _reference_maps(N_p, N_c, *qp.feedforward)
    f_du = 2.0 * (Lf.Gamma.T @ (By.T @ (q_y * (free[out_rows] - Y_ref @ rho))
                                + w.R_u * (u_prev - U_ref @ rho)))  # Eq. (19b)
    sel = np.array([i * N_X + c for i in range(N_p) for c in qp.constrained_states])
    slack_cols = np.kron(np.ones((N_p, 1)), np.diag(qp.state_scale))
    A_z = np.vstack((np.hstack((Lf.Gamma, np.zeros((N_c, n_c)))),
                     np.hstack((BG[sel], -slack_cols)), np.hstack((BG[sel], slack_cols))))
    H_z = scipy.linalg.block_diag(0.5 * (H + H.T), qp.slack_quadratic * np.eye(n_c))
    f_z = np.concatenate((f_du, np.full(n_c, qp.slack_linear)))
    x_sel = free[sel]
    upper = np.concatenate((du_max, np.full(n_c, DAQP_INF), u_hi - u_prev,
                            y_hi.ravel() - x_sel, np.full(L.n_s, DAQP_INF)))
    lower = np.concatenate((-du_max, np.zeros(n_c), u_lo - u_prev, np.full(L.n_s, -DAQP_INF),
                            y_lo.ravel() - x_sel))
    np.clip(upper, -DAQP_INF, DAQP_INF, out=upper)
    np.clip(lower, -DAQP_INF, DAQP_INF, out=lower)
    res = solve_qp_stacked(H_z, f_z, A_z, upper, lower, "daqp")
    dU = res.z[:N_c]
    x_pred = np.vstack((x0, (free + BG @ dU).reshape(N_p, N_X)))
    return MPCSolution(dU, Lf.Gamma @ dU + u_prev, x_pred, res.z[N_c:], res.status,
                       res.iterations, res.active, res.solve_time_s)


def _model_arrays(A_d: np.ndarray, B_d: np.ndarray,
                  E_d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    out = []
    for name, a, shape in (("A_d", A_d, (N_X, N_X)), ("B_d", B_d, (N_X, N_U)),
                           ("E_d", E_d, (N_X, 1))):
        a = np.asarray(a, dtype=np.float64)
        require(a.shape == shape, name, f"must have shape {shape}, got {a.shape}")
        require(bool(np.isfinite(a).all()), name, "must be finite")
        out.append(a)
    return out[0], out[1], out[2]


def _shaped(x: np.ndarray, name: str, shape: tuple[int, ...]) -> np.ndarray:
    if type(x) is np.ndarray and x.dtype is _F64 and x.shape == shape:
        return x  # the common case, cheaply
    a = np.asarray(x, dtype=np.float64)
    if a.shape != shape:  # not `require`: its message would be formatted on every call
        raise InvalidInputError(f"{name}: must have shape {shape}, got {a.shape}")
    return a


@njit(cache=True)
def _put(q: np.ndarray, k: int, part: np.ndarray, lo: float, hi: float) -> int:
    """q[k:k + len(part)] = part clipped to [lo, hi] (NaN kept); returns the next index."""
    for v in part:
        q[k] = lo if v < lo else (hi if v > hi else v)
        k += 1
    return k


@njit(cache=True)
def _fused_product(F: np.ndarray, x0: np.ndarray, u_prev: float, w: np.ndarray, rho: np.ndarray,
                   u_lo: np.ndarray, y_lo: np.ndarray, u_hi: np.ndarray, y_hi: np.ndarray,
                   du_max: np.ndarray, out: np.ndarray, big: float) -> bool:
    """out = F q with q = [x0, u_prev, w, rho, 1, u_lo, y_lo, u_hi, y_hi, du_max] (`_Layout`),
    absent bound sides clipped to +-big (DAQP's infinity); False (out unset) if what remains is
    not finite (a NaN, an inf in x0, u_prev, w or rho, a wrong-signed inf bound) or
    du_max <= 0."""
    q = np.empty(F.shape[1])
    k = _put(q, 0, x0, -np.inf, np.inf)
    q[k] = u_prev
    k = _put(q, k + 1, w, -np.inf, np.inf)
    k = _put(q, k, rho, -np.inf, np.inf)
    q[k] = 1.0
    k = _put(q, k + 1, u_lo, -big, np.inf)
    k = _put(q, k, y_lo, -big, np.inf)
    k = _put(q, k, u_hi, -np.inf, big)
    k = _put(q, k, y_hi, -np.inf, big)
    _put(q, k, du_max, -np.inf, big)
    for v in q:
        if not np.isfinite(v):
            return False
    for v in du_max:
        if not v > 0.0:
            return False
    out[:] = F @ q
    return True


def _check_step(x0: np.ndarray, u_prev: float, w: np.ndarray | None, rho: np.ndarray,
                u_lo: np.ndarray = _NO_BOUND, u_hi: np.ndarray = _NO_BOUND,
                y_lo: np.ndarray = _NO_BOUND, y_hi: np.ndarray = _NO_BOUND,
                du_max: float | np.ndarray = 1.0) -> None:
    """Raise `InvalidInputError` naming the first non-finite argument, NaN or wrong-signed
    infinite bound, or non-positive du_max; returns if every argument is valid."""
    for name, value in (("x0", x0), ("u_prev", u_prev), ("w", 0.0 if w is None else w),
                        ("rho", rho)):
        require(bool(np.isfinite(value).all()), name, "must be finite (no NaN or inf)")
    for name, a in (("u_lo", u_lo), ("y_lo", y_lo)):
        require(bool((np.asarray(a) < np.inf).all()), name,
                "must not be NaN or +inf (use -inf if absent)")
    for name, a in (("u_hi", u_hi), ("y_hi", y_hi)):
        require(bool((np.asarray(a) > -np.inf).all()), name,
                "must not be NaN or -inf (use +inf if absent)")
    require(bool(np.all(np.asarray(du_max) > 0)), "du_max",
            f"must be positive (inf allowed), got {du_max!r}")
