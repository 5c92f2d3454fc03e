"""The closed loop: a controller steering the nonlinear plant along a scenario, logged at 20 Hz."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import pandas as pd

from tubempc.control.interface import Controller, Observation
from tubempc.errors import NumericalError
from tubempc.reference.paths import Path
from tubempc.reference.preview import curvature_preview, tracking_errors
from tubempc.sim.metrics import compute_metrics, tube_metrics
from tubempc.sim.scenarios import Scenario, scenario_duration
from tubempc.vehicle.plant import Plant, PlantState, initial_plant_state
from tubempc.vehicle.speed_pid import SpeedPID, SpeedPIDState, speed_pid_step

LOG_COLUMNS = (
    "t", "X", "Y", "psi", "s_cg", "e_y", "e_phi", "v_y", "r", "e_y_cg", "e_phi_cg", "rho",
    "delta_cmd", "delta", "v_x", "a_y", "torque", "qp_status", "iterations", "n_active",
    "slack", "fallback", "tightening_floored", "actuator_limited", "step_time_ms",
    "solve_time_ms",
)
PREPARED_SPEED_BAND = 0.5  # [m/s] around the reference speed, built before the first step


@dataclass(frozen=True)
class SimResult:
    """A finished episode: the per-step log and the CONTRACT metrics."""

    scenario: Scenario
    controller: str
    log: pd.DataFrame  # one row per control step, columns LOG_COLUMNS
    metrics: dict[str, object]
    plans: np.ndarray  # (T, N_p+1, 4) nominal prediction used at each step (NaN past a plan)
    input_plans: np.ndarray  # (T, N_c) [rad] planned inputs of that prediction
    tube_half_width: np.ndarray | None  # (T, N_p+1, 4) interval hull of X~_i (tube controllers)


def simulate(controller: Controller, scenario: Scenario, *, path: Path | None = None,
             pid: SpeedPID = SpeedPID(), plant_dt: float = 1e-3,
             duration: float | None = None) -> SimResult:
    """Run `controller` on `scenario` from rest on the path at the reference speed.

    The tracking errors come from the plant's pose and the path; the speed PID runs at the
    control rate; the plant integrates with RK4 at `plant_dt` holding each command. A controller
    with `prepare(v_lo, v_hi)` builds its per-speed data for v_ref -+ PREPARED_SPEED_BAND first.
    """
    params, nominal = controller.params, controller.nominal
    Ts, t_pre = nominal.Ts, nominal.t_pre
    path = scenario.path() if path is None else path
    duration = scenario_duration(scenario, path) if duration is None else duration
    n_steps = int(round(duration / Ts))
    plant = Plant(params, plant_dt)
    N_p, N_c = controller.config.weights.N_p, controller.config.weights.N_c  # type: ignore[attr-defined]
    v_ref, mu = scenario.v_x, scenario.mu
    x0, y0 = path.position(0.0)
    state = initial_plant_state(float(x0), float(y0), float(path.heading(0.0)), v_ref, params)
    pid_state, u_prev, s_hint, a_y, torque = SpeedPIDState(), 0.0, 0.0, 0.0, 0.0
    prepare = getattr(controller, "prepare", None)  # build per-speed data before the loop
    if prepare is not None:
        prepare(v_ref - PREPARED_SPEED_BAND, v_ref + PREPARED_SPEED_BAND)
    controller.reset()
    rows, plans = [], np.empty((n_steps, N_p + 1, 4))
    input_plans = np.full((n_steps, N_c), np.nan)
    for k in range(n_steps):
        X, Y, psi = state[PlantState.X], state[PlantState.Y], state[PlantState.PSI]
        v_x = state[PlantState.V_X]
        err = tracking_errors(X, Y, psi, v_x, path, t_pre, s_hint)
        s_hint = err.s_cg
        x = np.array([err.e_y, err.e_phi, state[PlantState.V_Y], state[PlantState.R]])
        if not np.isfinite(x).all():
            raise NumericalError(f"non-finite tracking state at t = {k * Ts:.2f} s: {x}")
        obs = Observation(x, v_x, mu, curvature_preview(path, err.s_preview, v_x, Ts, N_p),
                          u_prev)
        t0 = time.perf_counter()
        cmd = controller.step(obs)
        step_time = time.perf_counter() - t0
        torque, pid_state = speed_pid_step(pid, pid_state, v_ref, v_x, Ts, params)
        out = plant.step(state, cmd.steering, torque, mu, Ts)
        d = cmd.diagnostics
        plans[k] = d.x_pred
        if d.u_plan is not None:
            input_plans[k] = d.u_plan
        rows.append((k * Ts, X, Y, psi, err.s_cg, err.e_y, err.e_phi, x[2], x[3], err.e_y_cg,
                     err.e_phi_cg, err.rho, cmd.steering, state[PlantState.DELTA], v_x, a_y,
                     torque, int(d.status), d.iterations, d.n_active, d.slack, int(d.fallback),
                     d.tightening_floored, out.actuator_limited, 1e3 * step_time,
                     1e3 * d.solve_time_s))
        state, a_y, u_prev = out.state, out.a_y, cmd.steering
    log = pd.DataFrame(rows, columns=list(LOG_COLUMNS))
    metrics = compute_metrics(log, controller, scenario)
    half_width = None
    tube_at = getattr(controller, "tube_at", None)  # tube controllers expose their tube
    if tube_at is not None:
        tubes = [tube_at(v) for v in log["v_x"]]
        half_width = np.stack([t.half_width for t in tubes])
        metrics.update(tube_metrics(log, plans, tubes, tube_at(v_ref),
                                    controller.config.constraints, mu,  # type: ignore[attr-defined]
                                    v_ref, params.delta_max, params.delta_rate_max * Ts))
    return SimResult(scenario, controller.name, log, metrics, plans, input_plans, half_width)
