"""Session-wide artefacts: a small collected dataset and a small model trained on it by the
full pipeline (collect -> train -> W_err), for the tests of the learned controller."""

import pytest

SMALL_EPISODES = 12


@pytest.fixture(scope="session")
def small_dataset():
    """Twelve episodes of the default envelope (about 1800 steps), seed 11."""
    from tubempc.learning.dataset import collect_dataset

    return collect_dataset(n_episodes=SMALL_EPISODES, seed=11, workers=1, progress=False)


@pytest.fixture(scope="session")
def small_model_file(small_dataset, tmp_path_factory):
    """A (32, 32) network trained for 60 epochs on `small_dataset`, saved; (path, model, report)."""
    import torch

    from tubempc.learning.config import TrainingConfig
    from tubempc.learning.model_file import save_model
    from tubempc.learning.pipeline import train_model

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
