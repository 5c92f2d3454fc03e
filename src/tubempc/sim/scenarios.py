"""Scenario registry: the evaluation double lane changes and the tuning scenarios.

Every path's peak lateral acceleration v_x^2 kappa_max is the scenario's severity times the
plant's measured largest steady lateral acceleration at the scenario's mu, so overriding the
speed or mu rescales the geometry and keeps the task's share of the friction limit. Severity
runs from 0.3 to 1.5: above 1.0 the path asks for more than the car can give in steady state,
which is where graceful degradation is measured. A scenario with a friction profile
(`sim.friction`) starts on its mu and changes to the profile's along the path; its geometry is
scaled to the lower of the two, so that the task stays drivable on the whole road and what
differs between runs is what the controller knows.

The registry is `SCENARIOS` (`tubempc.registry.Registry`, the controllers' and plants' type):
`register_scenario(scenario)` is its `register` under the scenario's id, and
`get_scenario(id, **overrides)` its `make`, the registered scenario with
`Scenario.with_overrides(**overrides)` applied; `scenarios(...)` lists them in registration
order, filtered.
"""

from __future__ import annotations

import functools
import json
import math
from dataclasses import dataclass, replace
from importlib import resources
from typing import Any, Literal, get_args

import numpy as np

from tubempc.errors import InvalidInputError, plain, require
from tubempc.reference.paths import (
    Path,
    circle,
    double_lane_change,
    lane_change_length_for,
    s_curve,
)
from tubempc.registry import Registry
from tubempc.sim.friction import FrictionProfile
from tubempc.vehicle.params import GRAVITY, check_mu, check_positive


def _measured(name: str) -> dict[str, Any]:
    """A table measured by one of the repository's studies (`studies/`), from the package's
    data directory."""
    doc: dict[str, Any] = json.loads(resources.files("tubempc").joinpath("data", name)
                                     .read_text(encoding="utf-8"))
    return doc


# Largest steady lateral acceleration of the default plant [m/s^2] per mu, from a 80 km/h
# constant-speed ramp steer, written by `python -m studies.handling --write` (in the
# repository). A test re-measures two entries, so a plant change that moves them fails loudly.
MAX_LATERAL_ACCELERATION = {float(mu): float(a) for mu, a in _measured(
    "handling_limits.json")["max_lateral_acceleration_m_s2"].items()}
LANE_OFFSET = 3.5  # [m] lateral offset of a lane change (centre to centre)
SPEED_RANGE_KMH = (5.0, 500.0)  # [km/h] reference speeds accepted (slower: the car stops)
SCENARIO_MU_MIN = 0.05  # [-] lowest scenario friction (polished ice)
SEVERITY_RANGE = (0.3, 1.5)  # [-] peak v^2 kappa as a share of the measured steady limit

PathKind = Literal["dlc", "circle", "s-curve"]


def max_lateral_acceleration(mu: float) -> float:
    """Measured steady limit [m/s^2] at `mu`, linear in the fraction of mu g between entries."""
    check_mu(mu)
    mus = np.array(sorted(MAX_LATERAL_ACCELERATION))
    ratio = np.array([MAX_LATERAL_ACCELERATION[m] / (m * GRAVITY) for m in mus])
    return float(np.interp(mu, mus, ratio)) * mu * GRAVITY


