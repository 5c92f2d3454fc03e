"""The configuration of `tubempc reproduce`: one TOML file mapped onto frozen dataclasses.

Sections and keys are exactly the fields below; an unknown section or key, or an invalid value,
is refused naming it. Defaults are the paper's (Tables I-II) where it gives them and our
documented choices (docs/method.md) elsewhere.
"""

from __future__ import annotations

import math
import os
from dataclasses import asdict, dataclass, field, fields
from typing import Any

from tubempc.control import PEERS
from tubempc.control.bound import STATISTICS
from tubempc.control.tube import LQRWeights
from tubempc.control.tube_mpc import DEFAULT_STATISTIC
from tubempc.errors import InvalidInputError, require
from tubempc.experiments.artifacts import read_toml
from tubempc.experiments.calibrate import AUTO, check_vehicle_spec
from tubempc.experiments.friction import FrictionConfig
from tubempc.experiments.severity import CURVE_CONDITIONS, CURVE_SEVERITIES
from tubempc.learning.config import TrainingConfig
from tubempc.learning.lowpass import DEFAULT_ALPHA, check_alpha
from tubempc.sim.plants import DEFAULT_PLANT, plant_names
from tubempc.sim.scenarios import (
    DROP_SCENARIOS,
    EVALUATION_SCENARIOS,
    MATCHED_SCENARIOS,
    SEVERITY_RANGE,
    get_scenario,
    scenarios,
)


@dataclass(frozen=True)
class DataConfig:
    """How many episodes, and which seed, for the training data and for W_phys."""

    # training data (80 / 10 / 10 by episode) and W_phys: twice the episodes of the runs up to
    # severity 0.8, the envelope's severity range being 2.5x as wide (0.4-1.4)
    episodes: int = 1000
    seed: int = 0
    w_phys_episodes: int = 256
    w_phys_seed: int = 0
    # the learned plan's W_err: one DAgger round of episodes with it in the loop
    # (`training.pipeline.dagger_learned_plan`), drawn from another seed than the data's
    learned_plan_episodes: int = 200
    learned_plan_seed: int = 1
    workers: int = 2  # processes (the data do not depend on it)

    def __post_init__(self) -> None:
        for name in ("episodes", "w_phys_episodes", "learned_plan_episodes", "workers"):
            value = getattr(self, name)
            require(isinstance(value, int) and not isinstance(value, bool) and value >= 1,
                    name, f"must be a positive integer, got {value!r}")
        require(self.episodes >= 3, "episodes", "needs >= 3 (train, validation, test)")
        require(self.learned_plan_seed != self.seed, "learned_plan_seed",
                f"must differ from seed ({self.seed}): its episodes would be the training data's")
        for name in ("seed", "w_phys_seed", "learned_plan_seed"):
            value = getattr(self, name)
            require(isinstance(value, int) and not isinstance(value, bool) and value >= 0,
                    name, f"must be a non-negative integer, got {value!r}")


@dataclass(frozen=True)
class ControllerConfig:
    """The tube and filter settings shared by the tube controllers."""

    statistic: str = DEFAULT_STATISTIC  # of W_phys and of W_err alike
    lqr_Q: tuple[float, float, float, float] = LQRWeights().Q
    lqr_R: float = LQRWeights().R
    alpha: float = DEFAULT_ALPHA  # Eq. (9), Table II
    # the peers (docs/method.md, "Peers"): simulated beside the three, in the report's peers
    # table and the severity curves, in results.json under scenarios.<id>.<name> and peers
    peers: tuple[str, ...] = PEERS
    # more controllers simulated beside the three (registered names or module:factory), in
    # results.json under scenarios.<id>.<name>; by default the Tube-MPC of the paper's design
    # (its tube uncut), beside `tube`'s default chosen by the rule of docs/method.md ("A tube
    # that follows the plan and fits"), so that no reduction rests on the baseline's design,
    # and the learned plan (docs/method.md, "The learned plan"), not the default of tube-dnn
    extra: tuple[str, ...] = ("tube+uncut", "tube-dnn-ltv")

    def __post_init__(self) -> None:
        for name in ("peers", "extra"):
            value = getattr(self, name)
            require(isinstance(value, tuple | list)
                    and all(isinstance(e, str) and e for e in value), name,
                    f"must be a list of controller names, got {value!r}")
            object.__setattr__(self, name, tuple(value))
        both = (*self.peers, *self.extra)
        require(len(set(both)) == len(both) and not set(both) & {"std", "tube", "tube-dnn"},
                "peers, extra", f"must not repeat a name or name the three of the paper, got "
                f"peers {self.peers!r}, extra {self.extra!r}")
        require(self.statistic in STATISTICS, "statistic",
                f"must be one of {', '.join(STATISTICS)}, got {self.statistic!r}")
        require(isinstance(self.lqr_Q, tuple | list) and len(self.lqr_Q) == 4
                and all(isinstance(q, int | float) and not isinstance(q, bool)
                        for q in self.lqr_Q), "lqr_Q",
                f"must be a list of 4 numbers, got {self.lqr_Q!r}")
        object.__setattr__(self, "lqr_Q", tuple(self.lqr_Q))
        LQRWeights(self.lqr_Q, self.lqr_R)
        check_alpha(self.alpha)

    @property
    def lqr(self) -> LQRWeights:
        """The ancillary LQR weights."""
        return LQRWeights(self.lqr_Q, self.lqr_R)


