"""Training hyperparameters (Table II) and the record of a run; torch-free, so that a model
loaded from a file carries them."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from tubempc.errors import InvalidInputError, require
from tubempc.learning.features import check_feature_set

SEED_MAX = 2**63 - 1


def _is_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


@dataclass(frozen=True)
class TrainingConfig:
    """Residual MLP and Adam settings; defaults are Table II."""

    hidden: tuple[int, ...] = (256, 256, 256)  # neurons of each ReLU hidden layer, L = 3
    lr: float = 1e-3  # Adam learning rate eta
    batch_size: int = 256  # B of Eq. (8)
    epochs: int = 1000  # N_epoch
    seed: int = 0  # seeds weight initialisation and shuffling
    patience: int = 0  # stop after this many epochs without a new best validation loss (0: off)
    features: str = "paper"  # the input set (`learning.features.FEATURE_SETS`); Eq. (7): paper

    def __post_init__(self) -> None:
        require(isinstance(self.hidden, tuple | list) and len(self.hidden) >= 1
                and all(_is_int(h) and h >= 1 for h in self.hidden), "hidden",
                f"must be a non-empty sequence of positive integers, got {self.hidden!r}")
        object.__setattr__(self, "hidden", tuple(self.hidden))
        require(isinstance(self.lr, int | float) and not isinstance(self.lr, bool)
                and math.isfinite(self.lr) and self.lr > 0, "lr",
                f"must be a finite positive number, got {self.lr!r}")
        require(_is_int(self.batch_size) and self.batch_size >= 1, "batch_size",
                f"must be a positive integer, got {self.batch_size!r}")
        require(_is_int(self.epochs) and self.epochs >= 1, "epochs",
                f"must be a positive integer, got {self.epochs!r}")
        require(_is_int(self.patience) and self.patience >= 0, "patience",
                f"must be a non-negative integer, got {self.patience!r}")
        require(_is_int(self.seed) and 0 <= self.seed <= SEED_MAX, "seed",
                f"must be an integer in [0, 2**63 - 1], got {self.seed!r}")
        check_feature_set(self.features)


@dataclass(frozen=True)
class TrainingHistory:
    """Loss per epoch, Eq. (8) on standardised targets: train (mean over the epoch's batches,
    weighted by batch size) and validation (whole set, after the epoch)."""

    train_loss: tuple[float, ...]
    val_loss: tuple[float, ...]

    def __post_init__(self) -> None:
        try:
            train = tuple(float(v) for v in self.train_loss)
            val = tuple(float(v) for v in self.val_loss)
        except (TypeError, ValueError):
            raise InvalidInputError("history: losses must be sequences of numbers") from None
        require(len(train) == len(val) >= 1, "history",
                f"need equally many (>= 1) train and validation losses, got {len(train)}, "
                f"{len(val)}")
        require(all(math.isfinite(v) for v in train + val), "history", "losses must be finite")
        object.__setattr__(self, "train_loss", train)
        object.__setattr__(self, "val_loss", val)

    @property
    def best_epoch(self) -> int:
        """0-based epoch with the lowest validation loss (the first one on ties)."""
        return int(np.argmin(self.val_loss))
