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
    from collections.abc import Sequence

    from tubempc.control import ConstraintSet
    from tubempc.control.tube import Tube
    from tubempc.sim.scenarios import Scenario

SLACK_TOL = 1e-6  # a step counts as using slack above this normalised violation


def _rmse(a: pd.Series) -> float:
    return float(np.sqrt(np.mean(np.square(a.to_numpy()))))


def episode_metrics(log: pd.DataFrame, *, controller: str, scenario: str, speed_kmh: float,
                    mu: float, corridor: float, yaw_rate_factor: float, plant: str = "two-track",
                    severity: float = float("nan"), diverged: str = "") -> dict[str, object]:
    """The CONTRACT metric dict from a log (see `closed_loop.LOG_COLUMNS`).

    A violation is a step whose actual state leaves the untightened constraint set
    |e_y| <= corridor, |r| <= yaw_rate_factor mu g / v_x at the road's mu of the step (the log's
    `mu`; `mu` is the scenario's at the start). `diverged` is why the run stopped early (""
    when it ran to the end); the errors are over the steps it ran.
    """
    road_mu = log["mu"]
    yaw_bound = yaw_rate_factor * road_mu * GRAVITY / log["v_x"]
    violation = (log["e_y"].abs() > corridor) | (log["r"].abs() > yaw_bound)
    step_ms = log["step_time_ms"].to_numpy()
    dt = float(log["t"].iloc[1] - log["t"].iloc[0]) if len(log) > 1 else float("nan")
    rate = np.diff(log["delta_cmd"].to_numpy()) / dt
    return {
        "controller": controller,
        "scenario": scenario,
        "plant": plant,
        "speed_kmh": float(speed_kmh),
        "mu": float(mu),
        "severity": float(severity),
        "diverged": bool(diverged),
        "diverged_reason": diverged,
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
        "feasibility_rate": float(((log["qp_status"] == QPStatus.SOLVED)
                                   & (log["slack"] <= SLACK_TOL)).mean()),
        "max_slack": float(log["slack"].max()),
        "floored_steps": int(log["tightening_floored"].sum()),
        "propagated_steps": int(log["propagated"].sum()) if "propagated" in log else 0,
        "steps": len(log),
        "steering_rate_rms_rad_s": float(np.sqrt(np.mean(rate**2))) if rate.size else 0.0,
        "max_abs_a_y_m_s2": float(log["a_y"].abs().max()),
        "peak_a_y_over_mu_g": float((log["a_y"].abs() / (road_mu * GRAVITY)).max()),
        "corridor_m": float(corridor),
    }


def compute_metrics(log: pd.DataFrame, controller: str, scenario: Scenario, plant: str,
                    constraints: ConstraintSet, diverged: str) -> dict[str, object]:
    """`episode_metrics` of a run of `controller` on `scenario` and `plant`, violations counted
    against the evaluation's `constraints`."""
    return episode_metrics(log, controller=controller, scenario=scenario.id,
                           speed_kmh=scenario.speed_kmh, mu=scenario.mu,
                           corridor=constraints.corridor,
                           yaw_rate_factor=constraints.yaw_rate_factor, plant=plant,
                           severity=scenario.severity, diverged=diverged)


def tube_containment(x: np.ndarray, plans: np.ndarray, tubes: Sequence[Tube],
                     planned: np.ndarray) -> tuple[float, np.ndarray]:
    """Whether the realised error x_{k+i} - x_bar_{k+i|k} lies in the predicted X~_i.

    x (T, 4) measured states, plans (T, N_p+1, 4) the nominal predictions, tubes (T,) the tube
    used at each step, planned (T,) bool: the step solved its own QP (x_bar_k = x_k; fallback
    steps are skipped). Returns the share of planned steps whose errors lie inside at every
    checkable i = 1..N_p, and the share per i (N_p,). Exact membership (`Zonotope.contains`,
    scaled by 1 + 1e-9) after a quick reject outside the interval hull.
    """
    T, N = len(x), plans.shape[1] - 1
    inside_all = np.ones(T, dtype=bool)
    counted = np.zeros(T, dtype=bool)
    hits, totals = np.zeros(N), np.zeros(N)
    for k in np.flatnonzero(planned):
        for i in range(1, min(N, T - 1 - k) + 1):
            e = x[k + i] - plans[k, i]
            if not np.isfinite(e).all():
                continue
            if (np.abs(e) > tubes[int(k)].half_width[i] + 1e-12).any():  # outside the interval hull
                ok = False
            else:
                ok = bool(tubes[int(k)].sets[i].contains(e[None])[0])
            counted[k] = True
            inside_all[k] &= ok
            hits[i - 1] += ok
            totals[i - 1] += 1
    share = float(inside_all[counted].mean()) if counted.any() else float("nan")
    with np.errstate(invalid="ignore"):
        return share, hits / totals


