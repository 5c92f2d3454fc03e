"""The trained residual model w_hat_DNN(xi) (Sec. III-A) as a plain NumPy ReLU MLP.

NumPy only (no torch): this is what the controller queries once per control step.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from tubempc.errors import InvalidInputError, require
from tubempc.learning.config import TrainingConfig, TrainingHistory
from tubempc.learning.features import N_RESIDUAL, n_features
from tubempc.learning.standardiser import Standardiser
from tubempc.vehicle.nominal import NominalSettings

Layer = tuple[np.ndarray, np.ndarray]  # (W (out, in), b (out,)) of h_out = W h_in + b


@dataclass(frozen=True, eq=False)
class ModelInfo:
    """What a model was trained with and for; saved in the model file's header."""

    config: TrainingConfig
    history: TrainingHistory
    settings: NominalSettings  # nominal model the residual targets were computed against
    params_hash: str  # `VehicleParams.fingerprint()` of that nominal model
    data_hash: str  # identifies the training data set (computed by the caller)
    # (k, 4) [state units] componentwise bound of the filtered residual error per horizon step
    # i = 0..k-1 (Sec. IV-B, W_err); k = 0 until it has been estimated
    w_err: np.ndarray = field(default_factory=lambda: np.zeros((0, N_RESIDUAL)))
    provenance: dict[str, Any] = field(default_factory=dict)  # free-form, JSON-serialisable
    plant: str = "two-track"  # the plant the training data came from (`sim.plants` name)

    def __post_init__(self) -> None:
        require(isinstance(self.config, TrainingConfig), "config", "must be a TrainingConfig")
        require(isinstance(self.history, TrainingHistory), "history",
                "must be a TrainingHistory")
        require(isinstance(self.settings, NominalSettings), "settings",
                "must be a NominalSettings")
        require(isinstance(self.params_hash, str) and len(self.params_hash) > 0, "params_hash",
                "must be a non-empty string")
        require(isinstance(self.data_hash, str), "data_hash", "must be a string")
        require(isinstance(self.plant, str) and len(self.plant) > 0, "plant",
                "must be a non-empty string")
        w_err = _w_err_array(self.w_err)
        w_err.setflags(write=False)
        object.__setattr__(self, "w_err", w_err)
        require(isinstance(self.provenance, dict), "provenance", "must be a dict")
        try:  # a JSON round trip validates and deep-copies
            provenance = json.loads(json.dumps(self.provenance, allow_nan=False))
        except (TypeError, ValueError) as exc:
            raise InvalidInputError(f"provenance: must be JSON-serialisable ({exc})") from None
        object.__setattr__(self, "provenance", provenance)


@dataclass(frozen=True, eq=False)
class ResidualModel:
    """ReLU MLP with standardised input and output: w = s_w * MLP((xi - m_xi) / s_xi) + m_w.

    `layers` are kept as given (float64); the standardisation is folded into the first and last
    layer of the float64 and float32 copies used by `predict` / `predict32` / `jacobian`.
    """

    layers: tuple[Layer, ...]  # hidden layers (ReLU) then the linear output layer
    xi_scaler: Standardiser  # (n_features,) statistics of the training inputs
    w_scaler: Standardiser  # (4,) statistics of the training targets
    info: ModelInfo
    _folded64: tuple[Layer, ...] = field(init=False, repr=False)  # (W^T (in, out), b)
    _folded32: tuple[Layer, ...] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        n_in = n_features(self.info.config.features)
        layers = _check_layers(self.layers, self.info.config.hidden, n_in)
        require(self.xi_scaler.mean.shape == (n_in,), "xi_scaler",
                f"must have {n_in} columns, got {self.xi_scaler.mean.shape}")
        require(self.w_scaler.mean.shape == (N_RESIDUAL,), "w_scaler",
                f"must have {N_RESIDUAL} columns, got {self.w_scaler.mean.shape}")
        folded = list(layers)
        W0, b0 = folded[0]
        WL, bL = folded[-1]
        with np.errstate(over="ignore", invalid="ignore"):  # inf: a file's model is refused on
            # loading (model_file), an in-memory one falls back in the controller
            folded[0] = (W0 / self.xi_scaler.std,
                         b0 - W0 @ (self.xi_scaler.mean / self.xi_scaler.std))
            folded[-1] = (self.w_scaler.std[:, None] * WL,
                          self.w_scaler.std * bL + self.w_scaler.mean)
            folded64, folded32 = _transposed(folded, np.float64), _transposed(folded, np.float32)
        object.__setattr__(self, "layers", layers)
        object.__setattr__(self, "_folded64", folded64)
        object.__setattr__(self, "_folded32", folded32)

    @property
    def n_features(self) -> int:
        """Columns of xi: 7 for the paper's features, 10 for `mismatch`."""
        return self.xi_scaler.mean.shape[0]

    def predict(self, xi: np.ndarray) -> np.ndarray:
        """Residual w_hat_DNN [state units], (n, 4) for xi (n, k) or (4,) for xi (k,),
        k = `n_features`; float64."""
        x = _check_xi(xi, self.n_features)
        out = _forward(x.reshape(-1, self.n_features), self._folded64)
        return out if x.ndim == 2 else out[0]

    def predict32(self, xi: np.ndarray) -> np.ndarray:
        """As `predict` but computed in float32 (relative error ~1e-6); returned as float64."""
        x = _check_xi(xi, self.n_features)
        out = _forward(x.astype(np.float32).reshape(-1, self.n_features), self._folded32)
        out = out.astype(np.float64)
        return out if x.ndim == 2 else out[0]

    @property
    def kernel_layers(self) -> tuple[tuple[np.ndarray, ...], tuple[np.ndarray, ...]]:
        """The folded float32 layers as (W^T (in, out) per layer, b per layer), the arguments
        of the compiled `learning.residual.mlp_forward32`."""
        return tuple(W for W, _ in self._folded32), tuple(b for _, b in self._folded32)

    def jacobian(self, xi: np.ndarray, inputs: Sequence[int] | None = None,
                 float32: bool = False) -> np.ndarray:
        """d w_hat / d xi, (n, 4, k) for xi (n, n_features) or (4, k) for one row,
        k = len(inputs) (default all inputs); float64, or float32 arithmetic (relative error
        ~1e-6) if asked.

        Exact where no hidden pre-activation is zero: W_L D_{L-1} ... D_1 W_1 with the
        standardisation folded in and D_l = diag(a_l > 0); at a_l = 0 the slope 0 is taken.
        """
        nf = self.n_features
        x = _check_xi(xi, nf)
        layers = self._folded32 if float32 else self._folded64
        cols = list(range(nf)) if inputs is None else list(inputs)
        h = x.reshape(-1, nf).astype(layers[0][0].dtype)
        n, k = h.shape[0], len(cols)
        seed = np.eye(nf, dtype=h.dtype)[:, cols]
        J = np.broadcast_to(seed[:, None, :], (nf, n, k))
        last = len(layers) - 1
        for i, (Wt, b) in enumerate(layers):  # J: (units, n, k), one GEMM per layer
            a = h @ Wt + b
            J = (Wt.T @ J.reshape(J.shape[0], -1)).reshape(-1, n, k)
            if i < last:
                active = a > 0
                h = np.where(active, a, 0.0).astype(h.dtype)
                J = J * active.T[:, :, None]
        J = np.ascontiguousarray(J.transpose(1, 0, 2), dtype=np.float64)
        return J if x.ndim == 2 else J[0]

    def with_w_err(self, w_err: np.ndarray) -> ResidualModel:
        """A copy whose `info.w_err` is `w_err` (k, 4), e.g. once it has been estimated."""
        return dataclasses.replace(self, info=dataclasses.replace(self.info, w_err=w_err))


