"""The training data of the residual network: features xi (Eq. 7), targets w (Eq. 6) and the
controller's plans, per step of every episode, in one compressed `.npz` (read with
`allow_pickle=False`) with a JSON metadata string and a content hash that loading checks. The
metadata name the plant (`plant`: name and parameter fingerprint); files written before plants
were named hold none and come from the two-track plant.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from tubempc.errors import InvalidInputError, require
from tubempc.learning.features import FEATURE_NAMES, N_FEATURES, Feature, check_feature_set
from tubempc.training.collect import (
    Envelope,
    EpisodeData,
    PlantSpec,
    one_step_mismatch,
    plant_record,
    run_episodes,
    sample_episodes,
)
from tubempc.vehicle.calibration import car_label
from tubempc.vehicle.nominal import N_X, NominalSettings
from tubempc.vehicle.params import VehicleParams

FORMAT = "tubempc-dataset-2"  # 2: the actual steering angle and the next step's curvature
ARRAYS = ("xi", "w", "rho", "episode", "plan_x", "plan_u", "delta", "rho_next")
PLANS = ("plan_x", "plan_u")  # the controller's plans: NaN at a step that fell back
SPLIT_SHARES = (0.8, 0.1, 0.1)  # train, validation, test (by episode)
SPLITS = ("train", "val", "test")
LEGACY_PLANT = "two-track"  # the plant of files that name none (the only one before names)


@dataclass(frozen=True, eq=False)
class Dataset:
    """Rows are the steps k of all episodes that have a successor (w_k needs x_{k+1})."""

    xi: np.ndarray  # (n, 7) [e_y, e_phi, v_y, r, delta_f (commanded), v_x, mu]
    w: np.ndarray  # (n, 4) one-step mismatch of the nominal model, Eq. (6)
    rho: np.ndarray  # (n,) [1/m] curvature at the preview point
    episode: np.ndarray  # (n,) int episode index; rows of an episode are consecutive in time
    plan_x: np.ndarray  # (n, N_p+1, 4) float32 nominal prediction of the controller at step k
    # (NaN where it is not its own: a step that fell back to the shifted plan or the feedback)
    plan_u: np.ndarray  # (n, N_c) float32 [rad] its planned inputs
    delta: np.ndarray  # (n,) [rad] actual road-wheel angle at the step's start
    rho_next: np.ndarray  # (n,) [1/m] curvature at the next step's preview point
    meta: dict[str, Any]  # seed, envelope, settings, fingerprint, splits, hash, version (JSON)

    def features(self, feature_set: str) -> np.ndarray:
        """The network's inputs (n, k) in `feature_set` (`learning.features.FEATURE_SETS`):
        xi, and for `mismatch` also delta, rho, rho_next."""
        if check_feature_set(feature_set) == "paper":
            return self.xi
        return np.column_stack((self.xi, self.delta, self.rho, self.rho_next))

    @property
    def content_hash(self) -> str:
        """SHA-256 of the arrays (what the training stage is keyed by)."""
        return str(self.meta["content_hash"])

    def rows(self, split: str) -> np.ndarray:
        """Boolean mask of the rows of `split` ("train", "val" or "test")."""
        require(split in SPLITS, "split", f"must be one of {SPLITS}, got {split!r}")
        return np.isin(self.episode, np.asarray(self.meta["splits"][split], dtype=np.int64))


def _hash_arrays(arrays: dict[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    for name in ARRAYS:
        a = np.ascontiguousarray(arrays[name])
        h.update(name.encode())
        h.update(str(a.dtype).encode() + str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def split_episodes(n_episodes: int, seed: int) -> dict[str, list[int]]:
    """Episode indices per split, 80 / 10 / 10 by a permutation drawn from `seed` (each split
    gets at least one episode when there are three or more)."""
    order = np.random.default_rng([seed, 1]).permutation(n_episodes)
    n_val = max(1, round(SPLIT_SHARES[1] * n_episodes)) if n_episodes >= 3 else 0
    n_test = max(1, round(SPLIT_SHARES[2] * n_episodes)) if n_episodes >= 3 else 0
    n_train = n_episodes - n_val - n_test
    parts = (order[:n_train], order[n_train:n_train + n_val], order[n_train + n_val:])
    return {name: sorted(int(i) for i in part) for name, part in zip(SPLITS, parts, strict=True)}


def episode_rows(data: EpisodeData, nominal: NominalSettings, params: VehicleParams
                 ) -> dict[str, np.ndarray]:
    """xi, w, plans of one episode's steps that have a successor."""
    w = one_step_mismatch(data, nominal, params)
    n = len(w)
    xi = np.empty((n, N_FEATURES))
    xi[:, :N_X] = data.x[:n]
    xi[:, Feature.DELTA_F] = data.u[:n]
    xi[:, Feature.V_X] = data.v_x[:n]
    xi[:, Feature.MU] = data.mu[:n]
    return {"xi": xi, "w": w, "rho": data.rho[:n],
            "episode": np.full(n, data.spec.index, dtype=np.int64),
            "plan_x": data.plan_x[:n].astype(np.float32),
            "plan_u": data.plan_u[:n].astype(np.float32),
            "delta": data.delta[:n], "rho_next": data.rho[1:n + 1]}