def tube_metrics(log: pd.DataFrame, plans: np.ndarray, tubes: Sequence[Tube], reference: Tube,
                 constraints: ConstraintSet, mu: float, v_x: float, delta_max: float,
                 du_max: float) -> dict[str, object]:
    """Containment (`tube_containment`) and the share of each bound the tube takes at the first
    and the last horizon step (states i = 1 and N_p; inputs and increments j = 1 and N_c - 1),
    at the reference speed `v_x` [m/s] and friction `mu`; delta_max, du_max [rad] untightened."""
    x = log[["e_y", "e_phi", "v_y", "r"]].to_numpy()
    share, per_step = tube_containment(x, plans, tubes,
                                       (log["fallback"] == Fallback.NONE).to_numpy())
    yaw = constraints.yaw_rate_bound(mu, v_x)
    m = reference.state_margin  # (N_p, 2): e_y and r at i = 1..N_p
    j1 = min(1, len(reference.input_margin) - 1)
    return {
        **applied_tightening(log, tubes, constraints, delta_max, du_max),
        "tube_containment": share,
        "tube_containment_i1": float(per_step[0]),
        "tube_containment_iN": float(per_step[-1]),
        "corridor_tightening_i1_frac": float(m[0, 0] / constraints.corridor),
        "corridor_tightening_iN_frac": float(m[-1, 0] / constraints.corridor),
        "yaw_rate_tightening_i1_frac": float(m[0, 1] / yaw),
        "yaw_rate_tightening_iN_frac": float(m[-1, 1] / yaw),
        "steering_tightening_i1_frac": float(reference.input_margin[j1] / delta_max),
        "steering_tightening_iN_frac": float(reference.input_margin[-1] / delta_max),
        "rate_tightening_i1_frac": float(reference.rate_margin[j1] / du_max),
        "rate_tightening_iN_frac": float(reference.rate_margin[-1] / du_max),
    }


PREDICTED_STATES = (("e_y", "m"), ("e_phi", "rad"), ("v_y", "mps"), ("r", "radps"))  # x


def prediction_error(x: np.ndarray, plans: np.ndarray) -> np.ndarray:
    """Open-loop error of each step's plan against what the plant then did: RMSE over the
    steps k of plans[k, i] - x[k + i], per horizon step i = 1..N_p (rows) and state (columns),
    (N_p, 4) in the units of x. `x` (T, 4) the measured tracking states, `plans`
    (T, N_p+1, 4) the predictions (NaN rows: a step without a plan, not counted); a row is
    NaN where no step has both."""
    T, n_1, _ = plans.shape
    out = np.full((n_1 - 1, x.shape[1]), np.nan)
    for i in range(1, min(n_1, T)):
        err = plans[:T - i, i] - x[i:]
        ok = np.isfinite(err).all(axis=1)
        if ok.any():
            out[i - 1] = np.sqrt(np.mean(err[ok] ** 2, axis=0))
    return out


def prediction_metrics(curve: np.ndarray) -> dict[str, float]:
    """`pred_rmse_<state>_i1_<unit>` and `..._iN_<unit>` (N: the plan's horizon) of a
    `prediction_error` curve; none if no step planned (a controller without a model)."""
    if not np.isfinite(curve).any():
        return {}
    out: dict[str, float] = {}
    for j, (name, unit) in enumerate(PREDICTED_STATES):
        out[f"pred_rmse_{name}_i1_{unit}"] = float(curve[0, j])
        out[f"pred_rmse_{name}_iN_{unit}"] = float(curve[-1, j])
    return out


def applied_tightening(log: pd.DataFrame, tubes: Sequence[Tube], constraints: ConstraintSet,
                       delta_max: float, du_max: float) -> dict[str, object]:
    """The share of each bound the tube of each step took, per horizon step and averaged over
    the steps: `tightening_corridor_i{i}_frac` and `tightening_yaw_rate_i{i}_frac` (states,
    i = 1..N_p; the yaw-rate bound at the step's known mu and speed),
    `tightening_steering_j{j}_frac` and `tightening_rate_j{j}_frac` (inputs and increments,
    j = 0..N_c-1; delta_max, du_max [rad] untightened), and `tube_held_steps`, the steps at
    which a bound's tightening was held (`control.tube.cut_to_fit`)."""
    yaw = (constraints.yaw_rate_factor * np.maximum(log["mu_known"].to_numpy(), 0.05)
           * GRAVITY / log["v_x"].to_numpy())  # (T,) [rad/s] at mu as `MPCConfig.bounded_mu`
    state = np.stack([t.state_margin for t in tubes])  # (T, N_p, 2): e_y, r
    corridor = (state[:, :, 0] / constraints.corridor).mean(axis=0)
    yaw_rate = (state[:, :, 1] / yaw[:, None]).mean(axis=0)
    steering = np.stack([t.input_margin for t in tubes]).mean(axis=0) / delta_max
    rate = np.stack([t.rate_margin for t in tubes]).mean(axis=0) / du_max
    limits = (state.shape[1],) * 2 + (steering.size,) * 2  # "none held" of e_y, r, u, du
    held = sum(any(h < n for h, n in zip(t.held_from, limits, strict=True))
               for t in tubes if t.held_from)
    return {"tube_held_steps": int(held),
            **{f"tightening_corridor_i{i + 1}_frac": float(v) for i, v in enumerate(corridor)},
            **{f"tightening_yaw_rate_i{i + 1}_frac": float(v) for i, v in enumerate(yaw_rate)},
            **{f"tightening_steering_j{j}_frac": float(v) for j, v in enumerate(steering)},
            **{f"tightening_rate_j{j}_frac": float(v) for j, v in enumerate(rate)}}
