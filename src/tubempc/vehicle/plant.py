"""Nonlinear two-track plant: a pure right-hand side f(x, u, p) and a fixed-step RK4 integrator.

Planar body (v_x, v_y, r, pose), four wheel speeds, a first-order rate-limited steering actuator,
Magic Formula tires (see `tire.py`), lateral load transfer split front/rear by roll stiffness and
longitudinal load transfer from the CG height, both through a first-order lag of the measured
accelerations (this also breaks the algebraic loop force -> acceleration -> load), aerodynamic
drag and rolling resistance. Compiled with numba; the parameters travel as a float64 vector.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum
from typing import TYPE_CHECKING

import numpy as np
from numba import njit

from tubempc.errors import NumericalError, require
from tubempc.vehicle.params import GRAVITY, VehicleParams, check_mu
from tubempc.vehicle.tire import tire_forces


class PlantState(IntEnum):
    """Indices of the plant state (world frame ISO: x forward/east, y left/north, z up)."""

    X = 0  # [m] CG position
    Y = 1  # [m]
    PSI = 2  # [rad] yaw angle
    V_X = 3  # [m/s] longitudinal velocity of the CG, body frame
    V_Y = 4  # [m/s] lateral velocity of the CG, body frame
    R = 5  # [rad/s] yaw rate
    OMEGA_FL = 6  # [rad/s] wheel speeds: front left, front right, rear left, rear right
    OMEGA_FR = 7
    OMEGA_RL = 8
    OMEGA_RR = 9
    DELTA = 10  # [rad] actual road-wheel steering angle
    A_X_LT = 11  # [m/s^2] lagged longitudinal acceleration driving load transfer
    A_Y_LT = 12  # [m/s^2] lagged lateral acceleration driving load transfer


N_PLANT = len(PlantState)

# Order of the compiled parameter vector (see `plant_parameter_vector`).
_PARAM_NAMES = ("m", "l_f", "l_r", "I_z", "C_f", "C_r", "track_f", "track_r", "h_cg",
                "roll_stiffness_front", "load_transfer_tau", "wheel_radius", "wheel_inertia",
                "drive_split_front", "brake_split_front", "mf_C_y", "mf_E_y", "mf_p_Ky2",
                "mf_p_Dy2", "mf_C_x", "mf_E_x", "mf_Kx_per_Fz", "mf_p_Dx2", "mf_B_x_alpha",
                "mf_B_y_kappa",
                "delta_max", "delta_rate_max", "steer_tau", "rho_air", "cd_area",
                "rolling_resistance")
(P_M, P_LF, P_LR, P_IZ, P_CF, P_CR, P_TF, P_TR, P_H, P_ROLLF, P_TAU_LT, P_RW, P_JW, P_SPLIT,
 P_BSPLIT, P_CY, P_EY, P_KY2, P_DY2, P_CX, P_EX, P_KX, P_DX2, P_BXA, P_BYK, P_DMAX, P_DRATE,
 P_TAU_S, P_RHO, P_CDA, P_FR) = range(len(_PARAM_NAMES))

V_SLIP_MIN = 0.5  # [m/s] floor of the slip denominators (the plant is meant for v_x >> this)


def plant_parameter_vector(params: VehicleParams) -> np.ndarray:
    """The parameter vector the compiled plant reads, in `_PARAM_NAMES` order."""
    return np.array([float(getattr(params, n)) for n in _PARAM_NAMES])


@njit(cache=True)
def wheel_loads(a_x: float, a_y: float, p: np.ndarray) -> tuple[float, float, float, float]:
    """Vertical loads (FL, FR, RL, RR) [N]: static, longitudinal transfer m a_x h / L, lateral
    transfer m a_y h chi / t per axle (roll-stiffness share chi; a_y > 0 loads the right)."""
    m, L = p[P_M], p[P_LF] + p[P_LR]
    dfz_long = m * a_x * p[P_H] / L
    fz_f = 0.5 * (m * GRAVITY * p[P_LR] / L - dfz_long)
    fz_r = 0.5 * (m * GRAVITY * p[P_LF] / L + dfz_long)
    dfz_lat_f = m * a_y * p[P_H] * p[P_ROLLF] / p[P_TF]
    dfz_lat_r = m * a_y * p[P_H] * (1.0 - p[P_ROLLF]) / p[P_TR]
    return fz_f - dfz_lat_f, fz_f + dfz_lat_f, fz_r - dfz_lat_r, fz_r + dfz_lat_r


@njit(cache=True)
def plant_rhs(x: np.ndarray, delta_cmd: float, torque: float, mu: float, p: np.ndarray
              ) -> tuple[np.ndarray, float, float, bool]:
    """State derivative, body accelerations a_x, a_y [m/s^2] and whether the actuator limits.

    x: (13,) plant state; delta_cmd: commanded road-wheel angle [rad]; torque: total wheel
    torque [N m] (positive drives); mu: road friction [-]; p: parameter vector.
    """
    m, lf, lr, Iz = p[P_M], p[P_LF], p[P_LR], p[P_IZ]
    L = lf + lr
    psi, vx, vy, r, delta = x[2], x[3], x[4], x[5], x[10]
    ax_lt, ay_lt = x[11], x[12]
    fz = wheel_loads(ax_lt, ay_lt, p)
    fz0_f = 0.5 * m * GRAVITY * lr / L
    fz0_r = 0.5 * m * GRAVITY * lf / L
    # Wheel positions (x_i, y_i) in the body frame, steering angle, nominal load and stiffness.
    xs = (lf, lf, -lr, -lr)
    ys = (0.5 * p[P_TF], -0.5 * p[P_TF], 0.5 * p[P_TR], -0.5 * p[P_TR])
    # Axle torques by drive or brake balance; within an axle in proportion to the wheel loads
    # (an idealised limited-slip differential: no unloaded inner wheel spins up).
    split = p[P_SPLIT] if torque >= 0.0 else p[P_BSPLIT]
    fzc = (max(fz[0], 0.0), max(fz[1], 0.0), max(fz[2], 0.0), max(fz[3], 0.0))
    wheel_torque = (split * torque * fzc[0] / max(fzc[0] + fzc[1], 1.0),
                    split * torque * fzc[1] / max(fzc[0] + fzc[1], 1.0),
                    (1.0 - split) * torque * fzc[2] / max(fzc[2] + fzc[3], 1.0),
                    (1.0 - split) * torque * fzc[3] / max(fzc[2] + fzc[3], 1.0))
    fx_sum = 0.0
    fy_sum = 0.0
    mz = 0.0
    dx = np.empty(13)
    for i in range(4):
        front = i < 2
        d = delta if front else 0.0
        cd, sd = math.cos(d), math.sin(d)
        vxi = vx - r * ys[i]
        vyi = vy + r * xs[i]
        vwx = vxi * cd + vyi * sd
        vwy = -vxi * sd + vyi * cd
        omega = x[6 + i]
        denom = max(abs(vwx), V_SLIP_MIN)
        kappa = (p[P_RW] * omega - vwx) / denom
        alpha = math.atan(vwy / denom)
        fx_w, fy_w = tire_forces(alpha, kappa, fz[i], fz0_f if front else fz0_r,
                                 -0.5 * (p[P_CF] if front else p[P_CR]), mu,
                                 p[P_CY], p[P_EY], p[P_KY2], p[P_DY2], p[P_CX], p[P_EX],
                                 p[P_KX], p[P_DX2], p[P_BXA], p[P_BYK])
        fxb = fx_w * cd - fy_w * sd
        fyb = fx_w * sd + fy_w * cd
        fx_sum += fxb
        fy_sum += fyb
        mz += xs[i] * fyb - ys[i] * fxb
        m_roll = p[P_FR] * fzc[i] * p[P_RW] * math.tanh(omega)
        dx[6 + i] = (wheel_torque[i] - p[P_RW] * fx_w - m_roll) / p[P_JW]
    drag = 0.5 * p[P_RHO] * p[P_CDA] * vx * abs(vx)
    ax = (fx_sum - drag) / m
    ay = fy_sum / m
    dx[0] = vx * math.cos(psi) - vy * math.sin(psi)
    dx[1] = vx * math.sin(psi) + vy * math.cos(psi)
    dx[2] = r
    dx[3] = ax + r * vy
    dx[4] = ay - r * vx
    dx[5] = mz / Iz
    target = min(max(delta_cmd, -p[P_DMAX]), p[P_DMAX])
    rate = (target - delta) / p[P_TAU_S]
    limited = rate > p[P_DRATE] or rate < -p[P_DRATE] or target != delta_cmd
    dx[10] = min(max(rate, -p[P_DRATE]), p[P_DRATE])
    dx[11] = (ax - ax_lt) / p[P_TAU_LT]
    dx[12] = (ay - ay_lt) / p[P_TAU_LT]
    return dx, ax, ay, limited


@njit(cache=True)
def rk4_integrate(x: np.ndarray, delta_cmd: float, torque: float, mu: float, p: np.ndarray,
                  dt: float, n_steps: int) -> tuple[np.ndarray, int]:
    """`n_steps` classic RK4 steps of `dt` [s] with the inputs held; also the count of steps
    at whose start the steering actuator limited (angle or rate)."""
    x = x.copy()
    n_limited = 0
    for _ in range(n_steps):
        k1, _, _, lim = plant_rhs(x, delta_cmd, torque, mu, p)
        if lim:
            n_limited += 1
        k2, _, _, _ = plant_rhs(x + 0.5 * dt * k1, delta_cmd, torque, mu, p)
        k3, _, _, _ = plant_rhs(x + 0.5 * dt * k2, delta_cmd, torque, mu, p)
        k4, _, _, _ = plant_rhs(x + dt * k3, delta_cmd, torque, mu, p)
        x = x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return x, n_limited


@dataclass(frozen=True)
class PlantStep:
    """Result of one control interval of the plant."""

    state: np.ndarray  # (13,) plant state at the end of the interval
    a_x: float  # [m/s^2] body longitudinal acceleration at the end
    a_y: float  # [m/s^2] body lateral acceleration at the end
    actuator_limited: bool  # steering angle or rate limit was active during the interval


@dataclass(frozen=True)
class Plant:
    """The plant for one parameter set: `step` advances one control interval."""

    params: VehicleParams = VehicleParams()
    dt: float = 1e-3  # [s] RK4 step, <= 1 ms
    if TYPE_CHECKING:  # not a field: set from `params` in __post_init__
        @property
        def _p(self) -> np.ndarray: ...

    def __post_init__(self) -> None:
        require(0 < self.dt <= 1e-3, "dt", f"RK4 step must lie in (0, 1 ms], got {self.dt}")
        object.__setattr__(self, "_p", plant_parameter_vector(self.params))

    def step(self, state: np.ndarray, delta_cmd: float, torque: float, mu: float,
             Ts: float) -> PlantStep:
        """Advance `Ts` [s] holding the steering command [rad] and wheel torque [N m]."""
        check_mu(mu)
        if not (math.isfinite(delta_cmd) and math.isfinite(torque)):
            raise NumericalError(f"non-finite plant input: delta_cmd={delta_cmd}, "
                                 f"torque={torque}")
        n = max(1, round(Ts / self.dt))
        require(abs(n * self.dt - Ts) < 1e-9, "Ts", f"must be a multiple of dt={self.dt}")
        new, n_limited = rk4_integrate(state, float(delta_cmd), float(torque), float(mu),
                                       self._p, self.dt, n)
        if not np.all(np.isfinite(new)):
            raise NumericalError("plant state became non-finite")
        _, a_x, a_y, _ = plant_rhs(new, float(delta_cmd), float(torque), float(mu), self._p)
        return PlantStep(new, a_x, a_y, n_limited > 0)

    def rhs(self, state: np.ndarray, delta_cmd: float, torque: float, mu: float) -> np.ndarray:
        """State derivative (13,) of the plant."""
        return plant_rhs(state, float(delta_cmd), float(torque), float(mu), self._p)[0]


def initial_plant_state(X: float, Y: float, psi: float, v_x: float,
                        params: VehicleParams = VehicleParams()) -> np.ndarray:
    """Straight-line rolling at `v_x` [m/s]: wheels at v_x / R, no steering, no transfer."""
    x = np.zeros(N_PLANT)
    x[PlantState.X], x[PlantState.Y], x[PlantState.PSI], x[PlantState.V_X] = X, Y, psi, v_x
    x[PlantState.OMEGA_FL:PlantState.OMEGA_RR + 1] = v_x / params.wheel_radius
    return x