def collect_dataset(envelope: Envelope = Envelope(), n_episodes: int = 500, seed: int = 0,
                    workers: int = 1, *, nominal: NominalSettings = NominalSettings(),
                    params: VehicleParams = VehicleParams(), controller: str = "std",
                    options: Mapping[str, object] | None = None,
                    progress: bool = True, plant: PlantSpec = PlantSpec(),
                    journal: Path | None = None) -> Dataset:
    """Run `n_episodes` episodes of `envelope` on `plant` (`controller` with `options` plus
    excitation; default the Std MPC) and tabulate them; with a `journal` folder an interrupted
    collection resumes from the episodes it finished (`collect.run_episodes`)."""
    from tubempc._version import __version__

    specs = sample_episodes(envelope, n_episodes, seed, params)
    data = run_episodes(specs, workers, hold_s=envelope.excitation_hold_s, nominal=nominal,
                        params=params, controller=controller, options=options,
                        progress=progress, plant=plant, journal=journal)
    parts = [episode_rows(d, nominal, params) for d in data]
    arrays = {k: np.concatenate([p[k] for p in parts]) for k in ARRAYS}
    meta: dict[str, Any] = {
        "format": FORMAT, "seed": seed, "episodes": n_episodes, "envelope": envelope.as_dict(),
        "lost_control_episodes": int(sum(d.lost_control for d in data)),
        "nominal": {"Ts": nominal.Ts, "t_pre": nominal.t_pre,
                    "preview_kinematics": nominal.preview_kinematics},
        "params_fingerprint": params.fingerprint(), "plant": plant_record(plant),
        "splits": split_episodes(n_episodes, seed),
        "tubempc_version": __version__, "content_hash": _hash_arrays(arrays),
    }
    meta["rounds"] = [{"seed": seed, "episodes": n_episodes, "controller": controller,
                       "options": {k: _describe_option(k, v) for k, v in (options or {}).items()},
                       "content_hash": meta["content_hash"]}]
    return Dataset(**arrays, meta=meta)


def _describe_option(name: str, value: object) -> str:
    """Provenance of a controller option; a model file by its content (SHA-256), not its path,
    so that the data do not depend on where the model was written."""
    if name == "model_file":
        return "sha256:" + hashlib.sha256(Path(str(value)).read_bytes()).hexdigest()
    return str(value)


def merge_datasets(base: Dataset, extra: Dataset) -> Dataset:
    """The union of two datasets of the same envelope, nominal model and vehicle: `extra`'s
    episodes are renumbered after `base`'s and keep their own train / val / test split."""
    for key in ("envelope", "nominal", "params_fingerprint", "plant"):
        require(base.meta[key] == extra.meta[key], "datasets",
                f"cannot merge data of different {key}")
    offset = int(base.meta["episodes"])
    arrays = {k: np.concatenate([getattr(base, k), getattr(extra, k)
                                 + (offset if k == "episode" else 0)]) for k in ARRAYS}
    splits = {s: [*base.meta["splits"][s],
                  *(i + offset for i in extra.meta["splits"][s])]
              for s in SPLITS}
    meta = dict(base.meta, episodes=offset + int(extra.meta["episodes"]),
                lost_control_episodes=int(base.meta["lost_control_episodes"])
                + int(extra.meta["lost_control_episodes"]),
                splits=splits, rounds=[*base.meta["rounds"], *extra.meta["rounds"]],
                content_hash=_hash_arrays(arrays))
    return Dataset(**arrays, meta=meta)


