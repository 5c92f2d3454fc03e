"""Simulation: scenarios (a registry), the plants (`sim.plants`), the closed loop, metrics and
logs.

The public names here are the scenario registry's (`SCENARIOS`, `tubempc.registry.Registry`)
under the names the package calls its methods by: `register_scenario`, `get_scenario`, and
`scenarios(...)` (the registered ones, filtered), with `Scenario` and the evaluation ids. The
rest is imported from its module (`sim.plants`, `sim.closed_loop`, ...; `tubempc` gathers what
a script needs).
"""

from tubempc.sim.scenarios import (
    EVALUATION_SCENARIOS,
    SCENARIOS,
    Scenario,
    get_scenario,
    register_scenario,
    scenarios,
)

__all__ = ["EVALUATION_SCENARIOS", "SCENARIOS", "Scenario", "get_scenario", "register_scenario",
           "scenarios"]
