"""tubempc: learning-augmented tube model predictive control for road vehicles."""

from importlib.metadata import PackageNotFoundError, version

from tubempc.sim.run import run
from tubempc.vehicle import VehicleParams, nominal_model

try:
    __version__ = version("tubempc")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+unknown"

__all__ = ["VehicleParams", "__version__", "nominal_model", "run"]
