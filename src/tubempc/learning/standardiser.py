"""Per-column standardisation z = (x - mean) / std with statistics from the training data."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tubempc.errors import require

# A column whose std is below this fraction of |mean| (or exactly zero) is constant up to
# rounding; it gets std = 1 so that it is centred but not amplified at inference.
CONSTANT_RTOL = 1e-9


@dataclass(frozen=True, eq=False)
class Standardiser:
    """Column means and standard deviations, both (d,) float64 read-only, std > 0."""

    mean: np.ndarray
    std: np.ndarray

    def __post_init__(self) -> None:
        mean = np.array(self.mean, dtype=np.float64).reshape(-1)
        std = np.array(self.std, dtype=np.float64).reshape(-1)
        require(mean.shape == std.shape, "standardiser",
                f"mean {mean.shape} and std {std.shape} differ in shape")
        require(bool(np.isfinite(mean).all() and np.isfinite(std).all()), "standardiser",
                "mean and std must be finite")
        require(bool((std > 0).all()), "standardiser", "std must be positive")
        mean.setflags(write=False)
        std.setflags(write=False)
        object.__setattr__(self, "mean", mean)
        object.__setattr__(self, "std", std)

    def apply(self, x: np.ndarray) -> np.ndarray:
        """(..., d) raw -> (..., d) standardised."""
        return (x - self.mean) / self.std

    def invert(self, z: np.ndarray) -> np.ndarray:
        """(..., d) standardised -> (..., d) raw."""
        return z * self.std + self.mean


def fit_standardiser(x: np.ndarray, name: str) -> Standardiser:
    """Mean and (population) std of each column of the training data `x` (n, d), n >= 2."""
    x = np.asarray(x, dtype=np.float64)
    require(x.ndim == 2 and x.shape[0] >= 2, name, f"need (n >= 2, d) rows, got {x.shape}")
    require(bool(np.isfinite(x).all()), name, "must be finite")
    mean = x.mean(axis=0)
    std = x.std(axis=0)
    constant = std <= CONSTANT_RTOL * np.abs(mean)
    return Standardiser(mean, np.where(constant, 1.0, std))
