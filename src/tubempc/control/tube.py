"""The tube of Sec. IV (Eq. 11-13) and the Tube-MPC baseline (middle column of Tables III-IV).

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
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tubempc.control.bound import (
    STATISTICS,
    DisturbanceBound,
    default_w_phys_path,
    load_bound,
)
from tubempc.control.interface import Command, Fallback, Observation
from tubempc.control.lqr import dlqr
from tubempc.control.qp import QPStatus
from tubempc.control.std_mpc import CONSTRAINED_STATES, CondensedMPC, MPCConfig, SpeedPoint
from tubempc.control.zonotope import Zonotope
from tubempc.errors import require
from tubempc.vehicle.nominal import N_X

DEFAULT_STATISTIC = "q90"  # chosen on the tuning scenarios (docs/method.md)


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


def build_tube(A_d: np.ndarray, B_d: np.ndarray, w_bar: np.ndarray, weights: LQRWeights,
               N_c: int, constrained_states: tuple[int, ...] = CONSTRAINED_STATES) -> Tube:
    """K, A_K and the tube of one speed for the boxes `w_bar` (N_p, 4) [units of x per step]."""
    w_bar = np.asarray(w_bar, dtype=np.float64)
    N_p = w_bar.shape[0]
    require(w_bar.ndim == 2 and w_bar.shape[1] == N_X and bool((w_bar >= 0).all()), "w_bar",
            f"must be (N_p, {N_X}) non-negative, got shape {w_bar.shape}")
    require(1 <= N_c <= N_p, "N_c", f"must lie in 1..{N_p}, got {N_c}")
    K, _ = dlqr(A_d, B_d, np.diag(weights.Q), np.array([[weights.R]]))
    A_K = A_d + B_d @ K  # Eq. (12)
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


@dataclass(frozen=True, kw_only=True)
class TubeMPCConfig(MPCConfig):
    """`MPCConfig` plus the tube: the disturbance bound, its statistic, the LQR weights and
    the authority floor."""

    bound: DisturbanceBound  # W_phys (Tube-MPC) or W_err (Tube-DNN-MPC)
    statistic: str = DEFAULT_STATISTIC  # which of the bound's statistics sizes the box
    lqr: LQRWeights = field(default_factory=LQRWeights)
    min_authority: float = 0.1  # [-] tightened input / increment bounds keep this share

    def __post_init__(self) -> None:
        super().__post_init__()
        require(self.statistic in STATISTICS, "statistic",
                f"must be one of {', '.join(STATISTICS)}, got {self.statistic!r}")
        require(0.0 < self.min_authority < 1.0, "min_authority",
                f"must lie in (0, 1), got {self.min_authority!r}")
        self.bound.check_settings(self.nominal, self.params)

    def w_bar(self) -> np.ndarray:
        """The boxes of the horizon steps i = 0..N_p-1, (N_p, 4)."""
        return self.bound.horizon(self.statistic, self.weights.N_p)


class TubeMPC(CondensedMPC):
    """Tube-MPC: the nominal QP with constraints tightened by the tube of a fixed box W,
    u_k = u_bar*_k + K (x_k - x_bar_k) with x_bar_k = x_k (so u_k = u_bar*_k), Sec. IV."""

    name = "tube"

    def __init__(self, config: TubeMPCConfig) -> None:
        super().__init__(config)
        self.config: TubeMPCConfig = config
        self._w_bar = config.w_bar()

    def tube_at(self, v_x: float) -> Tube:
        """The tube at `v_x` rounded to the speed grid (cached with the QP)."""
        return self.point_at(v_x).tube  # type: ignore[return-value]  # never None here

    def _build_point(self, v_x: float) -> SpeedPoint:
        model = self.nominal.model(v_x, self.params)
        tube = build_tube(model.A_d, model.B_d, self._w_bar, self.config.lqr,
                          self.config.weights.N_c)
        u_t, du_t, floored = self._input_tightening(tube)
        for a in (u_t, du_t):
            a.setflags(write=False)
        u_lo = -u_t
        u_lo.setflags(write=False)
        return SpeedPoint(self._build_qp(v_x), u_lo, u_t, du_t, tube.state_margin, floored,
                          tube)

    def _input_tightening(self, tube: Tube) -> tuple[np.ndarray, np.ndarray, bool]:
        """Steering and increment bounds tightened by `tube`, held at the `min_authority`
        floor, and whether one was."""
        p, floor = self.params, self.config.min_authority
        u_max, du_max = p.delta_max, p.delta_rate_max * self.nominal.Ts
        u_t, du_t = u_max - tube.input_margin, du_max - tube.rate_margin
        floored = bool((u_t < floor * u_max).any() or (du_t < floor * du_max).any())
        return np.maximum(u_t, floor * u_max), np.maximum(du_t, floor * du_max), floored

    def tightened_bounds(self, obs: Observation, tube: Tube
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                    np.ndarray, bool]:
        """u_lo, u_hi, y_lo, y_hi, du_max tightened by `tube` (Pontryagin differences), and
        whether an input or increment bound hit the `min_authority` floor (then the robust
        argument does not hold at that step). An exhausted state corridor becomes the single
        point 0, which the softened QP meets with slack. The plain computation; `bounds` is the
        cached one the steps use."""
        _, _, _, y_hi, _ = self.nominal_bounds(obs)
        y_hi = np.maximum(y_hi - tube.state_margin, 0.0)
        u_t, du_t, floored = self._input_tightening(tube)
        return -u_t, u_t, -y_hi, y_hi, du_t, floored

    def step(self, obs: Observation) -> Command:
        """One Tube-MPC step (no residual)."""
        return self.solve_tube(obs, None)

    def solve_tube(self, obs: Observation, w: np.ndarray | None) -> Command:
        """Solve the tightened QP from x_bar_k = x_k with the residual sequence `w` (N_p, 4)
        or None; on failure the shifted plan plus K (x_k - x_bar_{k|k-1}), then u = K x_k."""
        point = self.point_at(obs.v_x)
        u_lo, u_hi, y_lo, y_hi, du_max, floored = self.bounds(obs, point)
        sol = point.qp.solve(obs.x, obs.u_prev, w, obs.rho, du_max, u_lo, u_hi, y_lo, y_hi,
                             self.config.solver)
        if sol.status == QPStatus.SOLVED:  # the feedback fallback is not needed
            return self.solve_or_fall_back(sol, obs, math.nan, Fallback.FEEDBACK, None, floored)
        K = point.tube.K  # type: ignore[union-attr]
        feedback = float(np.clip(K[0] @ obs.x, -self.params.delta_max, self.params.delta_max))
        return self.solve_or_fall_back(sol, obs, feedback, Fallback.FEEDBACK, K, floored)


def make_tube_mpc(w_phys_file: str | Path | None = None, **options: object) -> TubeMPC:
    """Factory for the registry: W_phys from `w_phys_file` (default: the packaged file);
    other options are `TubeMPCConfig` fields (e.g. `statistic`, `lqr`)."""
    path = default_w_phys_path() if w_phys_file is None else Path(w_phys_file)
    return TubeMPC(TubeMPCConfig.from_options(bound=load_bound(path), **options))
