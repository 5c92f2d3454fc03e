"""The Tube-MPC baseline (middle column of Tables III-IV): the nominal condensed QP with the
constraints tightened by the tube of a fixed disturbance box (Sec. IV, `control.tube`).

The state bounds lose the tube's state margins (a corridor they exhaust becomes the point 0, met
with slack); the steering and increment bounds lose the input and rate margins, held at the
`min_authority` share of the untightened ones (the step then reports `tightening_floored`).

The nominal state: the paper re-initialises it to the measurement every step (x_bar_k = x_k,
so u_k = u_bar*_k and K never acts; `nominal_state = "measured"`). Beyond the paper,
`"propagated"` keeps x_bar_k = x_bar_{k|k-1} (the previous plan's prediction) while the error
x_k - x_bar_k stays inside the interval hull of X~_1, and applies u_k = u_bar*_k + K (x_k -
x_bar_k) (clipped to the steering limit); an error outside, or no solved plan to propagate,
re-initialises. The tightening stays that of an error starting at 0 (X~_i): the term
(A + B K)^i e_k of an error already present is not covered, so this is the common practical
variant, not a proof of robustness.

The box: the paper's is one global W. Beyond the paper, `operating_point = True` takes at each
step the box of the operating-point bin (`control.bound.OperatingPointBins`) of the largest
utilisation the step expects, max(|v_x r|, v_x^2 max_j |rho_j|) / (mu g) (the yaw rate now and
the previewed path's demand), for the whole horizon: narrow far from the limit, wide near it.
With `friction_bands` as well, the bin of that utilisation within the band of the mu the
controller knows (the boxes by utilisation and friction): on low friction the same utilisation
holds a smaller mismatch. One tube per speed and bin, built on first use (or by `prepare`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from tubempc.control.bound import (
    STATISTICS,
    DisturbanceBound,
    default_w_phys_path,
    load_bound,
)
from tubempc.control.condensed import MPCSolution
from tubempc.control.constraint_rows import QPBounds
from tubempc.control.interface import Command, Fallback, Observation, refuse_fixed
from tubempc.control.mpc import (
    CONSTRAINED_STATES,
    MU_FLOOR,
    CondensedMPC,
    MPCConfig,
    SpeedPoint,
    check_observation,
)
from tubempc.control.qp import QPStatus
from tubempc.control.tube import LQRWeights, Tube, build_tube
from tubempc.errors import check_path, require
from tubempc.vehicle.params import GRAVITY
from tubempc.vehicle.speed_grid import grid_key

DEFAULT_STATISTIC = "q90"  # chosen on the tuning scenarios (docs/method.md)
NOMINAL_STATES = ("measured", "propagated")


@dataclass(frozen=True, kw_only=True)
class TubeMPCConfig(MPCConfig):
    """`MPCConfig` plus the tube: the disturbance bound, its statistic, the LQR weights and
    the authority floor."""

    bound: DisturbanceBound  # W_phys (Tube-MPC) or W_err (Tube-DNN-MPC)
    statistic: str = DEFAULT_STATISTIC  # which of the bound's statistics sizes the box
    lqr: LQRWeights = field(default_factory=LQRWeights)
    min_authority: float = 0.1  # [-] tightened input / increment bounds keep this share
    nominal_state: str = "measured"  # "measured" (the paper) or "propagated" (module doc)
    operating_point: bool = False  # the tube of the bound's box at the step's operating point
    # (its utilisation bin, `control.bound.OperatingPointBins`; module doc), not the global box
    friction_bands: bool = False  # with operating_point: the bins by utilisation and friction

    def __post_init__(self) -> None:
        super().__post_init__()
        require(isinstance(self.bound, DisturbanceBound), "bound",
                f"must be a DisturbanceBound, got {type(self.bound).__name__}")
        require(isinstance(self.lqr, LQRWeights), "lqr",
                f"must be LQRWeights, got {type(self.lqr).__name__}")
        require(self.statistic in STATISTICS, "statistic",
                f"must be one of {', '.join(STATISTICS)}, got {self.statistic!r}")
        require(0.0 < self.min_authority < 1.0, "min_authority",
                f"must lie in (0, 1), got {self.min_authority!r}")
        require(self.nominal_state in NOMINAL_STATES, "nominal_state",
                f"must be one of {', '.join(NOMINAL_STATES)}, got {self.nominal_state!r}")
        require(isinstance(self.operating_point, bool), "operating_point",
                f"must be true or false, got {self.operating_point!r}")
        require(isinstance(self.friction_bands, bool), "friction_bands",
                f"must be true or false, got {self.friction_bands!r}")
        require(self.operating_point or not self.friction_bands, "friction_bands",
                "needs operating_point = true")
        if self.operating_point:
            self.bound.bins(self.friction_bands)  # refuses a bound that holds none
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
        self._nominal_next: tuple[np.ndarray, float] | None = None  # x_bar_k+1|k, u_bar_k
        self._op_points: dict[tuple[int, int], SpeedPoint] = {}  # (speed key, bin) -> point

    def reset(self) -> None:
        """Forget the plan and the propagated nominal state."""
        super().reset()
        self._nominal_next = None

    def tube_at(self, v_x: float) -> Tube:
        """The tube of the global box at `v_x` rounded to the speed grid (cached with the
        QP)."""
        return self.point_at(v_x).tube  # type: ignore[return-value]  # never None here

    def tube_for(self, obs: Observation) -> Tube:
        """The tube the step at `obs` plans with (`point_for`)."""
        return self.point_for(obs).tube  # type: ignore[return-value]  # never None here

    def point_for(self, obs: Observation) -> SpeedPoint:
        """The speed point of `obs.v_x` and, with `operating_point`, of the bin of utilisation
        max(|v_x r|, v_x^2 max_j |rho_j|) / (mu g) (now and along the previewed path) and,
        with `friction_bands`, of mu."""
        if not self.config.operating_point:
            return self.point_at(obs.v_x)
        mu = max(obs.mu, MU_FLOOR)
        demand = max(abs(obs.v_x * float(obs.x[3])),
                     obs.v_x**2 * float(np.abs(obs.rho).max(initial=0.0)))
        b = self.config.bound.bins(self.config.friction_bands).bin_of(demand / (mu * GRAVITY), mu)
        key = (grid_key(obs.v_x, self.config.speed_grid), b)
        point = self._op_points.get(key)
        if point is None:
            point = self._op_points[key] = self._build_op_point(*key)
        return point

    def prepare(self, v_lo: float, v_hi: float) -> None:
        """`CondensedMPC.prepare`, and with `operating_point` the points of every bin."""
        super().prepare(v_lo, v_hi)
        if self.config.operating_point:
            grid = self.config.speed_grid
            n_bins = len(self.config.bound.bins(self.config.friction_bands).w_bar)
            for key in range(grid_key(v_lo, grid), grid_key(v_hi, grid) + 1):
                for b in range(n_bins):
                    if (key, b) not in self._op_points:
                        self._op_points[(key, b)] = self._build_op_point(key, b)

    def _build_op_point(self, speed_key: int, op_bin: int) -> SpeedPoint:
        c = self.config
        return self._build_point(speed_key * c.speed_grid, c.bound.horizon(
            c.statistic, c.weights.N_p, op_bin, c.friction_bands))

    def measured_on(self) -> dict[str, str]:
        """The plant the bound's samples came from, by the file they were read from."""
        return {self.config.bound.source: self.config.bound.plant}

    def _build_point(self, v_x: float, w_bar: np.ndarray | None = None) -> SpeedPoint:
        """The tightened point at `v_x` for the boxes `w_bar` (N_p, 4) (None: the global)."""
        model = self.nominal.model(v_x, self.params)
        tube = build_tube(model.A_d, model.B_d, self._w_bar if w_bar is None else w_bar,
                          self.config.lqr, self.config.weights.N_c, CONSTRAINED_STATES)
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

    def tightened_bounds(self, obs: Observation, tube: Tube) -> QPBounds:
        """The bounds tightened by `tube` (Pontryagin differences), `floored` if an input or
        increment bound hit the `min_authority` floor (then the robust argument does not hold
        at that step). An exhausted state corridor becomes the single point 0, which the
        softened QP meets with slack. The plain computation; `bounds` is the cached one the
        steps use."""
        y_hi = np.maximum(self.nominal_bounds(obs).y_hi - tube.state_margin, 0.0)
        u_t, du_t, floored = self._input_tightening(tube)
        return QPBounds(-u_t, u_t, -y_hi, y_hi, du_t, floored)

    def step(self, obs: Observation) -> Command:
        """One Tube-MPC step (no residual)."""
        check_observation(obs, self.horizon)
        return self.solve_tube(obs, None)

    def solve_tube(self, obs: Observation, w: np.ndarray | None) -> Command:
        """Solve the tightened QP from x_bar_k = x_k with the residual sequence `w` (N_p, 4)
        or None; on failure `fall_back`."""
        point = self.point_for(obs)
        bounds = self.bounds(obs, point)
        x_bar, u_bar_prev, error = self._nominal_start(obs, point)
        sol = point.qp.solve(x_bar, u_bar_prev, w, obs.rho, bounds, self.config.solver)
        if sol.status != QPStatus.SOLVED:
            return self.fall_back(obs, point, sol)
        cmd = self.solve_or_fall_back(sol, obs, math.nan, Fallback.FEEDBACK, None,
                                      bounds.floored)  # the feedback fallback is not needed
        if self.config.nominal_state == "measured":
            return cmd
        self._nominal_next = (sol.x_pred[1], float(sol.u[0]))
        if error is None:
            return cmd
        K, delta_max = point.tube.K, self.params.delta_max  # type: ignore[union-attr]
        steering = min(max(cmd.steering + float(K[0] @ error), -delta_max), delta_max)
        return Command(steering, replace(cmd.diagnostics, propagated=True))

    def _nominal_start(self, obs: Observation, point: SpeedPoint
                       ) -> tuple[np.ndarray, float, np.ndarray | None]:
        """x_bar_k, u_bar_k-1 and the error x_k - x_bar_k (None: re-initialised, x_bar_k =
        x_k with the applied previous input)."""
        if self._nominal_next is not None:
            x_bar, u_bar_prev = self._nominal_next
            error = np.asarray(obs.x, dtype=np.float64) - x_bar
            if (np.abs(error) <= point.tube.half_width[1]).all():  # type: ignore[union-attr]
                return x_bar, u_bar_prev, error
        return obs.x, obs.u_prev, None

    def fall_back(self, obs: Observation, point: SpeedPoint, sol: MPCSolution) -> Command:
        """The command of a step without a solution `sol` (its status recorded): the shifted
        plan plus K (x_k - x_bar_{k|k-1}) while one lasts, then u = K x_k, clipped; a
        propagated nominal state re-initialises at the next solved step."""
        self._nominal_next = None
        K = point.tube.K  # type: ignore[union-attr]
        feedback = float(np.clip(K[0] @ obs.x, -self.params.delta_max, self.params.delta_max))
        return self.solve_or_fall_back(sol, obs, feedback, Fallback.FEEDBACK, K, point.floored)


def make_tube_mpc(w_phys_file: str | Path | None = None, **options: object) -> TubeMPC:
    """Factory for the registry: W_phys from `w_phys_file` (default: the packaged file);
    other options are `TubeMPCConfig` fields (e.g. `statistic`, `lqr`)."""
    refuse_fixed(options, "w_phys_file", "bound")
    path = (default_w_phys_path() if w_phys_file is None
            else Path(check_path(w_phys_file, "w_phys_file")))
    return TubeMPC(TubeMPCConfig.from_options(bound=load_bound(path), **options))
