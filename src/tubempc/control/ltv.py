"""A condensed QP's problem with a time-varying prediction, condensed and solved per call.

The prediction x_{i+1} = A_i x_i + B_i u_i + c_i (i = 0..N_p-1) replaces Eq. (10); cost
(Eq. 14a, the feedforward references of the QP included), softened rows, slack and bounds are
those of the QP it is given (`constraint_rows`, `lifting.condensed_cost`). One compiled call
(`_ltv_problem`) condenses: the free response X_free = X at dU = 0, its response to dU
BG = Bcal Gamma, H and f of Eq. (19) and DAQP's stacked bounds, in the row order of
`constraint_rows`; then one fresh DAQP solve.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from tubempc.control.condensed import CondensedQP, MPCSolution
from tubempc.control.constraint_rows import QPBounds
from tubempc.control.lifting import OUTPUT_STATES
from tubempc.control.qp import DAQP_INF, solve_qp_stacked
from tubempc.errors import InvalidInputError
from tubempc.vehicle.nominal import N_X

_OUTPUTS = np.array(OUTPUT_STATES, dtype=np.intp)  # y = C_d x: [e_y, e_phi, v_y]
_OUTPUTS.setflags(write=False)


def solve_ltv(qp: CondensedQP, A_seq: np.ndarray, B_seq: np.ndarray, c_seq: np.ndarray,
              x0: np.ndarray, u_prev: float, bounds: QPBounds,
              rho: np.ndarray | None = None, cg_weight: float = 0.0,
              L_pre: float = 0.0) -> MPCSolution:
    """`qp`'s problem (cost, constraints, slack) with a time-varying prediction
    x_{i+1} = A_i x_i + B_i u_i + c_i, i = 0..N_p-1: A_seq (N_p, 4, 4), B_seq (N_p, 4),
    c_seq (N_p, 4) (the affine part, curvature included); x0, u_prev and `bounds` as
    `CondensedQP.solve`; `rho` (N_p,) [1/m] feeds `qp`'s feedforward references, if any.
    `cg_weight` [-] adds sum_i cg_weight (e_y - L_pre e_phi - L_pre^2 rho / 2)^2 over
    x_1..x_{N_p} (rho at x_i's preview point, the last held): the CG's lateral error to first
    order, L_pre [m] the preview distance (beyond the paper).
    Solved by a fresh DAQP solve; equals `qp.solve` when A_i = A_d, B_i = B_d,
    c_i = w_i + E_d rho_i (tested). Raises `InvalidInputError` on an invalid argument."""
    L = qp.layout
    rows = L.rows
    N_p, N_c, n_c = rows.N_p, rows.N_c, rows.n_c
    A_seq, B_seq, c_seq = (_checked(A_seq, "A_seq", (N_p, N_X, N_X)),
                           _checked(B_seq, "B_seq", (N_p, N_X)),
                           _checked(c_seq, "c_seq", (N_p, N_X)))
    x0 = _checked(x0, "x0", (N_X,))
    rho = np.zeros(N_p) if rho is None else _checked(rho, "rho", (N_p,))
    du = np.broadcast_to(np.asarray(bounds.du_max, dtype=np.float64), (N_c,))
    if not (du > 0).all():  # not `require`: its message would be formatted on every call
        raise InvalidInputError(f"du_max: must be positive (inf allowed), got {du!r}")
    w = qp.weights
    H, f, A_z, upper, lower, response = _ltv_problem(
        A_seq, B_seq, c_seq, x0, float(u_prev), rho, np.asarray(w.Q0, dtype=np.float64),
        float(w.R_u), float(w.R_du), N_c, min(w.cost_horizon, N_p),
        np.asarray(qp.constrained_states, dtype=np.intp),
        np.asarray(qp.state_scale, dtype=np.float64), qp.slack_linear, qp.slack_quadratic,
        np.asarray(qp.feedforward, dtype=np.float64), _OUTPUTS,
        np.ascontiguousarray(bounds.u_lo, dtype=np.float64),
        np.ascontiguousarray(bounds.u_hi, dtype=np.float64),
        np.ascontiguousarray(bounds.y_lo, dtype=np.float64).reshape(N_p * n_c),
        np.ascontiguousarray(bounds.y_hi, dtype=np.float64).reshape(N_p * n_c),
        np.ascontiguousarray(du), DAQP_INF, float(cg_weight), float(L_pre))
    res = solve_qp_stacked(H, f, A_z, upper, lower, "daqp")
    return MPCSolution.from_result(L, response @ np.concatenate(([1.0], res.z)), res)


def _checked(a: object, name: str, shape: tuple[int, ...]) -> np.ndarray:
    out = np.ascontiguousarray(a, dtype=np.float64)
    if out.shape != shape:
        raise InvalidInputError(f"{name}: must have shape {shape}, got {out.shape}")
    if not np.isfinite(out).all():
        raise InvalidInputError(f"{name}: must be finite (no NaN or inf)")
    return out


@njit(cache=True)
def linearisation(A_d: np.ndarray, B_d: np.ndarray, X: np.ndarray, u: np.ndarray,
                  J: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A_i = A_d + J_i[:, :4], B_i = B_d + J_i[:, 4] and c_i = X_{i+1} - A_i X_i - B_i u_i:
    the prediction linearised about the states X (N_p+1, 4) and inputs u (N_p,) of a
    rollout whose model has the Jacobian J (N_p, 4, 5) w.r.t. [x, u] beside A_d, B_d (4, 1),
    exact at the rollout."""
    N_p = u.shape[0]
    A = np.empty((N_p, N_X, N_X))
    B = np.empty((N_p, N_X))
    c = np.empty((N_p, N_X))
    for i in range(N_p):
        for j in range(N_X):
            B[i, j] = B_d[j, 0] + J[i, j, N_X]
            acc = X[i + 1, j] - B[i, j] * u[i]
            for k in range(N_X):
                A[i, j, k] = A_d[j, k] + J[i, j, k]
                acc -= A[i, j, k] * X[i, k]
            c[i, j] = acc
    return A, B, c


@njit(cache=True)
def _ltv_problem(A: np.ndarray, B: np.ndarray, c: np.ndarray, x0: np.ndarray, u_prev: float,
                 rho: np.ndarray, Q0: np.ndarray, R_u: float, R_du: float, N_c: int,
                 N_q: int, states: np.ndarray, scale: np.ndarray, slack_linear: float,
                 slack_quadratic: float, gains: np.ndarray, outputs: np.ndarray,
                 u_lo: np.ndarray, u_hi: np.ndarray, y_lo: np.ndarray, y_hi: np.ndarray,
                 du_max: np.ndarray, big: float, cg_weight: float, L_pre: float
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                            np.ndarray]:
    """H_z (n_z, n_z), f_z (n_z,), A_z (m, n_z), upper and lower (n_z + m,) in DAQP's layout,
    and `response` (4 (N_p+1) + N_c, 1 + n_z): [x_pred, u] = response @ [1, z]. gains =
    (g_u, g_ephi, g_vy) of the feedforward references (zeros: the paper's)."""
    N_p = A.shape[0]
    n_c = states.size
    n_z = N_c + n_c
    # X_free (the prediction at dU = 0: u_i = u_prev) and S = dX / dU (N_p, 4, N_c): the held
    # input u_i = U[min(i, N_c - 1)] with U = u_prev + cumsum(dU), so du_j moves u_i for j <= i'
    X = np.empty((N_p + 1, N_X))
    X[0] = x0
    S = np.zeros((N_p + 1, N_X, N_c))
    for i in range(N_p):
        X[i + 1] = A[i] @ X[i] + B[i] * u_prev + c[i]
        S[i + 1] = A[i] @ S[i]
        for j in range(min(i, N_c - 1) + 1):
            S[i + 1, :, j] += B[i]
    # Cost: sum_{i < N_q} Q0 (y_{i+1} - y_ref,i)^2 + R_u (u_j - g_u rho_j)^2 + R_du du_j^2.
    H = np.zeros((n_z, n_z))
    f = np.zeros(n_z)
    ref = np.zeros(N_X)
    for i in range(N_q):
        ref[outputs[1]] = gains[1] * rho[i]
        ref[outputs[2]] = gains[2] * rho[i]
        for o in range(outputs.size):
            s = outputs[o]
            q = Q0[o]
            e = X[i + 1, s] - ref[s]
            for a in range(N_c):
                f[a] += 2.0 * q * S[i + 1, s, a] * e
                for b in range(N_c):
                    H[a, b] += 2.0 * q * S[i + 1, s, a] * S[i + 1, s, b]
        if cg_weight > 0.0:  # e_y,cg = e_y - L_pre e_phi - L_pre^2 rho / 2 at x_{i+1}
            e = (X[i + 1, outputs[0]] - L_pre * X[i + 1, outputs[1]]
                 - 0.5 * L_pre * L_pre * rho[min(i + 1, N_p - 1)])
            for a in range(N_c):
                g_a = S[i + 1, outputs[0], a] - L_pre * S[i + 1, outputs[1], a]
                f[a] += 2.0 * cg_weight * g_a * e
                for b in range(N_c):
                    H[a, b] += 2.0 * cg_weight * g_a * (S[i + 1, outputs[0], b]
                                                        - L_pre * S[i + 1, outputs[1], b])
    for j in range(N_c):  # u_j = u_prev + sum_{a <= j} du_a
        e = u_prev - gains[0] * rho[j]
        for a in range(j + 1):
            f[a] += 2.0 * R_u * e
            for b in range(j + 1):
                H[a, b] += 2.0 * R_u
        H[j, j] += 2.0 * R_du
    for k in range(n_c):
        H[N_c + k, N_c + k] = slack_quadratic
        f[N_c + k] = slack_linear
    # Rows (constraint_rows): inputs, states against y_hi, states against y_lo.
    n_s = N_p * n_c
    m = N_c + 2 * n_s
    A_z = np.zeros((m, n_z))
    upper = np.empty(n_z + m)
    lower = np.empty(n_z + m)
    for j in range(N_c):
        upper[j] = min(du_max[j], big)
        lower[j] = -upper[j]
        for a in range(j + 1):
            A_z[j, a] = 1.0
        upper[n_z + j] = min(max(u_hi[j] - u_prev, -big), big)
        lower[n_z + j] = min(max(u_lo[j] - u_prev, -big), big)
    for k in range(n_c):
        upper[N_c + k] = big
        lower[N_c + k] = 0.0
    for i in range(N_p):
        for k in range(n_c):
            r = i * n_c + k
            s = states[k]
            for a in range(N_c):
                A_z[N_c + r, a] = S[i + 1, s, a]
                A_z[N_c + n_s + r, a] = S[i + 1, s, a]
            A_z[N_c + r, N_c + k] = -scale[k]
            A_z[N_c + n_s + r, N_c + k] = scale[k]
            upper[n_z + N_c + r] = min(max(y_hi[r] - X[i + 1, s], -big), big)
            lower[n_z + N_c + r] = -big
            upper[n_z + N_c + n_s + r] = big
            lower[n_z + N_c + n_s + r] = min(max(y_lo[r] - X[i + 1, s], -big), big)
    response = np.zeros((N_X * (N_p + 1) + N_c, 1 + n_z))
    for i in range(N_p + 1):
        for s in range(N_X):
            response[N_X * i + s, 0] = X[i, s]
            for a in range(N_c):
                response[N_X * i + s, 1 + a] = S[i, s, a]
    for j in range(N_c):
        response[N_X * (N_p + 1) + j, 0] = u_prev
        for a in range(j + 1):
            response[N_X * (N_p + 1) + j, 1 + a] = 1.0
    return H, f, A_z, upper, lower, response
