"""The interface every controller shares, and the registry that finds controllers by name.

A controller is stateful over an episode (previous plan, filter states, nominal state), owns
that state itself, and clears it with `reset()`. Per step: `step(Observation) -> Command`.
`Controller` is the loop's whole contract: a class with `name`, `nominal`, `horizon`, `reset`
and `step` runs in `simulate`, the metrics, `reproduce` and the sweeps (see
`examples/own_controller.py`). Three optional capabilities, found by `isinstance`:
`Preparable.prepare(v_lo, v_hi)` builds per-speed data before the first step, and
`HasTube.tube_at(v_x)` exposes a tube controller's reachable sets (containment metrics, plots),
and `MeasuredOn.measured_on()` names the plants its measured artefacts (W files, models) came
from, so that the loop refuses to run it on another plant.
"""

from __future__ import annotations

import enum
import functools
import importlib
import os
import sys
import types
import typing
from collections.abc import Callable, Mapping
from dataclasses import Field, dataclass, fields, replace
from typing import TYPE_CHECKING, Any, ClassVar, Protocol, runtime_checkable

import numpy as np

from tubempc.control.qp import QPStatus
from tubempc.errors import InvalidInputError, plain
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

    `nominal.Ts` is the control period [s] and `nominal.t_pre` the preview time [s] at which
    the loop measures e_y and e_phi; `horizon` is how many samples of previewed curvature each
    `Observation.rho` carries (one per control period from the preview point on).
    """

    name: str
    nominal: NominalSettings

    @property
    def horizon(self) -> int:
        """N_p: a plain attribute or a read-only property (`CondensedMPC.horizon`)."""

    def reset(self) -> None:
        """Forget everything from the previous episode."""

    def step(self, obs: Observation) -> Command:
        """One control step."""


@runtime_checkable
class Preparable(Protocol):
    """Optional: build what depends on the speed before the loop starts."""

    def prepare(self, v_lo: float, v_hi: float) -> None:
        """Build per-speed data for speeds `v_lo`..`v_hi` [m/s]."""


@runtime_checkable
class HasTube(Protocol):
    """Optional: a tube controller's reachable sets X~_i at a speed (`control.tube.Tube`), and
    the vehicle parameters whose steering limits the tube tightens. A controller whose tube
    depends on more than the speed also has `tube_for(obs) -> Tube`, the tube of that step
    (the loop's containment metrics use it when present)."""

    params: VehicleParams

    def tube_at(self, v_x: float) -> Tube:
        """The tube used at `v_x` [m/s]."""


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


ControllerFactory = Callable[..., Controller]


@dataclass(frozen=True)
class ControllerEntry:
    """A registered controller: its factory, one line about it, and for a preset the base
    controller and options it fixes (a variant is a preset, not a flag inside `step`)."""

    factory: ControllerFactory
    summary: str = ""
    base: str | None = None  # a preset: the registered controller it configures
    options: tuple[tuple[str, object], ...] = ()  # ... and the options it fixes


_REGISTRY: dict[str, ControllerEntry] = {}


def register_controller(name: str, factory: ControllerFactory, summary: str = "") -> None:
    """Make `make_controller(name, **options)` call `factory(**options)`."""
    if not isinstance(name, str) or not name or ":" in name:
        raise InvalidInputError(f"controller: name must be a non-empty string without ':', "
                                f"got {name!r}")
    if not callable(factory):
        raise InvalidInputError(f"controller: factory for {name!r} must be callable, "
                                f"got {factory!r}")
    if name in _REGISTRY:
        raise InvalidInputError(f"controller: {name!r} is already registered")
    _REGISTRY[name] = ControllerEntry(factory, summary)


def register_preset(name: str, base: str, summary: str, **options: object) -> None:
    """Register `name` as the registered controller `base` with `options` fixed; options given
    to `make_controller(name, ...)` are added (a fixed one may not be given again)."""
    if base not in _REGISTRY or _REGISTRY[base].base is not None:
        raise InvalidInputError(f"controller: preset {name!r} needs a registered base "
                                f"controller, got {base!r}")

    def factory(**more: object) -> Controller:
        clash = sorted(set(more) & set(options))
        if clash:
            raise InvalidInputError(f"{clash[0]}: fixed by the preset {name!r} "
                                    f"(use {base!r} to set it)")
        return _named(_REGISTRY[base].factory(**options, **more), name)

    register_controller(name, factory, summary)
    _REGISTRY[name] = replace(_REGISTRY[name], base=base, options=tuple(options.items()))


def _named(controller: Controller, name: str) -> Controller:
    """`controller` reporting `name` in logs and metrics."""
    controller.name = name
    return controller


def make_controller(name: str, **options: object) -> Controller:
    """A new controller registered as `name`, or made by the factory `module:function` (a
    user's controller, imported on demand), built with `options` (NumPy numbers among them
    become Python ones)."""
    if not isinstance(name, str):
        raise InvalidInputError(f"controller: must be a name (str), got {name!r}")
    options = {key: plain(value) for key, value in options.items()}
    if ":" in name:
        return call_factory(name, "controller", CONTROLLER_MEMBERS, **options)
    if name not in _REGISTRY:
        raise InvalidInputError(f"controller: unknown {name!r}; known: "
                                f"{', '.join(sorted(_REGISTRY))} (or module:factory)")
    return _REGISTRY[name].factory(**options)


def load_factory(spec: str, what: str) -> Callable[..., Any]:
    """The callable `function` of `module` named by "module:function" (a user's controller or
    plant), the current directory first on the import path (as uvicorn and gunicorn do); an
    unimportable module or a missing or non-callable attribute is refused by name."""
    module, _, attribute = spec.partition(":")
    if not module or not attribute:
        raise InvalidInputError(f"{what}: {spec!r} is not of the form module:factory")
    if os.getcwd() not in sys.path:
        sys.path.insert(0, os.getcwd())
    try:
        imported = importlib.import_module(module)
    except ModuleNotFoundError as exc:
        raise InvalidInputError(f"{what}: cannot import {module!r} ({exc})") from None
    except Exception as exc:  # the user's module raised (SyntaxError included): their line
        first = (str(exc).strip().splitlines() or [""])[0]
        raise InvalidInputError(f"{what}: importing module {module!r} failed: "
                                f"{type(exc).__name__}: {first} (-v shows the traceback)"
                                ) from exc
    try:
        factory = getattr(imported, attribute)
    except AttributeError:
        raise InvalidInputError(f"{what}: module {module!r} has no {attribute!r}") from None
    if not callable(factory):
        raise InvalidInputError(f"{what}: {spec!r} is not callable")
    return factory


CONTROLLER_MEMBERS = ("name", "nominal", "horizon", "reset", "step")  # `Controller`


def call_factory(spec: str, what: str, members: tuple[str, ...], *args: object,
                 **options: object) -> Any:
    """The object a user's "module:function" `spec` makes from the arguments; a factory
    that does not take them (TypeError) or returns something without the protocol's
    `members` is refused naming `spec`."""
    factory = load_factory(spec, what)
    try:
        made = factory(*args, **options)
    except TypeError as exc:
        raise InvalidInputError(f"{what}: {spec!r} cannot be called with "
                                f"{sorted(options) or 'these arguments'} ({exc})") from None
    missing = [m for m in members if not hasattr(made, m)]
    if missing:
        raise InvalidInputError(f"{what}: {spec!r} returned a {type(made).__name__}, not a "
                                f"{what} (it has no {', '.join(missing)})")
    return made


def base_controller(name: str) -> str:
    """The registered controller a preset fixes options of; `name` itself otherwise (also for
    a name that is not registered)."""
    entry = _REGISTRY.get(name)
    return name if entry is None or entry.base is None else entry.base


def controller_names() -> list[str]:
    """Names of the registered controllers and presets."""
    return sorted(_REGISTRY)


def controller_summary(name: str) -> str:
    """One line about a registered controller; a preset says what it fixes."""
    entry = _REGISTRY[name]
    if entry.base is None:
        return entry.summary
    fixed = ", ".join(f"{k}={v!r}" for k, v in entry.options)
    return f"{entry.summary} (preset: {entry.base} with {fixed})"
