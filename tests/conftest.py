"""Session-wide artefacts: a small collected dataset and a small model trained on it by the
full pipeline (collect -> train -> W_err), for the tests of the learned controller; and small
synthetic data and models for the tests of learning and training (so they run in seconds)."""

import contextlib

import numpy as np
import pytest
import torch

from tubempc.learning import N_FEATURES, N_RESIDUAL, ModelInfo, ResidualModel, Standardiser
from tubempc.learning.config import TrainingConfig, TrainingHistory
from tubempc.training.network import build_mlp, train_residual_model
from tubempc.vehicle import NominalSettings, VehicleParams


@pytest.fixture(autouse=True, scope="session")
def private_cache(tmp_path_factory):
    """Generated solvers (acados-nmpc) go to a folder of the session, never ~/.cache."""
    import matplotlib

    patch = pytest.MonkeyPatch()  # matplotlib keeps its font cache where it was (else every
    patch.setenv("MPLCONFIGDIR", matplotlib.get_cachedir())  # subprocess rebuilds it, aloud)
    patch.setenv("XDG_CACHE_HOME", str(tmp_path_factory.mktemp("cache")))
    yield
    patch.undo()


def synthetic_data(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """xi (n, 7) on vehicle-like scales and a smooth nonlinear w (n, 4) on per-step scales."""
    rng = np.random.default_rng(seed)
    xi = np.column_stack([
        rng.normal(0, 0.3, n), rng.normal(0, 0.05, n), rng.normal(0, 0.5, n),
        rng.normal(0, 0.2, n), rng.normal(0, 0.05, n), rng.uniform(15, 35, n),
        rng.uniform(0.3, 1.0, n),
    ])
    e_y, e_phi, v_y, r, delta, v_x, mu = xi.T
    w = np.column_stack([
        1e-3 * np.tanh(2 * v_y) * v_x / 25,
        1e-3 * np.sin(10 * delta) * mu + 2e-3 * e_phi,
        1e-2 * np.tanh(3 * v_y + 5 * r) * (1.2 - mu),
        1e-2 * r * np.abs(delta) * v_x / 5 + 1e-3 * e_y,
    ])
    return xi, w


@contextlib.contextmanager
def single_torch_thread():
    """Train on one torch thread (restored after): fast and repeatable on a shared machine."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(n)


@pytest.fixture
def one_torch_thread():
    with single_torch_thread():
        yield


@pytest.fixture(scope="session")
def small_trained():
    """A (32, 32) model trained for 3 epochs, and its data."""
    xi, w = synthetic_data(600, seed=1)
    config = TrainingConfig(hidden=(32, 32), epochs=3, batch_size=64, seed=3)
    with single_torch_thread():
        return train_residual_model(xi[:500], w[:500], xi[500:], w[500:], config,
                                    progress=False)


@pytest.fixture(scope="session")
def small_model(small_trained):
    """`small_trained` as a ResidualModel labelled for the default settings, with a w_err."""
    w_err = np.abs(np.random.default_rng(2).normal(size=(10, N_RESIDUAL))) * 1e-3
    return small_trained.residual_model(NominalSettings(), VehicleParams(), "sha256:test-data",
                                        w_err, {"git": "abc123", "notes": ["unit test"]})


@pytest.fixture(scope="session")
def table2_model():
    """A Table II network (7-256-256-256-4) with torch's initial weights and scaled I/O."""
    config = TrainingConfig()
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(5)
        net = build_mlp(config.hidden)
    params = [p.detach().numpy().copy() for p in net.parameters()]
    layers = tuple(zip(params[::2], params[1::2], strict=True))
    rng = np.random.default_rng(4)
    xi_scaler = Standardiser(rng.normal(size=N_FEATURES), rng.uniform(0.05, 20, N_FEATURES))
    w_scaler = Standardiser(rng.normal(size=N_RESIDUAL) * 1e-3,
                            rng.uniform(1e-4, 1e-2, N_RESIDUAL))
    info = ModelInfo(config, TrainingHistory((1.0,), (1.0,)), NominalSettings(),
                     VehicleParams().fingerprint(), "none")
    return ResidualModel(layers, xi_scaler, w_scaler, info)



SMALL_EPISODES = 12


@pytest.fixture(scope="session")
def small_dataset():
    """Twelve episodes of `SMALL_ENVELOPE` (about 1800 steps), seed 11 (the episodes on a
    friction profile are tested in tests/training/test_collect.py)."""
    from tubempc.training.dataset import collect_dataset

    return collect_dataset(small_envelope(), n_episodes=SMALL_EPISODES, seed=11,
                           workers=1, progress=False)


def small_envelope():
    """The envelope of `small_dataset`: constant-mu roads at 60-120 km/h, where the preview
    point's residual (the L_pre r term) dominates, so that twelve episodes teach it."""
    from tubempc.training.collect import Envelope

    return Envelope(speed_kmh=(60.0, 120.0), profile_share=0.0)


@pytest.fixture(scope="session")
def small_model_file(small_dataset, tmp_path_factory):
    """A (32, 32) network trained for 60 epochs on `small_dataset`, saved; (path, model, report)."""
    import torch

    from tubempc.learning.config import TrainingConfig
    from tubempc.learning.model_file import save_model
    from tubempc.training.pipeline import train_model

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        model, report = train_model(small_dataset, TrainingConfig(hidden=(32, 32), epochs=60),
                                    progress=False)
    finally:
        torch.set_num_threads(threads)
    path = tmp_path_factory.mktemp("model") / "small.safetensors"
    save_model(path, model)
    return path, model, report
