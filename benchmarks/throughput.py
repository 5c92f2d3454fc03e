"""Throughput of the plant, of a closed-loop run, of data collection and of training."""

from __future__ import annotations

import math
import time

import numpy as np
import torch

from tubempc.control import make_controller
from tubempc.learning.config import TrainingConfig
from tubempc.sim.closed_loop import simulate
from tubempc.sim.scenarios import get_scenario
from tubempc.training.collect import Envelope, run_episodes, sample_episodes
from tubempc.training.dataset import episode_rows
from tubempc.training.network import train_residual_model
from tubempc.vehicle import VehicleParams
from tubempc.vehicle.nominal import NominalSettings
from tubempc.vehicle.plant import Plant, initial_plant_state

CLOSED_LOOP_SCENARIO = "dlc-80-0.85"
CLOSED_LOOP_S = 10.0  # [s] simulated


def plant(simulated_s: float) -> dict[str, float]:
    """The nonlinear plant alone (RK4 at 1 kHz) under a slalom steering, 20-Hz commands."""
    params, Ts = VehicleParams(), 0.05
    p = Plant(params, 1e-3)
    state = initial_plant_state(0.0, 0.0, 0.0, 80 / 3.6, params)
    n = int(round(simulated_s / Ts))
    p.step(state, 0.0, 0.0, 0.85, Ts)  # compile before timing
    t0 = time.perf_counter()
    for k in range(n):
        state = p.step(state, 0.03 * math.sin(2 * math.pi * 0.5 * k * Ts), 50.0, 0.85, Ts).state
    wall = time.perf_counter() - t0
    return {"sim_s_per_wall_s": n * Ts / wall, "plant_simulated_s": n * Ts}


def closed_loop(repeats: int) -> dict[str, object]:
    """Wall time of `simulate` over 10 s of the 80 km/h lane change: a new controller (its
    per-speed set-up included), the loop with the 1-kHz plant, and the metrics (tube
    containment included); median of `repeats`, per controller."""
    scenario = get_scenario(CLOSED_LOOP_SCENARIO)
    walls: dict[str, list[float]] = {"std": [], "tube": [], "tube-dnn": []}
    for _ in range(repeats):
        for name, times in walls.items():
            t0 = time.perf_counter()
            simulate(make_controller(name), scenario, duration=CLOSED_LOOP_S)
            times.append(time.perf_counter() - t0)
    return {"closed_loop_10s_wall_s": float(np.median(walls["tube-dnn"])),
            "closed_loop_10s_wall_s_by_controller": {k: float(np.median(v))
                                                     for k, v in walls.items()},
            "closed_loop_scenario": CLOSED_LOOP_SCENARIO}


def collect(n_episodes: int) -> tuple[dict[str, float], list]:
    """Collection samples (20-Hz steps) per second with 1 and 2 worker processes, from the
    envelope's episodes (seed 0); also returns the episodes (for the training benchmark)."""
    specs = sample_episodes(Envelope(), n_episodes, seed=0)
    out: dict[str, float] = {"episodes": n_episodes}
    data: list = []
    for workers, key in ((1, "samples_per_s_1_worker"), (2, "samples_per_s_2_workers")):
        t0 = time.perf_counter()
        data = run_episodes(specs, workers, progress=False)
        wall = time.perf_counter() - t0
        out[key] = sum(len(d.u) for d in data) / wall
    out["samples"] = sum(len(d.u) for d in data)
    return out, data


def training(episodes: list, rows: int, epochs: int) -> dict[str, float]:
    """Adam epochs of the Table II network over `rows` training rows (the collected rows tiled
    to that count; the cost does not depend on the values), validation pass included."""
    nominal, params = NominalSettings(), VehicleParams()
    parts = [episode_rows(d, nominal, params) for d in episodes]
    xi = np.concatenate([p["xi"] for p in parts])
    w = np.concatenate([p["w"] for p in parts])
    n_val = max(1, rows // 8)  # the full run's split: about 1 validation row per 8 train rows
    reps = -(-(rows + n_val) // len(xi))
    xi, w = np.tile(xi, (reps, 1)), np.tile(w, (reps, 1))
    config = TrainingConfig(epochs=epochs)
    warm = min(rows, 512)  # torch's first-call set-up, not per-epoch cost
    train_residual_model(xi[:warm], w[:warm], xi[:8], w[:8], TrainingConfig(epochs=1),
                         progress=False)
    t0 = time.perf_counter()
    train_residual_model(xi[:rows], w[:rows], xi[rows:rows + n_val], w[rows:rows + n_val],
                         config, progress=False)
    wall = time.perf_counter() - t0
    return {"samples_per_s": rows * epochs / wall, "s_per_epoch": wall / epochs,
            "train_rows": rows, "epochs": epochs, "torch_threads": torch.get_num_threads()}


def sweep(n_cases: int, workers: int = 2) -> dict[str, float]:
    """Sweep throughput: `n_cases` ten-second lane changes (dlc-80-0.85 at severities spread
    over 0.5-1.4) with the Tube-DNN-MPC, on the local pool and on a local Ray, each on
    `workers` processes into a fresh store; episodes per minute of the whole sweep (the pool's
    start, controller set-up and the store included; Ray's start reported apart, and with)."""
    import tempfile
    from pathlib import Path

    from tubempc.experiments.sweep import cases_from_grid
    from tubempc.experiments.sweep import sweep as run_sweep

    severities = [round(0.5 + 0.9 * i / max(n_cases - 1, 1), 4) for i in range(n_cases)]
    cases = cases_from_grid({"controllers": ["tube-dnn"], "scenarios": [CLOSED_LOOP_SCENARIO],
                             "severity": severities, "duration_s": CLOSED_LOOP_S})
    import ray

    out: dict[str, float] = {"cases": float(n_cases), "workers": float(workers)}
    with tempfile.TemporaryDirectory() as tmp:
        done = run_sweep(cases, Path(tmp) / "local", workers=workers, progress=False)
        out["episodes_per_min_local"] = 60.0 * done.ran / done.seconds
        t0 = time.perf_counter()  # Ray's start is a fixed cost, measured apart
        ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
        out["ray_start_s"] = time.perf_counter() - t0
        try:
            done = run_sweep(cases, Path(tmp) / "ray", backend="ray", workers=workers,
                             progress=False)
        finally:
            ray.shutdown()
        out["episodes_per_min_ray"] = 60.0 * done.ran / done.seconds
        out["episodes_per_min_ray_with_start"] = 60.0 * done.ran / (done.seconds
                                                                    + out["ray_start_s"])
    out["ray_over_local"] = out["episodes_per_min_ray"] / out["episodes_per_min_local"]
    return out
