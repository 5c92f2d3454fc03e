"""Disturbance bounds W = {w : |w| <= w_bar} (Sec. IV-B) from samples, and their file.

One bound holds w_bar for every statistic in `STATISTICS` (the componentwise max or a high
quantile of |w|), so the statistic is a controller option applied identically to W_phys (the
raw plant-model mismatch, Tube-MPC) and to the learned W_err (Tube-DNN-MPC). A bound has one
row (the same box at every horizon step) or one row per horizon step i = 0..N_p-1.

The file is JSON (no code is executed on loading); it records the nominal-model settings and
the vehicle-parameter fingerprint it was measured for, and loading it under others is an error;
it records the plant it was measured on (`plant`; files written before plants were named hold
none and were all measured on the built-in `two-track` plant), which a controller reports
(`MeasuredOn`) so that the loop refuses it on another plant.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np

from tubempc.errors import InvalidInputError, require
from tubempc.learning.inference import ResidualModel
from tubempc.vehicle.nominal import N_X, NominalSettings
from tubempc.vehicle.params import VehicleParams

STATISTICS = ("max", "q99.9", "q99.5", "q99", "q98", "q95", "q90")
FORMAT = "tubempc-bound-1"
DEFAULT_W_PHYS = "w_phys.json"  # in the package data
LEGACY_PLANT = "two-track"  # the plant of files that name none (the only plant before names)


def bound_statistic(abs_w: np.ndarray, statistic: str) -> np.ndarray:
    """The statistic of `abs_w` (n, ...) along the samples axis: max, or a quantile "qP"."""
    require(statistic in STATISTICS, "statistic",
            f"must be one of {', '.join(STATISTICS)}, got {statistic!r}")
    a = np.asarray(abs_w, dtype=np.float64)
    require(a.shape[0] > 0 and bool(np.isfinite(a).all()), "samples",
            "need at least one finite sample")
    if statistic == "max":
        return a.max(axis=0)
    return np.percentile(a, float(statistic[1:]), axis=0, method="higher")


@dataclass(frozen=True, eq=False)
class DisturbanceBound:
    """w_bar per statistic, each (n_rows, 4) with n_rows 1 or N_p, plus provenance."""

    name: str  # "W_phys" or "W_err"
    w_bar: dict[str, np.ndarray]  # statistic -> (n_rows, 4) read-only
    samples: int  # number of samples per row
    nominal: NominalSettings
    params_fingerprint: str
    provenance: dict[str, object] = field(default_factory=dict)
    source: str = "in-memory bound"  # where it was read from, for messages
    plant: str = LEGACY_PLANT  # the plant the samples came from (`sim.plants` registry name)

    def __post_init__(self) -> None:
        object.__setattr__(self, "w_bar", dict(self.w_bar))  # never alter the caller's dict
        require(set(self.w_bar) == set(STATISTICS), "w_bar",
                f"must hold every statistic {STATISTICS}")
        rows = {np.shape(v)[0] if np.ndim(v) == 2 else -1 for v in self.w_bar.values()}
        for key, value in self.w_bar.items():
            a = np.array(value, dtype=np.float64)
            require(a.ndim == 2 and a.shape[1] == N_X and len(rows) == 1, f"w_bar[{key}]",
                    f"must be (n_rows, {N_X}) like the others, got shape {a.shape}")
            require(bool(np.isfinite(a).all() and (a >= 0).all()), f"w_bar[{key}]",
                    "must be finite and non-negative")
            a.setflags(write=False)
            self.w_bar[key] = a

    @property
    def rows(self) -> int:
        """1 (one box for every horizon step) or N_p (one per step)."""
        return next(iter(self.w_bar.values())).shape[0]

    def horizon(self, statistic: str, N_p: int) -> np.ndarray:
        """w_bar of `statistic` for the horizon steps i = 0..N_p-1, (N_p, 4)."""
        require(statistic in STATISTICS, "statistic",
                f"must be one of {', '.join(STATISTICS)}, got {statistic!r}")
        w = self.w_bar[statistic]
        if w.shape[0] == 1:
            return np.repeat(w, N_p, axis=0)
        require(w.shape[0] >= N_p, "N_p", f"the {self.name} bound covers {w.shape[0]} steps, "
                f"fewer than N_p = {N_p}")
        return w[:N_p].copy()

    def check_settings(self, nominal: NominalSettings, params: VehicleParams) -> None:
        """Refuse a bound measured for other nominal-model settings or vehicle parameters."""
        for key in ("Ts", "t_pre", "preview_kinematics"):
            ours, theirs = getattr(nominal, key), getattr(self.nominal, key)
            if ours != theirs:
                raise InvalidInputError(f"{self.source}: measured for {key} = {theirs!r}, "
                                        f"but the controller uses {ours!r}")
        if params.fingerprint() != self.params_fingerprint:
            raise InvalidInputError(f"{self.source}: measured for other vehicle parameters "
                                    "(fingerprint differs)")


def bound_from_samples(name: str, w: np.ndarray, nominal: NominalSettings,
                       params: VehicleParams, provenance: dict[str, object],
                       plant: str = LEGACY_PLANT) -> DisturbanceBound:
    """Every statistic of |w|, w (n, 4) (one row) or (n, n_rows, 4), measured on `plant`."""
    a = np.abs(np.asarray(w, dtype=np.float64))
    if a.ndim == 2:
        a = a[:, None, :]
    require(a.ndim == 3 and a.shape[2] == N_X, "w", f"must be (n, 4) or (n, rows, 4), "
            f"got {np.shape(w)}")
    stats = {s: bound_statistic(a, s) for s in STATISTICS}
    return DisturbanceBound(name, stats, int(a.shape[0]), nominal, params.fingerprint(),
                            dict(provenance), plant=plant)


def bound_to_doc(bound: DisturbanceBound) -> dict[str, object]:
    """The JSON document of `bound` (the file's content; also embedded in model files)."""
    return {
        "format": FORMAT,
        "name": bound.name,
        "samples": bound.samples,
        "nominal": {"Ts": bound.nominal.Ts, "t_pre": bound.nominal.t_pre,
                    "preview_kinematics": bound.nominal.preview_kinematics},
        "params_fingerprint": bound.params_fingerprint,
        "plant": bound.plant,
        "w_bar": {k: v.tolist() for k, v in bound.w_bar.items()},
        "provenance": bound.provenance,
    }


def bound_from_doc(doc: object, source: str) -> DisturbanceBound:
    """Parse a bound document; a malformed one raises `InvalidInputError` naming `source`."""
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise InvalidInputError(f"{source}: not a {FORMAT} file")
    try:
        settings = NominalSettings(**doc["nominal"])
        w_bar = {k: np.asarray(v, dtype=np.float64) for k, v in doc["w_bar"].items()}
        plant = doc.get("plant", LEGACY_PLANT)
        if not isinstance(plant, str) or not plant:
            raise InvalidInputError(f"{source}: plant must be a non-empty string, got {plant!r}")
        return DisturbanceBound(str(doc["name"]), w_bar, int(doc["samples"]), settings,
                                str(doc["params_fingerprint"]), dict(doc["provenance"]),
                                source, plant)
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise InvalidInputError(f"{source}: malformed ({type(exc).__name__}: {exc})") from None


def save_bound(bound: DisturbanceBound, path: str | os.PathLike[str]) -> None:
    """Write `bound` as JSON to `path` (callers write atomically)."""
    with open(path, "w", encoding="utf-8") as fh:
        json.dump(bound_to_doc(bound), fh, indent=1)
        fh.write("\n")


def load_bound(path: str | os.PathLike[str]) -> DisturbanceBound:
    """Read a bound file; a missing or corrupt file raises `InvalidInputError` naming the file
    and the problem (the settings are checked by whoever uses it: `check_settings`)."""
    source = f"bound file {str(path)!r}"
    try:
        with open(path, encoding="utf-8") as fh:
            doc = json.load(fh)
    except FileNotFoundError:
        raise InvalidInputError(f"{source}: no such file") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InvalidInputError(f"{source}: not a readable bound file ({exc})") from None
    return bound_from_doc(doc, source)


def default_w_phys_path() -> Path:
    """The W_phys file shipped in the package data (made by `tubempc bound`)."""
    return Path(str(resources.files("tubempc") / "data" / DEFAULT_W_PHYS))



W_ERR_KEY = "w_err_bound"  # provenance key of a model file holding every W_err statistic


def w_err_of(model: ResidualModel, source: str) -> DisturbanceBound:
    """The W_err bound (every statistic) stored in a model file's provenance."""
    doc = model.info.provenance.get(W_ERR_KEY)
    if doc is None:
        raise InvalidInputError(f"{source}: has no W_err (train it with 'tubempc train')")
    return bound_from_doc(doc, f"{source} (W_err)")
