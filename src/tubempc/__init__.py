"""tubempc: learning-augmented tube model predictive control for road vehicles.

What a script needs: `run` (one closed loop by names), `simulate` (a closed loop of a
controller object on a `Scenario`) and its `SimResult`; the registries' names for the three
kinds found by name (`tubempc.registry.Registry`: register / make / names / summary, the same
errors for the three): `register_controller` / `make_controller`, `register_plant` /
`make_plant`, `register_scenario` / `get_scenario`; the controller protocol (`Controller`,
`Observation`, `Command`, `Diagnostics`), `VehicleParams` and `nominal_model`.

The names load on first use, so that `import tubempc` (and the `tubempc` command, which sets
its thread count before any numerical library loads) starts at once."""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

from tubempc._version import __version__

if TYPE_CHECKING:
    from tubempc.control import (
        Command,
        Controller,
        Diagnostics,
        Observation,
        make_controller,
        register_controller,
    )
    from tubempc.sim.closed_loop import SimResult, simulate
    from tubempc.sim.plants import make_plant, register_plant
    from tubempc.sim.run import run
    from tubempc.sim.scenarios import Scenario, get_scenario, register_scenario
    from tubempc.vehicle import VehicleParams, nominal_model

_LAZY = {
    **dict.fromkeys(("Command", "Controller", "Diagnostics", "Observation", "make_controller",
                     "register_controller"), "tubempc.control"),
    **dict.fromkeys(("SimResult", "simulate"), "tubempc.sim.closed_loop"),
    **dict.fromkeys(("make_plant", "register_plant"), "tubempc.sim.plants"),
    "run": "tubempc.sim.run",
    **dict.fromkeys(("Scenario", "get_scenario", "register_scenario"), "tubempc.sim.scenarios"),
    **dict.fromkeys(("VehicleParams", "nominal_model"), "tubempc.vehicle"),
}

__all__ = [
    "Command", "Controller", "Diagnostics", "Observation", "Scenario", "SimResult",
    "VehicleParams", "__version__", "get_scenario", "make_controller", "make_plant",
    "nominal_model", "register_controller", "register_plant", "register_scenario", "run",
    "simulate",
]


def __getattr__(name: str) -> object:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'tubempc' has no attribute {name!r}")