def aggregate(ds: Dataset, model_file: str | os.PathLike[str], n_episodes: int, seed: int,
              workers: int = 1, *, envelope: Envelope = Envelope(),
              nominal: NominalSettings = NominalSettings(),
              params: VehicleParams = VehicleParams(), options: Mapping[str, object] | None = None,
              progress: bool = True, plant: PlantSpec = PlantSpec()) -> Dataset:
    """One data-aggregation (DAgger) round: `n_episodes` new episodes of `envelope` drawn from
    `seed` with the Tube-DNN-MPC of `model_file` (and `options`) in the loop, merged into `ds`.
    The evaluation tasks stay out, as in every collection (`sample_episodes`)."""
    require(envelope.as_dict() == ds.meta["envelope"], "envelope",
            "must be the one the data were collected over")
    require(all(r["seed"] != seed for r in ds.meta["rounds"]), "seed",
            f"{seed} was already used by a round of these data")
    new = collect_dataset(envelope, n_episodes, seed, workers, nominal=nominal, params=params,
                          controller="tube-dnn",
                          options={**(options or {}), "model_file": str(model_file)},
                          progress=progress, plant=plant)
    return merge_datasets(ds, new)


def save_dataset(ds: Dataset, path: str | os.PathLike[str]) -> None:
    """Write `ds` as one compressed npz (callers write atomically)."""
    with open(path, "wb") as fh:
        np.savez_compressed(fh, **{k: getattr(ds, k) for k in ARRAYS},
                            meta=np.array(json.dumps(ds.meta)))


def load_dataset(path: str | os.PathLike[str], nominal: NominalSettings,
                 params: VehicleParams) -> Dataset:
    """Read a dataset file; a missing, corrupt, altered or mismatched file raises
    `InvalidInputError` naming the file and the problem."""
    source = f"data file {str(path)!r}"
    if not Path(path).is_file():
        raise InvalidInputError(f"{source}: no such file")
    try:
        with open(path, "rb") as fh, np.load(fh, allow_pickle=False) as f:  # closed on error
            meta = json.loads(str(f["meta"]))
            known = isinstance(meta, dict) and meta.get("format") == FORMAT
            arrays = {k: f[k] for k in ARRAYS} if known else {}
    except Exception as exc:  # this block only reads the file: zlib.error,
        # zipfile's NotImplementedError (compression) and RuntimeError (encryption), ...
        raise InvalidInputError(f"{source}: not a readable dataset ({npz_reason(exc)})"
                                ) from None
    if not known:
        raise InvalidInputError(f"{source}: not a {FORMAT} file (files of older versions lack "
                                "the actual steering angle: collect again)")
    _check_meta(meta, source)
    if _hash_arrays(arrays) != meta.get("content_hash"):
        raise InvalidInputError(f"{source}: content hash mismatch (file altered or corrupt)")
    _check_arrays(arrays, source)
    for key in ("Ts", "t_pre", "preview_kinematics"):
        if meta["nominal"][key] != getattr(nominal, key):
            raise InvalidInputError(f"{source}: collected for {key} = {meta['nominal'][key]!r}, "
                                    f"not {getattr(nominal, key)!r}")
    if meta["params_fingerprint"] != params.fingerprint():
        raise InvalidInputError(f"{source}: collected for other vehicle parameters: "
                                f"{car_label(meta['params_fingerprint'])}, not "
                                f"{car_label(params.fingerprint())} (--vehicle)")
    meta.setdefault("plant", {"name": LEGACY_PLANT,  # files from before plants were named
                              "params_fingerprint": meta["params_fingerprint"]})
    meta.setdefault("rounds", [{"seed": meta["seed"], "episodes": meta["episodes"],  # 0.x files
                                "controller": "std", "options": {},
                                "content_hash": meta["content_hash"]}])
    return Dataset(**arrays, meta=meta)


def npz_reason(exc: BaseException) -> str:
    """Why `np.load` refused a file, in words that never suggest unpickling it."""
    text = str(exc)
    if "Object arrays cannot be loaded" in text:
        return "it holds object arrays (pickled Python objects), which are never loaded"
    if "allow_pickle" in text:  # neither a zip nor an .npy file: numpy would unpickle it
        return "not an .npz archive"
    return " ".join(text.split())


# The metadata keys every dataset file holds, with their JSON types ("plant" and "rounds" are
# absent from files of older versions and filled in on loading).
META_TYPES: dict[str, type | tuple[type, ...]] = {
    "seed": int, "episodes": int, "envelope": dict, "lost_control_episodes": int,
    "nominal": dict, "params_fingerprint": str, "splits": dict, "content_hash": str}


