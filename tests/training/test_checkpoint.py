"""Resumable training (issue 15, item 2): an interrupted training, rerun, resumes from its
checkpoint and ends with the model of an uninterrupted run, bit for bit; a checkpoint of other
data, configuration or seed is never resumed; a write interrupted by Ctrl-C or SIGTERM leaves
no temporary file; `tubempc train` killed with SIGKILL resumes to the same model file."""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from safetensors import safe_open

from tests.conftest import synthetic_data
from tubempc.errors import InvalidInputError
from tubempc.learning.config import TrainingConfig
from tubempc.training import checkpoint_file, network
from tubempc.training.checkpoint import Checkpointing
from tubempc.training.checkpoint_file import HEADER_KEY

CONFIG = TrainingConfig(hidden=(32, 32), epochs=12, batch_size=64, seed=3)
XI, W = synthetic_data(300, seed=1)


def _train(config: TrainingConfig = CONFIG, checkpoint: Checkpointing | None = None,
           xi: np.ndarray = XI) -> network.TrainedModel:
    return network.train_residual_model(xi[:250], W[:250], xi[250:], W[250:], config,
                                        progress=False, checkpoint=checkpoint)


def _same(a: network.TrainedModel, b: network.TrainedModel) -> bool:
    """Bit-for-bit equal weights and loss history (exact: no tolerance)."""
    return a.history == b.history and all(
        np.array_equal(x, y) for la, lb in zip(a.layers, b.layers, strict=True)
        for x, y in zip(la, lb, strict=True))


def _interrupted_after(n_saves: int, monkeypatch: pytest.MonkeyPatch) -> None:
    """Make the n-th checkpoint write end the run as a Ctrl-C right after it."""
    real, count = checkpoint_file.save_state, [0]

    def save_then_interrupt(*args: object) -> None:
        real(*args)  # type: ignore[arg-type]
        count[0] += 1
        if count[0] == n_saves:
            raise KeyboardInterrupt

    monkeypatch.setattr(network, "save_state", save_then_interrupt)


def _header(path: Path) -> dict:
    import json

    with safe_open(str(path), framework="pt") as f:
        return json.loads(f.metadata()[HEADER_KEY])


def test_resumed_training_equals_the_uninterrupted_one_bit_for_bit(
        tmp_path, monkeypatch, caplog, one_torch_thread):
    reference = _train()
    ckpt = Checkpointing(tmp_path / "m.checkpoint", every_epochs=4)
    _interrupted_after(2, monkeypatch)
    with pytest.raises(KeyboardInterrupt):
        _train(checkpoint=ckpt)
    assert _header(ckpt.path)["next_epoch"] == 8 and not _header(ckpt.path)["finished"]
    monkeypatch.undo()
    with caplog.at_level(logging.INFO, "tubempc.training.checkpoint_file"):
        resumed = _train(checkpoint=ckpt)
    assert "after epoch 8" in caplog.text  # it did resume, not start over
    assert _same(resumed, reference)
    assert _header(ckpt.path)["finished"]  # kept until the caller has saved the model
    ckpt.remove()
    assert list(tmp_path.iterdir()) == []


def test_resume_is_exact_with_early_stopping_too(tmp_path, monkeypatch, one_torch_thread):
    config = replace(CONFIG, epochs=60, patience=3, lr=3e-2)
    reference = _train(config)
    assert len(reference.history.val_loss) < 60  # it stopped early
    ckpt = Checkpointing(tmp_path / "m.checkpoint", every_epochs=2)
    _interrupted_after(2, monkeypatch)
    with pytest.raises(KeyboardInterrupt):
        _train(config, ckpt)
    monkeypatch.undo()
    assert _same(_train(config, ckpt), reference)


def test_a_finished_checkpoint_gives_the_model_without_training(tmp_path, monkeypatch,
                                                                one_torch_thread):
    ckpt = Checkpointing(tmp_path / "m.checkpoint")
    first = _train(checkpoint=ckpt)

    def no_training(*args: object) -> float:
        raise AssertionError("trained again")

    monkeypatch.setattr(network, "_train_epoch", no_training)
    assert _same(_train(checkpoint=ckpt), first)


@pytest.mark.parametrize("change", ["seed", "lr", "data"])
def test_a_checkpoint_of_other_data_config_or_seed_is_ignored(change, tmp_path, caplog,
                                                              one_torch_thread):
    ckpt = Checkpointing(tmp_path / "m.checkpoint", every_epochs=4)
    _train(checkpoint=ckpt)
    config, xi = CONFIG, XI
    if change == "data":
        xi = XI.copy()
        xi[0, 0] += 1e-6
    else:
        config = replace(CONFIG, **{change: {"seed": 4, "lr": 2e-3}[change]})
    with caplog.at_level(logging.INFO, "tubempc.training.checkpoint_file"):
        got = _train(config, ckpt, xi)
    assert "of other data, configuration or torch set-up: ignored" in caplog.text
    assert _same(got, _train(config, xi=xi))


def test_an_unreadable_checkpoint_is_ignored_with_a_warning(tmp_path, caplog,
                                                            one_torch_thread):
    ckpt = Checkpointing(tmp_path / "m.checkpoint", every_epochs=4)
    _train(checkpoint=ckpt)
    ckpt.path.write_bytes(ckpt.path.read_bytes()[:100])  # truncated
    with caplog.at_level(logging.WARNING, "tubempc.training.checkpoint_file"):
        got = _train(checkpoint=ckpt)
    assert "unreadable" in caplog.text
    assert _same(got, _train())


