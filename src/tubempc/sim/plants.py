"""The plant protocol, the built-in two-track plant behind it, and the registry of plants.

A plant is the car the controller steers: the loop resets it to a pose and a speed, then asks
it to follow a steering command for one control interval at a time on a road of the given
friction while it holds the target speed with its own longitudinal loop (the paper's PID). It
reports what a car's sensors and a simulator know (`PlantReport`). Its vehicle parameters are
its own: a controller whose model is wrong about the car is a plant built with other
parameters than the controller's.

Writing your own: a class with `name`, `params`, `reset(X, Y, psi, v_x)` and
`step(delta_cmd, dt, *, mu, v_target)`, both returning a `PlantReport`; register a factory
`factory(params: VehicleParams | None, **options) -> Plant` with `register_plant` (see
`tests/sim/stub_plant.py` for a 40-line linear single-track plant).

The registry is `PLANTS` (`tubempc.registry.Registry`, the controllers' and scenarios' type):
`register_plant` is its `register`, `plant_names` and `plant_summary` its `names` and
`summary`, and `make_plant(name, params, **options)` its `make` with the default plant and
`params` checked.
"""

from __future__ import annotations

import importlib
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol, cast

import numpy as np

from tubempc.errors import InvalidInputError, require
from tubempc.registry import Registry
from tubempc.vehicle.params import VehicleParams, check_mu, check_positive
from tubempc.vehicle.plant import (
    PlantState,
    initial_plant_state,
    plant_parameter_vector,
    plant_rhs,
    rk4_integrate,
    wheel_loads,
)
from tubempc.vehicle.speed_pid import SpeedPID, SpeedPIDState, speed_pid_step

SPIN_OUT_SIDESLIP = math.radians(30.0)  # [rad] |atan(v_y / v_x)| beyond this: a spin-out
MIN_SPEED = 1.0  # [m/s] below this the car has stopped (the plants are for road speeds)


@dataclass(frozen=True)
class PlantReport:
    """What a plant reports after `reset` or `step` (SI units, body frame for velocities)."""

    X: float  # [m] CG position, world frame (x forward at the start, y left)
    Y: float  # [m]
    psi: float  # [rad] yaw angle
    v_x: float  # [m/s] longitudinal velocity of the CG
    v_y: float  # [m/s] lateral velocity of the CG
    r: float  # [rad/s] yaw rate
    delta: float  # [rad] actual road-wheel steering angle (after the actuator)
    a_y: float  # [m/s^2] lateral acceleration of the CG
    actuator_limited: bool = False  # the steering angle or rate limit acted in the interval
    longitudinal_input: float = 0.0  # the speed loop's output (two-track: wheel torque N m)
    wheel_loads: tuple[float, float, float, float] | None = None  # [N] FL, FR, RL, RR
    diverged: str = ""  # why the plant cannot go on ("" while it can): spin-out, non-finite


def divergence_reason(v_x: float, v_y: float, r: float, finite: bool) -> str:
    """The shared divergence test of the plants: "" or why the car is out of control."""
    if not finite or not math.isfinite(v_x + v_y + r):
        return "non-finite plant state"
    if v_x < MIN_SPEED:
        return f"stopped (v_x {v_x:.2f} m/s < {MIN_SPEED} m/s)"
    slip = math.atan2(abs(v_y), v_x)
    if slip > SPIN_OUT_SIDESLIP:
        return (f"spin-out (body sideslip {math.degrees(slip):.0f} deg > "
                f"{math.degrees(SPIN_OUT_SIDESLIP):.0f} deg)")
    return ""


class Plant(Protocol):
    """The loop's whole contract with a plant."""

    name: str  # registry name, recorded in data, bound and model files
    params: VehicleParams  # the vehicle it simulates (its fingerprint is recorded too)

    def reset(self, X: float, Y: float, psi: float, v_x: float) -> PlantReport:
        """Straight-line driving at `v_x` [m/s] from the pose (X, Y [m], psi [rad])."""

    def step(self, delta_cmd: float, dt: float, *, mu: float, v_target: float) -> PlantReport:
        """Follow the steering command [rad] for `dt` [s] on friction `mu` [-] while the speed
        loop holds `v_target` [m/s]."""


def plant_identity(plant: Plant) -> dict[str, str]:
    """What files record about the plant they were measured on."""
    return {"name": plant.name, "params_fingerprint": plant.params.fingerprint()}


