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

Two designs beyond that (docs/method.md, "A tube that follows the plan and fits"):
`follow_plan = True` (with `operating_point`) takes the box of horizon step i from the operating
point the plan predicts at i: utilisation max(|v_x r_i|, v_x^2 |rho_i|) / (mu g), r_0 measured,
r_i (i >= 1) from the previous plan shifted to now (held past its end), rho_i previewed, mu as
the controller knows it; the margins of that box sequence are one product with the speed's
`TubeMaps`. `fit_share = s` holds each bound's tightening, from the first horizon step where it
would take more than s of the room the path leaves in the bound (the corridor whole, the
yaw-rate bound less v_x |rho_i|, or whole with `fit_path_room = False`, the steering and
increment bounds whole), at the margin of the
step before (`control.tube.cut_to_fit`: the tightened set of the last step that fits is the
terminal condition of the rest; a first step that does not fit is held at 0, or with
`fit_cap_first` at s of its room), so no bound is exhausted or floored; the steps that hold one
are counted (`tube_held_steps`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import NamedTuple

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
from tubempc.control.tube import LQRWeights, Tube, TubeMaps, build_tube, cut_to_fit, tube_of
from tubempc.errors import check_path, require
from tubempc.vehicle.params import GRAVITY
from tubempc.vehicle.speed_grid import grid_key

DEFAULT_STATISTIC = "q90"  # chosen on the tuning scenarios (docs/method.md)
NOMINAL_STATES = ("measured", "propagated")


FIT_SHARE = 0.5  # [-] the default `fit_share`: half of each bound for the tube, half for the plan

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
    follow_plan: bool = False  # with operating_point: the box of horizon step i is that of the
    # operating point the plan predicts at i (module doc), not one bin for the whole horizon
    # (without operating_point the global box is every step's: nothing to follow)
    # [-] each bound's tightening is held from the first horizon step where it would exceed
    # this share of the bound's room (`cut_to_fit`); None: an exhausted state bound becomes 0
    # and an input bound is held at `min_authority`. 0.5 with the whole bound as the room:
    # chosen by the rule of docs/method.md ("A tube that follows the plan and fits", round 2)
    fit_share: float | None = FIT_SHARE
    fit_path_room: bool = False  # with fit_share: the yaw-rate room is the bound less the
    # path's steady yaw rate v_x |rho_i| (True) or the whole bound (False)
    fit_cap_first: bool = False  # with fit_share: a bound whose first step already exceeds
    # the share is held at the share of its room (True) instead of 0, no tightening (False)
    joint_box: bool = False  # the global box calibrated jointly over the four components
    # (`DisturbanceBound.joint`: its level holds for all four at once), not per component (the
    # boxes by operating point are jointly calibrated either way); `tube-dnn`'s default is True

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
        require(isinstance(self.follow_plan, bool), "follow_plan",
                f"must be true or false, got {self.follow_plan!r}")
        require(isinstance(self.fit_path_room, bool), "fit_path_room",
                f"must be true or false, got {self.fit_path_room!r}")
        require(isinstance(self.joint_box, bool), "joint_box",
                f"must be true or false, got {self.joint_box!r}")
        require(isinstance(self.fit_cap_first, bool), "fit_cap_first",
                f"must be true or false, got {self.fit_cap_first!r}")
        require(self.nominal_state == "measured" or not self.follows_plan, "follow_plan",
                "plans from the measurement only (nominal_state = 'measured')")
        require(self.fit_share is None or (isinstance(self.fit_share, int | float)
                                           and 0.0 < self.fit_share <= 1.0 - self.min_authority),
                "fit_share", f"must be None or lie in (0, 1 - min_authority], got "
                f"{self.fit_share!r}")
        if self.operating_point:
            self.bound.bins(self.friction_bands)  # refuses a bound that holds none
        if self.joint_box:
            self.bound.joint_boxes()  # refuses a bound that holds none
        self.bound.check_settings(self.nominal, self.params)

    @property
    def follows_plan(self) -> bool:
        """Whether the boxes change along the horizon: `follow_plan` with the boxes by
        operating point (the global box is that of every operating point)."""
        return self.operating_point and self.follow_plan

    def w_bar(self) -> np.ndarray:
        """The boxes of the horizon steps i = 0..N_p-1, (N_p, 4)."""
        return self.bound.horizon(self.statistic, self.weights.N_p, joint=self.joint_box)


class StepTube(NamedTuple):
    """The tube one step planned with, when it depends on more than the speed point."""

    obs: Observation  # the step's observation (identity: the step it belongs to)
    w_bar: np.ndarray | None  # (N_p, 4) the step's boxes (None: the speed point's)
    bins: tuple[int, ...]  # their operating-point bins per horizon step (() with w_bar None)
    state_margin: np.ndarray  # (N_p, n_c) applied (after `cut_to_fit`)
    input_margin: np.ndarray  # (N_c,) [rad] applied
    rate_margin: np.ndarray  # (N_c,) [rad] applied
    held_from: tuple[int, ...]  # per bound (e_y, r, steering, rate), `Tube.held_from`
    bounds: QPBounds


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
        self._maps: dict[int, TubeMaps] = {}  # speed key -> margins of any box sequence
        self._sets: dict[tuple[int, tuple[int, ...]], Tube] = {}  # (speed key, bins) -> tube
        self._step_tube: StepTube | None = None
        self._per_step = config.follows_plan or config.fit_share is not None
        if config.follows_plan:  # every bin's boxes of the horizon steps, (n_bins, N_p, 4)
            bins = config.bound.bins(config.friction_bands)
            self._bin_edges = (np.asarray(bins.edges), np.asarray(bins.friction_edges))
            self._boxes = np.stack([config.bound.horizon(
                config.statistic, config.weights.N_p, b, config.friction_bands)
                for b in range(len(bins.w_bar))])

    def reset(self) -> None:
        """Forget the plan and the propagated nominal state."""
        super().reset()
        self._nominal_next = None
        self._step_tube = None

    def tube_at(self, v_x: float) -> Tube:
        """The tube of the global box at `v_x` rounded to the speed grid (cached with the
        QP)."""
        tube = self.point_at(v_x).tube
        assert tube is not None  # a tube controller's points have one (`_point`)
        return tube

    def tube_for(self, obs: Observation) -> Tube:
        """The tube the step at `obs` plans with (`point_for`; with `follow_plan` or
        `fit_share`, the one of that step: its boxes' sets and the margins it applied)."""
        point = self.point_for(obs)
        tube = point.tube
        assert tube is not None  # a tube controller's points have one (`_point`)
        if not self._per_step:
            return tube
        st = self._step_tube
        if st is None or st.obs is not obs:
            st = self._fitted(obs, point)
        if st.w_bar is not None:  # the sets of that bin sequence (cached: exact membership
            key = (grid_key(obs.v_x, self.config.speed_grid), st.bins)  # caches its sandwich)
            cached = self._sets.get(key)
            if cached is None:
                cached = self._sets[key] = tube_of(tube.K, tube.A_K, st.w_bar,
                                                   self.config.weights.N_c, CONSTRAINED_STATES)
            tube = cached
        return replace(tube, state_margin=st.state_margin, input_margin=st.input_margin,
                       rate_margin=st.rate_margin, held_from=st.held_from)

    def plan_boxes(self, obs: Observation) -> tuple[np.ndarray, np.ndarray]:
        """`follow_plan`'s boxes (N_p, 4) and bins (N_p,): at horizon step i the bin of
        utilisation max(|v_x r_i|, v_x^2 |rho_i|) / (mu g), r_0 measured, r_i from the
        previous plan shifted to now (its last value held past its end; r_0 without a plan),
        within the friction band of mu with `friction_bands`."""
        N_p = self.config.weights.N_p
        r = np.full(N_p, float(obs.x[3]))
        if self._plan is not None:
            ahead = self._plan.x_pred[self._plan_age + 2:, 3]  # r_1, r_2, ... of that plan
            n = min(ahead.size, N_p - 1)
            if n:
                r[1:1 + n] = ahead[:n]
                r[1 + n:] = ahead[n - 1]
        mu, v = max(obs.mu, MU_FLOOR), obs.v_x
        u = np.maximum(np.abs(v * r), v * v * np.abs(obs.rho)) / (mu * GRAVITY)
        edges, f_edges = self._bin_edges
        band = int(np.searchsorted(f_edges, mu, side="right"))
        b = band * (edges.size + 1) + np.searchsorted(edges, u, side="right")
        return self._boxes[b, np.arange(N_p)], b

    def bounds(self, obs: Observation, point: SpeedPoint) -> QPBounds:
        """`CondensedMPC.bounds`; with `follow_plan` or `fit_share` those of the step's own
        tube (`_fitted`)."""
        if not self._per_step:
            return super().bounds(obs, point)
        self._step_tube = self._fitted(obs, point)
        return self._step_tube.bounds

    def _fitted(self, obs: Observation, point: SpeedPoint) -> StepTube:
        """The step's margins (of `plan_boxes` with `follow_plan`, else the point's tube),
        cut to fit with `fit_share`, and the bounds they leave."""
        c, tube = self.config, point.tube
        assert tube is not None  # a tube controller's points have one (`_point`)
        w, bins = None, ()
        if c.follows_plan:
            w, b = self.plan_boxes(obs)
            bins = tuple(b.tolist())
            s_m, u_m, r_m = self._maps_at(grid_key(obs.v_x, c.speed_grid), tube).margins(w)
        else:
            s_m, u_m, r_m = tube.state_margin, tube.input_margin, tube.rate_margin
        corridor = c.constraints.corridor
        yaw = c.constraints.yaw_rate_bound(c.bounded_mu(obs), obs.v_x)
        u_max, du_max = self.params.delta_max, self.params.delta_rate_max * self.nominal.Ts
        held: tuple[int, ...] = ()
        if c.fit_share is not None:  # one cut of the four bounds [e_y, r, u, du] (N_p, 4)
            N_p, N_c = s_m.shape[0], u_m.size
            m = np.zeros((N_p, 4))  # inputs past N_c: zero margins, never cut
            m[:, :2], m[:N_c, 2], m[:N_c, 3] = s_m, u_m, r_m
            room = np.empty((N_p, 4))
            room[:] = (corridor, yaw, u_max, du_max)
            if c.fit_path_room:  # the room the path leaves: its steady yaw rate v_x |rho_i|
                room[:, 1] = np.maximum(yaw - obs.v_x * np.abs(obs.rho), 0.0)
            m, first = cut_to_fit(m, room, c.fit_share, c.fit_cap_first)
            s_m, u_m, r_m = m[:, :2], m[:N_c, 2], m[:N_c, 3]
            held = (int(first[0]), int(first[1]), min(int(first[2]), N_c),
                    min(int(first[3]), N_c))
        y_hi = np.maximum(np.array((corridor, yaw)) - s_m, 0.0)
        floor = c.min_authority
        u_t, du_t = u_max - u_m, du_max - r_m
        floored = bool((u_t < floor * u_max).any() or (du_t < floor * du_max).any())
        u_t, du_t = np.maximum(u_t, floor * u_max), np.maximum(du_t, floor * du_max)
        return StepTube(obs, w, bins, s_m, u_m, r_m, held,
                        QPBounds(-u_t, u_t, -y_hi, y_hi, du_t, floored))

    def _maps_at(self, key: int, tube: Tube | None) -> TubeMaps:
        maps = self._maps.get(key)
        if maps is None:
            assert tube is not None  # a tube controller's points all have one
            maps = self._maps[key] = TubeMaps.of(tube.K, tube.A_K, self.config.weights.N_p,
                                                  self.config.weights.N_c, CONSTRAINED_STATES)
        return maps

    def point_for(self, obs: Observation) -> SpeedPoint:
        """The speed point of `obs.v_x` and, with `operating_point` (not `follow_plan`, whose
        boxes are per step: `plan_boxes`), of the bin of utilisation
        max(|v_x r|, v_x^2 max_j |rho_j|) / (mu g) (now and along the previewed path) and,
        with `friction_bands`, of mu."""
        if not self.config.operating_point or self.config.follows_plan:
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
        grid = self.config.speed_grid
        if self.config.follows_plan:
            for key in range(grid_key(v_lo, grid), grid_key(v_hi, grid) + 1):
                self._maps_at(key, self._point(key).tube)
        elif self.config.operating_point:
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
        softened QP meets with slack. With `fit_share`, each bound's margins are first cut to
        fit (the rule of `cut_to_fit`, written out here). The plain computation; `bounds` is
        the cached one the steps use."""
        nominal, c = self.nominal_bounds(obs), self.config
        s_m, u_m, r_m = (tube.state_margin.copy(), tube.input_margin.copy(),
                         tube.rate_margin.copy())
        if c.fit_share is not None:
            demand = obs.v_x * np.abs(obs.rho) if c.fit_path_room else 0.0
            p = self.params
            for m, room in ((s_m[:, 0], nominal.y_hi[:, 0]),
                            (s_m[:, 1], np.maximum(nominal.y_hi[:, 1] - demand, 0.0)),
                            (u_m, np.full(u_m.size, p.delta_max)),
                            (r_m, np.full(r_m.size, p.delta_rate_max * self.nominal.Ts))):
                for i in range(m.size):  # views: the cut is written into s_m, u_m, r_m
                    if m[i] > c.fit_share * room[i]:
                        first = c.fit_share * room[0] if c.fit_cap_first else 0.0
                        m[i:] = m[i - 1] if i else first
                        break
        y_hi = np.maximum(nominal.y_hi - s_m, 0.0)
        u_t, du_t, floored = self._input_tightening(replace(tube, input_margin=u_m,
                                                            rate_margin=r_m))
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
        assert point.tube is not None  # a tube controller's points have one (`_point`)
        K, delta_max = point.tube.K, self.params.delta_max
        steering = min(max(cmd.steering + float(K[0] @ error), -delta_max), delta_max)
        return Command(steering, replace(cmd.diagnostics, propagated=True))

    def _nominal_start(self, obs: Observation, point: SpeedPoint
                       ) -> tuple[np.ndarray, float, np.ndarray | None]:
        """x_bar_k, u_bar_k-1 and the error x_k - x_bar_k (None: re-initialised, x_bar_k =
        x_k with the applied previous input)."""
        if self._nominal_next is not None:
            x_bar, u_bar_prev = self._nominal_next
            error = np.asarray(obs.x, dtype=np.float64) - x_bar
            assert point.tube is not None  # a tube controller's points have one (`_point`)
            if (np.abs(error) <= point.tube.half_width[1]).all():
                return x_bar, u_bar_prev, error
        return obs.x, obs.u_prev, None

    def fall_back(self, obs: Observation, point: SpeedPoint, sol: MPCSolution) -> Command:
        """The command of a step without a solution `sol` (its status recorded): the shifted
        plan plus K (x_k - x_bar_{k|k-1}) while one lasts, then u = K x_k, clipped; a
        propagated nominal state re-initialises at the next solved step."""
        self._nominal_next = None
        assert point.tube is not None  # a tube controller's points have one (`_point`)
        K = point.tube.K
        feedback = float(np.clip(K[0] @ obs.x, -self.params.delta_max, self.params.delta_max))
        return self.solve_or_fall_back(sol, obs, feedback, Fallback.FEEDBACK, K, point.floored)


def make_tube_mpc(w_phys_file: str | Path | None = None, **options: object) -> TubeMPC:
    """Factory for the registry: W_phys from `w_phys_file` (default: the packaged file);
    other options are `TubeMPCConfig` fields (e.g. `statistic`, `lqr`)."""
    refuse_fixed(options, "w_phys_file", "bound")
    path = (default_w_phys_path() if w_phys_file is None
            else Path(check_path(w_phys_file, "w_phys_file")))
    return TubeMPC(TubeMPCConfig.from_options(bound=load_bound(path), **options))
