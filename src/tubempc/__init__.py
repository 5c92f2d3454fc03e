"""tubempc: learning-augmented tube model predictive control for road vehicles.

The names below load on first use, so that `import tubempc` (and the `tubempc` command, which
sets its thread count before any numerical library loads) starts at once."""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

from tubempc._version import __version__

if TYPE_CHECKING:
    from tubempc.sim.run import run
    from tubempc.vehicle import VehicleParams, nominal_model

_LAZY = {"run": "tubempc.sim.run", "VehicleParams": "tubempc.vehicle",
         "nominal_model": "tubempc.vehicle"}

__all__ = ["VehicleParams", "__version__", "nominal_model", "run"]


def __getattr__(name: str) -> object:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'tubempc' has no attribute {name!r}")
