"""`python -m benchmarks [--quick] [--json FILE]`: latency and throughput, one process run.

Prints a markdown table and writes the JSON of CONTRACT.md (plus more keys). Exit codes:
0 success; 2 bad input (one line on stderr); 1 any other failure, including a fast path that
does not equal its plain counterpart (the JSON is still written, with `"checks"`).
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from collections.abc import Sequence
from importlib.metadata import version

from benchmarks import load
from tubempc.errors import InvalidInputError
from tubempc.experiments.artifacts import check_output_file, json_writer, write_all_atomic
from tubempc.processes import configured_threads, set_threads


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # type: ignore[override]
        raise InvalidInputError(message)


def _settings(quick: bool) -> dict[str, object]:
    if quick:  # every code path and check, few samples: for the test suite
        return {"min_steps": 1, "max_steps_per_episode": 25, "paced_steps": 10,
                "pace_s": 0.002, "plant_s": 5.0, "closed_loop_repeats": 1,
                "collect_episodes": 2, "train_rows": 2048, "train_epochs": 1,
                "sweep_cases": 4, "load_grid": {**load.QUICK_GRID, "controllers": ["std"],
                                                "scenarios": ["dlc-80-0.85"],
                                                "severity": [0.8]}, "load_warm": False,
                "load_repeats": 1}
    return {"min_steps": 2000, "max_steps_per_episode": None, "paced_steps": 400,
            "pace_s": 0.005, "plant_s": 200.0, "closed_loop_repeats": 3,
            "collect_episodes": 16, "train_rows": 60_961, "train_epochs": 3,
            "sweep_cases": 360, "load_grid": load.QUICK_GRID, "load_warm": True,
            "load_repeats": 3}


def run(quick: bool) -> dict[str, object]:
    """Every benchmark with the settings of `quick`; the results as one JSON-ready dict."""
    from benchmarks import latency, throughput  # heavy imports after argument parsing

    cfg = _settings(quick)
    t0 = time.perf_counter()
    out = latency.measure(cfg["min_steps"], cfg["max_steps_per_episode"],  # type: ignore[arg-type]
                          cfg["paced_steps"], cfg["pace_s"])  # type: ignore[arg-type]
    plant = throughput.plant(cfg["plant_s"])  # type: ignore[arg-type]
    plant.update(throughput.closed_loop(cfg["closed_loop_repeats"]))  # type: ignore[arg-type]
    collect, episodes = throughput.collect(cfg["collect_episodes"])  # type: ignore[arg-type]
    training = throughput.training(episodes, cfg["train_rows"],  # type: ignore[arg-type]
                                   cfg["train_epochs"])  # type: ignore[arg-type]
    sweep = throughput.sweep(cfg["sweep_cases"])  # type: ignore[arg-type]
    loaded = {"step.tube-dnn": load.step(warm=bool(cfg["load_warm"])),
              "training": load.training(episodes, cfg["train_rows"],  # type: ignore[arg-type]
                                        cfg["train_epochs"]),  # type: ignore[arg-type]
              "quick_sweep": load.quick_sweep(
                  grid=cfg["load_grid"], repeats=cfg["load_repeats"])}  # type: ignore[arg-type]
    out.update(plant=plant, collect=collect, training=training, sweep=sweep, load=loaded)
    out["settings"] = {**cfg, "quick": quick, "wall_s": time.perf_counter() - t0,
                       "machine": f"{platform.processor() or platform.machine()}, "
                                  f"{os.cpu_count()} CPUs, Python {platform.python_version()}",
                       "versions": {p: version(p) for p in
                                    ("tubempc", "numpy", "daqp", "torch", "cvxpy", "osqp",
                                     "clarabel", "casadi", "comma-deps-acados")}}
    return out


def table(r: dict) -> str:
    """The results as a markdown table."""
    from benchmarks.latency import PAPER_MEAN_MS

    def row(name: str, s: dict, note: str = "") -> str:
        return (f"| {name} | {s['p50_us']:.1f} | {s['p99_us']:.1f} | {s['max_us']:.1f} | "
                f"{s['n']} | {note} |")

    p = r["parts"]["tube-dnn"]
    lines = ["| per step | p50 [us] | p99 [us] | max [us] | steps | note |",
             "|---|---|---|---|---|---|"]
    lines += [row(k, s) for k, s in r["step"].items()]
    lines.append(f"| tube-dnn parts | forward {p['forward_p50_us']:.1f} | build "
                 f"{p['build_p50_us']:.1f} | solve {p['solve_p50_us']:.1f} | | p50 each |")
    lines.append(row("typical (cvxpy + OSQP + torch)", r["typical"],
                     f"{r['typical']['failures']} failures"))
    lines.append(row("typical (cvxpy + Clarabel + torch)", r["typical_clarabel"],
                     f"{r['typical_clarabel']['failures']} failures"))
    lines.append(row("floor (raw forward + raw DAQP)", r["floor"]))
    paced = r["step_paced"]
    lines.append(row(f"tube-dnn, {paced['sleep_ms']:g} ms idle before each step",
                     paced["tube-dnn"], "as in a real loop"))
    lines += ["", "| ratio | value |", "|---|---|",
              f"| speedup vs typical (OSQP), p50 | {r['speedup_vs_typical']:.1f}x |",
              f"| speedup vs typical (Clarabel), p50 | {r['speedup_vs_typical_clarabel']:.1f}x |",
              f"| overhead vs floor, p50 | {r['overhead_vs_floor']:.2f}x |",
              f"| speedup vs nmpc (CasADi + IPOPT), p50 | {r['speedup_vs_nmpc']:.0f}x |",
              f"| speedup vs acados-nmpc (acados RTI + HPIPM), p50 | "
              f"{r['speedup_vs_acados_nmpc']:.1f}x |",
              f"| paper's {PAPER_MEAN_MS} ms mean / our mean | "
              f"{r['speedup_vs_paper_mean']:.0f}x |",
              "", "| throughput | value |", "|---|---|",
              f"| plant, simulated s per wall s | {r['plant']['sim_s_per_wall_s']:.0f} |",
              f"| closed loop, 10 s {r['plant']['closed_loop_scenario']}, tube-dnn, wall | "
              f"{r['plant']['closed_loop_10s_wall_s']:.3f} s |",
              f"| collection, samples/s, 1 worker | "
              f"{r['collect']['samples_per_s_1_worker']:.0f} |",
              f"| collection, samples/s, 2 workers | "
              f"{r['collect']['samples_per_s_2_workers']:.0f} |",
              f"| training, samples/s ({r['training']['train_rows']} rows) | "
              f"{r['training']['samples_per_s']:.0f} |",
              f"| training, s per epoch | {r['training']['s_per_epoch']:.2f} |",
              f"| sweep, 10-s lane changes per minute, tube-dnn, local, "
              f"{r['sweep']['workers']:.0f} workers | {r['sweep']['episodes_per_min_local']:.0f} |",
              f"| sweep, the same on a local Ray (started) | "
              f"{r['sweep']['episodes_per_min_ray']:.0f} ({r['sweep']['ray_over_local']:.2f}x; "
              f"{r['sweep']['episodes_per_min_ray_with_start']:.0f} with its "
              f"{r['sweep']['ray_start_s']:.1f}-s start) |",
              "", "| beside one CPU-bound process | alone | loaded | ratio |", "|---|---|---|---|",
              f"| tube-dnn step p99 (simulate's JSON) [ms] | "
              f"{r['load']['step.tube-dnn']['p99_ms_alone']:.3f} | "
              f"{r['load']['step.tube-dnn']['p99_ms_loaded']:.3f} | "
              f"{r['load']['step.tube-dnn']['p99_loaded_over_alone']:.2f}x |",
              f"| training, samples/s | {r['load']['training']['samples_per_s_alone']:.0f} | "
              f"{r['load']['training']['samples_per_s_loaded']:.0f} | "
              f"{r['load']['training']['loaded_over_alone']:.2f}x |",
              f"| quick sweep, local pool [s] | {r['load']['quick_sweep']['local_s_alone']:.1f} "
              f"| {r['load']['quick_sweep']['local_s_loaded']:.1f} | "
              f"{r['load']['quick_sweep']['local_loaded_over_alone']:.2f}x |",
              f"| quick sweep, Ray [s] | {r['load']['quick_sweep']['ray_s_alone']:.1f} | "
              f"{r['load']['quick_sweep']['ray_s_loaded']:.1f} | local/Ray loaded "
              f"{r['load']['quick_sweep']['local_over_ray_loaded']:.2f}x |",
              "", "| check | max error | tolerance | ok |", "|---|---|---|---|"]
    lines += [f"| {c['check']} | {c['max_abs_error']:.2e} | {c['tolerance']:.0e} | "
              f"{'yes' if c['ok'] else 'NO'} |" for c in r["checks"]]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; see the module docstring."""
    try:
        parser = _Parser(prog="python -m benchmarks", description=__doc__.splitlines()[0])
        parser.add_argument("--quick", action="store_true",
                            help="few samples of everything (the test suite runs this)")
        parser.add_argument("--json", metavar="FILE", help="write the results here")
        args = parser.parse_args(argv)
        target = None if args.json is None else check_output_file(args.json, "--json")
    except InvalidInputError as exc:
        print(f"benchmarks: error: {exc}", file=sys.stderr)
        return 2
    set_threads(configured_threads())  # one thread unless OMP_NUM_THREADS says otherwise
    try:
        results = run(args.quick)
        print(table(results))
        if target is not None:
            write_all_atomic({target: json_writer(results)})
    except KeyboardInterrupt:
        print("benchmarks: interrupted", file=sys.stderr)
        return 1
    except Exception as exc:  # one line for the user, no traceback
        print(f"benchmarks: failed: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    failed = [c["check"] for c in results["checks"] if not c["ok"]]
    if failed:
        print(f"benchmarks: failed checks: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
