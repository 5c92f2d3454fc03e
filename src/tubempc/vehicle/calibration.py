"""The car a controller predicts with: Table I, or a calibration file (`car.toml`).

A `Car` is the single-track parameters every controller and peer predicts with, the nominal
model's structural choices made for that car, and (for an identified car) where it came from.
`car.toml` is read with `tomllib` (no code runs) and validated; unknown tables and keys are
errors. Tables:

    format = "tubempc-vehicle/1"
    [vehicle]   VehicleParams fields (at least m, l_f, l_r, I_z, C_f, C_r; C negative, N/rad);
                fields left out keep Table I's value
    [choices]   preview_kinematics = "paper" | "rigid-body" (default "rigid-body")
    [source]    plant, plant_params (inline table), seed, speeds_kmh, mu (the data's envelope)
    [limits]    mu = [...], a_y_max_mps2 = [...]: measured steady lateral limit per mu
    [fit]       standard errors (`se_<field>`) and R^2 of the identification (a record)

`table1` names the paper's car (Table I's parameters, the default kinematics `rigid-body`)
whatever the plant.
"""

from __future__ import annotations

import json
import math
import os
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from typing import Any, cast

from tubempc.errors import InvalidInputError, check_path, require
from tubempc.vehicle.nominal import (
    DEFAULT_KINEMATICS,
    PREVIEW_KINEMATICS,
    NominalSettings,
    PreviewKinematics,
)
from tubempc.vehicle.params import VehicleParams, check_mu

FORMAT = "tubempc-vehicle/1"  # the `format` key of a calibration file
TABLE1 = "table1"  # `--vehicle table1`: the paper's car
REQUIRED_VEHICLE_KEYS = ("m", "l_f", "l_r", "I_z", "C_f", "C_r")
_TABLES = ("vehicle", "choices", "source", "limits", "fit")


@dataclass(frozen=True)
class StructuralChoices:
    """Structural options of the nominal model chosen for a car (docs/method.md,
    "Calibration")."""

    preview_kinematics: PreviewKinematics = DEFAULT_KINEMATICS  # "rigid-body": e_y' gains
    # L_pre r; "paper": Eq. 2a as printed

    def __post_init__(self) -> None:
        require(self.preview_kinematics in PREVIEW_KINEMATICS, "preview_kinematics",
                f"must be one of {PREVIEW_KINEMATICS}, got {self.preview_kinematics!r}")


@dataclass(frozen=True)
class CalibrationSource:
    """Where an identified car's data came from."""

    plant: str  # registry name (or module:factory)
    seed: int  # seed of the identification manoeuvres
    plant_params: tuple[tuple[str, float], ...] = ()  # `--plant-param` overrides
    speeds_kmh: tuple[float, ...] = ()  # [km/h] speeds of the manoeuvres
    mu: tuple[float, ...] = ()  # [-] road frictions of the manoeuvres

    def __post_init__(self) -> None:
        require(isinstance(self.plant, str) and self.plant != "", "plant",
                f"must be a plant name, got {self.plant!r}")
        require(isinstance(self.seed, int) and not isinstance(self.seed, bool)
                and self.seed >= 0, "seed", f"must be a non-negative integer, got {self.seed!r}")
        object.__setattr__(self, "plant_params", tuple(
            (str(k), _number(v, f"plant_params.{k}")) for k, v in self.plant_params))
        object.__setattr__(self, "speeds_kmh", tuple(
            _positive(v, "speeds_kmh") for v in self.speeds_kmh))
        object.__setattr__(self, "mu", tuple(check_mu(v) for v in self.mu))


