"""The closed loop: a controller steering a plant along a scenario, logged at 20 Hz.

The loop talks to the controller only through `control.interface.Controller` and to the plant
only through `sim.plants.Plant`. It stops early, and says why in the metrics (`diverged`,
`diverged_reason`), when the plant reports a divergence (spin-out, non-finite state) or the car
leaves the task: |e_y| > LOSS_OF_CONTROL_E_Y or |e_phi| > LOSS_OF_CONTROL_E_PHI at the preview
point.

The road's mu is the scenario's friction profile at the CG's station (`sim.friction`); what the
controller is told of it is `mu_knowledge`: the true mu (`oracle`, as in the paper), the mu at
the start (`stale`) or an online estimate from the plant's reports (`estimated`).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from functools import cached_property
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

from tubempc.control import ConstraintSet
from tubempc.control.interface import Controller, HasTube, MeasuredOn, Observation, Preparable
from tubempc.errors import InvalidInputError, NumericalError
from tubempc.reference.paths import Path
from tubempc.reference.preview import curvature_preview, tracking_errors
from tubempc.sim.friction import MuEstimator, MuKnowledge, change_delay, check_knowledge
from tubempc.sim.metrics import (
    EpisodeMetrics,
    FrictionMetrics,
    StepRecord,
    compute_metrics,
    log_frame,
    prediction_error,
    prediction_metrics,
    steps_of,
    tube_metrics,
)
from tubempc.sim.plants import Plant, make_plant
from tubempc.sim.scenarios import Scenario, scenario_duration

if TYPE_CHECKING:
    from tubempc.control.tube import Tube

PREPARED_SPEED_BAND = 0.5  # [m/s] around the reference speed, built before the first step
LOSS_OF_CONTROL_E_Y = 2.0  # [m] the run stops where |e_y| first exceeds this ...
LOSS_OF_CONTROL_E_PHI = 0.6  # [rad] ... or |e_phi| this (the car has left the task)


@dataclass(frozen=True)
class SimResult:
    """A finished episode: its steps (as a table and as records) and the CONTRACT metrics."""

    scenario: Scenario
    controller: str
    log: pd.DataFrame  # one row per control step, columns LOG_COLUMNS (`log_frame`)
    metrics: EpisodeMetrics
    plans: np.ndarray  # (T, N_p+1, 4) nominal prediction used at each step (NaN: none)
    input_plans: np.ndarray  # (T, N_c) [rad] planned inputs of that prediction (NaN: none)
    tube_half_width: np.ndarray | None  # (T, N_p+1, 4) interval hull of X~_i (tube controllers)

    @cached_property
    def steps(self) -> tuple[StepRecord, ...]:
        """The log's rows as typed records, one per control step."""
        return steps_of(self.log)


def _loss_of_control(e_y: float, e_phi: float) -> str:
    if abs(e_y) > LOSS_OF_CONTROL_E_Y:
        return f"left the task (|e_y| {abs(e_y):.2f} m > {LOSS_OF_CONTROL_E_Y} m)"
    if abs(e_phi) > LOSS_OF_CONTROL_E_PHI:
        return f"left the task (|e_phi| {abs(e_phi):.2f} rad > {LOSS_OF_CONTROL_E_PHI} rad)"
    return ""


