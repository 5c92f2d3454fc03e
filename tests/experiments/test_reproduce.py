"""`tubempc reproduce --quick` end to end: files, CONTRACT keys, the cache, interruption, config."""

import json

import pytest

from tubempc.control import PEERS
from tubempc.control.lifting import MPCWeights
from tubempc.errors import InvalidInputError
from tubempc.experiments.cli import main
from tubempc.experiments.config import (
    ControllerConfig,
    ReproduceConfig,
    config_from_dict,
    config_to_toml,
    load_config,
    quick_config,
)
from tubempc.experiments.severity import first_failure

METRIC_KEYS = {"controller", "scenario", "speed_kmh", "mu", "rmse_e_y_m", "max_e_y_m",
               "rmse_e_y_cg_m", "max_e_y_cg_m", "rmse_e_phi_rad", "step_time_mean_ms",
               "step_time_p50_ms", "step_time_p99_ms", "violation_steps", "clipped_steps",
               "slack_steps", "fallback_steps", "infeasible_steps"}


def report_text(folder):
    return (folder / "report.md").read_text()


@pytest.fixture
def quick_run(quick_reproduction):
    return quick_reproduction


def test_quick_run_writes_every_file_with_the_contract_keys(quick_run):
    for name in ("report.md", "results.json", "config.toml", "fig2.png", "fig3.png"):
        assert (quick_run / name).stat().st_size > 0
    doc = json.loads((quick_run / "results.json").read_text())
    assert set(doc) >= {"scenarios", "paper", "reduction_vs_tube_pct", "w_phys", "w_err",
                        "hashes", "versions", "stage_seconds"}
    for sid in ("dlc-80-0.85", "dlc-100-0.3"):
        for c in ("std", "tube", "tube-dnn"):
            assert METRIC_KEYS <= set(doc["scenarios"][sid][c])
            assert doc["paper"][sid][c]["rmse_e_y_m"] > 0
        red = doc["reduction_vs_tube_pct"][sid]
        by = doc["scenarios"][sid]
        assert red == pytest.approx(100 * (1 - by["tube-dnn"]["rmse_e_y_m"]
                                           / by["tube"]["rmse_e_y_m"]))
    assert len(doc["w_phys"]) == 4 and len(doc["w_err"]) == MPCWeights().N_p  # one per step
    # the severity curves (CONTRACT keys) and the difficulty-matched tables
    curve_keys = {"severity", "rmse_e_y_m", "max_e_y_m", "rmse_e_y_cg_m", "max_e_y_cg_m",
                  "rmse_e_phi_rad", "violation_steps", "diverged"}
    assert set(doc["severity_curves"]) == {"dlc-80-0.85", "dlc-100-0.3"}
    everyone = {"std", "tube", "tube-dnn", *PEERS, *ControllerConfig().extra}
    for by in doc["severity_curves"].values():
        assert set(by) == everyone
        for points in by.values():
            assert [p["severity"] for p in points] == [0.8, 1.2]
            assert all(curve_keys <= set(p) for p in points)
    for sid in ("paper-80-0.85", "paper-100-0.3"):
        assert set(doc["scenarios"][sid]) == everyone
        assert doc["paper"][sid] == doc["paper"][sid.replace("paper", "dlc")]
        assert sid in doc["reduction_vs_tube_pct"]
    assert (quick_run / "fig4.png").stat().st_size > 0
    assert "## Severity curves" in report_text(quick_run)
    assert "## Evaluation runs against the training envelope" in report_text(quick_run)
    for by in doc["envelope_exceedance"].values():
        for e in by.values():
            assert 0.0 <= e["share_outside"] <= 1.0 and set(e["excess"]) >= {"e_y", "mu"}
    report = (quick_run / "report.md").read_text()
    # the peers: under scenarios.<id>.<name>, in `peers` and their own table, not Table III's
    peers = doc["peers"]
    assert peers["controllers"] == ["std", "tube", "tube-dnn", *PEERS]
    for sid, by in doc["scenarios"].items():
        for name in PEERS:
            assert METRIC_KEYS <= set(by[name])
            assert peers["scenarios"][sid][name]["rmse_e_y_m"] == by[name]["rmse_e_y_m"]
    for cond, by in peers["fails_at"].items():
        assert set(by) == {"std", "tube", "tube-dnn", *PEERS}  # the peers' table: not extra
        for name, sev in by.items():
            assert sev == first_failure(doc["severity_curves"][cond][name])
    table3 = report.split("## Table III: ")[1].split("\n## ")[0]
    assert "`nmpc`" not in table3 and "## Peers" in report and "| `nmpc` |" in report
    assert "Table III" in report and "Table IV" in report and "(9.70)" in report
    # the friction study: the quick run's three under every knowledge on one drop scenario
    friction = doc["friction"]["closed_loop"]
    assert set(friction) == {"dlc-80-0.85-drop-0.3"}
    for by in friction.values():
        assert set(by) == {"std", "tube", "tube-dnn"}
        for points in by.values():
            assert set(points) == {"oracle", "stale", "estimated"}
            assert points["oracle"]["mu_known_rmse"] == 0.0
            assert points["stale"]["mu_delay_s"] is None  # never: NaN in JSON is null
    section = report.split("## Friction that changes under the car")[1].split("\n## ")[0]
    assert "| tube-dnn |" in section and ("found in" in section or "never found" in section)
    assert load_config(quick_run / "config.toml") == quick_config()
    # calibration: on the built-in plant the paper's car is used (with the default kinematics,
    # rigid-body since round 5), and the rule ran and says why
    cal = doc["calibration"]
    assert cal["used"] == "table1" and cal["preview_kinematics"] == "rigid-body"
    assert cal["identified"]["C_f"]["value"] == pytest.approx(-5.0e4, rel=0.1)
    assert cal["plant_true"]["C_f"] == -5.0e4
    assert cal["choice"]["preview_kinematics"] == "rigid-body" and cal["choice"]["reason"]
    assert "## Calibration" in report and (quick_run / "calibration.png").stat().st_size > 0