@dataclass(frozen=True)
class AblationConfig:
    """`reproduce --ablation` (docs/method.md): retraining, aggregation and the candidates."""

    retrain_epochs: int = 300  # most epochs of a retrained variant (rigid-body, DAgger) ...
    patience: int = 30  # ... which stops after this many without a better validation loss
    dagger_rounds: int = 2  # aggregation rounds with the Tube-DNN-MPC in the loop
    dagger_episodes: int = 250  # new episodes per round
    iterations: int = 3  # solves per step of the consistent-residual ingredient
    alphas: tuple[float, ...] = (0.0, 0.5, 0.75, 0.97)  # filter coefficients tried
    tuning_scenarios: int = 7  # the first this many tuning scenarios score the choices
    table_scenarios: int = 6  # the table runs on the first this many of the evaluation two,
    # the matched two and the off-centre two (at least the evaluation two)

    def __post_init__(self) -> None:
        for name in ("retrain_epochs", "dagger_rounds", "dagger_episodes", "tuning_scenarios"):
            value = getattr(self, name)
            require(isinstance(value, int) and not isinstance(value, bool) and value >= 1,
                    name, f"must be a positive integer, got {value!r}")
        for name, low in (("patience", 0), ("iterations", 2)):
            value = getattr(self, name)
            require(isinstance(value, int) and not isinstance(value, bool) and value >= low,
                    name, f"must be an integer >= {low}, got {value!r}")
        require(self.dagger_episodes >= 3, "dagger_episodes",
                "needs >= 3 (train, validation, test)")
        require(isinstance(self.table_scenarios, int) and not isinstance(self.table_scenarios, bool)
                and 2 <= self.table_scenarios <= 6, "table_scenarios",
                f"must be an integer in [2, 6], got {self.table_scenarios!r}")
        n_tuning = len(scenarios(tuning=True, friction=False))
        require(self.tuning_scenarios <= n_tuning, "tuning_scenarios",
                f"there are {n_tuning} tuning scenarios, got {self.tuning_scenarios}")
        require(isinstance(self.alphas, tuple | list) and len(self.alphas) >= 1, "alphas",
                f"must be a non-empty list of numbers, got {self.alphas!r}")
        object.__setattr__(self, "alphas", tuple(check_alpha(a) for a in self.alphas))
        require(len(set(self.alphas)) == len(self.alphas), "alphas",
                f"must not repeat a value, got {self.alphas!r}")


@dataclass(frozen=True)
class SeverityConfig:
    """The severity curves: conditions (registered lane changes) and severities, ascending."""

    conditions: tuple[str, ...] = CURVE_CONDITIONS
    severities: tuple[float, ...] = CURVE_SEVERITIES

    def __post_init__(self) -> None:
        for name in ("conditions", "severities"):
            value = getattr(self, name)
            require(isinstance(value, tuple | list) and len(value) >= 1, name,
                    f"must be a non-empty list, got {value!r}")
            object.__setattr__(self, name, tuple(value))
        for sid in self.conditions:
            require(isinstance(sid, str), "conditions", f"must hold scenario ids, got {sid!r}")
            require(get_scenario(sid).kind == "dlc", "conditions",
                    f"{sid!r} is not a lane change")
        lo, hi = SEVERITY_RANGE
        require(all(isinstance(v, int | float) and not isinstance(v, bool) and lo <= v <= hi
                    for v in self.severities), "severities",
                f"must be numbers in [{lo}, {hi}], got {self.severities!r}")
        require(list(self.severities) == sorted(set(self.severities)), "severities",
                "must be ascending without repeats")


