"""Simulation: scenarios (a registry), the closed loop, metrics and logs."""

from tubempc.sim.scenarios import (
    EVALUATION_SCENARIOS,
    Scenario,
    get_scenario,
    max_lateral_acceleration,
    register,
    scenarios,
)

__all__ = ["EVALUATION_SCENARIOS", "Scenario", "get_scenario", "max_lateral_acceleration",
           "register", "scenarios"]