def _check_meta(meta: dict[str, Any], source: str) -> None:
    """Refuse metadata lacking a key or holding one of the wrong type, naming it."""
    for key, kind in META_TYPES.items():
        require(key in meta, source,
                f"its metadata have no {key!r} (not written by 'tubempc collect')")
        require(isinstance(meta[key], kind) and not isinstance(meta[key], bool), source,
                f"metadata {key!r} must be a {getattr(kind, '__name__', kind)}, got "
                f"{type(meta[key]).__name__}")
    nominal, splits = meta["nominal"], meta["splits"]
    for key in ("Ts", "t_pre", "preview_kinematics"):
        require(key in nominal, source, f"its metadata 'nominal' have no {key!r}")
    require(set(splits) == set(SPLITS) and all(
        isinstance(v, list) and all(isinstance(i, int) for i in v)
        for v in splits.values()), source,
        f"metadata 'splits' must map {SPLITS} to lists of episode numbers")
    plant = meta.get("plant", {"name": LEGACY_PLANT})
    require(isinstance(plant, dict) and isinstance(plant.get("name"), str), source,
            "metadata 'plant' must be an object with a 'name'")
    rounds = meta.get("rounds", [])
    require(isinstance(rounds, list) and all(isinstance(r, dict) and "seed" in r
                                             for r in rounds), source,
            "metadata 'rounds' must be a list of objects with a 'seed'")


def _check_arrays(arrays: dict[str, np.ndarray], source: str) -> None:
    """Refuse arrays of the wrong shape, type or with non-finite values, naming them."""
    n = len(arrays["xi"]) if arrays["xi"].ndim else -1
    shapes = {"xi": (n, N_FEATURES), "w": (n, N_X), "rho": (n,), "episode": (n,),
              "delta": (n,), "rho_next": (n,)}
    for key, shape in shapes.items():
        require(arrays[key].shape == shape, source,
                f"array {key!r} has shape {arrays[key].shape}, expected {shape}")
    require(arrays["plan_x"].ndim == 3 and arrays["plan_x"].shape[0] == n
            and arrays["plan_x"].shape[2] == N_X and arrays["plan_u"].ndim == 2
            and arrays["plan_u"].shape[0] == n, source, "arrays 'plan_x' / 'plan_u' have "
            f"shapes {arrays['plan_x'].shape} / {arrays['plan_u'].shape}, expected (n, N_p+1, "
            f"{N_X}) / (n, N_c)")
    require(np.issubdtype(arrays["episode"].dtype, np.integer), source,
            f"array 'episode' must be integers, got {arrays['episode'].dtype}")
    for key in ARRAYS:
        if key in PLANS:  # NaN where the step solved no QP of its own (a fallback)
            a = arrays[key]
            require(np.issubdtype(a.dtype, np.floating) and not bool(np.isinf(a).any()),
                    source, f"array {key!r} must be floating point numbers, NaN or finite")
        elif key != "episode":
            a = arrays[key]
            require(np.issubdtype(a.dtype, np.floating) and bool(np.isfinite(a).all()), source,
                    f"array {key!r} must be finite floating point numbers")


ENVELOPE_QUANTILES = (0.5, 99.5)  # [%] the training features' box an evaluation run is held to


@dataclass(frozen=True, eq=False)
class FeatureBox:
    """The box of the training features xi (7,): low and high quantiles per feature."""

    lo: np.ndarray  # (7,)
    hi: np.ndarray  # (7,)


def feature_box(ds: Dataset) -> FeatureBox:
    """The ENVELOPE_QUANTILES of the training rows' features (Eq. 7)."""
    xi = ds.xi[ds.rows("train")]
    lo, hi = np.percentile(xi, ENVELOPE_QUANTILES, axis=0)
    return FeatureBox(lo, hi)


@dataclass(frozen=True)
class EnvelopeExceedance:
    """How far a closed-loop log leaves the training box (`envelope_exceedance`)."""

    share_outside: float  # [-] share of steps with any feature outside the box
    excess: tuple[float, ...]  # [box widths] per feature (FEATURE_NAMES), largest distance
    # outside (0: inside)

    def record(self) -> dict[str, Any]:
        """results.json's `envelope_exceedance` entry: `share_outside`, `excess` by name."""
        return {"share_outside": self.share_outside,
                "excess": dict(zip(FEATURE_NAMES, self.excess, strict=True))}


def envelope_exceedance(log: pd.DataFrame, box: FeatureBox) -> EnvelopeExceedance:
    """How far a closed-loop log leaves the training box: the share of steps with any feature
    outside it, and per feature the largest distance outside, in box widths (0: inside)."""
    xi = np.column_stack([log["e_y"], log["e_phi"], log["v_y"], log["r"], log["delta_cmd"],
                          log["v_x"], log["mu"]])
    width = np.maximum(box.hi - box.lo, 1e-12)
    below, above = (box.lo - xi) / width, (xi - box.hi) / width
    excess = np.nan_to_num(np.maximum(np.maximum(below, above), 0.0))
    return EnvelopeExceedance(
        float((excess > 0).any(axis=1).mean()) if len(xi) else 0.0,
        tuple(float(excess[:, i].max(initial=0.0)) for i in range(len(FEATURE_NAMES))))
