"""A condensed QP's problem with a time-varying prediction, condensed and solved per call.

The prediction x_{i+1} = A_i x_i + B_i u_i + c_i (i = 0..N_p-1) replaces Eq. (10); cost, rows,
slack and packing are those of the QP it is given, built by the same functions
(`lifting.condensed_cost`, `constraint_rows.general_rows`, `fused.fused_matrices`).
"""

from __future__ import annotations

import numpy as np

from tubempc.control.condensed import CondensedQP, MPCSolution
from tubempc.control.constraint_rows import QPBounds, general_rows, state_selection
from tubempc.control.fused import fused_matrices, pack_step
from tubempc.control.lifting import condensed_cost, lifted_ltv, slack_hessian
from tubempc.control.qp import solve_qp_stacked
from tubempc.errors import require
from tubempc.vehicle.nominal import N_X


def solve_ltv(qp: CondensedQP, A_seq: np.ndarray, B_seq: np.ndarray, c_seq: np.ndarray,
              x0: np.ndarray, u_prev: float, bounds: QPBounds,
              rho: np.ndarray | None = None) -> MPCSolution:
    """`qp`'s problem (cost, constraints, slack) with a time-varying prediction
    x_{i+1} = A_i x_i + B_i u_i + c_i, i = 0..N_p-1: A_seq (N_p, 4, 4), B_seq (N_p, 4),
    c_seq (N_p, 4) (the affine part, curvature included); x0, u_prev and `bounds` as
    `CondensedQP.solve`; `rho` (N_p,) [1/m] feeds `qp`'s feedforward references, if any.
    Solved by a fresh DAQP solve; equals `qp.solve` when A_i = A_d, B_i = B_d,
    c_i = w_i + E_d rho_i (tested). Raises `InvalidInputError` on an invalid argument."""
    L = qp.layout
    N_p, N_c = L.rows.N_p, L.rows.N_c
    Lf = lifted_ltv(A_seq, B_seq, N_p, N_c)
    require(np.shape(c_seq) == (N_p, N_X), "c_seq",
            f"must have shape {(N_p, N_X)}, got {np.shape(c_seq)}")
    require(bool(np.isfinite(c_seq).all()), "c_seq", "must be finite (no NaN or inf)")
    cost = condensed_cost(Lf, qp.weights, qp.feedforward)
    sel = state_selection(qp.constrained_states, N_p)
    F, forced = fused_matrices(L, Lf, cost.gradient, sel, qp.slack_linear)
    # c takes the place of W in q; Rho only moves the references (Lf.Ecal = 0).
    out = pack_step(F, L, x0, float(u_prev), c_seq, np.zeros(N_p) if rho is None else rho,
                    bounds)
    res = solve_qp_stacked(slack_hessian(cost.H, qp.slack_quadratic, L.rows.n_c),
                           out[L.f_z], general_rows(L.rows, Lf, sel, qp.state_scale),
                           out[L.upper.rows], out[L.lower.rows], "daqp")
    return MPCSolution.from_result(L, out[L.response] + forced @ res.z, res)
