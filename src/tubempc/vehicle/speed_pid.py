"""Discrete PID speed controller (the paper's longitudinal loop), run at the control rate."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

from tubempc.errors import require
from tubempc.vehicle.params import GRAVITY, VehicleParams


@dataclass(frozen=True)
class SpeedPID:
    """Gains on the speed error e = v_ref - v_x; output is the total wheel torque [N m].

    A resistance feedforward R (F_drag(v_ref) + f_r m g) starts the loop at its steady state.
    Tuned on straight-line speed steps: ~0.3 s closed-loop time constant, no overshoot.
    """

    kp: float = 1500.0  # [N m / (m/s)]
    ki: float = 1000.0  # [N m / m]
    kd: float = 0.0  # [N m / (m/s^2)] derivative on the measurement (off: no sensor noise here)

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            require(math.isfinite(v) and v >= 0, f.name, f"PID gain must be >= 0, got {v}")


@dataclass(frozen=True)
class SpeedPIDState:
    """Integral of the speed error [m] and the previous measured speed [m/s]."""

    integral: float = 0.0
    v_prev: float = math.nan


def speed_pid_step(pid: SpeedPID, state: SpeedPIDState, v_ref: float, v_x: float, Ts: float,
                   params: VehicleParams) -> tuple[float, SpeedPIDState]:
    """One PID update: wheel torque [N m] (clipped to the drive and brake limits), new state.

    Anti-windup by conditional integration: the integral freezes while the output saturates
    in the direction the error would push it.
    """
    error = v_ref - v_x
    feedforward = params.wheel_radius * (0.5 * params.rho_air * params.cd_area * v_ref**2
                                         + params.rolling_resistance * params.m * GRAVITY)
    derivative = 0.0 if math.isnan(state.v_prev) else -(v_x - state.v_prev) / Ts
    integral = state.integral + error * Ts
    raw = feedforward + pid.kp * error + pid.ki * integral + pid.kd * derivative
    low, high = -params.brake_torque_max, params.drive_torque_max
    if (raw > high and error > 0) or (raw < low and error < 0):
        integral = state.integral
        raw = feedforward + pid.kp * error + pid.ki * integral + pid.kd * derivative
    torque = min(max(raw, low), high)
    return torque, SpeedPIDState(integral, v_x)
