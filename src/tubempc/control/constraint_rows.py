"""The constraints of the condensed QP (Eq. 14b-14d, the state rows softened) and their bounds.

Decision vector z = [dU (N_c,), s (n_c,)], one slack per constrained state shared over the horizon
(an exact l-infinity penalty on the largest violation of that state's corridor). Simple bounds
|du_j| <= du_max[j] and s >= 0; general rows, in this order (`RowLayout`; the `active` masks of
the solutions follow it):

    N_c rows         u_lo[j] <= u_j <= u_hi[j]                     j = 0..N_c-1
    N_p*n_c rows     x_i[c] - scale_c s_c <= y_hi[i-1, c]          i = 1..N_p, c (step-major)
    N_p*n_c rows     x_i[c] + scale_c s_c >= y_lo[i-1, c]          i = 1..N_p, c (step-major)

with U = Gamma dU + 1 u_prev and X = [x_1..x_{N_p}] from the lifted prediction (Eq. 15).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from tubempc.control.lifting import Lifted
from tubempc.errors import require
from tubempc.vehicle.nominal import N_X


@dataclass(frozen=True, eq=False)
class QPBounds:
    """The bounds of one step's QP, as they are handed to `CondensedQP.solve` (not copied, not
    checked here: `solve` checks them). Absent sides are +-inf."""

    u_lo: np.ndarray  # (N_c,) [rad] lower bound of the steering u_0..u_{N_c-1}
    u_hi: np.ndarray  # (N_c,) [rad] upper bound of the steering
    y_lo: np.ndarray  # (N_p, n_c) lower bound of constrained state c at x_1..x_{N_p}, in its
    # unit ([m] for e_y, [rad/s] for r)
    y_hi: np.ndarray  # (N_p, n_c) upper bound of the constrained states, same units
    du_max: np.ndarray | float  # (N_c,) [rad] bound on |du_j| per step (> 0, may be inf); a
    # scalar bounds every step
    floored: bool = False  # an input or increment bound is held at the tube's authority floor


@dataclass(frozen=True)
class RowLayout:
    """Where each block lives in z and in the general rows (order of the module docstring)."""

    N_p: int
    N_c: int
    n_c: int  # constrained states
    n_z: int  # decision variables N_c + n_c
    m: int  # general rows N_c + 2 N_p n_c
    du: slice  # z[du] = dU (N_c,) [rad]
    s: slice  # z[s] = s (n_c,) [units of constraint c / scale_c]
    inputs: slice  # rows u_lo <= u <= u_hi (N_c)
    states_hi: slice  # rows x_i[c] - scale_c s_c <= y_hi (N_p n_c)
    states_lo: slice  # rows x_i[c] + scale_c s_c >= y_lo (N_p n_c)

    @classmethod
    def of(cls, N_p: int, N_c: int, n_c: int) -> RowLayout:
        """The layout for horizons N_p, N_c and n_c constrained states."""
        n_s = N_p * n_c  # state rows per side
        return cls(N_p=N_p, N_c=N_c, n_c=n_c, n_z=N_c + n_c, m=N_c + 2 * n_s,
                   du=slice(0, N_c), s=slice(N_c, N_c + n_c), inputs=slice(0, N_c),
                   states_hi=slice(N_c, N_c + n_s), states_lo=slice(N_c + n_s, N_c + 2 * n_s))


def check_soft_constraints(constrained_states: Sequence[int], state_scale: Sequence[float] | None,
                           slack_linear: float, slack_quadratic: float
                           ) -> tuple[tuple[int, ...], tuple[float, ...]]:
    """The constrained state indices and their slack scales (default ones) as tuples; raises
    `InvalidInputError` on repeated or unknown states, non-positive scales or slack weights that
    are negative (linear) or not positive (quadratic)."""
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
    return states, scale


def state_selection(constrained_states: tuple[int, ...], N_p: int) -> np.ndarray:
    """Indices into X (N_p*4,) of x_i[c], i = 1..N_p, c in `constrained_states` (step-major):
    the order of the state rows."""
    return np.array([i * N_X + c for i in range(N_p) for c in constrained_states], dtype=np.intp)


def general_rows(rows: RowLayout, lifted: Lifted, sel: np.ndarray,
                 state_scale: tuple[float, ...]) -> np.ndarray:
    """A_z (m, n_z): the general rows over z, C-contiguous and writable (for DAQP)."""
    BG = lifted.Bcal @ lifted.Gamma  # response of X to dU, Eq. (15)
    slack_cols = np.kron(np.ones((rows.N_p, 1)), np.diag(state_scale))  # (N_p n_c, n_c)
    A_z = np.zeros((rows.m, rows.n_z))
    A_z[rows.inputs, rows.du] = lifted.Gamma  # u - u_prev = Gamma dU
    A_z[rows.states_hi, rows.du] = BG[sel]
    A_z[rows.states_hi, rows.s] = -slack_cols
    A_z[rows.states_lo, rows.du] = BG[sel]
    A_z[rows.states_lo, rows.s] = slack_cols
    return A_z