def test_second_run_reuses_every_stage(quick_reproduction_copy, caplog):
    """Hardening (a cached stage printed its original compute time as if it ran now): a reused
    stage says it was reused and whose seconds those are."""
    import logging

    with caplog.at_level(logging.INFO):
        assert main(["reproduce", "--quick", "--out", str(quick_reproduction_copy)]) == 0
    doc = json.loads((quick_reproduction_copy / "results.json").read_text())
    assert set(doc["cached_stages"]) == {"calibrate", "collect", "bound", "train",
                                         "learned-plan", "simulate", "severity", "friction"}
    lines = [r.getMessage() for r in caplog.records if r.getMessage().startswith("stage train:")]
    assert lines and all("up to date (reused; it took" in m and "when computed" in m
                         for m in lines)


def test_quick_report_opens_with_a_smoke_test_banner(quick_run):
    """Hardening (the quick run's report had no banner and its numbers contradict the full
    run's): a run smaller than the full one says so first, naming what is smaller; the full
    configuration gets no banner."""
    from tubempc.experiments.report import smaller_than_full

    head = report_text(quick_run).split("\n## ")[0]
    assert "**Smoke test, not results**: episodes 12 (full: 1000)" in head
    assert "epochs 4 (full: 1000)" in head
    assert smaller_than_full(ReproduceConfig()) == []


def test_a_failing_stage_leaves_no_artefact_and_the_next_run_completes(
        quick_reproduction, tmp_path, monkeypatch):
    """The training stage fails in a folder holding every other stage of the quick run (so only
    the training is recomputed): no artefact of it, no results; the next run retrains to the
    same model and completes."""
    import shutil

    import tubempc.training.pipeline as pipeline

    stages = tmp_path / "stages"
    shutil.copytree(quick_reproduction / "stages", stages,
                    ignore=shutil.ignore_patterns("train-*"))
    before = sorted(p.name for p in stages.iterdir())

    def broken(*args, **kwargs):
        raise RuntimeError("interrupted")

    monkeypatch.setattr(pipeline, "train_model", broken)
    assert main(["reproduce", "--quick", "--out", str(tmp_path)]) == 1
    assert sorted(p.name for p in stages.iterdir()) == before  # nothing left by the failure
    assert not (tmp_path / "results.json").exists()
    monkeypatch.undo()
    assert main(["reproduce", "--quick", "--out", str(tmp_path)]) == 0
    (model,) = stages.glob("train-*.safetensors")
    (reference,) = (quick_reproduction / "stages").glob("train-*.safetensors")
    assert model.read_bytes() == reference.read_bytes()
    assert json.loads((tmp_path / "results.json").read_text())["scenarios"] == json.loads(
        (quick_reproduction / "results.json").read_text())["scenarios"]
    doc = json.loads((tmp_path / "results.json").read_text())
    assert {"collect", "bound"} <= set(doc["cached_stages"]) and "train" not in doc["cached_stages"]


def test_config_round_trip_and_refusals(tmp_path, capsys):
    cfg = ReproduceConfig()
    path = tmp_path / "c.toml"
    path.write_text(config_to_toml(cfg))
    assert load_config(path) == cfg
    with pytest.raises(InvalidInputError, match="epochz"):
        config_from_dict({"train": {"epochz": 3}})
    with pytest.raises(InvalidInputError, match="lr"):
        config_from_dict({"train": {"lr": -1.0}})
    with pytest.raises(InvalidInputError, match="statistic"):
        config_from_dict({"controllers": {"statistic": "q50"}})
    with pytest.raises(InvalidInputError, match="planets"):
        config_from_dict({"planets": {}})
    bad = tmp_path / "bad.toml"
    bad.write_text("[data]\nepisodes = 2\n")
    assert main(["reproduce", "--config", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "episodes" in capsys.readouterr().err


@pytest.mark.parametrize("text, named", [
    ("scenarios = 5", "scenarios: must be a list of scenario ids, got 5"),
    ('scenarios = "dlc-80-0.85"', "scenarios: must be a list of scenario ids"),  # not 'd'
    ('scenarios = [["a"]]', "scenarios: must be a list of scenario ids"),
    ("[controllers]\nlqr_Q = 5", "[controllers] lqr_Q: must be a list of 4 numbers"),
    ('[controllers]\nlqr_Q = [1, 2, "x", 4]', "[controllers] lqr_Q: must be a list of 4"),
    ('[controllers]\npeers = "nmpc"', "[controllers] peers: must be a list"),
])
def test_config_values_of_the_wrong_type_are_refused_by_name(tmp_path, capsys, text, named):
    """Hardening (config values of the wrong type reached a TypeError, exit 1, or a string was
    iterated character by character): exit 2, one line naming the file and the key."""
    path = tmp_path / "bad.toml"
    path.write_text(text + "\n")
    assert main(["reproduce", "--config", str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and str(path) in err and named in err, err
    assert not (tmp_path / "out").exists()