class TwoTrackPlant:
    """The built-in plant: `vehicle.plant`'s two-track model (RK4 at `dt_int`) with the PID
    speed loop (`vehicle.speed_pid`) updated once per control interval."""

    name = "two-track"

    def __init__(self, params: VehicleParams | None = None, *, dt_int: float = 1e-3,
                 pid: SpeedPID = SpeedPID()) -> None:
        require(isinstance(dt_int, float) and 0 < dt_int <= 1e-3, "dt_int",
                f"RK4 step must lie in (0, 1 ms], got {dt_int!r}")
        self.params = VehicleParams() if params is None else params
        self.dt_int, self.pid = dt_int, pid
        self._p = plant_parameter_vector(self.params)
        self._x = np.full(len(PlantState), np.nan)
        self._pid = SpeedPIDState()

    def reset(self, X: float, Y: float, psi: float, v_x: float) -> PlantReport:
        """Rolling straight at `v_x`: wheels at v_x / R, no steering, no load transfer."""
        check_positive(v_x, "v_x")
        self._x = initial_plant_state(X, Y, psi, v_x, self.params)
        self._pid = SpeedPIDState()
        return self._report(0.0, 0.0, 0.0, False, 0.0)

    def step(self, delta_cmd: float, dt: float, *, mu: float, v_target: float) -> PlantReport:
        """RK4 over `dt` (a multiple of `dt_int`) with steering command and PID torque held."""
        check_mu(mu)
        n = max(1, round(dt / self.dt_int))
        require(abs(n * self.dt_int - dt) < 1e-9, "dt", f"must be a multiple of {self.dt_int}")
        if not math.isfinite(delta_cmd):
            raise InvalidInputError(f"delta_cmd: must be finite, got {delta_cmd!r}")
        torque, self._pid = speed_pid_step(self.pid, self._pid, v_target,
                                           float(self._x[PlantState.V_X]), dt, self.params)
        x, n_limited = rk4_integrate(self._x, float(delta_cmd), float(torque), float(mu),
                                     self._p, self.dt_int, n)
        self._x = x
        if not np.isfinite(x).all():
            return PlantReport(*(math.nan,) * 8, diverged=divergence_reason(0, 0, 0, False))
        _, a_x, a_y, _ = plant_rhs(x, float(delta_cmd), float(torque), float(mu), self._p)
        return self._report(delta_cmd, a_y, torque, n_limited > 0, mu)

    def _report(self, delta_cmd: float, a_y: float, torque: float, limited: bool,
                mu: float) -> PlantReport:
        x = self._x
        loads = wheel_loads(float(x[PlantState.A_X_LT]), float(x[PlantState.A_Y_LT]), self._p)
        v_x, v_y, r = float(x[PlantState.V_X]), float(x[PlantState.V_Y]), float(x[PlantState.R])
        return PlantReport(float(x[PlantState.X]), float(x[PlantState.Y]),
                           float(x[PlantState.PSI]), v_x, v_y, r, float(x[PlantState.DELTA]),
                           float(a_y), limited, float(torque),
                           cast("tuple[float, float, float, float]",
                                tuple(float(f) for f in loads)),  # the four of `wheel_loads`
                           divergence_reason(v_x, v_y, r, True))


PLANT_MEMBERS = ("name", "params", "reset", "step")  # `Plant`: what a module:factory returns
PLANTS: Registry[Plant] = Registry("plant", PLANT_MEMBERS)
"""The plants by name (`tubempc.registry.Registry`; `tubempc plants`)."""
DEFAULT_PLANT = "two-track"

# The registry's methods under the names the package and its users call them by.
register_plant = PLANTS.register
plant_names = PLANTS.names
plant_summary = PLANTS.summary


def make_plant(name: str = DEFAULT_PLANT, params: VehicleParams | None = None,
               **options: object) -> Plant:
    """`PLANTS.make(name, params, **options)`: a new plant registered as `name` (or made by the
    factory `module:function`) for the vehicle `params` (None: the plant's default, Table I for
    the built-in ones)."""
    if params is not None and not isinstance(params, VehicleParams):
        raise InvalidInputError(f"plant params: must be VehicleParams or None, got "
                                f"{type(params).__name__} (a mapping of overrides: "
                                "VehicleParams().with_overrides(...))")
    return PLANTS.make(name, params, **options)


def _optional(module: str, attribute: str, extra: str) -> Callable[..., Plant]:
    """A factory that imports `module` (an optional extra) only when the plant is built."""
    def factory(params: VehicleParams | None = None, **options: object) -> Plant:
        try:
            cls = getattr(importlib.import_module(module), attribute)
        except ImportError as exc:
            raise InvalidInputError(f"plant: needs the optional extra {extra!r} "
                                    f"(pip install 'tubempc[{extra}]'): {exc}") from None
        return cls(params, **options)
    return factory


register_plant("two-track", TwoTrackPlant,
               "built-in two-track model: Magic Formula tires with load sensitivity and "
               "combined slip, load transfer, rate-limited actuator, PID speed loop")
register_plant("commonroad-std", _optional("tubempc.sim.commonroad", "CommonRoadSTPlant",
                                           "plants"),
               "CommonRoad single-track drift model (Pacejka tires, combined slip), our "
               "actuator in front (commonroad-vehicle-models)")
register_plant("commonroad-mb", _optional("tubempc.sim.commonroad", "CommonRoadMBPlant",
                                          "plants"),
               "CommonRoad multi-body model (29 states: roll, pitch, wheel dynamics), our "
               "actuator in front (commonroad-vehicle-models)")