@pytest.mark.parametrize("how", ["ctrl-c", "sigterm"])
def test_an_interrupted_write_leaves_no_temporary_file_and_the_last_checkpoint(
        how, tmp_path, monkeypatch, one_torch_thread):
    ckpt = Checkpointing(tmp_path / "m.checkpoint", every_epochs=4)
    real, count = checkpoint_file.save_file, [0]

    def write_then_stop(tensors: dict, filename: str, metadata: dict) -> None:
        real(tensors, filename, metadata)
        count[0] += 1
        if count[0] == 2:  # the second write, half done: the file is there, not yet renamed
            assert Path(filename).exists() and Path(filename).name.startswith(".m.checkpoint")
            if how == "ctrl-c":
                raise KeyboardInterrupt
            # (without the handler, the default action would end the test session)
            assert signal.getsignal(signal.SIGTERM) is not signal.SIG_DFL
            os.kill(os.getpid(), signal.SIGTERM)  # raises KeyboardInterrupt while training
            time.sleep(5)  # not reached

    monkeypatch.setattr(checkpoint_file, "save_file", write_then_stop)
    previous = signal.signal(signal.SIGTERM, signal.SIG_DFL)  # as in a plain `tubempc train`
    try:
        with pytest.raises(KeyboardInterrupt):
            _train(checkpoint=ckpt)
        assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # the handler is gone again
    finally:
        signal.signal(signal.SIGTERM, previous)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.checkpoint"]
    assert _header(ckpt.path)["next_epoch"] == 4  # the last complete one


def test_a_temporary_file_of_a_killed_write_is_removed_on_the_rerun(tmp_path,
                                                                    one_torch_thread):
    ckpt = Checkpointing(tmp_path / "m.checkpoint")
    stale = tmp_path / ".m.checkpoint.abc123.part"
    stale.write_bytes(b"")
    _train(checkpoint=ckpt)
    assert not stale.exists()


@pytest.mark.parametrize("field, value", [("every_epochs", 0), ("every_epochs", 2.5),
                                          ("every_seconds", 0.0), ("every_seconds", np.inf),
                                          ("path", 3)])
def test_policy_refuses_bad_values_naming_them(field, value, tmp_path):
    kwargs = {"path": tmp_path / "c", field: value}
    with pytest.raises(InvalidInputError, match="checkpoint" if field == "path" else field):
        Checkpointing(**kwargs)


def test_policy_is_due_after_epochs_or_seconds(tmp_path):
    ckpt = Checkpointing(tmp_path / "c", every_epochs=25, every_seconds=30.0)
    assert not ckpt.due(24, 29.9)
    assert ckpt.due(25, 0.0) and ckpt.due(1, 30.0)


def test_cli_refuses_a_bad_checkpoint_interval_by_name(capsys):
    from tubempc.experiments.cli import main

    assert main(["train", "--data", "d.npz", "--out", "m.safetensors",
                 "--checkpoint-every", "0"]) == 2
    assert "--checkpoint-every" in capsys.readouterr().err


@pytest.fixture(scope="module")
def three_episodes(tmp_path_factory):
    """A dataset file of three episodes (about 450 rows)."""
    from tubempc.training.dataset import collect_dataset, save_dataset

    path = tmp_path_factory.mktemp("data") / "d.npz"
    save_dataset(collect_dataset(n_episodes=3, seed=11, workers=1, progress=False), path)
    return path


def _cli_train(data: Path, out: Path, epochs: int) -> list[str]:
    return ["train", "--data", str(data), "--out", str(out), "--epochs", str(epochs),
            "--checkpoint-every", "3", "--learned-plan-episodes", "0"]


@pytest.mark.slow
def test_kill_9_mid_training_then_rerun_gives_the_uninterrupted_model_file(
        three_episodes, tmp_path, caplog, one_torch_thread):
    """`tubempc train` in a subprocess killed with SIGKILL after a checkpoint, then rerun (in
    this process: one torch thread in both): the same model file as an uninterrupted training
    without checkpoints, byte for byte."""
    from tubempc.experiments.cli import main
    from tubempc.learning.model_file import save_model
    from tubempc.training.dataset import load_dataset
    from tubempc.training.pipeline import train_model
    from tubempc.vehicle import NominalSettings, VehicleParams

    epochs = 20
    out = tmp_path / "m.safetensors"
    ckpt = tmp_path / "m.safetensors.checkpoint"
    proc = subprocess.Popen([sys.executable, "-m", "tubempc.experiments.cli",
                             *_cli_train(three_episodes, out, epochs)],
                            env=dict(os.environ, OMP_NUM_THREADS="1"),
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while not ckpt.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.01)
    proc.kill()  # SIGKILL: nothing of the process runs any more
    proc.wait()
    assert proc.returncode == -signal.SIGKILL, proc.stderr.read()  # type: ignore[union-attr]
    done = _header(ckpt)["next_epoch"]
    assert 3 <= done < epochs and not out.exists()  # killed in the middle

    with caplog.at_level(logging.INFO, "tubempc.training.checkpoint_file"):
        assert main(_cli_train(three_episodes, out, epochs)) == 0
    assert f"after epoch {done}" in caplog.text  # resumed from the checkpoint, not from scratch
    assert not ckpt.exists() and sorted(p.name for p in tmp_path.iterdir()) == [out.name]

    nominal, params = NominalSettings(), VehicleParams()
    model, _ = train_model(load_dataset(three_episodes, nominal, params),
                           TrainingConfig(epochs=epochs), nominal, params, progress=False)
    save_model(tmp_path / "reference.safetensors", model)
    assert out.read_bytes() == (tmp_path / "reference.safetensors").read_bytes()
