"""The machinery the condensed-QP controllers share: configuration, the per-speed QP cache, the
step's bounds and the fallbacks when the QP is not solved."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from tubempc.control.condensed import CondensedQP, MPCSolution, build_condensed_qp
from tubempc.control.constraint_rows import QPBounds
from tubempc.control.interface import (
    Command,
    Diagnostics,
    Fallback,
    FromOptions,
    NominalTimes,
    Observation,
)
from tubempc.control.lifting import MPCWeights
from tubempc.control.qp import SOLVERS, QPStatus
from tubempc.errors import InvalidInputError, require
from tubempc.vehicle.nominal import N_X, NominalSettings, TrackingState
from tubempc.vehicle.params import GRAVITY, VehicleParams, check_positive
from tubempc.vehicle.speed_grid import SPEED_GRID, grid_key

if TYPE_CHECKING:
    from tubempc.control.tube import Tube

CONSTRAINED_STATES = (TrackingState.E_Y, TrackingState.R)
YAW_RATE_SCALE = 0.1  # [rad/s] slack normalisation of the yaw-rate bound
MU_FLOOR = 0.05  # [-] lowest mu a yaw-rate bound is taken at


@dataclass(frozen=True)
class ConstraintSet:
    """The (untightened) state constraints; violations of the plant are counted against them."""

    corridor: float = 0.5  # [m] |e_y,p| bound at the preview point (docs/method.md)
    yaw_rate_factor: float = 1.0  # [-] |r| <= factor mu g / v_x (steady-state friction limit)

    def __post_init__(self) -> None:
        check_positive(self.corridor, "corridor")
        check_positive(self.yaw_rate_factor, "yaw_rate_factor")

    def yaw_rate_bound(self, mu: float, v_x: float) -> float:
        """|r| bound [rad/s] at friction `mu` and speed `v_x` [m/s]."""
        return self.yaw_rate_factor * mu * GRAVITY / v_x


@dataclass(frozen=True)
class MPCConfig(FromOptions):
    """Everything a condensed-QP controller is built from; defaults are Table I and ours."""

    weights: MPCWeights = field(default_factory=MPCWeights)
    constraints: ConstraintSet = field(default_factory=ConstraintSet)
    nominal: NominalSettings = field(default_factory=NominalSettings)
    params: VehicleParams = field(default_factory=VehicleParams)
    speed_grid: float = SPEED_GRID  # [m/s] QPs are built and cached at speeds rounded to this
    slack_linear: float = 1e4  # exact-penalty weight per unit of normalised violation
    slack_quadratic: float = 1e2
    solver: str = "daqp"
    feedforward: bool = False  # beyond the paper: u, e_phi, v_y relative to the steady state
    mu_margin_sigmas: float = 0.0  # [-] the yaw-rate bound at mu - k sigma when the
    # observation's mu is uncertain (an estimate, `Observation.mu_sigma`); 0: at mu

    def __post_init__(self) -> None:
        for name, kind in (("weights", MPCWeights), ("constraints", ConstraintSet),
                           ("nominal", NominalSettings), ("params", VehicleParams)):
            value = getattr(self, name)
            require(isinstance(value, kind), name,
                    f"must be a {kind.__name__}, got {type(value).__name__}")
        check_positive(self.speed_grid, "speed_grid")
        require(isinstance(self.feedforward, bool), "feedforward",
                f"must be true or false, got {self.feedforward!r}")
        require(self.solver in SOLVERS, "solver", f"must be one of {SOLVERS}, got {self.solver!r}")
        require(isinstance(self.mu_margin_sigmas, int | float)
                and not isinstance(self.mu_margin_sigmas, bool)
                and 0.0 <= self.mu_margin_sigmas < 10.0, "mu_margin_sigmas",
                f"must be a number in [0, 10), got {self.mu_margin_sigmas!r}")

    def bounded_mu(self, obs: Observation) -> float:
        """The mu [-] the yaw-rate bound is taken at: mu - k sigma, floored at MU_FLOOR."""
        return max(obs.mu - self.mu_margin_sigmas * obs.mu_sigma, MU_FLOOR)


@dataclass(frozen=True, eq=False)
class SpeedPoint:
    """What a condensed-QP controller precomputes for one grid speed; arrays are read-only."""

    qp: CondensedQP
    u_lo: np.ndarray  # (N_c,) [rad] steering bounds (tightened for a tube controller)
    u_hi: np.ndarray  # (N_c,) [rad]
    du_max: np.ndarray  # (N_c,) [rad] increment bound per step
    state_margin: np.ndarray  # (N_p, n_c) taken off the state bounds (zero without a tube)
    floored: bool  # an input or increment bound is held at the authority floor
    tube: Tube | None = None


class CondensedMPC(NominalTimes):
    """Shared machinery of the condensed-QP controllers: QP cache per speed, bounds, fallbacks."""

    name = "condensed"

    def __init__(self, config: MPCConfig) -> None:
        self.config = config
        self.nominal = config.nominal
        self.params = config.params
        self._points: dict[int, SpeedPoint] = {}
        self._plan: MPCSolution | None = None
        self._plan_age = 0

    @property
    def horizon(self) -> int:
        """N_p: the curvature samples each observation carries."""
        return self.config.weights.N_p

    if TYPE_CHECKING:  # each controller (a subclass) has its own
        def step(self, obs: Observation) -> Command: ...

    def reset(self) -> None:
        """Forget the previous plan."""
        self._plan, self._plan_age = None, 0

    def prepare(self, v_lo: float, v_hi: float) -> None:
        """Build the speed points from `v_lo` to `v_hi` [m/s] now rather than in a step, and
        run one step (then `reset`) so that the compiled kernels are loaded before the first
        real one (the first call of a numba function loads or compiles it: 0.1-3 s)."""
        grid = self.config.speed_grid
        for key in range(grid_key(v_lo, grid), grid_key(v_hi, grid) + 1):
            self._point(key)
        self.step(Observation(np.zeros(4), 0.5 * (v_lo + v_hi), 1.0,
                              np.zeros(self.horizon), 0.0, 0.0))
        self.reset()

    def point_at(self, v_x: float) -> SpeedPoint:
        """The precomputed QP and bounds at `v_x` [m/s] rounded to the speed grid."""
        if not (math.isfinite(v_x) and v_x > 0.0):
            raise InvalidInputError(f"v_x: must be finite and positive, got {v_x!r}")
        key = grid_key(v_x, self.config.speed_grid)
        point = self._points.get(key)
        return self._point(key) if point is None else point

    def qp_at(self, v_x: float) -> CondensedQP:
        """The condensed QP of the nominal model at `v_x` rounded to the speed grid."""
        return self.point_at(v_x).qp

    def _point(self, key: int) -> SpeedPoint:
        point = self._points.get(key)
        if point is None:  # built at the grid speed of `key` (`grid_speed`)
            point = self._points[key] = self._build_point(key * self.config.speed_grid)
        return point

    def _build_qp(self, v_x: float) -> CondensedQP:
        model = self.nominal.model(v_x, self.params)
        return build_condensed_qp(model.A_d, model.B_d, model.E_d, self.config.weights,
                                  CONSTRAINED_STATES, self.config.slack_linear,
                                  self.config.slack_quadratic,
                                  (self.config.constraints.corridor, YAW_RATE_SCALE),
                                  self.config.feedforward)

    def _build_point(self, v_x: float) -> SpeedPoint:
        """The untightened point (Std MPC); the tube controllers override this."""
        w, p = self.config.weights, self.params
        u_hi = _read_only(np.full(w.N_c, p.delta_max))
        du_max = _read_only(np.full(w.N_c, p.delta_rate_max * self.nominal.Ts))
        margin = _read_only(np.zeros((w.N_p, len(CONSTRAINED_STATES))))
        return SpeedPoint(self._build_qp(v_x), _read_only(-u_hi), u_hi, du_max, margin, False)

    def bounds(self, obs: Observation, point: SpeedPoint) -> QPBounds:
        """The step's bounds at `point` (the corridor and the yaw-rate bound at `bounded_mu`,
        `obs.v_x`, less the point's state margin): the hot path of `nominal_bounds` /
        `TubeMPC.tightened_bounds` (tested equal)."""
        c = self.config.constraints
        y_hi = (np.array((c.corridor, c.yaw_rate_bound(self.config.bounded_mu(obs), obs.v_x)))
                - point.state_margin)
        np.maximum(y_hi, 0.0, out=y_hi)  # an exhausted corridor becomes the point 0
        return QPBounds(point.u_lo, point.u_hi, -y_hi, y_hi, point.du_max, point.floored)

    def nominal_bounds(self, obs: Observation) -> QPBounds:
        """The untightened bounds: |u| <= delta_max, |du| <= delta_rate_max Ts, the corridor
        and the yaw-rate bound at `obs`."""
        w, p, c = self.config.weights, self.params, self.config.constraints
        u_hi = np.full(w.N_c, p.delta_max)
        y_hi = np.empty((w.N_p, len(CONSTRAINED_STATES)))
        y_hi[:, 0] = c.corridor
        y_hi[:, 1] = c.yaw_rate_bound(self.config.bounded_mu(obs), obs.v_x)
        du_max = np.full(w.N_c, p.delta_rate_max * self.nominal.Ts)
        return QPBounds(-u_hi, u_hi, -y_hi, y_hi, du_max)

    def solve_or_fall_back(self, sol: MPCSolution, obs: Observation, fallback_feedback: float,
                           no_plan: Fallback, K: np.ndarray | None = None,
                           floored: bool = False) -> Command:
        """The first planned input if the QP was solved; else the shifted previous plan while
        one lasts (plus K (x_k - x_bar_{k|k-1}) when an ancillary gain K (1, 4) is given), else
        `fallback_feedback`; every fallback is recorded in the diagnostics."""
        slack = max(sol.slack.tolist(), default=0.0)  # tolist: cheaper than ndarray.max here
        if sol.status == QPStatus.SOLVED:
            self._plan, self._plan_age = sol, 0
            steering, fallback, x_pred = float(sol.u[0]), Fallback.NONE, sol.x_pred
            u_plan = sol.u
        elif self._plan is not None and self._plan_age + 1 < self._plan.u.size:
            self._plan_age += 1
            plan, age = self._plan, self._plan_age
            steering = float(plan.u[age])
            if K is not None:  # the candidate of the robust argument (Chisci et al. 2001)
                steering += float(K[0] @ (obs.x - plan.x_pred[age]))
            delta_max = self.params.delta_max
            steering = min(max(steering, -delta_max), delta_max)
            x_pred = np.full_like(plan.x_pred, np.nan)  # the plan's prediction from now on
            x_pred[:plan.x_pred.shape[0] - age] = plan.x_pred[age:]
            u_plan = np.full_like(plan.u, np.nan)
            u_plan[:plan.u.size - age] = plan.u[age:]
            fallback, slack = Fallback.SHIFTED_PLAN, math.nan
        else:
            self._plan = None
            steering, fallback, x_pred, slack = fallback_feedback, no_plan, sol.x_pred, math.nan
            u_plan = sol.u
        diag = Diagnostics(sol.solve_time_s, sol.status, sol.iterations,
                           int(np.count_nonzero(sol.active)),
                           slack, fallback, x_pred, floored, u_plan)
        return Command(steering, diag)


def check_observation(obs: Observation, horizon: int) -> None:
    """Refuse, naming the field, an observation whose x (4,), v_x, mu, mu_sigma, rho (horizon,)
    or u_prev is misshapen or not finite (NaN or inf); cheap when it is valid (once per
    step)."""
    x = np.asarray(obs.x, dtype=np.float64)
    rho = np.asarray(obs.rho, dtype=np.float64)
    if x.shape != (N_X,) or rho.shape != (horizon,):
        raise InvalidInputError(f"observation: x must have shape ({N_X},) and rho "
                                f"({horizon},), got {x.shape} and {rho.shape}")
    if math.isfinite(float(x @ x) + float(rho @ rho) + obs.v_x + obs.mu + obs.mu_sigma
                     + obs.u_prev):
        return
    for name, value in (("x", x), ("v_x", obs.v_x), ("mu", obs.mu), ("mu_sigma", obs.mu_sigma),
                        ("rho", rho), ("u_prev", obs.u_prev)):
        if not np.isfinite(value).all():
            raise InvalidInputError(f"observation: {name} must be finite (no NaN or inf)")


def _read_only(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a
