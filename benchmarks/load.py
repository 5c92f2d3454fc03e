"""Alone and beside one CPU-bound process, in one run: the Tube-DNN-MPC's step as `tubempc
simulate` reports it, training throughput, and the quick sweep on the local pool and on Ray.

The competitor is one single-threaded busy loop, a stand-in for the other job on a shared
machine; on two cores it takes one, so a process with one thread keeps the other.
"""

from __future__ import annotations

import contextlib
import json
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path

STEP_SCENARIO = "dlc-80-0.85"
QUICK_GRID = {"controllers": ["std", "tube", "tube-dnn"], "plants": ["two-track"],
              "scenarios": ["dlc-80-0.85", "dlc-100-0.3"], "severity": [0.8, 1.2],
              "seeds": [0]}  # examples/grids/quick.toml (the examples are not installed)


@contextlib.contextmanager
def competitor() -> Iterator[None]:
    """One CPU-bound process running while the block runs."""
    proc = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        time.sleep(0.5)  # scheduled and spinning
        yield
    finally:
        proc.kill()
        proc.wait()


def _pair(measure: Callable[[], float], repeats: int = 1) -> tuple[float, float]:
    """`measure()` alone, then beside the competitor; with `repeats` > 1, the medians of that
    many such pairs (alone and loaded interleaved, so that a change of the machine's other
    load falls on both)."""
    alone, loaded = [], []
    for _ in range(repeats):
        alone.append(measure())
        with competitor():
            loaded.append(measure())
    return statistics.median(alone), statistics.median(loaded)


def step(controller: str = "tube-dnn", warm: bool = True) -> dict[str, float]:
    """`tubempc simulate --controller C --scenario dlc-80-0.85 --json F` (its defaults,
    threads included) alone and loaded: the JSON's step-time p50 and p99 [ms]; `warm`: one
    unmeasured run first (numba's cache, the packaged model's first read)."""
    runs: list[dict[str, float]] = []

    def once() -> float:
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "m.json"
            subprocess.run([sys.executable, "-m", "tubempc.experiments.cli", "simulate",
                            "--controller", controller, "--scenario", STEP_SCENARIO,
                            "--json", str(out)], check=True, capture_output=True)
            runs.append(json.loads(out.read_text()))
        return float(runs[-1]["step_time_p99_ms"])

    if warm:
        once()
        runs.clear()
    alone, loaded = _pair(once)
    return {"p99_ms_alone": alone, "p99_ms_loaded": loaded, "p99_loaded_over_alone":
            loaded / alone, "p50_ms_alone": float(runs[0]["step_time_p50_ms"]),
            "p50_ms_loaded": float(runs[1]["step_time_p50_ms"])}


def training(episodes: list, rows: int, epochs: int) -> dict[str, float]:
    """`throughput.training` alone and loaded: samples per second."""
    from benchmarks import throughput

    alone, loaded = _pair(lambda: throughput.training(episodes, rows, epochs)["samples_per_s"])
    return {"samples_per_s_alone": alone, "samples_per_s_loaded": loaded,
            "loaded_over_alone": loaded / alone}


def quick_sweep(workers: int = 2, grid: dict[str, object] = QUICK_GRID, repeats: int = 3
                ) -> dict[str, float]:
    """The quick grid (12 cases) on the local pool and on a local Ray, alone and loaded:
    wall seconds of each sweep into a fresh store, medians of `repeats` (Ray's start
    excluded; each backend warmed by one unmeasured sweep first, so that no measurement pays
    for compiling the plant, and both measured warm: Ray's workers and the local pool, which
    one process keeps between its sweeps; `local_s_first`: that first local sweep, the pool
    forked and warmed)."""
    import ray

    from tubempc.experiments.sweep import cases_from_grid, sweep

    cases = cases_from_grid(grid)
    out: dict[str, float] = {"cases": float(len(cases)), "workers": float(workers)}

    def timed(backend: str) -> float:
        with tempfile.TemporaryDirectory() as tmp:
            return sweep(cases, Path(tmp) / "s", backend=backend, workers=workers,
                         progress=False).seconds

    out["local_s_first"] = timed("local")
    out["local_s_alone"], out["local_s_loaded"] = _pair(lambda: timed("local"), repeats)
    ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
    try:
        timed("ray")
        out["ray_s_alone"], out["ray_s_loaded"] = _pair(lambda: timed("ray"), repeats)
    finally:
        ray.shutdown()
    out["local_loaded_over_alone"] = out["local_s_loaded"] / out["local_s_alone"]
    out["local_over_ray_alone"] = out["local_s_alone"] / out["ray_s_alone"]
    out["local_over_ray_loaded"] = out["local_s_loaded"] / out["ray_s_loaded"]
    return out


def threads_choice(thread_counts: tuple[int, ...] = (1, 2), epochs: int = 3) -> dict[str, object]:
    """The default thread count's evidence: `tubempc train` (a 40-episode collection,
    `epochs` epochs) and `tubempc simulate --controller tube-dnn` wall seconds and step p99 at
    each `--threads`, alone and loaded."""
    out: dict[str, object] = {}
    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp) / "d.npz"
        _cli("collect", "--out", str(data), "--episodes", "40", "--workers", "1")
        for n in thread_counts:
            def train(n: int = n) -> float:
                model = Path(tmp) / f"m{n}.safetensors"
                t0 = time.perf_counter()
                _cli("train", "--data", str(data), "--out", str(model), "--epochs", str(epochs),
                     "--threads", str(n), "--force")
                return time.perf_counter() - t0

            def step_p99(n: int = n) -> float:
                json_out = Path(tmp) / f"s{n}.json"
                _cli("simulate", "--controller", "tube-dnn", "--scenario", STEP_SCENARIO,
                     "--json", str(json_out), "--threads", str(n))
                return float(json.loads(json_out.read_text())["step_time_p99_ms"])

            train_alone, train_loaded = _pair(train)
            step_alone, step_loaded = _pair(step_p99)
            out[f"threads_{n}"] = {"train_s_alone": train_alone, "train_s_loaded": train_loaded,
                                   "step_p99_ms_alone": step_alone,
                                   "step_p99_ms_loaded": step_loaded}
    return out


def _cli(*args: str) -> None:
    subprocess.run([sys.executable, "-m", "tubempc.experiments.cli", *args], check=True,
                   capture_output=True)
