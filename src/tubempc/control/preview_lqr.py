"""Preview LQR (a peer): the unconstrained, infinite-horizon counterpart of the Std MPC.

Optimal preview control (Tomizuka 1976, J. Dyn. Sys. Meas. Control 98(3); for road vehicles
Sharp & Valtetsiotis 2001, Vehicle System Dynamics 35 suppl.): the nominal error model of
Eq. (5) augmented with the previous input and a shift register of the previewed curvature,
    z = [x; u_prev; rho_0 .. rho_{N-1}],  x+ = A_d x + B_d u + E_d rho_0,  u = u_prev + du,
    u_prev+ = u,  rho_i+ = rho_{i+1} (rho_N+ = 0: unknown beyond the preview),
and the Std MPC's stage cost y'Q_y y + R_u u^2 + R_du du^2 (Table I weights, scaled by the
rule of docs/method.md, "Peers"). The DARE gain du = -K z, scheduled on v_x (one design per
speed-grid point, cached), gives the feedback on x and the feedforward over the preview in one;
no constraints beyond the actuator's clip.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg

from tubempc.control.interface import Command, FromOptions, NominalTimes, Observation
from tubempc.control.lifting import TABLE_I, MPCWeights
from tubempc.errors import InvalidInputError, NumericalError, require
from tubempc.vehicle.nominal import N_X, NominalSettings
from tubempc.vehicle.params import VehicleParams, check_positive
from tubempc.vehicle.speed_grid import SPEED_GRID, grid_key, grid_speed

N_Y_WEIGHTED = 3  # y = [e_y, e_phi, v_y] (Eq. 17), the first three states


@dataclass(frozen=True, kw_only=True)
class PreviewLQRConfig(FromOptions):
    """The nominal model, the Std MPC's weights (`weights.Q0`, `R_u`, `R_du`) times `r_scale`
    on both input weights, and the preview length `horizon` [steps]."""

    nominal: NominalSettings = field(default_factory=NominalSettings)
    params: VehicleParams = field(default_factory=VehicleParams)
    weights: MPCWeights = TABLE_I  # Table I's horizon: the gains were decided at it
    r_scale: float = 0.1  # [-] on R_u and R_du (chosen on the tuning scenarios)
    horizon: int = 10  # [-] previewed curvature samples (the MPC's N_p)
    speed_grid: float = SPEED_GRID  # [m/s] designs are cached at speeds rounded to this

    def __post_init__(self) -> None:
        for name, kind in (("nominal", NominalSettings), ("params", VehicleParams),
                           ("weights", MPCWeights)):
            require(isinstance(getattr(self, name), kind), name,
                    f"must be {kind.__name__}, got {getattr(self, name)!r}")
        check_positive(self.r_scale, "r_scale")
        check_positive(self.speed_grid, "speed_grid")
        require(isinstance(self.horizon, int | np.integer) and not isinstance(self.horizon, bool)
                and self.horizon >= 1, "horizon",
                f"must be an integer >= 1, got {self.horizon!r}")


def augmented_system(A: np.ndarray, B: np.ndarray, E: np.ndarray, N: int
                     ) -> tuple[np.ndarray, np.ndarray]:
    """(A_z, B_z) of z = [x; u_prev; rho_0..rho_{N-1}] with input du (module docstring)."""
    n = N_X + 1 + N
    A_z = np.zeros((n, n))
    A_z[:N_X, :N_X] = A
    A_z[:N_X, N_X] = B[:, 0]
    A_z[:N_X, N_X + 1] = E[:, 0]
    A_z[N_X, N_X] = 1.0
    A_z[N_X + 1:n - 1, N_X + 2:] = np.eye(N - 1)  # the shift register
    B_z = np.zeros((n, 1))
    B_z[:N_X, 0] = B[:, 0]
    B_z[N_X, 0] = 1.0
    return A_z, B_z


def preview_gain(A: np.ndarray, B: np.ndarray, E: np.ndarray, weights: MPCWeights,
                 r_scale: float, N: int) -> np.ndarray:
    """K (1, 4 + 1 + N): du = -K z minimises sum y'Q_y y + R_u u^2 + R_du du^2 with
    u = u_prev + du (cross term S = R_u e_u, since R_u u^2 = R_u (u_prev + du)^2)."""
    A_z, B_z = augmented_system(A, B, E, N)
    n = A_z.shape[0]
    R_u, R_du = r_scale * weights.R_u, r_scale * weights.R_du
    Q = np.zeros((n, n))
    Q[:N_Y_WEIGHTED, :N_Y_WEIGHTED] = np.diag(weights.Q0)
    Q[N_X, N_X] = R_u
    S = np.zeros((n, 1))
    S[N_X, 0] = R_u
    R = np.array([[R_u + R_du]])
    P = scipy.linalg.solve_discrete_are(A_z, B_z, Q, R, s=S)
    K = np.linalg.solve(R + B_z.T @ P @ B_z, B_z.T @ P @ A_z + S.T)
    radius = max(abs(np.linalg.eigvals(A_z - B_z @ K)))
    if not radius < 1.0:
        raise NumericalError(f"preview LQR closed loop is not Schur stable (spectral radius "
                             f"{radius:.4f})")
    return K


class PreviewLQR(NominalTimes):
    """Gain-scheduled preview LQR on the nominal model (no constraints, no optimiser)."""

    name = "preview-lqr"

    def __init__(self, config: PreviewLQRConfig) -> None:
        self.config = config
        self.nominal, self.params, self.horizon = config.nominal, config.params, config.horizon
        self._gains: dict[int, np.ndarray] = {}

    def reset(self) -> None:
        """Nothing to forget (the designs stay cached: they depend on the speed only)."""

    def prepare(self, v_lo: float, v_hi: float) -> None:
        """Design the gains of every grid speed in `v_lo`..`v_hi` [m/s] before the loop."""
        grid = self.config.speed_grid
        for key in range(grid_key(v_lo, grid), grid_key(v_hi, grid) + 1):
            self.gain_at(key * grid)

    def gain_at(self, v_x: float) -> np.ndarray:
        """K (4 + 1 + horizon,) at the grid speed nearest v_x [m/s]."""
        key = grid_key(v_x, self.config.speed_grid)
        if key not in self._gains:
            m = self.nominal.model(grid_speed(v_x, self.config.speed_grid), self.params)
            self._gains[key] = preview_gain(m.A_d, m.B_d, m.E_d, self.config.weights,
                                            self.config.r_scale, self.horizon)[0]
        return self._gains[key]

    def step(self, obs: Observation) -> Command:
        """u = u_prev - K [x; u_prev; rho], clipped to the actuator's angle."""
        v_x, u_prev = float(obs.v_x), float(obs.u_prev)
        x, rho = np.asarray(obs.x, dtype=float), np.asarray(obs.rho, dtype=float)
        if not (math.isfinite(v_x + u_prev) and v_x > 0 and np.isfinite(x).all()
                and np.isfinite(rho).all() and x.shape == (N_X,)
                and rho.shape == (self.horizon,)):
            raise InvalidInputError(f"observation: x (4,), v_x > 0, u_prev and rho "
                                    f"({self.horizon},) must be finite, got x={obs.x!r}, "
                                    f"v_x={obs.v_x!r}")
        K = self.gain_at(v_x)
        u = u_prev - float(K[:N_X] @ x + K[N_X] * u_prev + K[N_X + 1:] @ rho)
        d = self.params.delta_max
        return Command(min(max(u, -d), d))


def make_preview_lqr(**options: object) -> PreviewLQR:
    """Factory for the registry: options are `PreviewLQRConfig` fields."""
    return PreviewLQR(PreviewLQRConfig.from_options(**options))
