"""Fuzz: the files a user hands to `tubempc` - reproduce configurations and sweep grids
(generated TOML documents, and the valid ones truncated or bit-flipped), model files (bit flips,
truncation, wrong shapes and dtypes, extreme values, absurd header entries), datasets (the same,
plus metadata edits under a recomputed hash) and W_phys files (JSON edits). Each is the one bad
input of an otherwise valid command: a refusal must name the file."""

import json
import math
import struct

import numpy as np
from hypothesis import given
from hypothesis import strategies as st
from safetensors.numpy import load, save

from tests.fuzz.harness import fuzz_settings, run_cli
from tubempc.training.dataset import ARRAYS, _hash_arrays

# --- generated values -------------------------------------------------------------------------

SCALARS = st.one_of(
    st.booleans(), st.integers(-2**70, 2**70), st.sampled_from([0, 1, 2, 3, -1, 10**9]),
    st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([0.5, 1e-300, 1e300]),
    st.text(max_size=8), st.sampled_from(["std", "dlc-80-0.85", "two-track", "q90", "paper"]))
VALUES = st.recursive(SCALARS, lambda inner: st.one_of(
    st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=6), inner, max_size=3)),
    max_leaves=8)
JSON_VALUES = st.recursive(
    st.one_of(st.none(), st.booleans(), st.integers(-2**70, 2**70),
              st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=8)),
    lambda inner: st.one_of(st.lists(inner, max_size=4),
                            st.dictionaries(st.text(max_size=6), inner, max_size=3)),
    max_leaves=8)


