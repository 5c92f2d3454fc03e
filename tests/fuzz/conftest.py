"""The fuzz suite's sandbox, its stubs of the expensive work, and the summary line it prints
(`pytest -q` shows it too): how many cases were tried, refused cleanly, accepted, and how many
crashed or touched a file outside their outputs."""

import json
import shutil
from pathlib import Path

import pytest

from tests.fuzz.harness import TALLY, WorkReached, pristine, snapshot

ROOT = Path(__file__).resolve().parents[2]
SHORT_S = 0.25  # [s] simulated time of an accepted closed loop (5 steps)


def _work(*args, **kwargs):
    raise WorkReached


@pytest.fixture(scope="package", autouse=True)
def stubbed_work():
    """Collection, W_phys, training, reproduce and sweeps stop where their work would begin
    (the input was accepted); closed loops run for SHORT_S only, their controllers prepared
    for a narrow band of speeds."""
    import tubempc.experiments.reproduce as reproduce
    import tubempc.experiments.sweep as sweep
    import tubempc.sim.closed_loop as closed_loop
    import tubempc.sim.run as run
    import tubempc.training.collect as collect
    import tubempc.training.dataset as dataset
    import tubempc.training.pipeline as pipeline

    real = closed_loop.simulate

    def short(*args, **kwargs):
        kwargs["duration"] = SHORT_S
        return real(*args, **kwargs)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(closed_loop, "simulate", short)
        mp.setattr(closed_loop, "PREPARED_SPEED_BAND", 0.1)  # [m/s] a few QPs, not 120
        mp.setattr(run, "simulate", short)
        for module, name in ((dataset, "collect_dataset"), (collect, "measure_w_phys"),
                             (pipeline, "train_model"), (reproduce, "reproduce"),
                             (sweep, "sweep"), (sweep, "write_outputs")):
            mp.setattr(module, name, _work)
        yield


@pytest.fixture(scope="package", autouse=True)
def repository_untouched():
    """The suite writes nothing in the repository (the packaged artefacts, the examples):
    every case runs with the sandbox as its working directory."""
    folders = [ROOT / "src" / "tubempc" / "data", ROOT / "examples"]
    before = [snapshot(f) for f in folders]
    yield
    assert [snapshot(f) for f in folders] == before


@pytest.fixture(scope="package")
def sandbox(tmp_path_factory):
    """A working directory with one valid file of every kind in `in/` (a model, a W_phys
    file, a dataset, a reproduce configuration, a sweep grid), `out/` for outputs."""
    from tubempc.control.bound import default_w_phys_path
    from tubempc.control.tube_dnn import default_model_path
    from tubempc.experiments.config import config_to_toml, quick_config
    from tubempc.training.dataset import Dataset, save_dataset

    root = tmp_path_factory.mktemp("fuzz")
    (root / "in").mkdir()
    (root / "out").mkdir()
    shutil.copy(default_model_path(), root / "in" / "model.safetensors")
    shutil.copy(default_w_phys_path(), root / "in" / "w_phys.json")
    shutil.copy(ROOT / "examples" / "grids" / "quick.toml", root / "in" / "grid.toml")
    (root / "in" / "config.toml").write_text(config_to_toml(quick_config()))
    data = _tiny_dataset(Dataset)
    save_dataset(data, root / "in" / "data.npz")
    (root / "in" / "empty").write_bytes(b"")
    (root / "in" / "binary").write_bytes(bytes(range(256)) * 4)
    (root / "in" / "folder").mkdir()
    shutil.copytree(root, pristine(root))
    return root


def _tiny_dataset(cls):
    """A valid dataset of three episodes (two rows each) without running the plant: the
    loader's checks are what the suite exercises."""
    import numpy as np

    from tubempc.training.dataset import FORMAT, _hash_arrays
    from tubempc.vehicle import NominalSettings, VehicleParams

    rng = np.random.default_rng(0)
    n = 6
    arrays = {"xi": rng.normal(size=(n, 7)), "w": rng.normal(size=(n, 4)) * 1e-3,
              "rho": rng.normal(size=n) * 1e-3, "episode": np.repeat(np.arange(3), 2),
              "plan_x": rng.normal(size=(n, 11, 4)).astype(np.float32),
              "plan_u": rng.normal(size=(n, 10)).astype(np.float32),
              "delta": rng.normal(size=n) * 1e-2, "rho_next": rng.normal(size=n) * 1e-3}
    nominal, params = NominalSettings(), VehicleParams()
    meta = {"format": FORMAT, "seed": 0, "episodes": 3,
            "envelope": {"speed_kmh": [60.0, 120.0]}, "lost_control_episodes": 0,
            "nominal": {"Ts": nominal.Ts, "t_pre": nominal.t_pre,
                        "preview_kinematics": nominal.preview_kinematics},
            "params_fingerprint": params.fingerprint(),
            "plant": {"name": "two-track", "params_fingerprint": params.fingerprint()},
            "splits": {"train": [0], "val": [1], "test": [2]}, "tubempc_version": "fuzz",
            "content_hash": _hash_arrays(arrays), "rounds": [{"seed": 0}]}
    return cls(**arrays, meta=json.loads(json.dumps(meta)))


def pytest_terminal_summary(terminalreporter):
    if TALLY["tried"]:
        terminalreporter.write_line(
            f"fuzz: {TALLY['tried']} cases tried: {TALLY['refused']} refused cleanly (exit 2, "
            f"one line naming the input), {TALLY['accepted']} accepted, {TALLY['crashes']} "
            f"crashes, {TALLY['corrupted']} artefacts corrupted")
