"""Vehicle: parameters (Table I), the nominal linear model (Eq. 1-5), the nonlinear plant.

The names below load on first use, so that a module needing only `vehicle.params` (a scenario
listing) does not load the compiled plant and the linear algebra."""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from tubempc.vehicle.nominal import (
        NominalModel,
        NominalSettings,
        TrackingState,
        nominal_model,
    )
    from tubempc.vehicle.params import GRAVITY, VehicleParams, check_mu
    from tubempc.vehicle.plant import Plant, PlantState, PlantStep, initial_plant_state
    from tubempc.vehicle.speed_pid import SpeedPID, SpeedPIDState, speed_pid_step

_LAZY = {
    **dict.fromkeys(("NominalModel", "NominalSettings", "TrackingState", "nominal_model"),
                    "tubempc.vehicle.nominal"),
    **dict.fromkeys(("GRAVITY", "VehicleParams", "check_mu"), "tubempc.vehicle.params"),
    **dict.fromkeys(("Plant", "PlantState", "PlantStep", "initial_plant_state"),
                    "tubempc.vehicle.plant"),
    **dict.fromkeys(("SpeedPID", "SpeedPIDState", "speed_pid_step"),
                    "tubempc.vehicle.speed_pid"),
}

__all__ = [
    "GRAVITY", "NominalModel", "NominalSettings", "Plant", "PlantState", "PlantStep", "SpeedPID",
    "SpeedPIDState",
    "TrackingState", "VehicleParams", "check_mu", "initial_plant_state", "nominal_model",
    "speed_pid_step",
]


def __getattr__(name: str) -> object:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'tubempc.vehicle' has no attribute {name!r}")
