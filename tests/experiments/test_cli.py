"""CLI: exit codes, one-line messages, files written."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tubempc.experiments.cli import main


def test_version_and_scenarios(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert main(["scenarios"]) == 0
    out = capsys.readouterr().out
    assert "dlc-80-0.85" in out and "dlc-100-0.3" in out and "tune-" in out


def test_simulate_writes_log_metrics_and_figure(tmp_path, capsys):
    out, js = tmp_path / "run", tmp_path / "m.json"
    assert main(["simulate", "--controller", "std", "--scenario", "dlc-100-0.3",
                 "--out", str(out), "--json", str(js)]) == 0
    assert "RMSE e_y" in capsys.readouterr().out
    names = sorted(p.name for p in out.iterdir())
    assert names == ["std-dlc-100-0.3-log.csv", "std-dlc-100-0.3-metrics.json",
                     "std-dlc-100-0.3.png"]
    metrics = json.loads(js.read_text())
    assert metrics["scenario"] == "dlc-100-0.3" and metrics["controller"] == "std"


def test_bound_then_simulate_tube_with_it(tmp_path, capsys):
    w = tmp_path / "w_phys.json"
    assert main(["bound", "--out", str(w), "--episodes", "2", "--seed", "1"]) == 0
    assert "q90" in capsys.readouterr().out
    doc = json.loads(w.read_text())
    assert doc["provenance"]["seed"] == 1 and doc["provenance"]["episodes"] == 2
    js = tmp_path / "m.json"
    assert main(["simulate", "--controller", "tube", "--scenario", "tune-dlc-60-0.5",
                 "--w-phys", str(w), "--json", str(js)]) == 0
    metrics = json.loads(js.read_text())
    assert metrics["controller"] == "tube" and 0 <= metrics["tube_containment"] <= 1


def test_collect_train_then_simulate_tube_dnn(tmp_path, capsys):
    data, model = tmp_path / "d.npz", tmp_path / "m.safetensors"
    assert main(["collect", "--out", str(data), "--episodes", "4", "--seed", "2",
                 "--workers", "2"]) == 0
    assert "train/val/test" in capsys.readouterr().out
    assert main(["train", "--data", str(data), "--out", str(model), "--epochs", "2",
                 "--learned-plan-episodes", "2"]) == 0
    out = capsys.readouterr().out
    assert "W_err (q90)" in out and "least_squares" in out
    from tubempc.control.bound import w_err_rollout_of
    from tubempc.learning.model_file import load_model
    from tubempc.vehicle import NominalSettings, VehicleParams

    learned = w_err_rollout_of(load_model(model, NominalSettings(), VehicleParams()), "m")
    assert "2 episodes (seed 3) with the learned plan in the loop" in learned.provenance["what"]
    js = tmp_path / "m.json"
    assert main(["simulate", "--controller", "tube-dnn", "--scenario", "tune-dlc-60-0.5",
                 "--model", str(model), "--json", str(js)]) == 0
    assert json.loads(js.read_text())["controller"] == "tube-dnn"
    (tmp_path / "bad.safetensors").write_bytes(b"not a model")
    assert main(["simulate", "--controller", "tube-dnn", "--scenario", "dlc-80-0.85",
                 "--model", str(tmp_path / "bad.safetensors")]) == 2
    assert main(["train", "--data", str(tmp_path / "none.npz"), "--out", str(model)]) == 2


@pytest.mark.parametrize("argv, fragment", [
    (["simulate", "--controller", "mpc", "--scenario", "dlc-80-0.85"], "controller"),
    (["simulate", "--controller", "std", "--scenario", "nope"], "scenario"),
    (["simulate", "--controller", "std", "--scenario", "dlc-80-0.85", "--mu", "2"], "mu"),
    (["simulate", "--controller", "std", "--scenario", "dlc-80-0.85", "--speed-kmh", "x"],
     "--speed-kmh"),
    (["simulate", "--controller", "std", "--scenario", "dlc-80-0.85", "--model", "m.npz"],
     "--model"),
    (["simulate", "--controller", "tube", "--scenario", "dlc-80-0.85", "--w-phys", "no.json"],
     "no such file"),
    (["simulate", "--controller", "std", "--scenario", "dlc-80-0.85", "--w-phys", "w.json"],
     "--w-phys"),
    (["bound", "--out", "w.json", "--workers", "0"], "--workers"),
    (["bound"], "--out"),
    (["bogus"], "bogus"),
    ([], "command"),
])
def test_bad_input_exits_2_with_one_line(argv, fragment, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and fragment in err[0] and "Traceback" not in err[0]


def test_unwritable_output_folder_exits_2_and_writes_nothing(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert main(["simulate", "--controller", "std", "--scenario", "dlc-80-0.85",
                 "--out", str(blocker / "sub")]) == 2
    assert "--out" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]


def test_json_target_that_is_a_folder_exits_2_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["simulate", "--controller", "std", "--scenario", "dlc-80-0.85",
                 "--out", str(out), "--json", str(tmp_path)]) == 2
    assert "--json" in capsys.readouterr().err
    assert not out.exists()


def test_failing_write_leaves_no_file(tmp_path, monkeypatch):
    from matplotlib.figure import Figure

    def broken(self, *args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(Figure, "savefig", broken)
    out = tmp_path / "run"
    assert main(["simulate", "--controller", "std", "--scenario", "dlc-100-0.3",
                 "--out", str(out), "--json", str(tmp_path / "m.json")]) == 1
    leftovers = [p.name for p in tmp_path.rglob("*") if p.is_file()]
    assert leftovers == []


def test_module_entry_point_exit_code():
    proc = subprocess.run([sys.executable, "-m", "tubempc.experiments.cli", "simulate",
                           "--controller", "std", "--scenario", "nope"],
                          capture_output=True, text=True, check=False)
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and "Traceback" not in proc.stderr


def test_an_output_never_overwrites_an_input_or_a_device(tmp_path, small_dataset, capsys):
    """Regression (hardening): `train --out` equal to `--data` used to overwrite the dataset
    with the model; writing the metrics JSON to a device node replaced the device."""
    from tubempc.training.dataset import save_dataset

    data = tmp_path / "d.npz"
    save_dataset(small_dataset, data)
    before = data.read_bytes()
    assert main(["train", "--data", str(data), "--out", str(data), "--epochs", "1"]) == 2
    assert "also an input" in capsys.readouterr().err and data.read_bytes() == before
    assert main(["simulate", "--controller", "std", "--scenario", "dlc-80-0.85",
                 "--json", "/dev/null"]) == 2
    assert "not a regular file" in capsys.readouterr().err


@pytest.mark.parametrize("argv, message", [
    (["collect", "--out", "x.npz", "--episodes", "2"], "argument --episodes: must be >= 3, got 2"),
    (["collect", "--out", "x.npz", "--workers", "64"], "argument --workers: 64 exceeds the"),
    (["simulate", "--controller", "std", "--scenario", "dlc-80-0.85", "--mu", "x"],
     "argument --mu: not a number: 'x'"),
])
def test_argparse_keeps_the_projects_message(argv, message, capsys, tmp_path, monkeypatch):
    """Regression (hardening): argparse used to print `invalid convert value: '2'`."""
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0]


@pytest.mark.parametrize("command, shown", [
    ("collect", ("--episodes EPISODES  (default: 500)", "--seed SEED          (default: 0)")),
    ("train", ("(default: 1000)", "(default:\n                        paper)")),
    ("simulate", ("(default: two-track)",)),
])
def test_help_gives_the_defaults(command, shown, capsys):
    """Hardening (`--help` gave no defaults): every option with a default says it."""
    with pytest.raises(SystemExit) as exc:
        main([command, "--help"])
    assert exc.value.code == 0
    out = " ".join(capsys.readouterr().out.split())  # argparse wraps at the terminal's width
    for text in shown:
        assert " ".join(text.split()) in out, (text, out)


def test_docs_cli_md_is_the_parsers_help():
    """docs/cli.md is generated from the parser, so it cannot drift from the flags."""
    from tubempc.experiments.cli import cli_reference

    committed = (Path(__file__).resolve().parents[2] / "docs" / "cli.md").read_text()
    assert committed == cli_reference(), ("docs/cli.md is stale; regenerate it (see "
                                          "tubempc.experiments.cli.cli_reference)")
