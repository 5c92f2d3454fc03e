"""Model file: exact round trip; refuses missing, corrupt, inconsistent or mismatched files."""

import dataclasses
import json

import numpy as np
import pytest
from safetensors import safe_open
from safetensors.numpy import save_file

from tubempc.errors import InvalidInputError
from tubempc.learning import load_model, save_model
from tubempc.learning.model_file import METADATA_KEY
from tubempc.vehicle import NominalSettings, VehicleParams

SETTINGS, PARAMS = NominalSettings(), VehicleParams()


@pytest.fixture
def saved(tmp_path, small_model):
    path = tmp_path / "residual.safetensors"
    save_model(path, small_model)
    return path


def _rewrite(path, edit_tensors=None, edit_header=None):
    """Re-save `path` with its tensors / JSON header changed by the given functions."""
    with safe_open(path, framework="numpy") as f:
        tensors = {k: f.get_tensor(k) for k in f.keys()}
        header = json.loads(f.metadata()[METADATA_KEY])
    if edit_tensors:
        edit_tensors(tensors)
    if edit_header:
        edit_header(header)
    save_file(tensors, path, {METADATA_KEY: json.dumps(header)})


def _refused(path, match, settings=SETTINGS, params=PARAMS):
    with pytest.raises(InvalidInputError, match=match) as info:
        load_model(path, settings, params)
    message = str(info.value)
    assert message.startswith(f"model file {path}: ") and "\n" not in message


def test_round_trip_is_exact(saved, small_model):
    loaded = load_model(saved, SETTINGS, PARAMS)
    # Independent check: bitwise equality of every array and field (float64 in the file).
    for (Wa, ba), (Wb, bb) in zip(loaded.layers, small_model.layers, strict=True):
        np.testing.assert_array_equal(Wa, Wb)
        np.testing.assert_array_equal(ba, bb)
    for name in ("xi_scaler", "w_scaler"):
        for stat in ("mean", "std"):
            np.testing.assert_array_equal(getattr(getattr(loaded, name), stat),
                                          getattr(getattr(small_model, name), stat))
    a, b = loaded.info, small_model.info
    np.testing.assert_array_equal(a.w_err, b.w_err)
    assert a.w_err.shape == (10, 4)
    assert (a.config, a.history, a.settings, a.params_hash, a.data_hash, a.provenance) == \
        (b.config, b.history, b.settings, b.params_hash, b.data_hash, b.provenance)
    xi = small_model.xi_scaler.mean + np.random.default_rng(0).normal(size=(10, 7))
    np.testing.assert_array_equal(loaded.predict(xi), small_model.predict(xi))
    assert not list(saved.parent.glob("*.partial"))


def test_empty_w_err_round_trips(tmp_path, small_trained):
    path = tmp_path / "m.safetensors"
    save_model(path, small_trained.residual_model(SETTINGS, PARAMS, "d"))
    assert load_model(path, SETTINGS, PARAMS).info.w_err.shape == (0, 4)


def test_file_is_safetensors_with_json_header(saved):
    raw = saved.read_bytes()
    n = int.from_bytes(raw[:8], "little")  # safetensors layout: u64 header length, JSON header
    header = json.loads(raw[8:8 + n])
    meta = json.loads(header["__metadata__"][METADATA_KEY])
    assert meta["nominal_settings"] == {"Ts": 0.05, "t_pre": 0.2,
                                        "preview_kinematics": "rigid-body"}
    assert meta["params_hash"] == PARAMS.fingerprint()
    assert meta["hyperparameters"]["hidden"] == [32, 32]
    assert header["layers.0.weight"] == {"dtype": "F64", "shape": [32, 7],
                                         "data_offsets": header["layers.0.weight"]["data_offsets"]}


def test_missing_file(tmp_path):
    _refused(tmp_path / "nope.safetensors", "no such file")


def test_random_bytes(tmp_path):
    path = tmp_path / "junk.safetensors"
    path.write_bytes(np.random.default_rng(0).bytes(4096))
    _refused(path, "not a readable safetensors file")


def test_truncated_file(saved):
    raw = saved.read_bytes()
    saved.write_bytes(raw[: len(raw) // 2])
    _refused(saved, "not a readable safetensors file")


@pytest.mark.parametrize(("settings", "name"), [
    (NominalSettings(t_pre=0.3), "t_pre"), (NominalSettings(Ts=0.02), "Ts"),
    (NominalSettings(preview_kinematics="paper"), "preview_kinematics"),
])
def test_other_nominal_settings(saved, settings, name):
    _refused(saved, f"{name}: model trained for {name}=", settings=settings)


def test_other_vehicle_parameters(saved):
    _refused(saved, "params_hash: model trained for other vehicle parameters",
             params=dataclasses.replace(PARAMS, m=1600.0))


def test_params_fingerprint_is_a_function_of_the_values():
    assert VehicleParams(m=1530).fingerprint() == VehicleParams().fingerprint()  # int == float
    assert VehicleParams(I_z=2315.4).fingerprint() != VehicleParams().fingerprint()
    assert len(PARAMS.fingerprint()) == 64


def test_missing_metadata(saved):
    with safe_open(saved, framework="numpy") as f:
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    save_file(tensors, saved)
    _refused(saved, "no 'tubempc' entry")


def test_metadata_not_json(saved):
    with safe_open(saved, framework="numpy") as f:
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    save_file(tensors, saved, {METADATA_KEY: '{"format_version": 1,'})
    _refused(saved, "not valid JSON")


@pytest.mark.parametrize(("edit", "match"), [
    (lambda h: h.pop("nominal_settings"), r"missing keys \['nominal_settings'\]"),
    (lambda h: h.update(extra=1), r"unknown keys \['extra'\]"),
    (lambda h: h.update(format_version=2), "format version 2, expected 1"),
    (lambda h: h.update(feature_names=h["feature_names"][::-1]), "feature names"),
    (lambda h: h["hyperparameters"].update(dropout=0.1), "dropout"),
    (lambda h: h["hyperparameters"].update(lr=-1.0), "lr: must be"),
    (lambda h: h["training"].update(val_loss=[]), "history"),
    (lambda h: h.update(w_err=[[1.0, 2.0]]), "metadata"),
    (lambda h: h.update(w_err="big"), "metadata"),
])
def test_bad_metadata(saved, edit, match):
    _rewrite(saved, edit_header=edit)
    _refused(saved, match)


def test_non_finite_number_in_metadata(saved):
    _rewrite(saved, edit_header=lambda h: h.update(w_err=[[float("nan"), 0.0, 0.0, 0.0]]))
    _refused(saved, "non-finite number NaN")


def _set(key, value):
    return lambda t: t.__setitem__(key, value)


@pytest.mark.parametrize(("edit", "match"), [
    (lambda t: t.pop("layers.2.bias"), r"missing \['layers.2.bias'\]"),
    (_set("layers.3.weight", np.zeros((4, 32))), r"unknown \['layers.3.weight'\]"),
    (_set("layers.1.weight", np.zeros((32, 31))), r"layer 1 weight: expected shape \(32, 32\)"),
    (_set("layers.0.bias", np.full(32, np.inf)), "layer 0: weights must be finite"),
    (_set("xi_std", np.zeros(7)), "std must be positive"),
    (_set("w_mean", np.zeros(3)), "differ in shape"),
    (_set("xi_mean", np.zeros(7, dtype=np.int64)), r"not floating point: \['xi_mean'\]"),
])
def test_bad_tensors(saved, edit, match):
    _rewrite(saved, edit_tensors=edit)
    _refused(saved, match)
