"""The interface every controller shares, and the registry that finds controllers by name.

A controller is stateful over an episode (previous plan, filter states, nominal state), owns
that state itself, and clears it with `reset()`. Per step: `step(Observation) -> Command`.
`Controller` is the loop's whole contract: a class with `name`, `sample_time`, `preview_time`,
`horizon`, `reset` and `step` runs in `simulate`, the metrics, `reproduce` and the sweeps (see
`examples/own_controller.py`). Three optional capabilities, found by `isinstance`:
`Preparable.prepare(v_lo, v_hi)` builds per-speed data before the first step,
`HasTube` exposes a tube controller's reachable sets (the tube each step planned with, for the
containment metrics and plots), and `MeasuredOn.measured_on()` names the plants its measured
artefacts (W files, models) came from, so that the loop refuses to run it on another plant.
"""

from __future__ import annotations

import enum
import functools
import sys
import types
import typing
from collections.abc import Mapping
from dataclasses import Field, dataclass, fields
from typing import TYPE_CHECKING, Any, ClassVar, Protocol, runtime_checkable

import numpy as np

from tubempc.control.qp import QPStatus
from tubempc.errors import InvalidInputError
from tubempc.registry import Entry, Registry
from tubempc.vehicle.nominal import NominalSettings
from tubempc.vehicle.params import VehicleParams

if TYPE_CHECKING:
    from tubempc.control.tube import Tube


@dataclass(frozen=True)
class Observation:
    """What a controller sees at one control step."""

    x: np.ndarray  # (4,) measured tracking state [e_y (m), e_phi (rad), v_y (m/s), r (rad/s)]
    v_x: float  # [m/s] measured longitudinal speed
    mu: float  # [-] road friction as the controller knows it (`sim.friction`: the true mu
    # under the car, as in the paper, the mu at the start, or an online estimate)
    rho: np.ndarray  # (N_p,) [1/m] path curvature previewed over the horizon
    u_prev: float  # [rad] steering command applied at the previous step
    delta: float  # [rad] actual road-wheel angle the plant reports (lags u_prev: actuator)
    mu_sigma: float = 0.0  # [-] standard deviation of `mu` (0: known exactly or assumed so)


class Fallback(enum.IntEnum):
    """What produced the command when the QP did not."""

    NONE = 0
    SHIFTED_PLAN = 1  # the previous plan shifted by one step
    HOLD = 2  # the previous command held (Std MPC, no plan left)
    FEEDBACK = 3  # the ancillary state feedback u = K x (tube controllers, no plan left)


@dataclass(frozen=True)
class Diagnostics:
    """Per-step record of how the command was obtained; the defaults describe a controller
    without an optimiser (a feedback law) that always produces its command."""

    solve_time_s: float = 0.0  # [s] solver call alone
    status: QPStatus = QPStatus.SOLVED
    iterations: int = 0
    n_active: int = 0  # active general constraint rows at the solution
    slack: float = 0.0  # largest state-constraint slack (0 when the state constraints hold)
    fallback: Fallback = Fallback.NONE
    x_pred: np.ndarray | None = None  # (N_p+1, 4) predicted nominal states of the plan used
    # (NaN past its end); None: the controller has no prediction
    tightening_floored: bool = False  # a tightened input bound was held at its floor
    u_plan: np.ndarray | None = None  # (N_c,) [rad] planned inputs from now on (NaN past the end)
    propagated: bool = False  # the plan started from the propagated nominal state x_bar_k|k-1
    # (a tube controller with `nominal_state = "propagated"`), not from the measurement


@dataclass(frozen=True)
class Command:
    """A steering command [rad] and how it was obtained."""

    steering: float
    diagnostics: Diagnostics = Diagnostics()


class Controller(Protocol):
    """The loop's whole contract with a controller.

    `sample_time` is the control period [s] and `preview_time` the preview time [s] at which
    the loop measures e_y and e_phi; `horizon` is how many samples of previewed curvature each
    `Observation.rho` carries (one per control period from the preview point on). Plain
    attributes or read-only properties (`NominalTimes`).
    """

    name: str

    @property
    def sample_time(self) -> float:
        """T_s [s], the control period."""

    @property
    def preview_time(self) -> float:
        """t_pre [s], where the loop measures e_y and e_phi ahead of the CG."""

    @property
    def horizon(self) -> int:
        """N_p: a plain attribute or a read-only property (`CondensedMPC.horizon`)."""

    def reset(self) -> None:
        """Forget everything from the previous episode."""

    def step(self, obs: Observation) -> Command:
        """One control step."""


class NominalTimes:
    """For a controller with `nominal` settings: the protocol's times are theirs."""

    nominal: NominalSettings

    @property
    def sample_time(self) -> float:
        """T_s [s] of the nominal settings."""
        return self.nominal.Ts

    @property
    def preview_time(self) -> float:
        """t_pre [s] of the nominal settings."""
        return self.nominal.t_pre


@runtime_checkable
class Preparable(Protocol):
    """Optional: build what depends on the speed before the loop starts."""

    def prepare(self, v_lo: float, v_hi: float) -> None:
        """Build per-speed data for speeds `v_lo`..`v_hi` [m/s]."""


