"""The tube of Sec. IV (Eq. 11-13): the ancillary gain, the reachable sets of the error and the
margins they take off the constraints, per speed.

Error dynamics x~_{i+1} = A_K x~_i + w~_i (Eq. 11 with the ancillary law u = u_bar + K x~,
A_K = A_d + B_d K, Eq. 12), w~_i in the box W_i = <0, diag(w_bar_i)>. From x~_0 = 0 (the nominal
state is re-initialised to the measurement every step) the reachable sets are

    X~_i = (+)_{j=0}^{i-1} A_K^{i-1-j} W_j,   i = 0..N_p        (Eq. 13; W_j = W for W_phys)

with generators G_i = [A_K G_{i-1}, diag(w_bar_{i-1})]. Every margin below is the exact support
||G^T a||_1 of an unreduced generator matrix (the generators belong to independent boxes):

* state rows  a^T x_bar_i <= b - ||G_i^T a||_1                i = 1..N_p
* inputs      |u_bar_j| <= u_max - ||G_j^T K^T||_1             j = 0..N_c-1 (the held last
  input takes the largest margin of the steps it covers)
* increments  |du_bar_j| <= du_max - ||D_j^T K^T||_1 with D_j = [(A_K - I) G_{j-1},
  diag(w_bar_{j-1})], the generators of x~_j - x~_{j-1}: the applied increment is
  du_bar_j + K (x~_j - x~_{j-1}); j = 0 is exact (x~_0 = 0 and u_prev is known). With
  N_c < N_p the increments K (x~_j - x~_{j-1}) of the held input, j >= N_c, are not covered
  (the default N_c = N_p has none).

Every margin is linear in the boxes: h_i(a) = sum_{j<i} w_bar_j . |(A_K^{i-1-j})^T a| (the
support of a box sequence), so `TubeMaps` holds them as matrices over vec(w_bar) and a tube whose
boxes change at every control step (`follow_plan` in `control.tube_mpc`) costs one product.
`cut_to_fit` is the design rule that keeps a tube inside its bounds: a bound's tightening is
held, from the first horizon step where it would exceed a share of the room the reference
leaves in the bound, at the margin of the step before (docs/method.md, "A tube that follows the
plan and fits"; a first step that does not fit is held at 0, or capped at the share).

The Tube-MPC that applies these margins is `control.tube_mpc`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from tubempc.control.lqr import dlqr
from tubempc.control.zonotope import Zonotope
from tubempc.errors import require
from tubempc.vehicle.nominal import N_X


@dataclass(frozen=True)
class LQRWeights:
    """Weights of the ancillary LQR (Eq. 12), chosen for the tube, not the MPC cost."""

    Q: tuple[float, float, float, float] = (1.0, 1.0, 0.01, 0.01)  # on [e_y, e_phi, v_y, r]
    R: float = 100.0  # on the steering angle; chosen on the tuning scenarios

    def __post_init__(self) -> None:
        object.__setattr__(self, "Q", tuple(float(q) for q in self.Q))
        require(len(self.Q) == N_X and all(math.isfinite(q) and q >= 0 for q in self.Q)
                and any(q > 0 for q in self.Q), "lqr.Q",
                f"must be {N_X} finite non-negative weights, not all zero, got {self.Q}")
        require(isinstance(self.R, int | float) and not isinstance(self.R, bool)
                and math.isfinite(self.R) and self.R > 0,
                "lqr.R", f"must be a finite positive number, got {self.R!r}")


@dataclass(frozen=True, eq=False)
class Tube:
    """The tube at one speed: gain, reachable sets and the margins they take; read-only."""

    K: np.ndarray  # (1, 4) ancillary gain, Eq. (12)
    A_K: np.ndarray  # (4, 4) A_d + B_d K, Schur stable
    sets: tuple[Zonotope, ...]  # X~_0..X~_{N_p}, Eq. (13)
    state_margin: np.ndarray  # (N_p, n_c) support of X~_i along each constrained state
    input_margin: np.ndarray  # (N_c,) [rad] support of K X~_j
    rate_margin: np.ndarray  # (N_c,) [rad] support of K (X~_j - X~_{j-1}), 0 at j = 0
    half_width: np.ndarray  # (N_p+1, 4) interval-hull half widths of X~_i (plots)
    held_from: tuple[int, ...] = ()  # per bound (e_y, r, steering, rate): the horizon step
    # from which `cut_to_fit` holds its margin (its length: none held); () = no cut applied


def build_tube(A_d: np.ndarray, B_d: np.ndarray, w_bar: np.ndarray, weights: LQRWeights,
               N_c: int, constrained_states: Sequence[int]) -> Tube:
    """K, A_K and the tube of one speed for the boxes `w_bar` (N_p, 4) [units of x per step];
    the state margins along the states `constrained_states` (indices of x, n_c of them)."""
    K, _ = dlqr(A_d, B_d, np.diag(weights.Q), np.array([[weights.R]]))
    return tube_of(K, A_d + B_d @ K, w_bar, N_c, constrained_states)  # A_K, Eq. (12)


def tube_of(K: np.ndarray, A_K: np.ndarray, w_bar: np.ndarray, N_c: int,
            constrained_states: Sequence[int]) -> Tube:
    """The tube of the gain `K` (1, 4) with A_K (4, 4) for the boxes `w_bar` (N_p, 4): the
    exact reachable sets X~_0..X~_{N_p} and their margins (`build_tube` without the LQR)."""
    w_bar = np.asarray(w_bar, dtype=np.float64)
    N_p = w_bar.shape[0]
    require(w_bar.ndim == 2 and w_bar.shape[1] == N_X and bool((w_bar >= 0).all()), "w_bar",
            f"must be (N_p, {N_X}) non-negative, got shape {w_bar.shape}")
    require(1 <= N_c <= N_p, "N_c", f"must lie in 1..{N_p}, got {N_c}")
    K, A_K = np.array(K, dtype=np.float64), np.array(A_K, dtype=np.float64)
    gens = [np.zeros((N_X, 0))]
    for i in range(N_p):
        gens.append(np.hstack((A_K @ gens[-1], np.diag(w_bar[i]))))  # Eq. (13)
    sets = tuple(Zonotope(np.zeros(N_X), G) for G in gens)
    rows = np.eye(N_X)[list(constrained_states)]
    state_margin = np.array([[z.support(a) for a in rows] for z in sets[1:]])
    k = K[0]
    per_step = np.array([z.support(k) for z in sets[:N_p]])  # K X~_i, i = 0..N_p-1
    input_margin = per_step[:N_c].copy()
    input_margin[-1] = per_step[N_c - 1:].max()  # the held input covers steps N_c-1..N_p-1
    rate_margin = np.zeros(N_c)
    for j in range(1, N_c):
        D = np.hstack(((A_K - np.eye(N_X)) @ gens[j - 1], np.diag(w_bar[j - 1])))
        rate_margin[j] = np.abs(D.T @ k).sum()
    half_width = np.array([z.interval_hull()[1] for z in sets])
    for a in (K, A_K, state_margin, input_margin, rate_margin, half_width):
        a.setflags(write=False)
    return Tube(K, A_K, sets, state_margin, input_margin, rate_margin, half_width)


@dataclass(frozen=True, eq=False)
class TubeMaps:
    """The margins of `tube_of` as linear maps of vec(w_bar) (N_p * 4,), at one speed; the
    boxes may differ at every horizon step. Read-only."""

    K: np.ndarray  # (1, 4)
    A_K: np.ndarray  # (4, 4)
    N_c: int
    constrained_states: tuple[int, ...]
    state: np.ndarray  # (N_p * n_c, N_p * 4): row (i-1) n_c + c is h_i(e_c), i = 1..N_p
    input: np.ndarray  # (N_p, N_p * 4): row j is the support of K X~_j, j = 0..N_p-1
    rate: np.ndarray  # (N_c, N_p * 4): row j the support of K (X~_j - X~_{j-1}), 0 at j = 0

    @classmethod
    def of(cls, K: np.ndarray, A_K: np.ndarray, N_p: int, N_c: int,
           constrained_states: Sequence[int]) -> TubeMaps:
        """The maps for horizons N_p, N_c: coefficient of w_bar_j[n] in h_i(a) is
        |(A_K^{i-1-j})^T a|[n] for j < i (the generators of box j after i-1-j steps)."""
        require(1 <= N_c <= N_p, "N_c", f"must lie in 1..{N_p}, got {N_c}")
        states = tuple(int(c) for c in constrained_states)
        k = np.asarray(K, dtype=np.float64)[0]
        powers = [np.eye(N_X)]
        for _ in range(N_p):
            powers.append(A_K @ powers[-1])  # A_K^0..A_K^{N_p}
        state = np.zeros((N_p, len(states), N_p, N_X))
        inp = np.zeros((N_p, N_p, N_X))
        rate = np.zeros((N_c, N_p, N_X))
        for i in range(1, N_p + 1):
            for j in range(i):
                P = powers[i - 1 - j]
                state[i - 1, :, j] = np.abs(P[list(states)])  # rows c of A_K^{i-1-j}
                if i < N_p:
                    inp[i, j] = np.abs(k @ P)
        for j in range(1, N_c):
            rate[j, j - 1] = np.abs(k)  # the new box w_{j-1}
            for m in range(j - 1):  # the earlier boxes through (A_K - I) A_K^{j-2-m}
                rate[j, m] = np.abs(k @ (A_K - np.eye(N_X)) @ powers[j - 2 - m])
        arrays = [np.array(K, dtype=np.float64), np.array(A_K, dtype=np.float64),
                  state.reshape(N_p * len(states), N_p * N_X), inp.reshape(N_p, N_p * N_X),
                  rate.reshape(N_c, N_p * N_X)]
        for a in arrays:
            a.setflags(write=False)
        return cls(arrays[0], arrays[1], N_c, states, *arrays[2:])

    def margins(self, w_bar: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(state (N_p, n_c), input (N_c,), rate (N_c,)) margins of the boxes `w_bar` (N_p, 4),
        equal to `tube_of`'s (tested); the held last input takes the largest of its steps."""
        w = np.asarray(w_bar, dtype=np.float64).reshape(-1)
        per_step = self.input @ w
        inp = per_step[:self.N_c].copy()
        inp[-1] = per_step[self.N_c - 1:].max()
        return ((self.state @ w).reshape(-1, len(self.constrained_states)), inp,
                self.rate @ w)