@dataclass(frozen=True)
class ReproduceConfig:
    """Everything `reproduce` depends on."""

    data: DataConfig = field(default_factory=DataConfig)
    # early stopping (patience 100 of at most 1000 epochs): the best-validation epoch is kept
    # either way, and it came early in every full run (epoch 30 of 1000 with the data up to
    # severity 0.8, 20-46 for the ablation's retrained variants, 86 with the data up to 1.4)
    train: TrainingConfig = field(default_factory=lambda: TrainingConfig(patience=100))
    controllers: ControllerConfig = field(default_factory=ControllerConfig)
    scenarios: tuple[str, ...] = (*EVALUATION_SCENARIOS, *MATCHED_SCENARIOS)
    ablation: AblationConfig = field(default_factory=AblationConfig)
    severity: SeverityConfig = field(default_factory=SeverityConfig)
    friction: FrictionConfig = field(default_factory=FrictionConfig)
    plant: str = DEFAULT_PLANT  # where data, W_phys and the closed loops run (`tubempc plants`)
    # the car every controller predicts with (docs/method.md, "Calibration"): "auto" (table1
    # on the built-in plant, else "calibrated"), "calibrated" (the calibration stage's),
    # "table1", or a calibration file
    vehicle: str = AUTO

    def __post_init__(self) -> None:
        check_vehicle_spec(self.vehicle)
        require(isinstance(self.plant, str) and self.plant != "", "plant",
                f"must be a plant name, got {self.plant!r}")
        if ":" not in self.plant:  # a module:factory is imported when it is used
            require(self.plant in plant_names(), "plant",
                    f"unknown {self.plant!r}; known: {', '.join(plant_names())}")
        require(isinstance(self.scenarios, tuple | list)
                and all(isinstance(s, str) for s in self.scenarios), "scenarios",
                f"must be a list of scenario ids, got {self.scenarios!r}")
        object.__setattr__(self, "scenarios", tuple(self.scenarios))
        require(len(self.scenarios) >= 1, "scenarios", "needs at least one scenario")
        simulated = {"std", "tube", "tube-dnn", *self.controllers.peers, *self.controllers.extra}
        unknown = [c for c in self.friction.controllers if c not in simulated]
        require(not unknown, "friction", f"controllers: {unknown[0] if unknown else ''!r} is "
                "not simulated by this reproduction (the three, peers or extra)")
        for sid in self.scenarios:
            get_scenario(sid)

    def as_dict(self) -> dict[str, Any]:
        """Plain data (for hashing and for the TOML file)."""
        return asdict(self)


def quick_config() -> ReproduceConfig:
    """The `--quick` run: small data and few epochs, same code path (< 60 s)."""
    return ReproduceConfig(DataConfig(episodes=12, w_phys_episodes=6, learned_plan_episodes=3),
                           TrainingConfig(epochs=4),
                           severity=SeverityConfig(CURVE_CONDITIONS[:2], (0.8, 1.2)),
                           friction=FrictionConfig(DROP_SCENARIOS[:1],
                                                   controllers=("std", "tube", "tube-dnn")),
                           ablation=AblationConfig(retrain_epochs=4, patience=2, dagger_rounds=1,
                                                   dagger_episodes=3, alphas=(0.5,),
                                                   tuning_scenarios=1, table_scenarios=2))


_SECTIONS = {"data": DataConfig, "train": TrainingConfig, "controllers": ControllerConfig,
             "ablation": AblationConfig, "severity": SeverityConfig, "friction": FrictionConfig}


def config_from_dict(doc: dict[str, Any], source: str = "config") -> ReproduceConfig:
    """Map a parsed TOML document onto `ReproduceConfig`; unknown keys are refused by name."""
    parts: dict[str, Any] = {}
    for key, value in doc.items():
        if key in ("scenarios", "plant", "vehicle"):
            parts[key] = value
            continue
        if key not in _SECTIONS:
            raise InvalidInputError(f"{source}: unknown section or key {key!r}; known: "
                                    f"{', '.join([*_SECTIONS, 'scenarios', 'plant', 'vehicle'])}")
        cls = _SECTIONS[key]
        if not isinstance(value, dict):
            raise InvalidInputError(f"{source}: [{key}] must be a table")
        known = {f.name for f in fields(cls)}
        for k in value:
            if k not in known:
                raise InvalidInputError(f"{source}: [{key}] unknown key {k!r}; known: "
                                        f"{', '.join(sorted(known))}")
        try:
            parts[key] = cls(**value)
        except InvalidInputError as exc:
            raise InvalidInputError(f"{source}: [{key}] {exc}") from None
        except TypeError as exc:
            raise InvalidInputError(f"{source}: [{key}] {exc}") from None
    try:
        return ReproduceConfig(**parts)
    except InvalidInputError as exc:
        raise InvalidInputError(f"{source}: {exc}") from None


def load_config(path: str | os.PathLike[str]) -> ReproduceConfig:
    """Read a TOML configuration file; `[data] workers` beyond this machine's CPUs (only
    oversubscribing them) is refused."""
    source = f"config {str(path)!r}"
    config = config_from_dict(read_toml(path, source), source)
    cpus = os.cpu_count() or 1
    if config.data.workers > cpus:
        raise InvalidInputError(f"{source}: [data] workers: {config.data.workers} exceeds the "
                                f"{cpus} CPUs of this machine")
    return config


def _toml_value(value: object) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return repr(value) if math.isfinite(value) else "nan"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {type(value).__name__} to TOML")


def config_to_toml(config: ReproduceConfig) -> str:
    """The TOML text that `load_config` reads back to an equal config."""
    doc = config.as_dict()
    lines = ["# tubempc reproduce configuration (all keys; edit and pass with --config)",
             f"scenarios = {_toml_value(doc.pop('scenarios'))}",
             f"plant = {_toml_value(doc.pop('plant'))}",
             f"vehicle = {_toml_value(doc.pop('vehicle'))}", ""]
    for section, values in doc.items():
        lines.append(f"[{section}]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in values.items()]
        lines.append("")
    return "\n".join(lines)