def simulate(controller: Controller, scenario: Scenario, *, plant: Plant | None = None,
             path: Path | None = None, duration: float | None = None,
             constraints: ConstraintSet = ConstraintSet(),
             mu_knowledge: MuKnowledge = "oracle") -> SimResult:
    """Run `controller` on `scenario` from the path's start at the reference speed.

    `plant` defaults to the built-in two-track plant with Table I's parameters (whatever the
    controller assumes). The tracking errors come from the plant's pose and the path, measured
    at the controller's preview time; the plant's speed loop holds the reference speed; the
    friction under the car is the scenario's profile at the CG's station, the controller is
    told it by `mu_knowledge` (module docstring). Violations are counted against
    `constraints` at the true mu.
    A `Preparable` controller builds its per-speed data for v_ref -+ PREPARED_SPEED_BAND first;
    a `MeasuredOn` controller whose W file or model comes from another plant is refused.
    """
    plant = make_plant() if plant is None else plant
    if isinstance(controller, MeasuredOn):
        for source, measured in controller.measured_on().items():
            if measured != plant.name:
                raise InvalidInputError(f"{source}: measured on plant {measured!r}, not on "
                                        f"{plant.name!r} (measure it there: tubempc reproduce "
                                        f"--plant {plant.name})")
    Ts, t_pre = float(controller.sample_time), float(controller.preview_time)
    N_p = int(controller.horizon)
    path = scenario.path() if path is None else path
    duration = scenario_duration(scenario, path) if duration is None else duration
    n_steps = int(round(duration / Ts))
    v_ref, mu_start = scenario.v_x, scenario.mu
    station = scenario.change_station(path)
    estimator = (MuEstimator(plant.params, mu_start, Ts)
                 if check_knowledge(mu_knowledge) == "estimated" else None)
    x0, y0 = path.position(0.0)
    rep = plant.reset(float(x0), float(y0), float(path.heading(0.0)), v_ref)
    if isinstance(controller, Preparable):
        controller.prepare(v_ref - PREPARED_SPEED_BAND, v_ref + PREPARED_SPEED_BAND)
    controller.reset()
    rows: list[StepRecord] = []
    plans, input_plans, diverged, s_hint, u_prev = [], [], "", 0.0, 0.0
    tubes: list[Tube] = []
    for k in range(n_steps):
        err = tracking_errors(rep.X, rep.Y, rep.psi, rep.v_x, path, t_pre, s_hint)
        s_hint = err.s_cg
        x = np.array([err.e_y, err.e_phi, rep.v_y, rep.r])
        if not (np.isfinite(x).all() and math.isfinite(rep.v_x + rep.delta + rep.a_y)):
            raise NumericalError(f"non-finite plant report at t = {k * Ts:.2f} s: tracking "
                                 f"state {x}, v_x {rep.v_x}, delta {rep.delta}, a_y {rep.a_y}")
        diverged = _loss_of_control(err.e_y, err.e_phi)
        if diverged:
            break
        mu = scenario.road_mu(err.s_cg, station)
        mu_known, mu_sigma = ((mu if mu_knowledge == "oracle" else mu_start, 0.0)
                              if estimator is None else
                              estimator.update(rep.v_x, rep.v_y, rep.r, rep.delta, rep.a_y))
        obs = Observation(x, rep.v_x, mu_known, curvature_preview(path, err.s_preview, rep.v_x,
                                                                  Ts, N_p), u_prev, rep.delta,
                          mu_sigma)
        if not (np.isfinite(obs.rho).all() and math.isfinite(mu_known + mu_sigma)):
            raise NumericalError(f"non-finite observation at t = {k * Ts:.2f} s: curvature "
                                 f"preview or mu ({mu_known}, sigma {mu_sigma})")
        t0 = time.perf_counter()
        cmd = controller.step(obs)
        step_time = time.perf_counter() - t0
        if isinstance(controller, HasTube):  # the tube this step planned with
            tubes.append(controller.tube_for(obs))
        if not math.isfinite(cmd.steering):  # never sent to the plant
            raise NumericalError(f"{controller.name}: non-finite steering command "
                                 f"{cmd.steering!r} at t = {k * Ts:.2f} s")
        nxt = plant.step(cmd.steering, Ts, mu=mu, v_target=v_ref)
        d = cmd.diagnostics
        plans.append(d.x_pred)
        input_plans.append(d.u_plan)
        rows.append(StepRecord(
            k * Ts, rep.X, rep.Y, rep.psi, err.s_cg, err.e_y, err.e_phi, float(x[2]),
            float(x[3]), err.e_y_cg, err.e_phi_cg, err.rho, cmd.steering, rep.delta, rep.v_x,
            mu, mu_known, mu_sigma, rep.a_y, nxt.longitudinal_input, int(d.status),
            d.iterations, d.n_active, d.slack, int(d.fallback), d.tightening_floored,
            d.propagated, nxt.actuator_limited, 1e3 * step_time, 1e3 * d.solve_time_s))
        rep, diverged, u_prev = nxt, nxt.diverged, cmd.steering
        if diverged:
            break
    log = log_frame(rows)
    plan_array = _stack(plans, (N_p + 1, 4))
    metrics = replace(
        compute_metrics(log, controller.name, scenario, plant.name, constraints, diverged),
        friction=friction_metrics(log, scenario, mu_knowledge),
        prediction=prediction_metrics(prediction_error(
            log[["e_y", "e_phi", "v_y", "r"]].to_numpy(), plan_array)))
    half_width = None
    if isinstance(controller, HasTube) and len(log):
        tubes = tubes[:len(log)]
        half_width = np.stack([t.half_width for t in tubes])
        metrics = replace(metrics, tube=tube_metrics(
            log, plan_array, tubes, controller.tube_at(v_ref), constraints,
            scenario.mu_design, v_ref, controller.params.delta_max,
            controller.params.delta_rate_max * Ts))
    width = max((len(u) for u in input_plans if u is not None), default=0)
    return SimResult(scenario, controller.name, log, metrics, plan_array,
                     _stack(input_plans, (width,)), half_width)


def friction_metrics(log: pd.DataFrame, scenario: Scenario, mu_knowledge: str
                     ) -> FrictionMetrics:
    """The road's profile, what the controller knew, and how far and how long it was wrong:
    RMSE of the known mu against the true one, and the time until it found the new mu
    (`sim.friction.change_delay`; NaN without a profile or if it never did)."""
    f = scenario.friction
    error = (log["mu_known"] - log["mu"]).to_numpy()
    return FrictionMetrics(
        mu_profile="constant" if f is None else f.spec(),
        mu_design=float(scenario.mu_design),
        mu_end=float(scenario.mu if f is None else f.mu),
        mu_knowledge=mu_knowledge,
        mu_known_rmse=float(np.sqrt(np.mean(error**2))) if len(log) else float("nan"),
        mu_known_max_error=float(np.abs(error).max()) if len(log) else float("nan"),
        mu_delay_s=(float("nan") if f is None else
                    change_delay(log["t"].to_numpy(), log["mu"].to_numpy(),
                                 log["mu_known"].to_numpy(), f.mu)),
    )


def _stack(rows: list[np.ndarray | None], shape: tuple[int, ...]) -> np.ndarray:
    """(T, *shape): each row, NaN where a controller gave none."""
    out = np.full((len(rows), *shape), np.nan)
    for k, row in enumerate(rows):
        if row is not None:
            out[k] = row
    return out
