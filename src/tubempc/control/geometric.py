"""Geometric path trackers, the field's everyday lateral controllers (peers, not the paper's).

Both read only the `Observation`: the path ahead is rebuilt in the vehicle (CG) frame from the
preview point's errors e_y,p, e_phi,p and the previewed curvature (`local_path`), so they run
on any plant the loop drives.

- `PurePursuit` (Coulter 1992, CMU-RI-TR-92-01; the form of Snider 2009, CMU-RI-TR-09-08,
  Sec. 2.2): the circle through the rear axle and the path point at the look-ahead distance
  L_d = clip(k_v v_x, L_min, L_max), kappa = 2 sin(alpha) / L_d, with understeer compensation
  delta = atan(L kappa) + K_us v_x^2 kappa (K_us the understeer gradient of the nominal axles).
- `Stanley` (Thrun et al. 2006, J. Field Robotics 23(9), Sec. 9.2; Hoffmann et al. 2007, ACC):
  delta = psi_e - atan(k e_fa / (k_soft + v_x)) + k_yaw (r_path - r), psi_e the path's heading
  minus the car's and e_fa the front axle's offset from the path (positive to the left),
  r_path = v_x kappa the path's yaw rate there;
  optionally (`feedforward`) plus the steady-state steering L kappa + K_us v_x^2 kappa.

Gains were chosen on the tuning scenarios by the rule in docs/method.md ("Peers").
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from tubempc.control.interface import Command, FromOptions, NominalTimes, Observation
from tubempc.errors import InvalidInputError, require
from tubempc.vehicle.nominal import NominalSettings, TrackingState
from tubempc.vehicle.params import VehicleParams, check_positive

PATH_STEP = 0.25  # [m] spacing of the rebuilt local path
BEHIND = 10.0  # [m] the local path also extends this far behind the preview point's projection


def local_path(obs: Observation, L_pre: float, ds: float) -> np.ndarray:
    """(n, 4) points [x, y, heading, curvature] of the path in the vehicle frame (x forward,
    y left, CG at the origin) from the preview point's projection Q back `BEHIND` m and
    forward over the previewed curvature (samples `ds` [m] apart, interpolated linearly,
    extrapolated linearly behind Q and held beyond the last).

    Q = P - e_y n: P = (L_pre, 0) the preview point, n = (sin e_phi, cos e_phi) the path's
    left normal (the path's heading is -e_phi in this frame). Each PATH_STEP advances the
    heading exactly and the position along the mid-step heading.
    """
    e_y, e_phi = float(obs.x[TrackingState.E_Y]), float(obs.x[TrackingState.E_PHI])
    rho = np.asarray(obs.rho, dtype=float)
    n_back = int(math.ceil(BEHIND / PATH_STEP))
    n_fwd = int(math.ceil(rho.size * ds / PATH_STEP)) + 1
    # curvature at each step's middle
    s_fwd = PATH_STEP * (np.arange(n_fwd) + 0.5)
    k_fwd = np.interp(s_fwd, ds * np.arange(rho.size), rho)
    slope = (rho[1] - rho[0]) / ds if rho.size > 1 else 0.0
    k_back = rho[0] - slope * PATH_STEP * (np.arange(n_back) + 0.5)
    q = np.array([L_pre - e_y * math.sin(e_phi), -e_y * math.cos(e_phi)])
    fwd = _integrate(q, -e_phi, k_fwd, PATH_STEP)
    back = _integrate(q, -e_phi, k_back, -PATH_STEP)[::-1]
    return np.vstack((back[:-1], fwd))


def _integrate(q: np.ndarray, heading: float, kappa: np.ndarray, h: float) -> np.ndarray:
    """Points from q along steps of signed length h with curvature kappa (first row: q)."""
    theta = heading + np.concatenate(([0.0], np.cumsum(kappa * h)))
    mid = 0.5 * (theta[:-1] + theta[1:])
    x = q[0] + np.concatenate(([0.0], np.cumsum(h * np.cos(mid))))
    y = q[1] + np.concatenate(([0.0], np.cumsum(h * np.sin(mid))))
    return np.column_stack((x, y, theta, np.concatenate((kappa[:1], kappa))))


def understeer_gradient(params: VehicleParams) -> float:
    """K_us [rad / (m/s^2)] of the nominal axles: delta_ss = L kappa + K_us a_y (Table I)."""
    L = params.wheelbase
    return params.m / L * (params.l_r / -params.C_f - params.l_f / -params.C_r)


@dataclass(frozen=True, kw_only=True)
class GeometricConfig(FromOptions):
    """What both trackers share: the nominal settings the loop measures with (Ts, t_pre), the
    vehicle they steer (wheelbase, K_us, steering limit) and the preview they read [steps]."""

    nominal: NominalSettings = field(default_factory=NominalSettings)
    params: VehicleParams = field(default_factory=VehicleParams)
    horizon: int = 40  # [-] curvature samples read (2 s of path at Ts = 0.05 s)

    def __post_init__(self) -> None:
        require(isinstance(self.nominal, NominalSettings), "nominal",
                f"must be NominalSettings, got {self.nominal!r}")
        require(isinstance(self.params, VehicleParams), "params",
                f"must be VehicleParams, got {self.params!r}")
        require(isinstance(self.horizon, int | np.integer) and not isinstance(self.horizon, bool)
                and self.horizon >= 1, "horizon", f"must be an integer >= 1, got "
                f"{self.horizon!r}")


@dataclass(frozen=True, kw_only=True)
class PurePursuitConfig(GeometricConfig):
    """Look-ahead L_d = clip(k_v v_x, L_min, L_max); `understeer` adds K_us v_x^2 kappa."""

    k_v: float = 0.5  # [s] look-ahead time (chosen on the tuning scenarios)
    L_min: float = 10.0  # [m] shortest look-ahead (chosen on the tuning scenarios)
    L_max: float = 60.0  # [m] longest look-ahead
    understeer: bool = True

    def __post_init__(self) -> None:
        super().__post_init__()
        for name in ("k_v", "L_min", "L_max"):
            check_positive(getattr(self, name), name)
        require(self.L_min <= self.L_max, "L_min", f"must not exceed L_max = {self.L_max}")
        require(isinstance(self.understeer, bool), "understeer", "must be true or false")


@dataclass(frozen=True, kw_only=True)
class StanleyConfig(GeometricConfig):
    """delta = psi_e - atan(k e_fa / (k_soft + v_x)) + k_yaw (r_path - r) [+ feedforward]."""

    k: float = 4.0  # [1/s] cross-track gain (chosen on the tuning scenarios)
    k_soft: float = 1.0  # [m/s] softening at low speed (Thrun et al. 2006)
    k_yaw: float = 0.0  # [s] yaw-rate damping (chosen on the tuning scenarios)
    feedforward: bool = True  # add the steady-state steering L kappa + K_us v_x^2 kappa

    def __post_init__(self) -> None:
        super().__post_init__()
        check_positive(self.k, "k")
        check_positive(self.k_soft, "k_soft")
        require(isinstance(self.k_yaw, int | float) and math.isfinite(self.k_yaw)
                and self.k_yaw >= 0, "k_yaw", f"must be a finite non-negative number, got "
                f"{self.k_yaw!r}")
        require(isinstance(self.feedforward, bool), "feedforward", "must be true or false")


class _Geometric(NominalTimes):
    """What both trackers share: a law of the local path with no memory."""

    name: str

    def __init__(self, config: GeometricConfig) -> None:
        self.config = config
        self.nominal, self.params, self.horizon = config.nominal, config.params, config.horizon
        self._k_us = understeer_gradient(config.params)

    def reset(self) -> None:
        """Nothing to forget: the law has no memory."""

    def _path(self, obs: Observation) -> np.ndarray:
        v_x = float(obs.v_x)
        x, rho = np.asarray(obs.x, dtype=float), np.asarray(obs.rho, dtype=float)
        if not (math.isfinite(v_x) and v_x > 0 and x.shape == (TrackingState.R + 1,)
                and rho.ndim == 1 and rho.size >= 1 and np.isfinite(x).all()
                and np.isfinite(rho).all()):
            raise InvalidInputError(f"observation: x (4,), v_x > 0 and rho (n >= 1,) must be "
                                    f"finite, got x={obs.x!r}, v_x={obs.v_x!r}")
        return local_path(obs, self.nominal.t_pre * v_x, v_x * self.nominal.Ts)

    def _steady(self, kappa: float, v_x: float) -> float:
        """Steady-state road-wheel angle [rad] on curvature kappa at v_x: L k + K_us v^2 k."""
        return math.atan(self.params.wheelbase * kappa) + self._k_us * v_x * v_x * kappa

    def _command(self, delta: float) -> Command:
        d = self.params.delta_max
        return Command(min(max(delta, -d), d))


class PurePursuit(_Geometric):
    """Pure pursuit with a speed-scheduled look-ahead and understeer compensation."""

    name = "pure-pursuit"
    config: PurePursuitConfig  # (the factory passes one)

    def step(self, obs: Observation) -> Command:
        """Steer onto the circle through the rear axle and the look-ahead point."""
        cfg = self.config
        pts = self._path(obs)
        v_x = float(obs.v_x)
        L_d = min(max(cfg.k_v * v_x, cfg.L_min), cfg.L_max)
        dx, dy = pts[:, 0] + self.params.l_r, pts[:, 1]  # from the rear axle
        dist = np.hypot(dx, dy)
        j0 = int(np.argmin(dist))
        ahead = np.nonzero(dist[j0:] >= L_d)[0]
        j = j0 + int(ahead[0]) if ahead.size else dist.size - 1
        if 0 < j and dist[j] > L_d and dist[j - 1] < L_d:  # interpolate onto the circle L_d
            t = (L_d - dist[j - 1]) / (dist[j] - dist[j - 1])
            tx, ty = dx[j - 1] + t * (dx[j] - dx[j - 1]), dy[j - 1] + t * (dy[j] - dy[j - 1])
        else:
            tx, ty = dx[j], dy[j]
        alpha = math.atan2(ty, tx)
        kappa = 2.0 * math.sin(alpha) / max(math.hypot(tx, ty), 1e-6)
        delta = math.atan(self.params.wheelbase * kappa)
        if cfg.understeer:
            delta += self._k_us * v_x * v_x * kappa
        return self._command(delta)


class Stanley(_Geometric):
    """The Stanley front-axle law with yaw-rate damping and optional feedforward."""

    name = "stanley"
    config: StanleyConfig  # (the factory passes one)

    def step(self, obs: Observation) -> Command:
        """Align with the path at the front axle and steer out its cross-track error."""
        cfg = self.config
        pts = self._path(obs)
        v_x = float(obs.v_x)
        dx, dy = pts[:, 0] - self.params.l_f, pts[:, 1]  # from the front axle
        j = int(np.argmin(np.hypot(dx, dy)))
        heading, kappa = float(pts[j, 2]), float(pts[j, 3])
        # signed cross-track error of the front axle: positive when it is left of the path
        e_fa = float(dx[j] * math.sin(heading) - dy[j] * math.cos(heading))
        delta = heading - math.atan(cfg.k * e_fa / (cfg.k_soft + v_x))
        delta += cfg.k_yaw * (v_x * kappa - float(obs.x[TrackingState.R]))
        if cfg.feedforward:
            delta += self._steady(kappa, v_x)
        return self._command(delta)


def make_pure_pursuit(**options: object) -> PurePursuit:
    """Factory for the registry: options are `PurePursuitConfig` fields."""
    return PurePursuit(PurePursuitConfig.from_options(**options))


def make_stanley(**options: object) -> Stanley:
    """Factory for the registry: options are `StanleyConfig` fields."""
    return Stanley(StanleyConfig.from_options(**options))
