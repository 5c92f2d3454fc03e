"""The training-seed spread of the Tube-DNN-MPC on the evaluation scenarios: error bars for the
headline (docs/method.md).

`python -m studies.seeds DATA.npz W_PHYS.json [SEED ...]` trains the Table II
network once per seed on the collected data (early stopping, `PATIENCE`), simulates the
Tube-DNN-MPC and the Tube-MPC (W_PHYS) on both evaluation scenarios and prints RMSE e_y, CG
RMSE and the reduction against the Tube-MPC per seed, with their mean and standard deviation.
"""

from __future__ import annotations

import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from tubempc.errors import InvalidInputError
from tubempc.sim.scenarios import EVALUATION_SCENARIOS

PATIENCE = 30  # epochs; the reproduction's seed-0 model has its best epoch at 30 of 1000


def seed_spread(data: Path, w_phys: Path, seeds: Sequence[int]) -> list[dict[str, object]]:
    """One row per seed: the Tube-DNN-MPC's metrics per evaluation scenario and the best
    epoch; the Tube-MPC's (seed-independent) metrics as the row of seed None."""
    from tubempc.control import make_controller
    from tubempc.learning.config import TrainingConfig
    from tubempc.learning.model_file import save_model
    from tubempc.sim.closed_loop import simulate
    from tubempc.sim.scenarios import get_scenario
    from tubempc.training.dataset import load_dataset
    from tubempc.training.pipeline import train_model
    from tubempc.vehicle.nominal import NominalSettings
    from tubempc.vehicle.params import VehicleParams

    ds = load_dataset(data, NominalSettings(), VehicleParams())
    tube = {sid: simulate(make_controller("tube", w_phys_file=w_phys), get_scenario(sid)).metrics
            for sid in EVALUATION_SCENARIOS}
    rows: list[dict[str, object]] = [{"seed": None, "best_epoch": None, "metrics": tube}]
    with tempfile.TemporaryDirectory() as tmp:
        for seed in seeds:
            model, _ = train_model(ds, TrainingConfig(seed=seed, patience=PATIENCE),
                                   progress=False)
            path = Path(tmp) / f"seed-{seed}.safetensors"
            save_model(path, model)
            metrics = {sid: simulate(make_controller("tube-dnn", model_file=path),
                                     get_scenario(sid)).metrics for sid in EVALUATION_SCENARIOS}
            rows.append({"seed": seed, "best_epoch": model.info.history.best_epoch,
                         "metrics": metrics})
    return rows


def spread_table(rows: list[dict[str, Any]]) -> str:
    """Markdown: per seed RMSE e_y / CG RMSE [cm] and the reduction against the Tube-MPC [%]."""
    tube = rows[0]["metrics"]
    head = "| seed | best epoch | " + " | ".join(
        f"{sid}: RMSE / CG [cm], vs Tube" for sid in EVALUATION_SCENARIOS) + " |"
    lines = [head, "|---|---:|" + "---:|" * len(EVALUATION_SCENARIOS)]
    reductions: dict[str, list[float]] = {sid: [] for sid in EVALUATION_SCENARIOS}
    rmse: dict[str, list[float]] = {sid: [] for sid in EVALUATION_SCENARIOS}
    for row in rows[1:]:
        cells = []
        for sid in EVALUATION_SCENARIOS:
            m, t = row["metrics"][sid], tube[sid]
            red = 100 * (1 - m.rmse_e_y_m / t.rmse_e_y_m)
            reductions[sid].append(red)
            rmse[sid].append(100 * m.rmse_e_y_m)
            cells.append(f"{100 * m.rmse_e_y_m:.2f} / {100 * m.rmse_e_y_cg_m:.2f}, "
                         f"{red:+.1f} %")
        lines.append(f"| {row['seed']} | {row['best_epoch']} | " + " | ".join(cells) + " |")
    lines.append("| mean +- sd | | " + " | ".join(
        f"{np.mean(rmse[s]):.2f} +- {np.std(rmse[s], ddof=1):.2f}, "
        f"{np.mean(reductions[s]):.1f} +- {np.std(reductions[s], ddof=1):.1f} %"
        for s in EVALUATION_SCENARIOS) + " |")
    lines.append("| Tube-MPC | | " + " | ".join(
        f"{100 * tube[s].rmse_e_y_m:.2f} / {100 * tube[s].rmse_e_y_cg_m:.2f}"
        for s in EVALUATION_SCENARIOS) + " |")
    return "\n".join(lines)


def main(argv: Sequence[str]) -> int:
    if len(argv) < 3:
        print("usage: python -m studies.seeds DATA.npz W_PHYS.json SEED SEED [...]",
              file=sys.stderr)
        return 2
    try:
        seeds = [int(s) for s in argv[2:]]
    except ValueError:
        print(f"seeds: must be integers, got {argv[2:]}", file=sys.stderr)
        return 2
    if len(seeds) < 2:
        print("seeds: need at least two for a spread", file=sys.stderr)
        return 2
    try:
        print(spread_table(seed_spread(Path(argv[0]), Path(argv[1]), seeds)))
    except InvalidInputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
