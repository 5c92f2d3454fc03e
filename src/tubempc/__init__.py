"""tubempc: learning-augmented tube model predictive control for road vehicles."""

from tubempc._version import __version__
from tubempc.sim.run import run
from tubempc.vehicle import VehicleParams, nominal_model

__all__ = ["VehicleParams", "__version__", "nominal_model", "run"]
