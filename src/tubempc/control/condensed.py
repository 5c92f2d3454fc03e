"""The condensed MPC QP over input increments of one model (one speed), Eq. (14)-(19): built once
by `build_condensed_qp`, solved per step by `CondensedQP.solve`.

It composes the lifted prediction and the cost (`lifting`), the softened constraint rows and
their bounds (`constraint_rows`) and the fused packing of one step (`fused`); the time-varying
variant, condensed per call, is `ltv.solve_ltv`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import cast

import numpy as np
import scipy.linalg

from tubempc.control.constraint_rows import (
    QPBounds,
    check_soft_constraints,
    general_rows,
    state_selection,
)
from tubempc.control.fused import FusedLayout, dynamic_parameters, fused_matrices, pack_step
from tubempc.control.lifting import (
    NO_FEEDFORWARD,
    TABLE_I,
    Lifted,
    MPCWeights,
    condensed_cost,
    lifted_matrices,
    slack_hessian,
    steady_state_gains,
)
from tubempc.control.qp import SOLVERS, DAQPWorkspace, QPResult, QPStatus, Solver, solve_qp_stacked
from tubempc.errors import InvalidInputError
from tubempc.vehicle.nominal import N_X, TrackingState


@dataclass(frozen=True, eq=False)
class MPCSolution:
    """One solve of the condensed QP; du, u, x_pred and slack are NaN unless status is SOLVED."""

    du: np.ndarray  # (N_c,) [rad] input increments
    u: np.ndarray  # (N_c,) [rad] absolute inputs u_0..u_{N_c-1}
    x_pred: np.ndarray  # (N_p+1, 4) predicted states x_0..x_{N_p}
    slack: np.ndarray  # (n_c,) largest corridor violation per constrained state / scale_c
    status: QPStatus
    iterations: int
    active: np.ndarray  # (N_c + 2 N_p n_c,) bool mask over the general rows (`RowLayout`)
    solve_time_s: float  # [s] solver call alone

    @classmethod
    def from_result(cls, layout: FusedLayout, response: np.ndarray, res: QPResult) -> MPCSolution:
        """The solution from the solver's `res` and the plan `response` = [x_pred, u] (free
        response plus `forced @ z`)."""
        rows = layout.rows
        return cls(res.z[rows.du], response[layout.pred_u],
                   response[layout.pred_x].reshape(rows.N_p + 1, N_X), res.z[rows.s],
                   res.status, res.iterations, res.active, res.solve_time_s)

    @classmethod
    def unsolved(cls, layout: FusedLayout) -> MPCSolution:
        """No solution (NaN plan, status FAILED): a step whose QP could not be posed (e.g. the
        network's residual was not finite)."""
        r = layout.rows
        return cls(np.full(r.N_c, np.nan), np.full(r.N_c, np.nan),
                   np.full((r.N_p + 1, N_X), np.nan), np.full(r.n_c, np.nan), QPStatus.FAILED,
                   0, np.zeros(r.m, dtype=bool), 0.0)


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
    A_z: np.ndarray  # (m, n_z) general rows (`constraint_rows`)
    fused: np.ndarray  # affine map of q to gradient, bounds and free response (`fused`)
    forced: np.ndarray  # (4 (N_p+1) + N_c, n_z) response of [x_pred, u] to z
    K_unc: np.ndarray  # (N_c, 5 + 5 N_p) unconstrained minimiser dU = K_unc [x0, u_prev, W, Rho]
    layout: FusedLayout
    workspace: DAQPWorkspace  # H_z and A_z set up once (the only mutable part: solver state)
    feedforward: tuple[float, float, float] = NO_FEEDFORWARD  # (g_u, g_ephi, g_vy), 0: paper

    def solve(self, x0: np.ndarray, u_prev: float, w: np.ndarray | None, rho: np.ndarray,
              bounds: QPBounds, solver: str = "daqp") -> MPCSolution:
        """Solve one step.

        x0 (4,) current nominal state, u_prev [rad] last applied input, w (N_p, 4) residual
        sequence or None (zero), rho (N_p,) [1/m] curvature, `bounds` the step's input,
        increment and corridor bounds (+-inf where absent). Raises `InvalidInputError` on a
        misshapen or non-finite argument; a solver failure is a status.
        """
        L = self.layout
        if solver not in SOLVERS:
            raise InvalidInputError(f"solver: must be one of {SOLVERS}, got {solver!r}")
        out = pack_step(self.fused, L, x0, float(u_prev), w, rho, bounds)
        if solver == "daqp":
            res = self.workspace.solve(out[L.f_z], out[L.upper.rows], out[L.lower.rows])
        else:
            res = solve_qp_stacked(self.H_z, out[L.f_z], self.A_z, out[L.upper.rows],
                                   out[L.lower.rows], cast(Solver, solver))  # in SOLVERS
        return MPCSolution.from_result(L, out[L.response] + self.forced @ res.z, res)

    def unconstrained_du(self, x0: np.ndarray, u_prev: float, w: np.ndarray | None,
                         rho: np.ndarray) -> np.ndarray:
        """Unconstrained minimiser dU = -H^{-1} f of Eq. (18), (N_c,); arguments as `solve`."""
        return self.K_unc @ dynamic_parameters(self.layout, x0, float(u_prev), w, rho)


def build_condensed_qp(A_d: np.ndarray, B_d: np.ndarray, E_d: np.ndarray,
                       weights: MPCWeights = TABLE_I,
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
    states, scale = check_soft_constraints(constrained_states, state_scale, slack_linear,
                                           slack_quadratic)
    N_p, N_c = weights.N_p, weights.N_c
    Lf = lifted_matrices(A_d, B_d, E_d, N_p, N_c)
    L = FusedLayout.of(N_p, N_c, len(states))
    gains = steady_state_gains(A_d, B_d, E_d) if feedforward else NO_FEEDFORWARD
    cost = condensed_cost(Lf, weights, gains)
    sel = state_selection(states, N_p)
    F, forced = fused_matrices(L, Lf, cost.gradient, sel, slack_linear)
    A_z = general_rows(L.rows, Lf, sel, scale)
    H_z = slack_hessian(cost.H, slack_quadratic, len(states))
    K_unc = -scipy.linalg.cho_solve(scipy.linalg.cho_factor(cost.H), cost.gradient)  # Eq. (18)
    K_unc.setflags(write=False)
    return CondensedQP(weights, Lf, states, scale, float(slack_linear), float(slack_quadratic),
                       cost.H, H_z, A_z, F, forced, K_unc, L, DAQPWorkspace(H_z, A_z), gains)
