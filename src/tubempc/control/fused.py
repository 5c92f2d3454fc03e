"""The fused packing of one step: everything the solver needs, and the free response, as one
affine map `F q` of the step's parameters, formed by one compiled call.

    q   = [x0 (4), u_prev, W (N_p*4), Rho (N_p), 1, u_lo (N_c), y_lo (N_p n_c), u_hi (N_c),
           y_hi (N_p n_c), du_max (N_c)]
    F q = [f_z (n_z), upper = [ub (n_z), hi (m)], lower = [lb (n_z), lo (m)],
           free response = [x_pred (4 (N_p+1)), u (N_c)]]

f_z is the gradient of z = [dU, s] (Eq. 19b and the slack weight), upper/lower are DAQP's stacked
bounds (general rows as in `constraint_rows`: the input rows relative to u_prev, the state rows
relative to the free response of Eq. 15), and the free response plus `forced @ z` is the plan.
`FusedLayout` names where each block lives.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from tubempc.control.constraint_rows import QPBounds, RowLayout
from tubempc.control.lifting import Lifted, free_response
from tubempc.control.qp import DAQP_INF
from tubempc.errors import InvalidInputError, require
from tubempc.vehicle.nominal import N_U, N_X

_NO_BOUND = np.zeros(0)  # default of the bound arguments of _check_step
_NO_BOUND.setflags(write=False)
_F64 = np.dtype(np.float64)


def _span(start: int, length: int) -> slice:
    return slice(start, start + length)


def _shift(s: slice, offset: int) -> slice:
    return slice(s.start + offset, s.stop + offset)


@dataclass(frozen=True)
class StackedSide:
    """One side of DAQP's stacked bounds, [simple (n_z), general (m)], as rows of `F q`."""

    rows: slice  # the whole side (n_z + m)
    du: slice  # simple bounds of dU (N_c)
    s: slice  # simple bounds of the slack (n_c)
    inputs: slice  # input rows (N_c)
    states_hi: slice  # state rows against y_hi (N_p n_c)
    states_lo: slice  # state rows against y_lo (N_p n_c)

    @classmethod
    def at(cls, start: int, rows: RowLayout) -> StackedSide:
        """The side whose first row is `start`."""
        general = start + rows.n_z
        return cls(_span(start, rows.n_z + rows.m), _shift(rows.du, start),
                   _shift(rows.s, start), _shift(rows.inputs, general),
                   _shift(rows.states_hi, general), _shift(rows.states_lo, general))


@dataclass(frozen=True)
class FusedLayout:
    """Where each block lives in q (columns of F) and in `F q` (rows); module docstring."""

    rows: RowLayout  # z and the general rows
    # Columns of q, in the order `_fused_product` writes them.
    x0: slice  # (4,) nominal state
    u_prev: int  # [rad] last applied input
    dynamic: slice  # p = [x0, u_prev, W, Rho]: what the gradient and the free response map
    one: int  # the constant 1 (slack weight, DAQP's infinities)
    u_lo: slice  # (N_c,)
    y_lo: slice  # (N_p n_c,)
    u_hi: slice  # (N_c,)
    y_hi: slice  # (N_p n_c,)
    du_max: slice  # (N_c,)
    n_q: int
    # Rows of F q.
    f_z: slice  # (n_z,) gradient of z, in z's order (so `rows.du`, `rows.s` index it)
    upper: StackedSide  # [ub, hi]
    lower: StackedSide  # [lb, lo]
    response: slice  # the free response [x_pred, u] (4 (N_p+1) + N_c)
    pred_x: slice  # x_pred = [x0, X] within the response (4 (N_p+1))
    pred_u: slice  # u within the response (N_c)
    n_out: int

    @classmethod
    def of(cls, N_p: int, N_c: int, n_c: int) -> FusedLayout:
        """The layout for horizons N_p, N_c and n_c constrained states."""
        rows = RowLayout.of(N_p, N_c, n_c)
        n_s = N_p * n_c
        one = N_X + N_U + N_p * (N_X + 1)
        u_lo = _span(one + 1, N_c)
        y_lo = _span(u_lo.stop, n_s)
        u_hi = _span(y_lo.stop, N_c)
        y_hi = _span(u_hi.stop, n_s)
        du_max = _span(y_hi.stop, N_c)
        upper = StackedSide.at(rows.n_z, rows)
        lower = StackedSide.at(upper.rows.stop, rows)
        n_x_pred = N_X * (N_p + 1)
        response = _span(lower.rows.stop, n_x_pred + N_c)
        return cls(rows=rows, x0=slice(0, N_X), u_prev=N_X, dynamic=slice(0, one), one=one,
                   u_lo=u_lo, y_lo=y_lo, u_hi=u_hi, y_hi=y_hi, du_max=du_max, n_q=du_max.stop,
                   f_z=slice(0, rows.n_z), upper=upper, lower=lower, response=response,
                   pred_x=slice(0, n_x_pred), pred_u=_span(n_x_pred, N_c), n_out=response.stop)


