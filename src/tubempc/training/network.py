"""Training of the residual MLP of Table II with torch (Sec. III-A, Eq. 8).

xi (n, 7) -> standardise -> [Linear, ReLU] x L -> Linear -> standardised w (n, 4).
"""

from __future__ import annotations

import contextlib
import logging
import math
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any, cast

import numpy as np
import torch
from numpy.typing import ArrayLike
from tqdm.auto import tqdm

from tubempc.errors import NumericalError, require
from tubempc.learning.config import TrainingConfig, TrainingHistory
from tubempc.learning.features import N_RESIDUAL, n_features
from tubempc.learning.inference import Layer, ModelInfo, ResidualModel
from tubempc.learning.standardiser import Standardiser, fit_standardiser
from tubempc.training.checkpoint import Checkpointing, sigterm_interrupts
from tubempc.training.checkpoint_file import TrainingState, load_state, save_state, training_key
from tubempc.vehicle.nominal import NominalSettings
from tubempc.vehicle.params import VehicleParams

logger = logging.getLogger(__name__)


@dataclass(frozen=True, eq=False)
class TrainedModel:
    """Result of `train_residual_model`: the weights of the best-validation epoch."""

    layers: tuple[Layer, ...]  # (W (out, in), b (out,)) float32, read-only; output layer last
    xi_scaler: Standardiser  # (7,) from the training inputs
    w_scaler: Standardiser  # (4,) from the training targets
    config: TrainingConfig
    history: TrainingHistory  # best epoch: history.best_epoch

    def residual_model(self, settings: NominalSettings, params: VehicleParams, data_hash: str,
                       w_err: ArrayLike = (), provenance: dict[str, Any] | None = None,
                       plant: str = "two-track") -> ResidualModel:
        """The NumPy model for inference and saving, labelled with what it was trained for
        (and on which `plant`); `w_err` (k, 4) as in `ModelInfo` (empty until estimated)."""
        info = ModelInfo(self.config, self.history, settings, params.fingerprint(), data_hash,
                         cast(np.ndarray, w_err),  # ModelInfo makes it an array (and checks it)
                         {} if provenance is None else provenance, plant)
        return ResidualModel(self.layers, self.xi_scaler, self.w_scaler, info)


def build_mlp(hidden: tuple[int, ...], n_in: int = n_features("paper")) -> torch.nn.Sequential:
    """The Table II network n_in (7) -> hidden... -> 4 with ReLU, torch default
    initialisation."""
    sizes = (n_in, *hidden, N_RESIDUAL)
    modules: list[torch.nn.Module] = []
    for n_in, n_out in zip(sizes[:-2], sizes[1:-1], strict=True):
        modules += [torch.nn.Linear(n_in, n_out), torch.nn.ReLU()]
    modules.append(torch.nn.Linear(sizes[-2], sizes[-1]))
    return torch.nn.Sequential(*modules)