@dataclass(frozen=True)
class Car:
    """The car controllers predict with: parameters, structural choices, provenance."""

    name: str  # "table1" or the calibration file's name
    params: VehicleParams = field(default_factory=VehicleParams)
    choices: StructuralChoices = field(default_factory=StructuralChoices)
    source: CalibrationSource | None = None  # None: not identified (Table I)
    limits: tuple[tuple[float, float], ...] = ()  # (mu [-], steady a_y limit [m/s^2])
    fit: tuple[tuple[str, float], ...] = ()  # standard errors and R^2 (a record)

    def __post_init__(self) -> None:
        require(isinstance(self.params, VehicleParams), "params",
                f"must be VehicleParams, got {type(self.params).__name__}")
        require(isinstance(self.choices, StructuralChoices), "choices",
                f"must be StructuralChoices, got {type(self.choices).__name__}")
        object.__setattr__(self, "limits", tuple(
            (check_mu(m), _positive(a, "a_y_max_mps2")) for m, a in self.limits))
        object.__setattr__(self, "fit", tuple((str(k), _number(v, k)) for k, v in self.fit))

    @property
    def is_table1(self) -> bool:
        """Whether this is the paper's car with the paper's kinematics (the default)."""
        return self.params == VehicleParams() and self.choices == StructuralChoices()

    def nominal(self, base: NominalSettings = NominalSettings()) -> NominalSettings:
        """`base` (Ts, t_pre) with this car's structural choices."""
        return replace(base, preview_kinematics=self.choices.preview_kinematics)

    def with_choices(self, choices: StructuralChoices) -> Car:
        """This car with other structural choices."""
        return replace(self, choices=choices)

    def label(self) -> str:
        """A short name for messages and reports: the name and the parameter fingerprint."""
        return f"{self.name} (vehicle fingerprint {self.params.fingerprint()[:12]})"


TABLE1_CAR = Car(TABLE1)


def car_label(fingerprint: str) -> str:
    """Name a car by its parameter fingerprint: Table I's is `table1`."""
    if fingerprint == VehicleParams().fingerprint():
        return f"{TABLE1} (Table I)"
    return f"the car with vehicle fingerprint {fingerprint[:12]}"


def resolve_car(spec: str | os.PathLike[str] | None) -> Car:
    """`table1` (or None) -> the paper's car; anything else names a calibration file."""
    if spec is None or spec == TABLE1:
        return TABLE1_CAR
    return load_car(spec)