def fused_matrices(layout: FusedLayout, lifted: Lifted, gradient: np.ndarray, sel: np.ndarray,
                   slack_linear: float) -> tuple[np.ndarray, np.ndarray]:
    """F (n_out, n_q) of the module docstring, and `forced` (4 (N_p+1) + N_c, n_z), the
    response of [x_pred, u] to z; both read-only. `gradient` (N_c, 5 + 5 N_p) is f of
    Eq. (19b) as a map of p (`CondensedCost.gradient`), `sel` the state rows' indices into X
    (`state_selection`)."""
    L, rows = layout, layout.rows
    free = free_response(lifted)  # X at dU = 0, Eq. (15), a map of p
    free_sel = free[sel]
    eye_c, eye_s = np.eye(rows.N_c), np.eye(rows.N_p * rows.n_c)
    F = np.zeros((L.n_out, L.n_q))
    F[rows.du, L.dynamic] = gradient  # f_z = [f, slack_linear]
    F[rows.s, L.one] = slack_linear
    up = L.upper  # ub = [du_max, inf], hi = [u_hi - u_prev, y_hi - x_free, inf]
    F[up.du, L.du_max] = eye_c
    F[up.s, L.one] = DAQP_INF
    F[up.inputs, L.u_hi] = eye_c
    F[up.inputs, L.u_prev] = -1.0
    F[up.states_hi, L.y_hi] = eye_s
    F[up.states_hi, L.dynamic] = -free_sel
    F[up.states_lo, L.one] = DAQP_INF
    lo = L.lower  # lb = [-du_max, 0], lo = [u_lo - u_prev, -inf, y_lo - x_free]
    F[lo.du, L.du_max] = -eye_c
    F[lo.inputs, L.u_lo] = eye_c
    F[lo.inputs, L.u_prev] = -1.0
    F[lo.states_hi, L.one] = -DAQP_INF
    F[lo.states_lo, L.y_lo] = eye_s
    F[lo.states_lo, L.dynamic] = -free_sel
    resp = F[L.response]  # a view: x_pred = [x0, X free], u = 1 u_prev
    x_pred = resp[L.pred_x]
    x_pred[:N_X, L.x0] = np.eye(N_X)
    x_pred[N_X:, L.dynamic] = free
    resp[L.pred_u, L.u_prev] = 1.0
    forced = np.zeros((L.pred_u.stop, rows.n_z))  # rows as the response
    forced[L.pred_x][N_X:, rows.du] = lifted.Bcal @ lifted.Gamma  # X's response to dU
    forced[L.pred_u, rows.du] = lifted.Gamma
    for a in (F, forced):
        a.setflags(write=False)
    return F, forced


def pack_step(F: np.ndarray, layout: FusedLayout, x0: np.ndarray, u_prev: float,
              w: np.ndarray | None, rho: np.ndarray, bounds: QPBounds) -> np.ndarray:
    """F q for one step, absent bound sides clipped to DAQP's infinity: x0 (4,), u_prev [rad]
    (a float), w (N_p, 4) or None (zero), rho (N_p,) [1/m] and the step's `bounds`. Raises
    `InvalidInputError` naming a misshapen or non-finite argument, a NaN or wrong-signed
    infinite bound or a non-positive du_max."""
    rows = layout.rows
    N_p, N_c = rows.N_p, rows.N_c
    du = bounds.du_max if type(bounds.du_max) is np.ndarray else np.asarray(bounds.du_max,
                                                                             dtype=np.float64)
    du = _shaped(du, "du_max", (N_c,)) if du.ndim else np.full(N_c, du)
    y_shape = (N_p, rows.n_c)
    w_flat = np.zeros(N_p * N_X) if w is None else _shaped(w, "w", (N_p, N_X)).ravel()
    out = np.empty(layout.n_out)
    if not _fused_product(  # gradient Eq. (19b), bounds and free response Eq. (15) at once
            F, _shaped(x0, "x0", (N_X,)), u_prev, w_flat, _shaped(rho, "rho", (N_p,)),
            _shaped(bounds.u_lo, "u_lo", (N_c,)), _shaped(bounds.y_lo, "y_lo", y_shape).ravel(),
            _shaped(bounds.u_hi, "u_hi", (N_c,)), _shaped(bounds.y_hi, "y_hi", y_shape).ravel(),
            du, out, DAQP_INF):
        _check_step(x0, u_prev, w, rho, bounds.u_lo, bounds.u_hi, bounds.y_lo, bounds.y_hi, du)
        raise InvalidInputError("step: the parameter vector is not finite")  # not reached
    return out


def dynamic_parameters(layout: FusedLayout, x0: np.ndarray, u_prev: float,
                       w: np.ndarray | None, rho: np.ndarray) -> np.ndarray:
    """p = [x0, u_prev, W, Rho] (5 + 5 N_p,), shape-checked; arguments as `pack_step`. Raises
    `InvalidInputError` naming a non-finite argument."""
    N_p = layout.rows.N_p
    w_flat = np.zeros(N_p * N_X) if w is None else _shaped(w, "w", (N_p, N_X)).ravel()
    p = np.concatenate((_shaped(x0, "x0", (N_X,)), (u_prev,), w_flat,
                        _shaped(rho, "rho", (N_p,))))
    if not math.isfinite(p @ p):
        _check_step(x0, u_prev, w, rho)
    return p


def _shaped(x: np.ndarray, name: str, shape: tuple[int, ...]) -> np.ndarray:
    if type(x) is np.ndarray and x.dtype is _F64 and x.shape == shape:
        return x  # the common case, cheaply
    a = np.asarray(x, dtype=np.float64)
    if a.shape != shape:  # not `require`: its message would be formatted on every call
        raise InvalidInputError(f"{name}: must have shape {shape}, got {a.shape}")
    return a


# Both kernels live in this file: numba's on-disk cache (cache=True) is per file, so a compiled
# function stays in the file of its compiled caller.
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
    """out = F q with q = [x0, u_prev, w, rho, 1, u_lo, y_lo, u_hi, y_hi, du_max]
    (`FusedLayout`), absent bound sides clipped to +-big (DAQP's infinity); False (out unset) if
    what remains is not finite (a NaN, an inf in x0, u_prev, w or rho, a wrong-signed inf
    bound) or du_max <= 0."""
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
