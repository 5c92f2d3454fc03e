"""Design sweeps on the tuning scenarios only (never the evaluation ones).

`python -m tubempc.experiments.tuning preview` prints the preview-time sweep of docs/method.md,
`python -m tubempc.experiments.tuning tube` the sweep that chose the tube's statistic and LQR.
"""

from __future__ import annotations

import concurrent.futures
import multiprocessing
import sys
from collections.abc import Sequence

import numpy as np

from tubempc.control import make_controller
from tubempc.control.bound import STATISTICS
from tubempc.control.tube import LQRWeights
from tubempc.sim.closed_loop import simulate
from tubempc.sim.scenarios import scenarios
from tubempc.vehicle.nominal import NominalSettings

PREVIEW_TIMES = (0.1, 0.15, 0.2, 0.25, 0.3, 0.5, 0.8)
LQR_R = (1.0, 10.0, 100.0, 1e3, 1e4)  # candidate LQR input weights (Q = LQRWeights().Q)
SLACK_FREE_SHARE = 0.95  # the tube must plan within its tightened set this often


def preview_time_sweep(t_pres: Sequence[float] = PREVIEW_TIMES) -> list[dict[str, float]]:
    """Std MPC over all tuning scenarios per t_pre [s]: mean RMSE (preview, CG), worst CG max."""
    rows = []
    for t_pre in t_pres:
        m = [simulate(make_controller("std", nominal=NominalSettings(t_pre=t_pre)), sc).metrics
             for sc in scenarios(tuning=True)]
        rows.append({"t_pre": t_pre,
                     "rmse_e_y_m": float(np.mean([r["rmse_e_y_m"] for r in m])),
                     "rmse_e_y_cg_m": float(np.mean([r["rmse_e_y_cg_m"] for r in m])),
                     "worst_max_e_y_cg_m": float(np.max([r["max_e_y_cg_m"] for r in m]))})
    return rows


def _tube_row(R: float, statistic: str) -> dict[str, float | str]:
    m = [simulate(make_controller("tube", lqr=LQRWeights(R=R), statistic=statistic), sc).metrics
         for sc in scenarios(tuning=True)]
    mean = {k: float(np.mean([r[k] for r in m]))  # type: ignore[misc]
            for k in ("rmse_e_y_m", "rmse_e_y_cg_m", "feasibility_rate", "tube_containment",
                      "corridor_tightening_iN_frac", "yaw_rate_tightening_iN_frac",
                      "steering_tightening_iN_frac", "rate_tightening_iN_frac",
                      "floored_steps", "violation_steps")}
    return {"R": R, "statistic": statistic, **mean}


def tube_sweep(R_values: Sequence[float] = LQR_R, statistics: Sequence[str] = STATISTICS,
               workers: int = 2) -> list[dict[str, float | str]]:
    """Tube-MPC over all tuning scenarios per (LQR R, statistic): means of the metrics."""
    grid = [(R, s) for s in statistics for R in R_values]
    ctx = multiprocessing.get_context("fork")
    with concurrent.futures.ProcessPoolExecutor(workers, mp_context=ctx) as pool:
        return list(pool.map(_tube_row, *zip(*grid, strict=True)))


def choose_tube(rows: Sequence[dict[str, float | str]]) -> dict[str, float | str] | None:
    """The rule fixed before the sweep: the most conservative statistic (order of STATISTICS)
    for which some R keeps the plan within the tightened set at >= SLACK_FREE_SHARE of the
    tuning steps; among those R, the lowest mean CG lateral RMSE."""
    for statistic in STATISTICS:
        ok = [r for r in rows if r["statistic"] == statistic
              and float(r["feasibility_rate"]) >= SLACK_FREE_SHARE]
        if ok:
            return min(ok, key=lambda r: float(r["rmse_e_y_cg_m"]))
    return None


def _print_preview() -> None:
    print("| t_pre [s] | RMSE e_y preview [cm] | RMSE e_y CG [cm] | worst max e_y CG [cm] |")
    print("|---|---|---|---|")
    for r in preview_time_sweep():
        print(f"| {r['t_pre']} | {100 * r['rmse_e_y_m']:.1f} | {100 * r['rmse_e_y_cg_m']:.1f} "
              f"| {100 * r['worst_max_e_y_cg_m']:.1f} |")


def _print_tube() -> None:
    rows = tube_sweep()
    print("| statistic | LQR R | RMSE e_y [cm] | RMSE e_y CG [cm] | slack-free | containment "
          "| corridor @N | yaw rate @N | steering @N | rate @N | floored | violations |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['statistic']} | {r['R']:g} | {100 * float(r['rmse_e_y_m']):.1f} "
              f"| {100 * float(r['rmse_e_y_cg_m']):.1f} | {float(r['feasibility_rate']):.2f} "
              f"| {float(r['tube_containment']):.2f} "
              f"| {float(r['corridor_tightening_iN_frac']):.2f} "
              f"| {float(r['yaw_rate_tightening_iN_frac']):.2f} "
              f"| {float(r['steering_tightening_iN_frac']):.2f} "
              f"| {float(r['rate_tightening_iN_frac']):.2f} | {float(r['floored_steps']):.0f} "
              f"| {float(r['violation_steps']):.1f} |")
    best = choose_tube(rows)
    print("chosen:", "none meets the rule" if best is None
          else f"statistic {best['statistic']}, R {best['R']:g}")


def main(argv: Sequence[str] | None = None) -> None:
    """Print the sweep named on the command line (`preview` or `tube`) as a markdown table."""
    which = (sys.argv[1:] if argv is None else list(argv)) or ["preview"]
    {"preview": _print_preview, "tube": _print_tube}[which[0]]()


if __name__ == "__main__":
    main()