def cut_to_fit(margin: np.ndarray, room: np.ndarray, share: float, cap_first: bool = False
               ) -> tuple[np.ndarray, np.ndarray]:
    """The tightening that fits: `margin` (n, b) along the horizon steps for b bounds whose
    `room` (b,) or (n, b) [their units] is what the reference leaves of each bound (the
    bound less the path's own demand on it); in each column, from the first step whose margin
    exceeds `share` of the room on, the margin of the step before is held: the tightened set
    of the last step that fits is the terminal condition of the rest. When the first step
    itself does not fit, the bound is held at 0 (no tightening; rounds 2-6) or, with
    `cap_first`, at `share` of the first step's room (round 7's candidate).
    Returns the cut margins (n, b) and per bound the step it is held from (n: none held)."""
    m = np.array(margin, dtype=np.float64)
    cap = share * np.broadcast_to(np.asarray(room, dtype=np.float64), m.shape)
    over = m > cap
    n = m.shape[0]
    if not over.any():
        return m, np.full(m.shape[1], n)
    first = np.where(over.any(axis=0), over.argmax(axis=0), n)
    for c, i in enumerate(first.tolist()):
        if i < n:
            m[i:, c] = m[i - 1, c] if i > 0 else (cap[0, c] if cap_first else 0.0)
    return m, first
