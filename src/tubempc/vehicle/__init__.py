"""Vehicle: parameters (Table I), the nominal linear model (Eq. 1-5), the nonlinear plant."""

from tubempc.vehicle.nominal import NominalModel, NominalSettings, TrackingState, nominal_model
from tubempc.vehicle.params import GRAVITY, VehicleParams, check_mu
from tubempc.vehicle.plant import Plant, PlantState, PlantStep, initial_plant_state
from tubempc.vehicle.speed_pid import SpeedPID, SpeedPIDState, speed_pid_step

__all__ = [
    "GRAVITY", "NominalModel", "NominalSettings", "Plant", "PlantState", "PlantStep", "SpeedPID",
    "SpeedPIDState",
    "TrackingState", "VehicleParams", "check_mu", "initial_plant_state", "nominal_model",
    "speed_pid_step",
]