def _w_err_array(value: object) -> np.ndarray:
    try:
        w_err = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InvalidInputError(f"w_err: must be a (k, {N_RESIDUAL}) array of numbers, got "
                                f"{value!r:.60}") from None
    w_err = w_err.reshape(0, N_RESIDUAL) if w_err.size == 0 else w_err
    require(w_err.ndim == 2 and w_err.shape[1] == N_RESIDUAL, "w_err",
            f"must have shape (k, {N_RESIDUAL}), got {w_err.shape}")
    require(bool(np.isfinite(w_err).all() and (w_err >= 0).all()), "w_err",
            "must be finite and non-negative")
    return w_err


def _check_layers(layers: Sequence[Layer], hidden: tuple[int, ...], n_in: int
                  ) -> tuple[Layer, ...]:
    sizes = (n_in, *hidden, N_RESIDUAL)
    require(len(layers) == len(sizes) - 1, "layers",
            f"expected {len(sizes) - 1} layers for hidden sizes {hidden}, got {len(layers)}")
    out = []
    for i, (W, b) in enumerate(layers):
        W = np.array(W, dtype=np.float64)
        b = np.array(b, dtype=np.float64)
        expected = (sizes[i + 1], sizes[i])
        require(W.shape == expected, "layers", f"layer {i} weight: expected shape {expected}, "
                f"got {W.shape}")
        require(b.shape == expected[:1], "layers", f"layer {i} bias: expected shape "
                f"{expected[:1]}, got {b.shape}")
        require(bool(np.isfinite(W).all() and np.isfinite(b).all()), "layers",
                f"layer {i}: weights must be finite")
        W.setflags(write=False)
        b.setflags(write=False)
        out.append((W, b))
    return tuple(out)


def _transposed(layers: Sequence[Layer], dtype: type) -> tuple[Layer, ...]:
    out = []
    for W, b in layers:
        Wt: np.ndarray = np.ascontiguousarray(W.T, dtype=dtype)
        b = b.astype(dtype)
        Wt.setflags(write=False)
        b.setflags(write=False)
        out.append((Wt, b))
    return tuple(out)


def _check_xi(xi: np.ndarray, n: int) -> np.ndarray:
    x = np.asarray(xi, dtype=np.float64)
    if x.ndim not in (1, 2) or x.shape[-1] != n:  # messages formatted on failure only
        raise InvalidInputError(f"xi: must have shape ({n},) or (m, {n}), got {x.shape}")
    if not np.isfinite(x).all():
        raise InvalidInputError("xi: must be finite")
    return x


def _forward(h: np.ndarray, layers: tuple[Layer, ...]) -> np.ndarray:
    for Wt, b in layers[:-1]:
        h = h @ Wt
        h += b
        np.maximum(h, 0, out=h)
    Wt, b = layers[-1]
    return h @ Wt + b
