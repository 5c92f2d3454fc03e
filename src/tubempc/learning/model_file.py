"""A trained residual model as one `.safetensors` file: tensors plus a JSON header (no pickle).

Tensors (float64): `layers.{i}.weight` (out, in), `layers.{i}.bias` (out,) for i = 0..L (output
layer last), `xi_mean`, `xi_std` (7,, or 10, for the `mismatch` features), `w_mean`, `w_std`
(4,). The header's metadata holds one
key, `tubempc`, whose value is a JSON object with exactly these keys:
    format_version    int, FORMAT_VERSION
    feature_names     the columns of xi: FEATURE_SETS[hyperparameters.features] (Eq. 7 for
                      `paper`; files without `features` in the hyperparameters are `paper`)
    residual_names    RESIDUAL_NAMES, the components of w
    hyperparameters   TrainingConfig fields {hidden, lr, batch_size, epochs, seed, patience,
                      features} (files without the last two: 0 and "paper")
    training          {train_loss: [...], val_loss: [...]} per epoch (TrainingHistory)
    nominal_settings  NominalSettings fields {Ts, t_pre, preview_kinematics}
    params_hash       `VehicleParams.fingerprint()` of the nominal model
    data_hash         str identifying the training data
    w_err             [[4 floats] per horizon step], possibly empty
    provenance        free-form JSON object
and optionally (absent in files written before plants were named, all of the two-track plant):
    plant             registry name of the plant the training data came from
Loading under other nominal settings or vehicle parameters is an error (CONTRACT, "Files").
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any

import numpy as np
from safetensors import SafetensorError, safe_open
from safetensors.numpy import save

from tubempc.errors import InvalidInputError, require
from tubempc.learning.config import TrainingConfig, TrainingHistory
from tubempc.learning.features import FEATURE_SETS, RESIDUAL_NAMES
from tubempc.learning.inference import ModelInfo, ResidualModel
from tubempc.learning.standardiser import Standardiser
from tubempc.vehicle.calibration import car_label
from tubempc.vehicle.nominal import NominalSettings
from tubempc.vehicle.params import VehicleParams

FORMAT_VERSION = 1
METADATA_KEY = "tubempc"
METADATA_FIELDS = ("format_version", "feature_names", "residual_names", "hyperparameters",
                   "training", "nominal_settings", "params_hash", "data_hash", "w_err",
                   "provenance")
OPTIONAL_FIELDS = ("plant",)
LEGACY_PLANT = "two-track"  # the plant of files that name none
SCALER_TENSORS = ("xi_mean", "xi_std", "w_mean", "w_std")


def save_model(path: str | os.PathLike[str], model: ResidualModel) -> None:
    """Write `model` to `path` (replaced atomically: a partial file never has the final name)."""
    path = Path(path)
    tensors = {"xi_mean": model.xi_scaler.mean, "xi_std": model.xi_scaler.std,
               "w_mean": model.w_scaler.mean, "w_std": model.w_scaler.std}
    for i, (W, b) in enumerate(model.layers):
        tensors[f"layers.{i}.weight"] = W
        tensors[f"layers.{i}.bias"] = b
    info = model.info
    header = {
        "format_version": FORMAT_VERSION,
        "feature_names": list(FEATURE_SETS[info.config.features]),
        "residual_names": list(RESIDUAL_NAMES),
        "hyperparameters": dataclasses.asdict(info.config),
        "training": {"train_loss": list(info.history.train_loss),
                     "val_loss": list(info.history.val_loss)},
        "nominal_settings": dataclasses.asdict(info.settings),
        "params_hash": info.params_hash,
        "data_hash": info.data_hash,
        "w_err": info.w_err.tolist(),
        "provenance": info.provenance,
        "plant": info.plant,
    }
    metadata = {METADATA_KEY: json.dumps(header, allow_nan=False)}
    partial = path.with_name(path.name + ".partial")
    try:  # written by open(): mode 0666 less the umask, like every other file (save_file: 0600)
        partial.write_bytes(save({k: np.ascontiguousarray(v) for k, v in tensors.items()},
                                 metadata))
        os.replace(partial, path)
    finally:
        partial.unlink(missing_ok=True)


def load_model(path: str | os.PathLike[str], expected_settings: NominalSettings,
               expected_params: VehicleParams) -> ResidualModel:
    """Read a model saved by `save_model`; refuse (InvalidInputError) a missing, corrupt or
    inconsistent file and one trained for other nominal settings or vehicle parameters."""
    path = Path(path)
    try:
        if not path.is_file():
            raise InvalidInputError("not a regular file" if path.exists() else "no such file")
        metadata, tensors = _read(path)
        info = _parse_metadata(metadata)
        check_compatible(info, expected_settings, expected_params)
        return _build(tensors, info)
    except InvalidInputError as exc:
        raise InvalidInputError(f"model file {path}: {exc}") from None


def _read(path: Path) -> tuple[dict[str, str] | None, dict[str, np.ndarray]]:
    try:
        with safe_open(path, framework="numpy") as f:
            return f.metadata(), {k: f.get_tensor(k) for k in f.keys()}
    except (SafetensorError, OSError) as exc:
        reason = " ".join(str(exc).split())
        raise InvalidInputError(f"not a readable safetensors file ({reason})") from None


def _parse_metadata(metadata: dict[str, str] | None) -> ModelInfo:
    require(metadata is not None and METADATA_KEY in metadata, "metadata",
            f"no {METADATA_KEY!r} entry in the header")
    assert metadata is not None  # required just above
    try:
        header = json.loads(metadata[METADATA_KEY], parse_constant=_reject_constant)
    except ValueError as exc:
        raise InvalidInputError(f"metadata: not valid JSON ({exc})") from None
    require(isinstance(header, dict), "metadata", "must be a JSON object")
    missing = [k for k in METADATA_FIELDS if k not in header]
    unknown = sorted(set(header) - set(METADATA_FIELDS) - set(OPTIONAL_FIELDS))
    require(not missing, "metadata", f"missing keys {missing}")
    require(not unknown, "metadata", f"unknown keys {unknown}")
    require(header["format_version"] == FORMAT_VERSION, "metadata",
            f"format version {header['format_version']!r}, expected {FORMAT_VERSION}")
    require(header["residual_names"] == list(RESIDUAL_NAMES), "metadata",
            f"residual names {header['residual_names']!r}, expected {list(RESIDUAL_NAMES)}")
    try:
        config = TrainingConfig(**_object(header, "hyperparameters"))
        expected = list(FEATURE_SETS[config.features])
        require(header["feature_names"] == expected, "metadata",
                f"feature names {header['feature_names']!r}, expected {expected} for the "
                f"feature set {config.features!r}")
        return ModelInfo(
            config=config,
            history=TrainingHistory(**_object(header, "training")),
            settings=NominalSettings(**_object(header, "nominal_settings")),
            params_hash=header["params_hash"],
            data_hash=header["data_hash"],
            w_err=header["w_err"],
            provenance=header["provenance"],
            plant=header.get("plant", LEGACY_PLANT),
        )
    except (TypeError, ValueError) as exc:  # InvalidInputError is a ValueError
        raise InvalidInputError(f"metadata: {exc}") from None


def _reject_constant(name: str) -> Any:
    raise ValueError(f"non-finite number {name}")


def _object(header: dict[str, Any], key: str) -> dict[str, Any]:
    require(isinstance(header[key], dict), key, "must be a JSON object")
    return header[key]


def check_compatible(info: ModelInfo, settings: NominalSettings, params: VehicleParams) -> None:
    """Refuse a model trained for other nominal-model settings or vehicle parameters."""
    for f in dataclasses.fields(NominalSettings):
        trained, expected = getattr(info.settings, f.name), getattr(settings, f.name)
        require(trained == expected, f.name,
                f"model trained for {f.name}={trained!r}, expected {expected!r}")
    expected_hash = params.fingerprint()
    require(info.params_hash == expected_hash, "params_hash",
            f"model trained for other vehicle parameters: {car_label(info.params_hash)}, "
            f"the controller predicts with {car_label(expected_hash)} (train with --vehicle)")


def _build(tensors: dict[str, np.ndarray], info: ModelInfo) -> ResidualModel:
    n_layers = len(info.config.hidden) + 1
    layer_names = [f"layers.{i}.{p}" for i in range(n_layers) for p in ("weight", "bias")]
    missing = [k for k in (*layer_names, *SCALER_TENSORS) if k not in tensors]
    unknown = sorted(set(tensors) - set(layer_names) - set(SCALER_TENSORS))
    require(not missing, "tensors", f"missing {missing}")
    require(not unknown, "tensors", f"unknown {unknown}")
    bad_dtype = sorted(k for k, v in tensors.items() if not np.issubdtype(v.dtype, np.floating))
    require(not bad_dtype, "tensors", f"not floating point: {bad_dtype}")
    layers = tuple((tensors[f"layers.{i}.weight"], tensors[f"layers.{i}.bias"])
                   for i in range(n_layers))
    model = ResidualModel(layers, Standardiser(tensors["xi_mean"], tensors["xi_std"]),
                          Standardiser(tensors["w_mean"], tensors["w_std"]), info)
    weights, biases = model.kernel_layers  # float32, the standardisation folded in
    require(all(np.isfinite(a).all() for a in (*weights, *biases)), "layers",
            "overflow: with the standardisation folded in, the weights exceed float32's "
            "range (3.4e38)")
    return model