def residual_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Eq. (8): mean over the rows of the squared Euclidean error, (B, 4) -> scalar."""
    return ((pred - target) ** 2).sum(dim=1).mean()


def train_residual_model(xi_train: np.ndarray, w_train: np.ndarray, xi_val: np.ndarray,
                         w_val: np.ndarray, config: TrainingConfig, progress: bool = True,
                         checkpoint: Checkpointing | None = None) -> TrainedModel:
    """Fit the residual MLP with Adam on standardised targets and keep the best-validation epoch
    (stopping early once `config.patience` epochs bring no new best, if it is > 0).

    xi_* (n, 7) features (Eq. 7), w_* (n, 4) residual targets (Eq. 6); the standardisation is
    fitted on the training rows only. The run is a function of the data and `config.seed`
    (initialisation under a forked, seeded global RNG; shuffling by its own generator) for a given
    torch thread count, which is left to the caller. With `checkpoint`, the run resumes from a
    checkpoint of the same data, configuration and torch set-up, writes one as often as it
    says and when the loop ends (the caller removes it once the model is saved): an
    interrupted run, rerun, returns the same model bit for bit (`training.checkpoint`).
    """
    n_in = n_features(config.features)
    xi_train, w_train = _check_pair(xi_train, w_train, "train", 2, n_in)
    xi_val, w_val = _check_pair(xi_val, w_val, "val", 1, n_in)
    xi_scaler = fit_standardiser(xi_train, "xi_train")
    w_scaler = fit_standardiser(w_train, "w_train")
    X, Y = _tensor(xi_scaler.apply(xi_train)), _tensor(w_scaler.apply(w_train))
    X_val, Y_val = _tensor(xi_scaler.apply(xi_val)), _tensor(w_scaler.apply(w_val))
    key = "" if checkpoint is None else training_key((X, Y, X_val, Y_val), config)

    with torch.random.fork_rng(devices=[]), _subnormals_flushed(), sigterm_interrupts():
        torch.manual_seed(config.seed)
        model = build_mlp(config.hidden, n_in)
        optimiser = torch.optim.Adam(model.parameters(), lr=config.lr)
        shuffle = torch.Generator().manual_seed(config.seed)
        train_loss: list[float] = []
        val_loss: list[float] = []
        best: list[torch.Tensor] = []  # parameters of the best-validation epoch
        best_val, best_epoch, start, finished = math.inf, 0, 0, False
        resumed = None if checkpoint is None else load_state(checkpoint, key, model)
        if resumed is not None:
            resumed.restore(model, optimiser, shuffle)
            train_loss, val_loss = list(resumed.train_loss), list(resumed.val_loss)
            best, best_val, best_epoch = list(resumed.best), resumed.best_val, resumed.best_epoch
            start, finished = resumed.next_epoch, resumed.finished
        saved_epoch, saved_time = start, time.monotonic()
        bar = tqdm(range(start, start if finished else config.epochs), desc="residual MLP",
                   unit="epoch", initial=start, total=config.epochs, disable=not progress)
        with bar:
            for epoch in bar:
                train_loss.append(_train_epoch(model, optimiser, shuffle, X, Y,
                                               config.batch_size))
                model.eval()
                with torch.no_grad():
                    val = residual_loss(model(X_val), Y_val).item()
                val_loss.append(val)
                if not (math.isfinite(train_loss[-1]) and math.isfinite(val)):
                    raise NumericalError(f"residual MLP: non-finite loss at epoch {epoch} "
                                         f"(train {train_loss[-1]}, val {val}); lower lr")
                if val < best_val:
                    best_val, best = val, [p.detach().clone() for p in model.parameters()]
                    best_epoch = epoch
                bar.set_postfix(train=f"{train_loss[-1]:.4g}", val=f"{val:.4g}")
                finished = (epoch + 1 == config.epochs
                            or bool(config.patience and epoch - best_epoch >= config.patience))
                if checkpoint is not None and (finished or checkpoint.due(
                        epoch + 1 - saved_epoch, time.monotonic() - saved_time)):
                    save_state(checkpoint, key, TrainingState.capture(
                        epoch + 1, finished, model, optimiser, shuffle, best, train_loss,
                        val_loss, best_val, best_epoch))
                    saved_epoch, saved_time = epoch + 1, time.monotonic()
                if finished:
                    break  # every epoch run, or early stopping on the validation loss

    history = TrainingHistory(tuple(train_loss), tuple(val_loss))
    logger.info("residual MLP: best validation loss %.4g at epoch %d of %d run (of %d)",
                val_loss[history.best_epoch], history.best_epoch, len(val_loss), config.epochs)
    params = [p.numpy() for p in best]
    layers = tuple(_frozen_layer(W, b) for W, b in zip(params[::2], params[1::2], strict=True))
    return TrainedModel(layers, xi_scaler, w_scaler, config, history)


def _train_epoch(model: torch.nn.Module, optimiser: torch.optim.Optimizer,
                 shuffle: torch.Generator, X: torch.Tensor, Y: torch.Tensor, batch_size: int
                 ) -> float:
    """One pass over (X, Y) in batches shuffled by `shuffle`; the mean loss (Eq. 8) over it."""
    model.train()
    n, total = X.shape[0], 0.0
    perm = torch.randperm(n, generator=shuffle)
    for start in range(0, n, batch_size):
        idx = perm[start:start + batch_size]
        loss = residual_loss(model(X[idx]), Y[idx])
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()
        total += loss.item() * idx.numel()
    return total / n


@contextlib.contextmanager
def _subnormals_flushed() -> Iterator[None]:
    """Late in training Adam's moment estimates and many gradients fall into the float32
    subnormal range, where this CPU is ~100x slower (measured); flush them to zero while
    training. The setting is process-wide (it also changes NumPy's arithmetic), so it is
    switched back off afterwards (off is the default; torch has no getter)."""
    torch.set_flush_denormal(True)
    try:
        yield
    finally:
        torch.set_flush_denormal(False)


def _check_pair(xi: np.ndarray, w: np.ndarray, name: str, min_rows: int, n_in: int
                ) -> tuple[np.ndarray, np.ndarray]:
    xi, w = np.asarray(xi, dtype=np.float64), np.asarray(w, dtype=np.float64)
    require(xi.ndim == 2 and xi.shape[1] == n_in and xi.shape[0] >= min_rows,
            f"xi_{name}", f"must have shape (n >= {min_rows}, {n_in}), got {xi.shape}")
    require(w.shape == (xi.shape[0], N_RESIDUAL), f"w_{name}",
            f"must have shape ({xi.shape[0]}, {N_RESIDUAL}), got {w.shape}")
    require(bool(np.isfinite(xi).all()), f"xi_{name}", "must be finite")
    require(bool(np.isfinite(w).all()), f"w_{name}", "must be finite")
    return xi, w


def _tensor(a: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(a.astype(np.float32))


def _frozen_layer(W: np.ndarray, b: np.ndarray) -> Layer:
    W, b = W.copy(), b.copy()
    W.setflags(write=False)
    b.setflags(write=False)
    return W, b
