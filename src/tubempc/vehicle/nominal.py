"""Nominal speed-varying linear single-track model with preview-point errors (Eq. 1-5).

State x = [e_y,p, e_phi,p, v_y, r] (m, rad, m/s, rad/s), input u = delta_f (rad), and the
previewed path curvature rho (1/m) as a known measured disturbance:
    x' = A_c(v_x) x + B_c u + E_c(v_x) rho,   x_{k+1} = A_d x_k + B_d u_k + E_d rho_k.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from enum import IntEnum
from typing import Literal

import numpy as np
import scipy.linalg

from tubempc.errors import require
from tubempc.vehicle.params import VehicleParams, check_positive

PreviewKinematics = Literal["paper", "rigid-body"]
PREVIEW_KINEMATICS: tuple[PreviewKinematics, ...] = ("paper", "rigid-body")
DEFAULT_KINEMATICS: PreviewKinematics = "rigid-body"  # the default since round 5 of the design
# rule (docs/method.md): "paper" (Eq. 2a as printed) misses the L_pre r term of the measured
# preview error, which over the 1-s horizon is larger than the corridor
SPEED_KEY_DECIMALS = 6  # speeds equal to 1e-6 m/s share one cached model


class TrackingState(IntEnum):
    """Indices of the tracking state x."""

    E_Y = 0  # [m] lateral error of the preview point
    E_PHI = 1  # [rad] heading error at the preview point
    V_Y = 2  # [m/s] lateral velocity of the CG (body frame)
    R = 3  # [rad/s] yaw rate


N_X = 4  # state dimension
N_U = 1  # input dimension


@dataclass(frozen=True)
class NominalModel:
    """Continuous and zero-order-hold matrices at one speed; arrays are read-only."""

    v_x: float  # [m/s] speed the model was built at
    Ts: float  # [s] sample time of the discrete matrices
    t_pre: float  # [s] preview time (only enters with rigid-body kinematics)
    preview_kinematics: PreviewKinematics
    A_c: np.ndarray  # (4, 4) Eq. (3)
    B_c: np.ndarray  # (4, 1) Eq. (4)
    E_c: np.ndarray  # (4, 1) curvature column, Eq. (2b)
    A_d: np.ndarray  # (4, 4) Eq. (5)
    B_d: np.ndarray  # (4, 1)
    E_d: np.ndarray  # (4, 1)


def continuous_matrices(v_x: float, params: VehicleParams, t_pre: float,
                        preview_kinematics: PreviewKinematics
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A_c(v_x), B_c, E_c(v_x) of Eq. (2)-(4); `rigid-body` adds L_pre r = t_pre v_x r to e_y'."""
    p = params
    m, Iz, lf, lr, Cf, Cr = p.m, p.I_z, p.l_f, p.l_r, p.C_f, p.C_r
    A = np.array([
        [0.0, v_x, 1.0, 0.0],
        [0.0, 0.0, 0.0, 1.0],
        [0.0, 0.0, (Cf + Cr) / (m * v_x), (Cf * lf - Cr * lr) / (m * v_x) - v_x],
        [0.0, 0.0, (Cf * lf - Cr * lr) / (Iz * v_x), (Cf * lf**2 + Cr * lr**2) / (Iz * v_x)],
    ])
    if preview_kinematics == "rigid-body":
        A[TrackingState.E_Y, TrackingState.R] = t_pre * v_x  # L_pre r, omitted by Eq. (2a)
    B = np.array([[0.0], [0.0], [-Cf / m], [-Cf * lf / Iz]])
    E = np.array([[0.0], [-v_x], [0.0], [0.0]])  # e_phi' = r - v_x rho, Eq. (2b)
    return A, B, E


def zoh(A: np.ndarray, B: np.ndarray, Ts: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order hold: expm([[A, B], [0, 0]] Ts) = [[A_d, B_d], [0, I]]."""
    n, m = A.shape[0], B.shape[1]
    M = np.zeros((n + m, n + m))
    M[:n, :n] = A
    M[:n, n:] = B
    Phi = scipy.linalg.expm(M * Ts)
    return Phi[:n, :n], Phi[:n, n:]


def nominal_model(v_x: float, params: VehicleParams = VehicleParams(), Ts: float = 0.05, *,
                  t_pre: float = 0.2, preview_kinematics: PreviewKinematics = DEFAULT_KINEMATICS
                  ) -> NominalModel:
    """The nominal model at speed `v_x` [m/s], cached per speed rounded to 1e-6 m/s."""
    check_positive(v_x, "v_x")
    check_positive(Ts, "Ts")
    check_positive(t_pre, "t_pre")
    require(preview_kinematics in PREVIEW_KINEMATICS, "preview_kinematics",
            f"must be one of {PREVIEW_KINEMATICS}, got {preview_kinematics!r}")
    return _cached_model(round(float(v_x), SPEED_KEY_DECIMALS), params, float(Ts), float(t_pre),
                         preview_kinematics)


@functools.lru_cache(maxsize=4096)
def _cached_model(v_x: float, params: VehicleParams, Ts: float, t_pre: float,
                  preview_kinematics: PreviewKinematics) -> NominalModel:
    A_c, B_c, E_c = continuous_matrices(v_x, params, t_pre, preview_kinematics)
    A_d, BE_d = zoh(A_c, np.hstack([B_c, E_c]), Ts)
    arrays = [A_c, B_c, E_c, A_d, BE_d[:, :1].copy(), BE_d[:, 1:].copy()]
    for a in arrays:
        a.setflags(write=False)
    return NominalModel(v_x, Ts, t_pre, preview_kinematics, *arrays)


@dataclass(frozen=True)
class NominalSettings:
    """The settings a nominal model (and a model file trained for it) depends on."""

    Ts: float = 0.05  # [s] control interval, Table I
    t_pre: float = 0.2  # [s] preview time L_pre = t_pre v_x, chosen on tuning scenarios
    preview_kinematics: PreviewKinematics = DEFAULT_KINEMATICS

    def __post_init__(self) -> None:
        check_positive(self.Ts, "Ts")
        check_positive(self.t_pre, "t_pre")
        require(self.preview_kinematics in PREVIEW_KINEMATICS, "preview_kinematics",
                f"must be one of {PREVIEW_KINEMATICS}, got {self.preview_kinematics!r}")

    def model(self, v_x: float, params: VehicleParams) -> NominalModel:
        """The nominal model at `v_x` [m/s] under these settings."""
        return nominal_model(v_x, params, self.Ts, t_pre=self.t_pre,
                             preview_kinematics=self.preview_kinematics)
