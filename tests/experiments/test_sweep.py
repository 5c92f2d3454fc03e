"""`tubempc sweep`: the grid file, the store that survives a kill, the backends, the outputs."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest

from tubempc.errors import InvalidInputError
from tubempc.experiments.cli import main
from tubempc.experiments.sweep import (
    STORE,
    cases_from_grid,
    load_grid,
    read_store,
    strip_timings,
    sweep,
)

ROOT = Path(__file__).resolve().parents[2]
SMALL = {"controllers": ["std", {"name": "tube-dnn+feedforward", "label": "dnn-ff"}],
         "scenarios": ["dlc-80-0.85"], "severity": [0.7, 1.1], "duration_s": 3.0}


def test_grid_is_the_cartesian_product_plus_explicit_cases():
    doc = {**SMALL, "plants": ["two-track", {"name": "two-track", "label": "heavy",
                                             "params": {"mass": 1836}}],
           "seeds": [0, 1], "mu": {"start": 0.3, "stop": 0.5, "step": 0.1},
           "case": [{"controller": "std", "scenario": "dlc-100-0.3", "severity": 1.3}]}
    cases = cases_from_grid(doc)
    assert len(cases) == 2 * 2 * 1 * 3 * 2 * 2 + 1
    assert {c.mu for c in cases} == {0.3, 0.4, 0.5, None}
    assert {c.controller for c in cases} == {"std", "dnn-ff"}
    assert cases[-1].scenario == "dlc-100-0.3" and cases[-1].severity == 1.3
    heavy = [c for c in cases if c.plant == "heavy"]
    assert heavy and json.loads(heavy[0].plant_params) == {"mass": 1836}
    seeded = cases_from_grid({**SMALL, "seeds": [3], "controllers": [
        {"name": "tube-dnn", "options": {"model_file": "m-{seed}.safetensors"}}]})
    assert json.loads(seeded[0].controller_options) == {"model_file": "m-3.safetensors"}


def test_friction_axes_multiply_the_grid_and_reach_the_loop(tmp_path):
    doc = {"controllers": ["std"], "scenarios": ["dlc-80-0.85"], "duration_s": 6.0,
           "mu_profile": ["constant", "step:0.4@60"],
           "mu_knowledge": ["oracle", "stale", "estimated"]}
    cases = cases_from_grid(doc)
    assert len(cases) == 6 and len({c.key("x") for c in cases}) == 6
    assert {(c.mu_profile, c.mu_knowledge) for c in cases} == {
        (p, k) for p in ("constant", "step:0.4@60") for k in ("oracle", "stale", "estimated")}
    sweep(cases, tmp_path, workers=1, progress=False)
    rows = {(r["mu_profile"], r["mu_knowledge"]): r for r in read_store(tmp_path)}
    assert rows[("step:0.4@60", "stale")]["mu_known_rmse"] > 0.1
    assert rows[("step:0.4@60", "oracle")]["mu_delay_s"] == 0.0
    summary = (tmp_path / "summary.md").read_text()
    assert "| step:0.4@60 | stale |" in summary and "(1 never)" in summary


@pytest.mark.parametrize("change, fragment", [
    ({"speeds": [80]}, "unknown key 'speeds'"),
    ({"severity": [2.0]}, "severity"),
    ({"severity": "0.8"}, "severity: must be a non-empty list"),
    ({"scenarios": ["nope"]}, "unknown 'nope'"),
    ({"plants": [{"name": "two-track", "params": {"mass_kg": 1}}]}, "mass_kg"),
    ({"case": [{"controller": "pid", "scenario": "dlc-80-0.85"}]}, "unknown controller 'pid'"),
    ({"seeds": [0.5]}, "seeds: must hold integers"),
    ({"controllers": [{"name": "std", "opts": {}}]}, "unknown key 'opts'"),
    ({"controllers": ["std", {"name": "std", "options": {"solver": "quadprog"}}]}, "twice"),
    ({"case": [{"scenario": "dlc-80-0.85"}]}, "needs a controller and a scenario"),
    ({"case": [{"controller": "std", "scenario": "dlc-80-0.85", "seed": "x"}]}, "integer"),
    ({"duration_s": True}, "duration_s"),
    ({"duration_s": 0.01}, "duration_s"),
    ({"mu_knowledge": ["psychic"]}, "mu-knowledge: must be one of oracle, stale, estimated"),
    ({"mu_knowledge": "oracle"}, "mu_knowledge: must be a non-empty list of strings"),
    ({"mu_profile": ["step:x"]}, "mu-profile: 'step:x' has a number"),
    ({"case": [{"controller": "std", "scenario": "dlc-80-0.85", "mu_profile": 3}]},
     "mu_profile must be a string"),
])
def test_bad_grids_are_refused_by_name(change, fragment):
    with pytest.raises(InvalidInputError, match=fragment.replace("(", r"\(")):
        cases_from_grid({**SMALL, **change})


def test_a_sweep_stores_every_case_once_and_a_rerun_skips_them(tmp_path):
    cases = cases_from_grid(SMALL)
    first = sweep(cases, tmp_path, workers=1, progress=False)
    assert (first.cases, first.ran, first.skipped) == (4, 4, 0)
    again = sweep(cases, tmp_path, workers=2, progress=False)
    assert (again.ran, again.skipped) == (0, 4)
    rows = read_store(tmp_path)
    assert len(rows) == 4 and len({r["case_id"] for r in rows}) == 4
    table = pd.read_parquet(tmp_path / "results.parquet")
    assert len(table) == 4 and set(table["controller"]) == {"std", "dnn-ff"}
    assert {"case_id", "rmse_e_y_m", "diverged", "severity", "plant", "seed"} <= set(table)
    # Independent: the sweep's row equals a direct closed loop of the same case.
    from tubempc.control import make_controller
    from tubempc.sim.closed_loop import simulate
    from tubempc.sim.scenarios import get_scenario

    direct = simulate(make_controller("std"), get_scenario("dlc-80-0.85").with_overrides(
        severity=1.1), duration=3.0).metrics
    row = table[(table["controller"] == "std") & (table["severity"] == 1.1)].iloc[0]
    assert row["rmse_e_y_m"] == direct.rmse_e_y_m
    assert len(pd.read_csv(tmp_path / "results.csv")) == 4
    assert "| std | two-track | dlc-80-0.85 |" in (tmp_path / "summary.md").read_text()
    for name in ("severity.png", "heatmap_rmse.png", "failures.png"):
        assert (tmp_path / "figures" / name).stat().st_size > 0


def test_workers_do_not_change_the_metrics(tmp_path):
    cases = cases_from_grid(SMALL)
    sweep(cases, tmp_path / "one", workers=1, progress=False)
    sweep(cases, tmp_path / "two", workers=2, progress=False)
    a = {r["case_id"]: strip_timings(r) for r in read_store(tmp_path / "one")}
    b = {r["case_id"]: strip_timings(r) for r in read_store(tmp_path / "two")}
    assert a == b


@pytest.mark.slow
def test_ray_gives_the_local_metrics(tmp_path):
    cases = cases_from_grid(SMALL)
    sweep(cases, tmp_path / "local", workers=2, progress=False)
    sweep(cases, tmp_path / "ray", backend="ray", workers=2, progress=False)
    a = {r["case_id"]: strip_timings(r) for r in read_store(tmp_path / "local")}
    b = {r["case_id"]: strip_timings(r) for r in read_store(tmp_path / "ray")}
    assert a == b and len(a) == 4


@pytest.mark.slow
def test_sigkill_then_rerun_completes_the_grid_without_duplicates(tmp_path):
    grid = tmp_path / "grid.toml"
    grid.write_text('controllers = ["std", "tube"]\nscenarios = ["dlc-80-0.85"]\n'
                    'severity = {start = 0.5, stop = 1.2, step = 0.1}\nduration_s = 4.0\n')
    out = tmp_path / "out"
    argv = [sys.executable, "-m", "tubempc.experiments.cli", "sweep", "--grid", str(grid),
            "--out", str(out), "--workers", "2"]
    proc = subprocess.Popen(argv, cwd=ROOT, start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    store = out / STORE
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        if store.exists() and store.read_bytes().count(b"\n") >= 3:
            break
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)  # the sweep and its workers, mid-run
    proc.wait()
    before = store.read_bytes().count(b"\n")
    assert 3 <= before < 16
    with open(store, "ab") as fh:  # as if killed while writing a line
        fh.write(b'{"case_id": "half')
    assert main(["sweep", "--grid", str(grid), "--out", str(out), "--workers", "2"]) == 0
    rows = read_store(out)
    ids = [r["case_id"] for r in rows]
    assert len(ids) == len(set(ids)) == 16
    assert len(pd.read_parquet(out / "results.parquet")) == 16


def test_cli_report_redraws_and_refuses_bad_input(tmp_path, capsys):
    grid = tmp_path / "g.toml"
    grid.write_text('controllers = ["std"]\nscenarios = ["dlc-80-0.85"]\nduration_s = 2.0\n')
    out = tmp_path / "s"
    assert main(["sweep", "--grid", str(grid), "--out", str(out), "--workers", "1"]) == 0
    (out / "summary.md").unlink()
    assert main(["sweep", "--report", str(out)]) == 0
    assert (out / "summary.md").exists()
    capsys.readouterr()
    assert main(["sweep", "--report", str(tmp_path / "none")]) == 2
    assert main(["sweep", "--grid", str(grid)]) == 2
    assert main(["sweep", "--grid", str(tmp_path / "missing.toml"), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and "missing.toml" in err[-1] and "no such file" in err[-1]


def test_example_grids_are_valid():
    for grid in sorted((ROOT / "examples" / "grids").glob("*.toml")):
        assert load_grid(grid)


def test_a_model_from_another_plant_fails_before_any_case_runs(tmp_path):
    doc = {"controllers": ["tube"], "plants": ["commonroad-std"],
           "scenarios": ["dlc-80-0.85"], "duration_s": 1.0}
    with pytest.raises(InvalidInputError, match="measured on 'two-track'"):
        sweep(cases_from_grid(doc), tmp_path, workers=1, progress=False)
    assert read_store(tmp_path) == []


def test_structured_options_are_tables_of_their_fields():
    from tubempc.control import LQRWeights
    from tubempc.experiments.sweep import controller_options, encode_options

    lqr = {"Q": [1.0, 1.0, 0.01, 0.01], "R": 10.0}
    (case,) = cases_from_grid({"controllers": [{"name": "tube", "options": {"lqr": lqr}}],
                               "scenarios": ["dlc-80-0.85"]})
    built = controller_options(case)["lqr"]
    assert built == LQRWeights((1.0, 1.0, 0.01, 0.01), 10.0)
    assert json.loads(encode_options({"lqr": built})) == {"lqr": {**lqr, "Q": lqr["Q"]}}
    (bad,) = cases_from_grid({"controllers": [{"name": "tube", "options": {"lqr": {"S": 1}}}],
                              "scenarios": ["dlc-80-0.85"]})
    with pytest.raises(InvalidInputError, match="lqr"):
        controller_options(bad)
    with pytest.raises(InvalidInputError, match="must be tables of fields"):
        cases_from_grid({"controllers": [{"name": "tube", "options": {"lqr": 3}}],
                         "scenarios": ["dlc-80-0.85"]})


class _FailingPlant:
    """A plant whose reset raises (as CommonRoad's multi-body equilibrium solve can)."""

    name = "failing"

    def __init__(self, params=None):  # the factory signature
        from tubempc.vehicle import VehicleParams

        self.params = VehicleParams() if params is None else params

    def reset(self, X, Y, psi, v_x):
        raise RuntimeError("no equilibrium")

    def step(self, delta_cmd, dt, *, mu, v_target):  # the protocol's
        raise AssertionError("never reached: reset raises")


def make_failing_plant(params=None):
    return _FailingPlant(params)


def test_a_failing_case_is_a_row_and_the_grid_completes(tmp_path):
    doc = {"controllers": ["std"], "plants": ["two-track",
           "tests.experiments.test_sweep:make_failing_plant"], "scenarios": ["dlc-80-0.85"],
           "duration_s": 2.0}
    done = sweep(cases_from_grid(doc), tmp_path, workers=1, progress=False)
    assert done.ran == 2
    table = pd.read_parquet(tmp_path / "results.parquet")
    failed = table[table["error"].notna()]
    assert len(failed) == 1 and "RuntimeError: no equilibrium" in failed.iloc[0]["error"]
    assert "## Failed cases" in (tmp_path / "summary.md").read_text()


def test_a_rewritten_file_is_a_new_case_and_a_new_controller(tmp_path):
    """Regression (review): the workers' controller cache was keyed by the file's path, so a
    W file rewritten in place gave the old file's results under the new case id."""
    from tubempc.control.bound import default_w_phys_path

    w = tmp_path / "w.json"
    doc = json.loads(default_w_phys_path().read_text())
    w.write_text(json.dumps(doc))
    grid = {"controllers": [{"name": "tube", "options": {"w_phys_file": str(w)}}],
            "scenarios": ["dlc-80-0.85"], "duration_s": 3.0}
    sweep(cases_from_grid(grid), tmp_path / "a", workers=1, progress=False)
    doc["w_bar"] = {k: [[0.5 * x for x in row] for row in v] for k, v in doc["w_bar"].items()}
    w.write_text(json.dumps(doc))
    sweep(cases_from_grid(grid), tmp_path / "b", workers=1, progress=False)
    (a,), (b,) = read_store(tmp_path / "a"), read_store(tmp_path / "b")
    assert a["case_id"] != b["case_id"]
    assert b["corridor_tightening_iN_frac"] == pytest.approx(
        0.5 * a["corridor_tightening_iN_frac"], rel=1e-9)  # the margin is linear in w_bar


def test_outputs_show_the_last_grid_only(tmp_path):
    sweep(cases_from_grid({**SMALL, "severity": [0.7]}), tmp_path, workers=1, progress=False)
    sweep(cases_from_grid({**SMALL, "severity": [1.1]}), tmp_path, workers=1, progress=False)
    assert len(read_store(tmp_path)) == 4  # both grids stay in the store ...
    assert main(["sweep", "--report", str(tmp_path)]) == 0
    table = pd.read_parquet(tmp_path / "results.parquet")
    assert set(table["severity"]) == {1.1} and len(table) == 2  # ... the outputs are the last
