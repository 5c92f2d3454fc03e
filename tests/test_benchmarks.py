"""`python -m benchmarks --quick`: runs every benchmark on few samples, its fast-path checks
pass, and the JSON has every key of CONTRACT.md (timings are not asserted)."""

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CONTRACT_KEYS = {
    "step": {"std": ("p50_us", "p99_us", "max_us"), "tube": ("p50_us", "p99_us", "max_us"),
             "tube-dnn": ("p50_us", "p99_us", "max_us")},
    "parts": {"tube-dnn": ("forward_p50_us", "build_p50_us", "solve_p50_us")},
    "typical": ("p50_us", "p99_us"),
    "floor": ("p50_us", "p99_us"),
    "plant": ("sim_s_per_wall_s", "closed_loop_10s_wall_s"),
    "collect": ("samples_per_s_1_worker", "samples_per_s_2_workers"),
    "training": ("samples_per_s", "s_per_epoch"),
    "sweep": ("episodes_per_min_local", "episodes_per_min_ray"),
}


def _positive(value: object) -> bool:
    return isinstance(value, int | float) and math.isfinite(value) and value > 0


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "benchmarks", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=900)  # the quick run
    # took 250-330 s on 2 shared cores beside the suite since the 20-step tubes (their exact
    # containment metric, docs/benchmarks.md); a hang still fails


@pytest.mark.slow
def test_quick_benchmark_checks_pass_and_json_is_complete(tmp_path):
    out = tmp_path / "bench.json"
    proc = _run("--quick", "--json", str(out))
    assert proc.returncode == 0, proc.stderr
    r = json.loads(out.read_text())
    for section, keys in CONTRACT_KEYS.items():
        if isinstance(keys, dict):
            for name, sub in keys.items():
                assert all(_positive(r[section][name][k]) for k in sub), (section, name)
        else:
            assert all(_positive(r[section][k]) for k in keys), section
    assert _positive(r["speedup_vs_typical"]) and _positive(r["overhead_vs_floor"])
    from tubempc.control import controller_names  # every registered controller is timed
    assert set(r["step"]) == set(controller_names())
    assert all(_positive(s["p50_us"]) and _positive(s["p99_us"]) for s in r["step"].values())
    assert _positive(r["speedup_vs_nmpc"])
    assert _positive(r["speedup_vs_acados_nmpc"])
    load = r["load"]  # alone and beside a CPU-bound process, in the same run
    assert all(_positive(load["step.tube-dnn"][k]) for k in ("p99_ms_alone", "p99_ms_loaded"))
    assert all(_positive(load["training"][k]) for k in ("samples_per_s_alone",
                                                        "samples_per_s_loaded"))
    assert all(_positive(load["quick_sweep"][f"{b}_s_{w}"]) for b in ("local", "ray")
               for w in ("alone", "loaded"))
    # the interior-point peer solves every step; the ADMM peer's failures (its iteration limit
    # on corridor-exhausted steps) are reported in the table, not asserted
    assert r["typical_clarabel"]["failures"] == 0 and r["typical"]["failures"] >= 0
    names = {c["check"] for c in r["checks"]}
    assert {"qp_workspace_vs_cold_daqp", "qp_workspace_vs_quadprog", "residual_kernel_vs_plain",
            "cached_bounds_vs_plain", "typical_clarabel_vs_ours"} <= names
    assert r["typical_deviation"]["osqp_max_abs_rad"] >= 0.0
    assert all(c["ok"] for c in r["checks"]), r["checks"]
    assert "| tube-dnn |" in proc.stdout  # the markdown table


def test_bad_output_path_is_one_line_and_exit_2(tmp_path):
    proc = _run("--json", str(tmp_path))  # a folder, not a file
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and "is a folder" in proc.stderr
    assert _run("--bogus").returncode == 2