@dataclass(frozen=True)
class Scenario:
    """A path shape driven at a constant reference speed on a road of friction mu."""

    id: str
    kind: PathKind
    speed_kmh: float  # [km/h] reference speed held by the PID
    mu: float  # [-] road friction
    severity: float  # [-] peak v^2 kappa as a share of the measured steady limit at mu
    tuning: bool  # True: design choices may be made on it; False: evaluation only
    summary: str
    friction: FrictionProfile | None = None  # None: mu all along the path

    def __post_init__(self) -> None:
        for name in ("speed_kmh", "mu", "severity"):  # a NumPy number is stored as a float
            value = plain(getattr(self, name))
            if isinstance(value, int | float) and not isinstance(value, bool):
                object.__setattr__(self, name, float(value))
        require(isinstance(self.id, str) and self.id != "", "id",
                f"must be a non-empty string, got {self.id!r}")
        require(isinstance(self.kind, str) and self.kind in get_args(PathKind), "kind",
                f"must be one of {get_args(PathKind)}, got {self.kind!r}")
        require(isinstance(self.tuning, bool), "tuning", f"must be true or false, got "
                f"{self.tuning!r}")
        check_positive(self.speed_kmh, "speed_kmh")
        lo_v, hi_v = SPEED_RANGE_KMH
        require(lo_v <= self.speed_kmh <= hi_v, "speed_kmh",
                f"must lie in [{lo_v:g}, {hi_v:g}] km/h (a road vehicle's), got "
                f"{self.speed_kmh:g}")
        check_mu(self.mu)
        require(self.mu >= SCENARIO_MU_MIN, "mu", f"must be >= {SCENARIO_MU_MIN} on a scenario "
                f"(lower, the path grows to kilometres), got {self.mu:g}")
        require(self.friction is None or isinstance(self.friction, FrictionProfile),
                "friction", f"must be a FrictionProfile or None, got {self.friction!r}")
        lo, hi = SEVERITY_RANGE
        require(isinstance(self.severity, int | float) and lo <= self.severity <= hi,
                "severity", f"must lie in [{lo}, {hi}], got {self.severity!r}")

    @property
    def v_x(self) -> float:
        """Reference speed [m/s]."""
        return self.speed_kmh / 3.6

    @property
    def mu_design(self) -> float:
        """The mu [-] the geometry is scaled to: the lowest on the road."""
        return self.mu if self.friction is None else min(self.mu, self.friction.mu)

    @property
    def a_lat_peak(self) -> float:
        """Peak path lateral acceleration v^2 kappa_max [m/s^2] (at `mu_design`)."""
        return self.severity * max_lateral_acceleration(self.mu_design)

    def change_station(self, path: Path) -> float:
        """Arc length [m] where the friction changes: the profile's station or, by default,
        halfway between the path's first and last curved stations (NaN: no profile)."""
        if self.friction is None:
            return math.nan
        if self.friction.station_m is not None:
            return float(self.friction.station_m)
        curved = path.s[np.abs(path.kappa) > 1e-9]
        return float(0.5 * (curved[0] + curved[-1])) if curved.size else 0.5 * path.length

    def road_mu(self, s: float, station: float) -> float:
        """Road mu [-] at arc length `s` [m] (`station` from `change_station`)."""
        return self.mu if self.friction is None else self.friction.mu_at(s, self.mu, station)

    def path(self) -> Path:
        """The reference path, scaled to speed, mu and severity."""
        v, a = self.v_x, self.a_lat_peak
        if self.kind == "dlc":
            return double_lane_change(lane_change_length_for(v, a, LANE_OFFSET), hold_length=v,
                                      lead_in=v, lead_out=3.0 * v, offset=LANE_OFFSET,
                                      name=self.id)
        if self.kind == "circle":
            radius = v**2 / a
            return circle(radius, arc_length=6.0 * v, lead_in=v, name=self.id)
        return s_curve(a / v**2, wavelength=5.0 * v, lead_in=v, lead_out=3.0 * v, name=self.id)

    def describe(self) -> str:
        """One line: id, use, speed, mu, severity, geometry."""
        use = "tuning" if self.tuning else "evaluation"
        path = self.path()
        geometry = f"path {path.length:.0f} m, peak a_y {self.a_lat_peak:.2f} m/s^2"
        if self.kind == "dlc":
            length = lane_change_length_for(self.v_x, self.a_lat_peak, LANE_OFFSET)
            geometry += f", lane change {LANE_OFFSET} m over {length:.1f} m, hold {self.v_x:.1f} m"
        if self.friction is not None:
            at = self.change_station(path)
            geometry += (f", mu {self.mu:g} -> {self.friction.mu:g} ({self.friction.kind} at "
                         f"s = {at:.0f} m{self._length_text()})")
        return (f"{self.id:<28} {use:<10} {self.speed_kmh:5.0f} km/h  mu {self.mu:<4}  "
                f"severity {self.severity:.2f} (peak v^2 kappa {self.severity:.0%} of the steady "
                f"limit{'' if self.friction is None else f' at mu {self.mu_design:g}'})  "
                f"{geometry}  - {self.summary}")

    def _length_text(self) -> str:
        f = self.friction
        return "" if f is None or f.kind == "step" else f" over {f.length_m:g} m"

    def with_friction(self, friction: FrictionProfile | None) -> Scenario:
        """The same task on a road with the friction profile `friction` (None: constant),
        its path sized to the lowest mu on the road (`mu_design`). A change that begins or,
        for a patch or ramp, ends beyond the path's end is refused ("mu-profile: ...")."""
        task = replace(self, friction=friction)
        if friction is not None and friction.station_m is not None:
            length = task.path().length
            end = friction.station_m + (0.0 if friction.kind == "step" else friction.length_m)
            require(end < length, "mu-profile",
                    f"the change ({friction.spec()}) reaches s = {end:g} m, beyond the path's "
                    f"end at {length:.0f} m (sized to mu {task.mu_design:g})")
        return task

    def with_overrides(self, speed_kmh: float | None = None, mu: float | None = None,
                       severity: float | None = None) -> Scenario:
        """The same task at another speed, friction and/or severity, geometry rescaled."""
        return replace(self, speed_kmh=self.speed_kmh if speed_kmh is None else speed_kmh,
                       mu=self.mu if mu is None else mu,
                       severity=self.severity if severity is None else severity)