def toml_value(value) -> str:
    """A TOML literal (inline) for a generated value."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return "nan" if math.isnan(value) else ("inf" if value > 0 else "-inf") \
            if math.isinf(value) else repr(value)
    if isinstance(value, str):
        return json.dumps(value)  # a TOML basic string
    if isinstance(value, list):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    return "{" + ", ".join(f"{json.dumps(k)} = {toml_value(v)}" for k, v in value.items()) + "}"


def toml_document(top: dict, sections: dict) -> str:
    lines = [f"{json.dumps(k)} = {toml_value(v)}" for k, v in top.items()]
    for name, table in sections.items():
        lines.append(f"[{json.dumps(name)}]")
        lines += [f"{json.dumps(k)} = {toml_value(v)}" for k, v in table.items()]
    return "\n".join(lines) + "\n"


CONFIG_KEYS = {"data": ["episodes", "seed", "w_phys_episodes", "w_phys_seed", "workers"],
               "train": ["hidden", "lr", "batch_size", "epochs", "seed", "patience",
                         "features"],
               "controllers": ["statistic", "lqr_Q", "lqr_R", "alpha", "peers", "extra"],
               "severity": ["conditions", "severities"],
               "ablation": ["retrain_epochs", "patience", "dagger_rounds", "dagger_episodes",
                            "iterations", "alphas", "tuning_scenarios"],
               "friction": ["scenarios"], "nope": ["x"]}
GRID_KEYS = ["controllers", "plants", "scenarios", "speed_kmh", "mu", "severity", "seeds",
             "duration_s", "case", "mu_profile", "mu_knowledge", "nope"]


@st.composite
def config_documents(draw) -> str:
    top = draw(st.dictionaries(st.sampled_from(["scenarios", "plant", "bogus"]), VALUES,
                               max_size=2))
    sections = {}
    for name in draw(st.lists(st.sampled_from(sorted(CONFIG_KEYS)), max_size=3, unique=True)):
        sections[name] = draw(st.dictionaries(st.sampled_from(CONFIG_KEYS[name]), VALUES,
                                              max_size=3))
    return toml_document(top, sections)


@st.composite
def grid_documents(draw) -> str:
    top = {"scenarios": ["dlc-80-0.85"], "controllers": ["std"]}
    top.update(draw(st.dictionaries(st.sampled_from(GRID_KEYS), VALUES, max_size=3)))
    return toml_document(top, {})


def mutated_bytes(data: bytes):
    """`data` truncated, with bytes flipped, or with junk spliced in."""
    n = len(data)
    return st.one_of(
        st.integers(0, n - 1).map(lambda k: data[:k]),
        st.lists(st.tuples(st.integers(0, n - 1), st.integers(0, 7)), min_size=1,
                 max_size=4).map(lambda flips: _flip(data, flips)),
        st.tuples(st.integers(0, n), st.binary(min_size=1, max_size=16)).map(
            lambda t: data[:t[0]] + t[1] + data[t[0]:]))


def _flip(data: bytes, flips) -> bytes:
    b = bytearray(data)
    for i, bit in flips:
        b[i] ^= 1 << bit
    return bytes(b)


# --- configurations and grids -----------------------------------------------------------------

@fuzz_settings(120)
@given(text=st.one_of(config_documents(), st.binary(max_size=64).map(
    lambda b: b.decode("latin-1"))))
def test_reproduce_configuration_documents(sandbox, text):
    (sandbox / "in" / "fuzz.toml").write_text(text, encoding="utf-8")
    run_cli(["reproduce", "--config", "in/fuzz.toml", "--out", "out/r"], sandbox, ["out/r"],
            must_name="in/fuzz.toml")


@fuzz_settings(40)
@given(data=st.data())
def test_reproduce_configuration_truncated_or_flipped(sandbox, data):
    valid = (sandbox / "in" / "config.toml").read_bytes()
    (sandbox / "in" / "fuzz.toml").write_bytes(data.draw(mutated_bytes(valid)))
    run_cli(["reproduce", "--config", "in/fuzz.toml", "--out", "out/r"], sandbox, ["out/r"],
            must_name="in/fuzz.toml")


@fuzz_settings(120)
@given(text=grid_documents())
def test_sweep_grid_documents(sandbox, text):
    (sandbox / "in" / "fuzz.toml").write_text(text, encoding="utf-8")
    run_cli(["sweep", "--grid", "in/fuzz.toml", "--out", "out/s"], sandbox, ["out/s"],
            must_name="in/fuzz.toml")


# --- model files ------------------------------------------------------------------------------

def _header_length(blob: bytes) -> int:
    return struct.unpack("<Q", blob[:8])[0]


@st.composite
def model_files(draw, valid: bytes) -> bytes:
    """The valid model with one kind of damage."""
    kind = draw(st.sampled_from(["bytes", "tensor", "header", "length"]))
    if kind == "bytes":
        return draw(mutated_bytes(valid))
    if kind == "length":  # an absurd header length
        return struct.pack("<Q", draw(st.sampled_from([0, 1, 2**63, 2**64 - 1,
                                                       len(valid)]))) + valid[8:]
    header = json.loads(valid[8:8 + _header_length(valid)])
    meta = header["__metadata__"]
    tensors = load(valid)
    if kind == "tensor":
        name = draw(st.sampled_from(sorted(tensors)))
        t = tensors[name]
        damage = draw(st.sampled_from(["nan", "inf", "huge", "zero", "negative", "shape",
                                       "dtype", "drop", "extra", "scalar"]))
        if damage == "drop":
            del tensors[name]
        elif damage == "extra":
            tensors["extra.weight"] = np.ones(3)
        elif damage == "shape":
            tensors[name] = np.resize(t, (max(1, t.shape[0] - 1),) + t.shape[1:])
        elif damage == "dtype":
            tensors[name] = t.astype(draw(st.sampled_from([np.int32, np.float16, np.uint8,
                                                           np.bool_, np.complex64])))
        elif damage == "scalar":
            tensors[name] = np.array(1.0)
        else:
            value = {"nan": np.nan, "inf": np.inf, "huge": 1e300, "zero": 0.0,
                     "negative": -1.0}[damage]
            t = t.copy()
            t.flat[draw(st.integers(0, t.size - 1))] = value
            tensors[name] = t
        return save(tensors, meta)
    doc = json.loads(meta["tubempc"])
    key = draw(st.sampled_from(sorted(doc) + ["extra_key"]))
    action = draw(st.sampled_from(["delete", "replace", "nested"]))
    if action == "delete":
        doc.pop(key, None)
    elif action == "replace":
        doc[key] = draw(JSON_VALUES)
    elif isinstance(doc.get(key), dict) and doc[key]:
        sub = draw(st.sampled_from(sorted(doc[key])))
        doc[key][sub] = draw(JSON_VALUES)
    else:
        doc[key] = draw(JSON_VALUES)
    return save(tensors, {"tubempc": json.dumps(doc)})


@fuzz_settings(80)
@given(data=st.data())
def test_model_files(sandbox, data):
    valid = (sandbox / "in" / "model.safetensors").read_bytes()
    (sandbox / "in" / "fuzz.safetensors").write_bytes(data.draw(model_files(valid)))
    run_cli(["simulate", "--controller", "tube-dnn", "--scenario", "tune-dlc-60-0.5",
             "--model", "in/fuzz.safetensors", "--json", "out/m.json"], sandbox,
            ["out/m.json"], must_name="in/fuzz.safetensors")


# --- datasets ---------------------------------------------------------------------------------

def _npz(arrays: dict, meta: dict) -> bytes:
    import io

    buf = io.BytesIO()
    np.savez(buf, **arrays, meta=np.array(json.dumps(meta)))
    return buf.getvalue()


@st.composite
def data_files(draw, path) -> bytes:
    """The valid dataset with one kind of damage (arrays and metadata under a recomputed
    hash, so that the checks behind the hash are reached)."""
    valid = path.read_bytes()
    kind = draw(st.sampled_from(["bytes", "array", "meta", "object"]))
    if kind == "bytes":
        return draw(mutated_bytes(valid))
    with np.load(path) as f:
        arrays = {k: f[k] for k in ARRAYS}
        meta = json.loads(str(f["meta"]))
    if kind == "object":
        return _npz(dict(arrays, xi=np.array([{"a": 1}], dtype=object)), meta)
    if kind == "array":
        name = draw(st.sampled_from(ARRAYS))
        damage = draw(st.sampled_from(["nan", "inf", "huge", "shape", "dtype", "drop",
                                       "empty"]))
        a = arrays[name]
        if damage == "drop":
            del arrays[name]
        elif damage == "shape":
            arrays[name] = a.reshape(-1)[:-1] if a.size > 1 else a[None]
        elif damage == "dtype":
            arrays[name] = a.astype(draw(st.sampled_from([np.int8, np.bool_, np.complex64,
                                                          np.float16, "U3"])))
        elif damage == "empty":
            arrays[name] = a[:0]
        else:
            a = a.astype(np.float64)
            a.flat[draw(st.integers(0, a.size - 1))] = {"nan": np.nan, "inf": np.inf,
                                                        "huge": 1e308}[damage]
            arrays[name] = a
        if all(k in arrays for k in ARRAYS):
            meta["content_hash"] = _hash_arrays(arrays)
        return _npz(arrays, meta)
    key = draw(st.sampled_from(sorted(meta) + ["extra"]))
    if draw(st.booleans()):
        meta.pop(key, None)
    elif isinstance(meta.get(key), dict) and meta[key] and draw(st.booleans()):
        meta[key][draw(st.sampled_from(sorted(meta[key])))] = draw(JSON_VALUES)
    else:
        meta[key] = draw(JSON_VALUES)
    return _npz(arrays, meta)


@fuzz_settings(80)
@given(data=st.data())
def test_data_files(sandbox, data):
    blob = data.draw(data_files(sandbox / "in" / "data.npz"))
    (sandbox / "in" / "fuzz.npz").write_bytes(blob)
    run_cli(["train", "--data", "in/fuzz.npz", "--out", "out/m.safetensors", "--epochs", "1",
             "--learned-plan-episodes", "0"],
            sandbox, ["out/m.safetensors"], must_name="in/fuzz.npz")


# --- W_phys files -----------------------------------------------------------------------------

@st.composite
def bound_files(draw, valid: str) -> bytes:
    doc = json.loads(valid)
    kind = draw(st.sampled_from(["bytes", "key", "nested", "w_bar"]))
    if kind == "bytes":
        return draw(mutated_bytes(valid.encode()))
    if kind == "key":
        key = draw(st.sampled_from(sorted(doc) + ["extra"]))
        if draw(st.booleans()):
            doc.pop(key, None)
        else:
            doc[key] = draw(JSON_VALUES)
    elif kind == "nested":
        key = draw(st.sampled_from(["nominal", "provenance", "w_bar"]))
        sub = draw(st.sampled_from(sorted(doc[key]) + ["extra"]))
        doc[key][sub] = draw(JSON_VALUES)
    else:
        stat = draw(st.sampled_from(sorted(doc["w_bar"])))
        doc["w_bar"][stat] = draw(st.one_of(
            st.lists(st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=4,
                              max_size=4), min_size=0, max_size=3),
            st.sampled_from([[[1e300] * 4], [[-1.0] * 4], [[0.0] * 4], [[1.0] * 3], [1, 2],
                             "q90", None, [[[0.1] * 4]]])))
    return json.dumps(doc, allow_nan=True).encode()


@fuzz_settings(80)
@given(data=st.data())
def test_w_phys_files(sandbox, data):
    valid = (sandbox / "in" / "w_phys.json").read_text()
    (sandbox / "in" / "fuzz.json").write_bytes(data.draw(bound_files(valid)))
    run_cli(["simulate", "--controller", "tube", "--scenario", "tune-dlc-60-0.5",
             "--w-phys", "in/fuzz.json", "--json", "out/m.json"], sandbox, ["out/m.json"],
            must_name="in/fuzz.json")