def load_car(path: str | os.PathLike[str]) -> Car:
    """Read and validate a calibration file; every problem is one `InvalidInputError` naming
    the file and the key."""
    path = check_path(path, "vehicle")
    source = f"vehicle file {path!r}"
    try:
        with open(path, "rb") as fh:
            doc = tomllib.load(fh)
    except FileNotFoundError:
        raise InvalidInputError(f"{source}: no such file") from None
    except (OSError, tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise InvalidInputError(f"{source}: not a TOML calibration file ({exc})") from None
    try:
        return car_from_dict(doc, os.path.basename(path))
    except InvalidInputError as exc:
        raise InvalidInputError(f"{source}: {exc}") from None


def car_from_dict(doc: Mapping[str, Any], name: str) -> Car:
    """Map a parsed calibration document onto a `Car` (unknown tables or keys refused)."""
    fmt = doc.get("format")
    require(fmt == FORMAT, "format", f"not a tubempc vehicle file (format {fmt!r}, expected "
            f"{FORMAT!r}; write one with 'tubempc identify')")
    unknown = sorted(set(doc) - {"format", *_TABLES})
    require(not unknown, unknown[0] if unknown else "", f"unknown table or key; known: format, "
            f"{', '.join(_TABLES)}")
    for table in _TABLES:
        require(isinstance(doc.get(table, {}), dict), f"[{table}]", "must be a table")
    vehicle = doc.get("vehicle", {})
    known = {f.name for f in fields(VehicleParams)}
    _known_keys(vehicle, known, "vehicle")
    missing = [k for k in REQUIRED_VEHICLE_KEYS if k not in vehicle]
    require(not missing, "[vehicle]", f"missing {', '.join(missing)}")
    for key, value in vehicle.items():
        _number(value, f"[vehicle] {key}")
    try:
        params = VehicleParams(**{k: float(v) for k, v in vehicle.items()})
    except InvalidInputError as exc:
        raise InvalidInputError(f"[vehicle] {exc}") from None
    choices_doc = doc.get("choices", {})
    _known_keys(choices_doc, {f.name for f in fields(StructuralChoices)}, "choices")
    src_doc = dict(doc.get("source", {}))
    limits_doc = doc.get("limits", {})
    _known_keys(limits_doc, {"mu", "a_y_max_mps2"}, "limits")
    mus, limits = limits_doc.get("mu", []), limits_doc.get("a_y_max_mps2", [])
    require(isinstance(mus, list) and isinstance(limits, list) and len(mus) == len(limits),
            "[limits]", "mu and a_y_max_mps2 must be lists of one length")
    try:
        choices = StructuralChoices(**choices_doc)
        src = None
        if src_doc:
            _known_keys(src_doc, {f.name for f in fields(CalibrationSource)}, "source")
            pp = src_doc.pop("plant_params", {})
            require(isinstance(pp, dict), "plant_params", "must be a table")
            src = CalibrationSource(plant_params=tuple(pp.items()), **src_doc)
        return Car(name, params, choices, src, tuple(zip(mus, limits, strict=True)),
                   tuple(doc.get("fit", {}).items()))
    except TypeError as exc:
        raise InvalidInputError(f"bad value ({exc})") from None


def car_to_toml(car: Car, comment: str = "") -> str:
    """The text `load_car` reads back to an equal car (every `VehicleParams` field written)."""
    lines = [f"# {line}".rstrip() for line in comment.splitlines()]
    lines += [f"format = {_value(FORMAT)}", "", "[vehicle]"]
    lines += [f"{f.name} = {_value(getattr(car.params, f.name))}"
              for f in fields(VehicleParams)]
    lines += ["", "[choices]", f"preview_kinematics = {_value(car.choices.preview_kinematics)}"]
    if car.source is not None:
        s = car.source
        pp = ", ".join(f"{k} = {_value(v)}" for k, v in s.plant_params)
        lines += ["", "[source]", f"plant = {_value(s.plant)}", f"seed = {s.seed}",
                  f"plant_params = {{{pp}}}" if pp else "plant_params = {}",
                  f"speeds_kmh = {_value(s.speeds_kmh)}", f"mu = {_value(s.mu)}"]
    if car.limits:
        lines += ["", "[limits]", f"mu = {_value([m for m, _ in car.limits])}",
                  f"a_y_max_mps2 = {_value([a for _, a in car.limits])}"]
    if car.fit:
        lines += ["", "[fit]"] + [f"{k} = {_value(v)}" for k, v in car.fit]
    return "\n".join(lines) + "\n"


def save_car(car: Car, path: str | os.PathLike[str], comment: str = "") -> None:
    """Write `car` as a calibration file."""
    with open(check_path(path, "out"), "w", encoding="utf-8") as fh:
        fh.write(car_to_toml(car, comment))


def _known_keys(table: Mapping[str, Any], known: set[str], name: str) -> None:
    unknown = sorted(set(table) - known)
    require(not unknown, f"[{name}] {unknown[0] if unknown else ''}",
            f"unknown key; known: {', '.join(sorted(known))}")


def _number(value: object, name: str) -> float:
    require(isinstance(value, int | float) and not isinstance(value, bool)
            and math.isfinite(value), name, f"must be a finite number, got {value!r}")
    return float(cast(float, value))  # a number: required just above


def _positive(value: object, name: str) -> float:
    value = _number(value, name)
    require(value > 0, name, f"must be positive, got {value!r}")
    return value


def _value(value: object) -> str:
    """A TOML literal (strings as JSON strings, a subset of TOML's basic strings)."""
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {type(value).__name__} to TOML")