@runtime_checkable
class HasTube(Protocol):
    """Optional: a tube controller's reachable sets X~_i (`control.tube.Tube`), and the
    vehicle parameters whose steering limits the tube tightens."""

    params: VehicleParams

    def tube_at(self, v_x: float) -> Tube:
        """The tube of the global box at `v_x` [m/s] (the reference for the shares)."""

    def tube_for(self, obs: Observation) -> Tube:
        """The tube the step at `obs` plans with (after that step: the loop's containment
        metrics)."""


@runtime_checkable
class MeasuredOn(Protocol):
    """Optional: where the controller's measured artefacts come from."""

    def measured_on(self) -> Mapping[str, str]:
        """Plant name (`sim.plants` registry) per artefact (a file, for messages)."""


class FromOptions:
    """For a config dataclass: `from_options(**options)`, unknown names refused by name (the
    controllers' factories take their config's fields as options)."""

    if TYPE_CHECKING:  # what the dataclass decorator of a subclass adds (`fields(cls)`)
        __dataclass_fields__: ClassVar[dict[str, Field[Any]]]

    @classmethod
    def from_options(cls, **options: object) -> Any:
        """A config from keyword options; unknown names and values of another type than the
        field's annotation (a string for a float, None for a number) are refused by name."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(options) - known)
        if unknown:
            raise InvalidInputError(f"{unknown[0]}: unknown option; known: "
                                    f"{', '.join(sorted(known))}")
        klass: type = cls  # (mypy: a class object is Hashable, the cache's key)
        hints = _field_hints(klass)
        for name, value in options.items():
            if name in hints and not _matches(value, hints[name]):
                raise InvalidInputError(f"{name}: must be {_describe(hints[name])}, got "
                                        f"{value!r:.60}")
        return cls(**options)


def refuse_fixed(options: Mapping[str, object], source: str, *names: str) -> None:
    """Refuse, by name, an option that a factory sets itself from its `source` option (a
    grid's `model` beside the factory's model file)."""
    clash = sorted(set(options) & set(names))
    if clash:
        raise InvalidInputError(f"{clash[0]}: set by the factory from {source}; not an option")


@functools.cache
def _field_hints(cls: type) -> dict[str, object]:
    """The resolved annotations of `cls`'s fields (those that resolve at run time: names
    imported for type checking only are left to the config's own checks)."""
    hints: dict[str, object] = {}
    for klass in reversed(cls.__mro__):
        namespace = vars(sys.modules[klass.__module__])
        for name, annotation in vars(klass).get("__annotations__", {}).items():
            try:
                hints[name] = (eval(annotation, namespace) if isinstance(annotation, str)
                               else annotation)
            except NameError:
                hints.pop(name, None)
    return hints


def _matches(value: object, hint: object) -> bool:
    """Whether `value` has the annotated type (float: any real number but a bool; tuples
    and lists element by element; unknown annotations match)."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if hint is typing.Any:
        return True
    if origin in (typing.Union, types.UnionType):
        return any(_matches(value, a) for a in args)
    if hint is type(None):
        return value is None
    if hint is float:
        return isinstance(value, int | float) and not isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if origin is typing.Literal:
        return any(value == a and type(value) is type(a) for a in args)
    if origin in (tuple, list) or hint in (tuple, list):
        if not isinstance(value, tuple | list):
            return False
        if len(args) == 2 and args[1] is Ellipsis:
            return all(_matches(v, args[0]) for v in value)
        return not args or (len(args) == len(value)
                            and all(_matches(v, a) for v, a in zip(value, args, strict=True)))
    if isinstance(hint, type):
        return isinstance(value, hint)
    return True


def _describe(hint: object) -> str:
    """An annotation in words for a message."""
    words: dict[object, str] = {float: "a number", int: "an integer", bool: "true or false",
                                str: "a string"}
    return words.get(hint, f"of type {getattr(hint, '__name__', None) or hint}")


CONTROLLER_MEMBERS = ("name", "sample_time", "preview_time", "horizon", "reset",
                      "step")  # `Controller`: what a user's module:factory must return
CONTROLLERS: Registry[Controller] = Registry("controller", CONTROLLER_MEMBERS)
"""The controllers and presets by name (`tubempc.registry.Registry`; `tubempc controllers`)."""

# The registry's methods under the names the package and its users call them by.
register_controller = CONTROLLERS.register
make_controller = CONTROLLERS.make
controller_names = CONTROLLERS.names
controller_summary = CONTROLLERS.summary
base_controller = CONTROLLERS.base  # the registered controller a preset configures


def register_preset(name: str, base: str, summary: str, **options: object) -> None:
    """Register `name` as the registered controller `base` with `options` fixed; options given
    to `make_controller(name, ...)` are added (a fixed one may not be given again)."""
    if base not in CONTROLLERS or CONTROLLERS.entry(base).base is not None:
        raise InvalidInputError(f"controller: preset {name!r} needs a registered base "
                                f"controller, got {base!r}")

    def factory(**more: object) -> Controller:
        clash = sorted(set(more) & set(options))
        if clash:
            raise InvalidInputError(f"{clash[0]}: fixed by the preset {name!r} "
                                    f"(use {base!r} to set it)")
        controller = CONTROLLERS.make(base, **options, **more)
        controller.name = name  # logs and metrics report the preset
        return controller

    CONTROLLERS.register(name, Entry(factory, summary, base, tuple(options.items())))
