"""First-order low-pass filter of the residual prediction, Eq. (9)."""

from __future__ import annotations

import math

import numpy as np

from tubempc.errors import require

DEFAULT_ALPHA = 0.9  # [-] LPF coefficient, Table II


def check_alpha(alpha: float) -> float:
    """Validate a filter coefficient alpha in [0, 1)."""
    require(isinstance(alpha, int | float) and not isinstance(alpha, bool)
            and math.isfinite(alpha) and 0.0 <= alpha < 1.0, "alpha",
            f"must lie in [0, 1), got {alpha!r}")
    return float(alpha)


def lowpass_step(prev: np.ndarray, new: np.ndarray, alpha: float = DEFAULT_ALPHA) -> np.ndarray:
    """w_f(k) = alpha w_f(k-1) + (1 - alpha) w_hat(k), Eq. (9); `prev`, `new` of one shape."""
    alpha = check_alpha(alpha)
    prev, new = np.asarray(prev, dtype=np.float64), np.asarray(new, dtype=np.float64)
    require(prev.shape == new.shape, "new", f"shape {new.shape} differs from prev {prev.shape}")
    return alpha * prev + (1.0 - alpha) * new


def lowpass_sequence(w_hat: np.ndarray, alpha: float = DEFAULT_ALPHA,
                     initial: np.ndarray | None = None) -> np.ndarray:
    """Eq. (9) along the first axis of `w_hat` (T, ...) -> w_f (T, ...), for offline use.

    `initial` is w_f(-1), the filter state before the first sample. None means zero: the filter
    starts at rest, as a causal filter switched on with the controller would, so a constant input
    c gives w_f(k) = (1 - alpha^(k+1)) c. Pass `initial=w_hat[0]` to start without a transient.
    """
    alpha = check_alpha(alpha)
    w_hat = np.asarray(w_hat, dtype=np.float64)
    require(w_hat.ndim >= 1, "w_hat", "must have a time axis")
    state = np.zeros(w_hat.shape[1:]) if initial is None else np.asarray(initial, np.float64)
    require(state.shape == w_hat.shape[1:], "initial",
            f"must have shape {w_hat.shape[1:]}, got {state.shape}")
    out = np.empty_like(w_hat)
    for k, new in enumerate(w_hat):
        state = out[k] = lowpass_step(state, new, alpha)
    return out