SCENARIOS: Registry[Scenario] = Registry("scenario")
"""The scenarios by id (`tubempc.registry.Registry`; `tubempc scenarios`)."""
get_scenario = SCENARIOS.make  # the name the package and its users call it by
_OVERRIDES = ("mu", "severity", "speed_kmh")  # what `get_scenario(id, **overrides)` takes


def register_scenario(scenario: Scenario) -> Scenario:
    """Register `scenario` under its id, its summary the registry's; returns it."""
    if not isinstance(scenario, Scenario):
        raise InvalidInputError(f"scenario: must be a Scenario, got {scenario!r:.60}")
    SCENARIOS.register(scenario.id, functools.partial(_overridden, scenario), scenario.summary)
    return scenario


def _overridden(scenario: Scenario, **overrides: float | None) -> Scenario:
    """`scenario` itself, or with `overrides` (`Scenario.with_overrides`); other names are
    refused by name."""
    unknown = sorted(set(overrides) - set(_OVERRIDES))
    if unknown:
        raise InvalidInputError(f"{unknown[0]}: unknown option; known: {', '.join(_OVERRIDES)}")
    return scenario.with_overrides(**overrides) if overrides else scenario


def scenarios(tuning: bool | None = None, friction: bool | None = None) -> list[Scenario]:
    """The registered scenarios in registration order (optionally only tuning or only
    evaluation ones, only those with or only those without a friction profile)."""
    every = [get_scenario(sid) for sid in SCENARIOS]
    return [s for s in every if (tuning is None or s.tuning == tuning)
            and (friction is None or (s.friction is not None) == friction)]


EVALUATION_SCENARIOS = ("dlc-80-0.85", "dlc-100-0.3")

register_scenario(Scenario("dlc-80-0.85", "dlc", 80.0, 0.85, 0.7, False,
                           "paper's conventional condition (Table III)"))
register_scenario(Scenario("dlc-100-0.3", "dlc", 100.0, 0.3, 0.8, False,
                           "paper's extreme condition (Table IV)"))
# The paper's two conditions at the severity where our Std MPC's RMSE e_y equals the paper's
# (9.70 cm, 33.15 cm): the paper's difficulty matched on the baseline alone, its geometry being
# unknown. Derived by bisection and written by `python -m studies.difficulty --write`; a test
# checks that the registered severities still give the paper's Std MPC error within 5 %.
MATCHED_SCENARIOS = ("paper-80-0.85", "paper-100-0.3")
_MATCHED = _measured("matched_severities.json")["severity"]
register_scenario(Scenario("paper-80-0.85", "dlc", 80.0, 0.85, _MATCHED["paper-80-0.85"], False,
                           "paper's conventional condition, difficulty matched (Std MPC 9.70 cm)"))
