"""Design sweeps on the tuning scenarios only (never the evaluation ones).

`python -m tubempc.experiments.tuning` prints the preview-time sweep of docs/method.md.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from tubempc.control import make_controller
from tubempc.sim.closed_loop import simulate
from tubempc.sim.scenarios import scenarios
from tubempc.vehicle.nominal import NominalSettings

PREVIEW_TIMES = (0.1, 0.15, 0.2, 0.25, 0.3, 0.5, 0.8)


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


def main() -> None:
    """Print the sweep as a markdown table."""
    print("| t_pre [s] | RMSE e_y preview [cm] | RMSE e_y CG [cm] | worst max e_y CG [cm] |")
    print("|---|---|---|---|")
    for r in preview_time_sweep():
        print(f"| {r['t_pre']} | {100 * r['rmse_e_y_m']:.1f} | {100 * r['rmse_e_y_cg_m']:.1f} "
              f"| {100 * r['worst_max_e_y_cg_m']:.1f} |")


if __name__ == "__main__":
    main()
