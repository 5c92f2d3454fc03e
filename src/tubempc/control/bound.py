"""Disturbance bounds W = {w : |w| <= w_bar} (Sec. IV-B) from samples, and their file.

One bound holds w_bar for every statistic in `STATISTICS` (the componentwise max or a high
quantile of |w|), so the statistic is a controller option applied identically to W_phys (the
raw plant-model mismatch, Tube-MPC) and to the learned W_err (Tube-DNN-MPC). A bound has one
row (the same box at every horizon step) or one row per horizon step i = 0..N_p-1.

A bound also holds every statistic *jointly* over the four components (`joint`, by
`joint_statistic`): the box a quantile qP there holds P % of the samples in all four components
at once, where the componentwise box holds each component P % of the time and all four only
about P^4 of it. A controller with `joint_box` takes it (docs/method.md, round 6).

Beyond the paper, a bound may also hold boxes by operating point (`OperatingPointBins`): per
bin of the friction utilisation |v_x r| / (mu g) of the sample, each calibrated *jointly*: a
quantile statistic qP is the box of per-component quantiles at the lowest common level p >= P
that holds P % of the bin's samples in all four components at once (so that containment at the
nominal level is what the box promises); `max` is the bin's max. A second set of bins splits
each utilisation bin by the sample's friction coefficient (`FRICTION_EDGES`), because the
mismatch scales with mu: the same utilisation on mu 0.3 holds about half the yaw-rate error it
holds on mu 0.85 (docs/method.md, "A tube that follows the operating point").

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
from typing import Any

import numpy as np

from tubempc.errors import InvalidInputError, require
from tubempc.learning.inference import ResidualModel
from tubempc.vehicle.calibration import car_label
from tubempc.vehicle.nominal import N_X, NominalSettings
from tubempc.vehicle.params import GRAVITY, VehicleParams

STATISTICS = ("max", "q99.9", "q99.5", "q99", "q98", "q95", "q90")
UTILISATION_EDGES = (0.2, 0.4, 0.6, 0.8, 1.0)  # [-] bin edges of |v_x r| / (mu g)
FRICTION_EDGES = (0.45, 0.7)  # [-] friction bands of the bins by utilisation and friction
MIN_BIN_SAMPLES = 100  # a bin with fewer takes the boxes of all samples (jointly calibrated)
FORMAT = "tubempc-bound-1"
DEFAULT_W_PHYS = "w_phys.json"  # in the package data
W_BAR_MAX = 1e3  # [m, rad, m/s, rad/s] per step: no state is that far off its prediction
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


def utilisation(v_x: np.ndarray, r: np.ndarray, mu: np.ndarray) -> np.ndarray:
    """|v_x r| / (mu g) [-]: the steady lateral acceleration as a share of the friction limit."""
    return np.abs(np.asarray(v_x) * np.asarray(r)) / (np.asarray(mu) * GRAVITY)


def joint_statistic(abs_w: np.ndarray, statistic: str) -> np.ndarray:
    """(rows, 4) from |w| (n, rows, 4): `max`, or per row the per-component quantiles at the
    lowest level p in [P, 100] (steps of 0.05) whose box holds P % of the samples jointly."""
    a = np.asarray(abs_w, dtype=np.float64)
    if statistic == "max":
        return a.max(axis=0)
    target = float(statistic[1:])
    levels = np.arange(target, 100.0 + 1e-9, 0.05)
    out = np.empty(a.shape[1:])
    for i in range(a.shape[1]):
        boxes = np.percentile(a[:, i], levels, axis=0, method="higher")  # (levels, 4)
        held = (a[None, :, i] <= boxes[:, None]).all(axis=2).mean(axis=1)  # (levels,)
        out[i] = boxes[int(np.argmax(held >= target / 100.0 - 1e-12))]
    return out


@dataclass(frozen=True, eq=False)
class OperatingPointBins:
    """Boxes per operating-point bin: utilisation bin j holds edges[j-1] <= u < edges[j]
    (first from 0, last to infinity); with `friction_edges`, each friction band f (the same
    rule on mu) holds its own, bin f * (len(edges) + 1) + j. Per bin every statistic (jointly
    calibrated) and its sample count."""

    edges: tuple[float, ...]
    w_bar: tuple[dict[str, np.ndarray], ...]  # per bin: statistic -> (n_rows, 4) read-only
    samples: tuple[int, ...]
    friction_edges: tuple[float, ...] = ()  # [-] mu band edges; () = utilisation only

    def __post_init__(self) -> None:
        require(len(self.edges) >= 1, "operating_point", "needs at least one edge")
        for name, e in (("edges", self.edges), ("friction_edges", self.friction_edges)):
            require(list(e) == sorted(set(e)) and all(x > 0 for x in e), "operating_point",
                    f"{name} must be positive and ascending, got {e!r}")
        n = (len(self.edges) + 1) * (len(self.friction_edges) + 1)
        require(len(self.w_bar) == len(self.samples) == n, "operating_point",
                f"needs {n} bins for {len(self.edges)} edges and {len(self.friction_edges)} "
                "friction edges")
        bins = []
        for b, boxes in enumerate(self.w_bar):
            require(set(boxes) == set(STATISTICS), "operating_point",
                    f"bin {b} must hold every statistic {STATISTICS}")
            frozen = {}
            for key, value in boxes.items():
                a = np.array(value, dtype=np.float64)
                require(a.ndim == 2 and a.shape[1] == N_X and bool(np.isfinite(a).all())
                        and bool((a >= 0).all()), "operating_point",
                        f"bin {b} {key}: must be finite, non-negative (n_rows, {N_X})")
                a.setflags(write=False)
                frozen[key] = a
            bins.append(frozen)
        object.__setattr__(self, "w_bar", tuple(bins))

    def bin_of(self, u: float, mu: float) -> int:
        """The bin of utilisation `u` [-] on friction coefficient `mu` [-]."""
        band = int(np.searchsorted(self.friction_edges, mu, side="right"))
        return band * (len(self.edges) + 1) + int(np.searchsorted(self.edges, u, side="right"))


@dataclass(frozen=True, eq=False)
class DisturbanceBound:
    """w_bar per statistic, each (n_rows, 4) with n_rows 1 or N_p, plus provenance."""

    name: str  # "W_phys" or "W_err"
    w_bar: dict[str, np.ndarray]  # statistic -> (n_rows, 4) read-only
    samples: int  # number of samples per row
    nominal: NominalSettings
    params_fingerprint: str
    provenance: dict[str, Any] = field(default_factory=dict)  # free-form, JSON-serialisable
    source: str = "in-memory bound"  # where it was read from, for messages
    plant: str = LEGACY_PLANT  # the plant the samples came from (`sim.plants` registry name)
    operating_point: OperatingPointBins | None = None  # boxes by utilisation (module doc)
    by_friction: OperatingPointBins | None = None  # boxes by utilisation and friction
    joint: dict[str, np.ndarray] | None = None  # statistic -> (n_rows, 4), jointly calibrated
    # over the four components (module doc); None in files measured before it existed

    def __post_init__(self) -> None:
        object.__setattr__(self, "w_bar", _boxes(self.w_bar, "w_bar", None))
        if self.joint is not None:
            object.__setattr__(self, "joint", _boxes(self.joint, "joint", self.rows))
        for op in (self.operating_point, self.by_friction):
            require(op is None or (isinstance(op, OperatingPointBins)
                                   and all(v.shape == (self.rows, N_X) for b in op.w_bar
                                           for v in b.values())), "operating_point",
                    f"must be OperatingPointBins with {self.rows} rows per box")

    @property
    def rows(self) -> int:
        """1 (one box for every horizon step) or N_p (one per step)."""
        return next(iter(self.w_bar.values())).shape[0]

    def bins(self, by_friction: bool) -> OperatingPointBins:
        """The boxes by utilisation, or by utilisation and friction."""
        bins = self.by_friction if by_friction else self.operating_point
        require(bins is not None, "friction_bands" if by_friction else "operating_point",
                f"{self.source} holds no boxes by operating point"
                f"{' and friction' if by_friction else ''} (measured before they existed: "
                "measure it again, tubempc bound / train)")
        assert bins is not None  # required just above
        return bins

    def joint_boxes(self) -> dict[str, np.ndarray]:
        """`joint`; a bound measured before it existed is refused, naming its source."""
        require(self.joint is not None, "joint_box", f"{self.source} holds no jointly "
                "calibrated global box (measured before it existed: measure it again, "
                "tubempc bound / train)")
        assert self.joint is not None  # required just above
        return self.joint

    def horizon(self, statistic: str, N_p: int, op_bin: int | None = None,
                by_friction: bool = False, joint: bool = False) -> np.ndarray:
        """w_bar of `statistic` for the horizon steps i = 0..N_p-1, (N_p, 4): the global box
        (componentwise, or with `joint` jointly calibrated) or, with `op_bin`, that bin's of
        `bins(by_friction)` (always jointly calibrated)."""
        require(statistic in STATISTICS, "statistic",
                f"must be one of {', '.join(STATISTICS)}, got {statistic!r}")
        if op_bin is None:
            w = (self.joint_boxes() if joint else self.w_bar)[statistic]
        else:
            w = self.bins(by_friction).w_bar[op_bin][statistic]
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
            raise InvalidInputError(f"{self.source}: measured for other vehicle parameters: "
                                    f"{car_label(self.params_fingerprint)}, the controller "
                                    f"predicts with {car_label(params.fingerprint())} "
                                    "(measure it with 'tubempc bound --vehicle')")


def _boxes(boxes: dict[str, np.ndarray], name: str, rows: int | None
           ) -> dict[str, np.ndarray]:
    """A read-only copy of `boxes` (statistic -> (n_rows, 4)), checked: every statistic, one
    row count (`rows` when given), finite, non-negative and plausible."""
    out = dict(boxes)  # never alter the caller's dict
    require(set(out) == set(STATISTICS), name, f"must hold every statistic {STATISTICS}")
    counts = {np.shape(v)[0] if np.ndim(v) == 2 else -1 for v in out.values()}
    for key, value in out.items():
        a = np.array(value, dtype=np.float64)
        require(a.ndim == 2 and a.shape[1] == N_X and len(counts) == 1
                and rows in (None, a.shape[0]), f"{name}[{key}]",
                f"must be (n_rows, {N_X}) like the others, got shape {a.shape}")
        require(bool(np.isfinite(a).all() and (a >= 0).all()), f"{name}[{key}]",
                "must be finite and non-negative")
        require(bool((a <= W_BAR_MAX).all()), f"{name}[{key}]", f"exceeds {W_BAR_MAX:g} "
                "state units in one step: not a plausible mismatch (file altered?)")
        a.setflags(write=False)
        out[key] = a
    return out


def bound_from_samples(name: str, w: np.ndarray, nominal: NominalSettings,
                       params: VehicleParams, provenance: dict[str, object],
                       plant: str = LEGACY_PLANT, utilisation: np.ndarray | None = None,
                       mu: np.ndarray | None = None, joint: bool = False) -> DisturbanceBound:
    """Every statistic of |w|, w (n, 4) (one row) or (n, n_rows, 4), measured on `plant`, per
    component or with `joint` at its level jointly over the four (`joint_statistic`);
    with the samples' `utilisation` (n,), also the jointly calibrated boxes per bin of
    `UTILISATION_EDGES`, and with their `mu` (n,) those per bin and `FRICTION_EDGES` band (a
    bin of fewer than MIN_BIN_SAMPLES samples takes the boxes of all samples)."""
    a = np.abs(np.asarray(w, dtype=np.float64))
    if a.ndim == 2:
        a = a[:, None, :]
    require(a.ndim == 3 and a.shape[2] == N_X, "w", f"must be (n, 4) or (n, rows, 4), "
            f"got {np.shape(w)}")
    everything = {s: joint_statistic(a, s) for s in STATISTICS}
    stats = everything if joint else {s: bound_statistic(a, s) for s in STATISTICS}
    bins = by_friction = None
    if utilisation is not None:
        u = _per_sample(utilisation, "utilisation", a.shape[0])
        bins = _bins(a, u, np.ones_like(u), (), everything)
        if mu is not None:
            by_friction = _bins(a, u, _per_sample(mu, "mu", a.shape[0]), FRICTION_EDGES,
                                everything)
    return DisturbanceBound(name, stats, int(a.shape[0]), nominal, params.fingerprint(),
                            dict(provenance), plant=plant, operating_point=bins,
                            by_friction=by_friction, joint=everything)


def _per_sample(values: np.ndarray, name: str, n: int) -> np.ndarray:
    v = np.asarray(values, dtype=np.float64)
    require(v.shape == (n,) and bool(np.isfinite(v).all()), name,
            f"must be finite, one per sample ({n},), got {v.shape}")
    return v


def _bins(a: np.ndarray, u: np.ndarray, mu: np.ndarray, friction_edges: tuple[float, ...],
          everything: dict[str, np.ndarray]) -> OperatingPointBins:
    """The jointly calibrated boxes of |w| `a` (n, rows, 4) per bin of (u, mu)."""
    n_u = len(UTILISATION_EDGES) + 1
    which = (np.searchsorted(friction_edges, mu, side="right") * n_u
             + np.searchsorted(UTILISATION_EDGES, u, side="right"))
    boxes, counts = [], []
    for b in range(n_u * (len(friction_edges) + 1)):
        part = a[which == b]
        counts.append(int(part.shape[0]))
        boxes.append(everything if part.shape[0] < MIN_BIN_SAMPLES else
                     {s: joint_statistic(part, s) for s in STATISTICS})
    return OperatingPointBins(UTILISATION_EDGES, tuple(boxes), tuple(counts), friction_edges)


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
        **({"w_bar_joint": {k: v.tolist() for k, v in bound.joint.items()}}
           if bound.joint is not None else {}),
        "provenance": bound.provenance,
        **{key: _bins_doc(bins) for key, bins in (("operating_point", bound.operating_point),
                                                   ("by_friction", bound.by_friction))
           if bins is not None},
    }


def _bins_doc(bins: OperatingPointBins) -> dict[str, object]:
    return {"variable": "|v_x r| / (mu g)", "calibration": "joint", "edges": list(bins.edges),
            **({"friction_edges": list(bins.friction_edges)} if bins.friction_edges else {}),
            "samples": list(bins.samples),
            "w_bar": [{k: v.tolist() for k, v in b.items()} for b in bins.w_bar]}


def _bins_from_doc(op: dict[str, Any] | None) -> OperatingPointBins | None:
    if op is None:
        return None
    return OperatingPointBins(
        tuple(float(e) for e in op["edges"]),
        tuple({k: np.asarray(v, dtype=np.float64) for k, v in b.items()} for b in op["w_bar"]),
        tuple(int(n) for n in op["samples"]),
        tuple(float(e) for e in op.get("friction_edges", ())))


def bound_from_doc(doc: object, source: str) -> DisturbanceBound:
    """Parse a bound document; a malformed one raises `InvalidInputError` naming `source`."""
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise InvalidInputError(f"{source}: not a {FORMAT} file")
    try:
        settings = NominalSettings(**doc["nominal"])
        w_bar = {k: np.asarray(v, dtype=np.float64) for k, v in doc["w_bar"].items()}
        plant = doc.get("plant", LEGACY_PLANT)
        joint = doc.get("w_bar_joint")
        if not isinstance(plant, str) or not plant:
            raise InvalidInputError(f"{source}: plant must be a non-empty string, got {plant!r}")
        return DisturbanceBound(str(doc["name"]), w_bar, int(doc["samples"]), settings,
                                str(doc["params_fingerprint"]), dict(doc["provenance"]),
                                source, plant, _bins_from_doc(doc.get("operating_point")),
                                _bins_from_doc(doc.get("by_friction")),
                                None if joint is None else
                                {k: np.asarray(v, dtype=np.float64) for k, v in joint.items()})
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
# ... and the W_err of the learned plan: the increments of the rolled-out model's error
# (`training.w_err.rollout_errors`), every statistic jointly over the components
W_ERR_ROLLOUT_KEY = "w_err_rollout_bound"


def w_err_of(model: ResidualModel, source: str) -> DisturbanceBound:
    """The W_err bound (every statistic) stored in a model file's provenance. The header's
    `w_err` is its row of the training statistic: a file where the two differ (one of them
    emptied or edited) is refused, so that no copy is silently ignored."""
    doc = model.info.provenance.get(W_ERR_KEY)
    if doc is None:
        raise InvalidInputError(f"{source}: has no W_err (train it with 'tubempc train')")
    bound = bound_from_doc(doc, f"{source} (W_err)")
    statistic = model.info.provenance.get("statistic")
    if statistic not in STATISTICS or not np.array_equal(model.info.w_err,
                                                         bound.w_bar[statistic]):
        raise InvalidInputError(f"{source}: its header's w_err ({model.info.w_err.shape[0]} "
                                f"rows) is not the W_err of its provenance at the statistic "
                                f"{statistic!r}: the file was altered; train it again")
    return bound


def w_err_rollout_of(model: ResidualModel, source: str) -> DisturbanceBound:
    """The W_err of the learned plan stored in a model file's provenance
    (`W_ERR_ROLLOUT_KEY`); a file without one is refused, naming it."""
    doc = model.info.provenance.get(W_ERR_ROLLOUT_KEY)
    if doc is None:
        raise InvalidInputError(f"{source}: has no W_err of the learned plan (train it with "
                                "this version's 'tubempc train')")
    return bound_from_doc(doc, f"{source} (W_err of the learned plan)")
