"""Metrics of an episode, keyed as CONTRACT.md: errors over the whole maneuver, step times,
and counts of violations, clipping, slack, fallbacks and infeasible QPs."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

from tubempc.control.interface import Fallback
from tubempc.control.qp import QPStatus
from tubempc.vehicle.params import GRAVITY

if TYPE_CHECKING:
    from tubempc.control.interface import Controller
    from tubempc.sim.scenarios import Scenario

SLACK_TOL = 1e-6  # a step counts as using slack above this normalised violation


def _rmse(a: pd.Series) -> float:
    return float(np.sqrt(np.mean(np.square(a.to_numpy()))))


def episode_metrics(log: pd.DataFrame, *, controller: str, scenario: str, speed_kmh: float,
                    mu: float, corridor: float, yaw_rate_factor: float) -> dict[str, object]:
    """The CONTRACT metric dict from a log (see `closed_loop.LOG_COLUMNS`).

    A violation is a step whose actual state leaves the untightened constraint set
    |e_y| <= corridor, |r| <= yaw_rate_factor mu g / v_x.
    """
    yaw_bound = yaw_rate_factor * mu * GRAVITY / log["v_x"]
    violation = (log["e_y"].abs() > corridor) | (log["r"].abs() > yaw_bound)
    step_ms = log["step_time_ms"].to_numpy()
    dt = float(log["t"].iloc[1] - log["t"].iloc[0]) if len(log) > 1 else float("nan")
    rate = np.diff(log["delta_cmd"].to_numpy()) / dt
    return {
        "controller": controller,
        "scenario": scenario,
        "speed_kmh": float(speed_kmh),
        "mu": float(mu),
        "rmse_e_y_m": _rmse(log["e_y"]),
        "max_e_y_m": float(log["e_y"].abs().max()),
        "rmse_e_y_cg_m": _rmse(log["e_y_cg"]),
        "max_e_y_cg_m": float(log["e_y_cg"].abs().max()),
        "rmse_e_phi_rad": _rmse(log["e_phi"]),
        "max_e_phi_rad": float(log["e_phi"].abs().max()),
        "step_time_mean_ms": float(np.mean(step_ms)),
        "step_time_p50_ms": float(np.percentile(step_ms, 50)),
        "step_time_p99_ms": float(np.percentile(step_ms, 99)),
        "violation_steps": int(violation.sum()),
        "clipped_steps": int(log["actuator_limited"].sum()),
        "slack_steps": int((log["slack"] > SLACK_TOL).sum()),
        "fallback_steps": int((log["fallback"] != Fallback.NONE).sum()),
        "infeasible_steps": int((log["qp_status"] != QPStatus.SOLVED).sum()),
        "steps": len(log),
        "steering_rate_rms_rad_s": float(np.sqrt(np.mean(rate**2))) if rate.size else 0.0,
        "max_abs_a_y_m_s2": float(log["a_y"].abs().max()),
        "corridor_m": float(corridor),
    }


def compute_metrics(log: pd.DataFrame, controller: Controller, scenario: Scenario
                    ) -> dict[str, object]:
    """`episode_metrics` with the controller's own constraint set."""
    c = controller.config.constraints  # type: ignore[attr-defined]
    return episode_metrics(log, controller=controller.name, scenario=scenario.id,
                           speed_kmh=scenario.speed_kmh, mu=scenario.mu, corridor=c.corridor,
                           yaw_rate_factor=c.yaw_rate_factor)
