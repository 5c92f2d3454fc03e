"""The interface every controller shares, and the registry that finds controllers by name.

A controller is stateful over an episode (previous plan, filter states, nominal state), owns
that state itself, and clears it with `reset()`. Per step: `step(Observation) -> Command`.
"""

from __future__ import annotations

import enum
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from tubempc.control.qp import QPStatus
from tubempc.errors import InvalidInputError
from tubempc.vehicle.nominal import NominalSettings
from tubempc.vehicle.params import VehicleParams


@dataclass(frozen=True)
class Observation:
    """What a controller sees at one control step."""

    x: np.ndarray  # (4,) measured tracking state [e_y (m), e_phi (rad), v_y (m/s), r (rad/s)]
    v_x: float  # [m/s] measured longitudinal speed
    mu: float  # [-] road friction (known to the controller, as in the paper)
    rho: np.ndarray  # (N_p,) [1/m] path curvature previewed over the horizon
    u_prev: float  # [rad] steering command applied at the previous step


class Fallback(enum.IntEnum):
    """What produced the command when the QP did not."""

    NONE = 0
    SHIFTED_PLAN = 1  # the previous plan shifted by one step
    HOLD = 2  # the previous command held (Std MPC, no plan left)
    FEEDBACK = 3  # the ancillary state feedback u = K x (tube controllers, no plan left)


@dataclass(frozen=True)
class Diagnostics:
    """Per-step record of how the command was obtained."""

    solve_time_s: float  # [s] solver call alone
    status: QPStatus
    iterations: int
    n_active: int  # active general constraint rows at the solution
    slack: float  # largest state-constraint slack (0 when the state constraints hold)
    fallback: Fallback
    x_pred: np.ndarray  # (N_p+1, 4) predicted nominal states of the plan used (NaN past its end)
    tightening_floored: bool = False  # a tightened input bound was held at its floor
    u_plan: np.ndarray | None = None  # (N_c,) [rad] planned inputs from now on (NaN past the end)


@dataclass(frozen=True)
class Command:
    """A steering command [rad] and how it was obtained."""

    steering: float
    diagnostics: Diagnostics


class Controller(Protocol):
    """The shared interface; `nominal` and `params` tell the simulator what the model assumes."""

    name: str
    nominal: NominalSettings
    params: VehicleParams

    def reset(self) -> None:
        """Forget everything from the previous episode."""

    def step(self, obs: Observation) -> Command:
        """One control step."""


ControllerFactory = Callable[..., Controller]
_REGISTRY: dict[str, ControllerFactory] = {}


def register_controller(name: str, factory: ControllerFactory) -> None:
    """Make `make_controller(name, **options)` call `factory(**options)`."""
    if name in _REGISTRY:
        raise InvalidInputError(f"controller: {name!r} is already registered")
    _REGISTRY[name] = factory


def make_controller(name: str, **options: object) -> Controller:
    """A new controller registered as `name`, built with `options`."""
    if name not in _REGISTRY:
        raise InvalidInputError(f"controller: unknown {name!r}; known: "
                                f"{', '.join(sorted(_REGISTRY))}")
    return _REGISTRY[name](**options)


def controller_names() -> list[str]:
    """Names of the registered controllers."""
    return sorted(_REGISTRY)
