"""The lifted prediction over the horizon (Eq. 15-17) and the condensed cost over the input
increments (Eq. 14a, 18-19).

Prediction (Eq. 10, 15): x_{i+1} = A_d x_i + B_d u_i + w_i + E_d rho_i, i = 0..N_p-1, with the
residual sequence W = [w_0..w_{N_p-1}] and the previewed curvature Rho fixed before the solve.
Inputs U = Gamma dU + 1 u_prev; with N_c < N_p the last input is held. Stacked:
X = [x_1..x_{N_p}] = Acal x0 + Bcal U + Bw W + Ecal Rho, outputs Y = Cy X (y = C_d x, Eq. 17).

Cost (Eq. 14a): sum_{i <= N_q} y_i' Q0 y_i + R_u u_j^2 + R_du du_j^2 = 1/2 dU' H dU + f' dU
+ const, with H of Eq. (19a) and f of Eq. (19b) affine in the step's dynamic parameters
p = [x0, u_prev, W, Rho]: f = G p (`CondensedCost.gradient`); N_q = N_p unless the weights
say otherwise (`MPCWeights.N_q`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg

from tubempc.errors import require
from tubempc.vehicle.nominal import N_U, N_X, TrackingState

OUTPUT_STATES = (TrackingState.E_Y, TrackingState.E_PHI, TrackingState.V_Y)  # y = C_d x
C_D = np.eye(N_X)[list(OUTPUT_STATES)]  # (3, 4) output selection, Eq. (17)
C_D.setflags(write=False)
N_Y = len(OUTPUT_STATES)
NO_FEEDFORWARD = (0.0, 0.0, 0.0)  # (g_u, g_ephi, g_vy): the paper's zero references


def _check_horizons(N_p: int, N_c: int) -> None:
    for name, value in (("N_p", N_p), ("N_c", N_c)):
        require(isinstance(value, int | np.integer) and not isinstance(value, bool) and value >= 1,
                name, f"must be a positive integer, got {value!r}")
    require(N_c <= N_p, "N_c", f"must not exceed N_p = {N_p}, got {N_c}")


@dataclass(frozen=True)
class MPCWeights:
    """Cost weights of Eq. (14a) (Table I's) and the horizons: 20 steps, the Std MPC's, the
    Tube-MPC's and the Tube-DNN-MPC's since round 5 of the design rule (docs/method.md,
    "Round 5, the preview kinematics with the horizon"); Table I's 10 steps are `TABLE_I`."""

    Q0: tuple[float, ...] = (50.0, 50.0, 1.0)  # [-] on y = [e_y, e_phi, v_y], Q_y = I (x) Q0
    R_u: float = 1200.0  # [-] on the steering angle u, R = R_u I_{N_c}
    R_du: float = 20.0  # [-] on the increment du, R_Delta = R_du I_{N_c}
    N_p: int = 20  # [-] prediction horizon (steps); Table I: 10
    N_c: int = 20  # [-] control horizon (steps), N_c <= N_p; the last input is held after it
    N_q: int | None = None  # [-] outputs weighed by Q0: y_1..y_{N_q} (None: N_p); the steps
    # beyond only constrain (a constraint horizon longer than the cost's), N_q <= N_p

    def __post_init__(self) -> None:
        require(len(self.Q0) == N_Y, "Q0", f"must have {N_Y} entries, got {self.Q0!r}")
        object.__setattr__(self, "Q0", tuple(float(q) for q in self.Q0))
        for q in self.Q0:
            require(math.isfinite(q) and q > 0, "Q0", f"entries must be positive, got {self.Q0}")
        require(isinstance(self.R_u, int | float) and math.isfinite(self.R_u) and self.R_u >= 0,
                "R_u", f"must be a finite non-negative number, got {self.R_u!r}")
        require(isinstance(self.R_du, int | float) and math.isfinite(self.R_du) and self.R_du > 0,
                "R_du", f"must be a finite positive number (keeps H positive definite), "
                f"got {self.R_du!r}")
        _check_horizons(self.N_p, self.N_c)
        if self.N_q is not None:
            require(isinstance(self.N_q, int | np.integer) and not isinstance(self.N_q, bool)
                    and 1 <= self.N_q <= self.N_p, "N_q",
                    f"must be a positive integer not above N_p = {self.N_p}, got {self.N_q!r}")

    @property
    def cost_horizon(self) -> int:
        """N_q [-]: the outputs y_1..y_{N_q} carry the tracking cost."""
        return self.N_p if self.N_q is None else int(self.N_q)


TABLE_I = MPCWeights(N_p=10, N_c=10)  # Table I's horizon too: the peers' default (their gains
# were decided at it), `std-paper`'s and `build_condensed_qp`'s


@dataclass(frozen=True, eq=False)
class Lifted:
    """Stacked prediction matrices of Eq. (15)-(17); arrays are read-only.

    X = [x_1..x_{N_p}] (N_p*4,) = Acal x0 + Bcal U + Bw W + Ecal Rho, Y = Cy X,
    U = Gamma dU + 1 u_prev.
    """

    N_p: int
    N_c: int
    Acal: np.ndarray  # (N_p*4, 4) Eq. (15)
    Bcal: np.ndarray  # (N_p*4, N_c) Eq. (15), input blocking after N_c
    Bw: np.ndarray  # (N_p*4, N_p*4) Eq. (16)
    Ecal: np.ndarray  # (N_p*4, N_p) = Bw (I (x) E_d), curvature
    Gamma: np.ndarray  # (N_c, N_c) lower-triangular ones
    Cy: np.ndarray  # (N_p*3, N_p*4) = I (x) C_d, Eq. (17)
    Ay: np.ndarray  # (N_p*3, 4) = Cy Acal
    By: np.ndarray  # (N_p*3, N_c) = Cy Bcal
    Bwy: np.ndarray  # (N_p*3, N_p*4) = Cy Bw
    Ey: np.ndarray  # (N_p*3, N_p) = Cy Ecal


def lifted_matrices(A_d: np.ndarray, B_d: np.ndarray, E_d: np.ndarray, N_p: int,
                    N_c: int) -> Lifted:
    """Lift x_{i+1} = A_d x_i + B_d u_i + w_i + E_d rho_i over N_p steps, Eq. (15)-(17)."""
    A_d, B_d, E_d = _model_arrays(A_d, B_d, E_d)
    _check_horizons(N_p, N_c)
    powers = [np.eye(N_X)]
    for _ in range(N_p):
        powers.append(A_d @ powers[-1])
    Bw = np.zeros((N_p * N_X, N_p * N_X))
    for i in range(N_p):
        for j in range(i + 1):
            Bw[i * N_X:(i + 1) * N_X, j * N_X:(j + 1) * N_X] = powers[i - j]  # Eq. (16)
    Acal = np.vstack(powers[1:])
    hold = np.zeros((N_p, N_c))  # per-step input u_i = U[min(i, N_c - 1)]
    hold[np.arange(N_p), np.minimum(np.arange(N_p), N_c - 1)] = 1.0
    Bcal = Bw @ np.kron(np.eye(N_p), B_d) @ hold
    Ecal = Bw @ np.kron(np.eye(N_p), E_d)
    return _stacked(N_p, N_c, Acal, Bcal, Bw, Ecal)


def _stacked(N_p: int, N_c: int, Acal: np.ndarray, Bcal: np.ndarray, Bw: np.ndarray,
             Ecal: np.ndarray) -> Lifted:
    """The `Lifted` of the state maps, with Gamma and the output maps of Eq. (17)."""
    Gamma = np.tril(np.ones((N_c, N_c)))
    Cy = np.kron(np.eye(N_p), C_D)
    arrays = [Acal, Bcal, Bw, Ecal, Gamma, Cy, Cy @ Acal, Cy @ Bcal, Cy @ Bw, Cy @ Ecal]
    for a in arrays:
        a.setflags(write=False)
    return Lifted(N_p, N_c, *arrays)


def free_response(lifted: Lifted) -> np.ndarray:
    """X at dU = 0 (Eq. 15) as a map of p = [x0, u_prev, W, Rho], (N_p*4, 5 + 5 N_p)."""
    ones = np.ones((lifted.N_c, N_U))
    return np.hstack((lifted.Acal, lifted.Bcal @ ones, lifted.Bw, lifted.Ecal))


@dataclass(frozen=True, eq=False)
class CondensedCost:
    """The cost (Eq. 14a) over dU: 1/2 dU' H dU + f' dU with f = gradient @ p,
    p = [x0, u_prev, W, Rho]; arrays are read-only."""

    H: np.ndarray  # (N_c, N_c) Eq. (19a), symmetric positive definite
    gradient: np.ndarray  # (N_c, 5 + 5 N_p) Eq. (19b) as a map of p


def condensed_cost(lifted: Lifted, weights: MPCWeights,
                   feedforward: tuple[float, float, float] = NO_FEEDFORWARD) -> CondensedCost:
    """H and f of Eq. (19) for the prediction `lifted`; `feedforward` = (g_u, g_ephi, g_vy)
    (`steady_state_gains`) penalises u_j - g_u rho_j, e_phi,i+1 - g_ephi rho_i and
    v_y,i+1 - g_vy rho_i instead of u, e_phi and v_y (beyond the paper)."""
    N_p, N_c = lifted.N_p, lifted.N_c
    weighed = (np.arange(N_p) < min(weights.cost_horizon, N_p)).astype(np.float64)
    Qy = np.kron(np.diag(weighed), np.diag(weights.Q0))  # Q_y = I (x) Q0 on y_1..y_{N_q}
    R = weights.R_u * np.eye(N_c)
    BQ = lifted.By.T @ Qy
    M = BQ @ lifted.By + R  # B_y' Q_y B_y + R
    H = 2.0 * (lifted.Gamma.T @ M @ lifted.Gamma + weights.R_du * np.eye(N_c))  # Eq. (19a)
    H = 0.5 * (H + H.T)
    ones = np.ones((N_c, N_U))
    Y_ref, U_ref = _reference_maps(N_p, N_c, *feedforward)  # references = (Y_ref, U_ref) @ Rho
    # Columns of p = [x0, u_prev, W, Rho]; Rho enters like W through Ey.
    gradient = 2.0 * lifted.Gamma.T @ np.hstack((BQ @ lifted.Ay, M @ ones, BQ @ lifted.Bwy,
                                                 BQ @ (lifted.Ey - Y_ref) - R @ U_ref))  # (19b)
    for a in (H, gradient):
        a.setflags(write=False)
    return CondensedCost(H, gradient)


def slack_hessian(H: np.ndarray, slack_quadratic: float, n_c: int) -> np.ndarray:
    """The Hessian of z = [dU, s]: blockdiag(H, slack_quadratic I_{n_c}), C-contiguous and
    writable (DAQP's and quadprog's memoryviews refuse read-only buffers)."""
    return np.ascontiguousarray(scipy.linalg.block_diag(H, slack_quadratic * np.eye(n_c)))


def steady_state_gains(A_d: np.ndarray, B_d: np.ndarray, E_d: np.ndarray
                       ) -> tuple[float, float, float]:
    """(g_u [rad m], g_ephi [rad m], g_vy [m^2/s]): the steering, heading error and lateral
    velocity that hold the nominal model in equilibrium with e_y = 0 on a constant curvature
    rho, per unit rho: the solution of (A_d - I) x + B_d u + E_d rho = 0, x = [0, e_phi, v_y, r].
    """
    M = np.hstack(((A_d - np.eye(N_X))[:, 1:], B_d))  # unknowns [e_phi, v_y, r, u]
    z = np.linalg.solve(M, -E_d[:, 0])
    return float(z[3]), float(z[0]), float(z[1])


def _reference_maps(N_p: int, N_c: int, g_u: float, g_ephi: float, g_vy: float
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Y_ref (N_p 3, N_p): [e_y, e_phi, v_y] of x_{i+1} -> [0, g_ephi, g_vy] rho_i;
    U_ref (N_c, N_p): u_j -> g_u rho_j."""
    Y_ref = np.zeros((N_p * N_Y, N_p))
    steps = np.arange(N_p)
    Y_ref[steps * N_Y + OUTPUT_STATES.index(TrackingState.E_PHI), steps] = g_ephi
    Y_ref[steps * N_Y + OUTPUT_STATES.index(TrackingState.V_Y), steps] = g_vy
    U_ref = np.zeros((N_c, N_p))
    U_ref[np.arange(N_c), np.arange(N_c)] = g_u
    return Y_ref, U_ref


def _model_arrays(A_d: np.ndarray, B_d: np.ndarray,
                  E_d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    out = []
    for name, a, shape in (("A_d", A_d, (N_X, N_X)), ("B_d", B_d, (N_X, N_U)),
                           ("E_d", E_d, (N_X, 1))):
        a = np.asarray(a, dtype=np.float64)
        require(a.shape == shape, name, f"must have shape {shape}, got {a.shape}")
        require(bool(np.isfinite(a).all()), name, "must be finite")
        out.append(a)
    return out[0], out[1], out[2]