register_scenario(Scenario("paper-100-0.3", "dlc", 100.0, 0.3, _MATCHED["paper-100-0.3"], False,
                           "paper's extreme condition, difficulty matched (Std MPC 33.15 cm)"))
# Two conditions away from the collection envelope's centre (90 km/h, mu 0.6), for the ablation
# (docs/method.md); fixed before any ablation result was seen. Held out of the data like the
# paper's two.
OFF_CENTRE_SCENARIOS = ("dlc-65-1.0", "dlc-115-0.2")
register_scenario(Scenario("dlc-65-1.0", "dlc", 65.0, 1.0, 0.7, False,
                           "off-centre: slow lane change on dry asphalt (ablation)"))
register_scenario(Scenario("dlc-115-0.2", "dlc", 115.0, 0.2, 0.8, False,
                           "off-centre: fast lane change on ice-like friction (ablation)"))
# The paper's two conditions with a sudden drop to mu 0.3 in the middle of the maneuver (the
# geometry scaled to 0.3: drivable after the drop), evaluation only; fixed before any run.
DROP_SCENARIOS = ("dlc-80-0.85-drop-0.3", "dlc-100-0.85-drop-0.3")
_MID_DROP = FrictionProfile("step", 0.3)
register_scenario(Scenario("dlc-80-0.85-drop-0.3", "dlc", 80.0, 0.85, 0.7, False,
                           "conventional condition, mu drops to 0.3 mid-maneuver", _MID_DROP))
register_scenario(Scenario("dlc-100-0.85-drop-0.3", "dlc", 100.0, 0.85, 0.8, False,
                           "extreme condition reached by a drop from 0.85 mid-maneuver", _MID_DROP))
_TUNING_ROWS: list[tuple[str, PathKind, float, float, float, str]] = [
    ("tune-dlc-60-0.5", "dlc", 60.0, 0.5, 0.7, "slow lane change, medium friction"),
    ("tune-dlc-90-0.6", "dlc", 90.0, 0.6, 0.75, "lane change between the evaluation speeds"),
    ("tune-dlc-120-0.9", "dlc", 120.0, 0.9, 0.7, "fast lane change, high friction"),
    ("tune-dlc-70-0.25", "dlc", 70.0, 0.25, 0.8, "lane change on snow"),
    ("tune-circle-80-0.6", "circle", 80.0, 0.6, 0.7, "steady cornering"),
    ("tune-scurve-100-0.4", "s-curve", 100.0, 0.4, 0.75, "S-bend on a wet road"),
    ("tune-scurve-70-1.0", "s-curve", 70.0, 1.0, 0.7, "S-bend on dry asphalt"),
]
for _id, _kind, _v, _mu, _frac, _summary in _TUNING_ROWS:
    register_scenario(Scenario(_id, _kind, _v, _mu, _frac, True, _summary))
# Tuning twins of the friction scenarios: a drop, a patch and a ramp elsewhere in speed and mu.
_TUNING_FRICTION_ROWS: list[tuple[str, PathKind, float, float, float, str, FrictionProfile]] = [
    ("tune-dlc-90-0.7-drop-0.25", "dlc", 90.0, 0.7, 0.75, "lane change, drop to snow",
     FrictionProfile("step", 0.25)),
    ("tune-dlc-60-1.0-patch-0.4", "dlc", 60.0, 1.0, 0.75, "lane change over a wet patch",
     FrictionProfile("patch", 0.4, None, 30.0)),
    ("tune-scurve-110-0.9-ramp-0.4", "s-curve", 110.0, 0.9, 0.7, "S-bend into rain",
     FrictionProfile("ramp", 0.4, None, 60.0)),
]
for _id, _kind, _v, _mu, _frac, _summary, _profile in _TUNING_FRICTION_ROWS:
    register_scenario(Scenario(_id, _kind, _v, _mu, _frac, True, _summary, _profile))


def scenario_duration(scenario: Scenario, path: Path) -> float:
    """Simulated time [s]: the path length at the reference speed, minus a second of margin."""
    return math.floor((path.length / scenario.v_x - 1.0) * 20.0) / 20.0
