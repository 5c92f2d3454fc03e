"""The one-call Python API: `tubempc.run(controller, scenario, **overrides)`."""

from __future__ import annotations

import logging
from collections.abc import Mapping

from tubempc.control import make_controller
from tubempc.sim.closed_loop import SimResult, simulate
from tubempc.sim.envelope import outside_built_for
from tubempc.sim.friction import MuKnowledge, parse_mu_profile
from tubempc.sim.plants import DEFAULT_PLANT, make_plant
from tubempc.sim.scenarios import get_scenario
from tubempc.vehicle.params import VehicleParams

log = logging.getLogger(__name__)


def run(controller: str = "std", scenario: str = "dlc-80-0.85", *,
        speed_kmh: float | None = None, mu: float | None = None,
        severity: float | None = None, plant: str = DEFAULT_PLANT,
        plant_params: Mapping[str, float] | None = None, mu_profile: str | None = None,
        mu_knowledge: MuKnowledge = "oracle", **controller_options: object) -> SimResult:
    """Simulate a registered controller (or `module:factory`) on a registered scenario.

    `speed_kmh` / `mu` / `severity` override the scenario (the path rescales); `plant` names
    the plant
    and `plant_params` overrides its vehicle parameters (Table I otherwise; the controller's
    model keeps its own); `mu_profile` replaces the scenario's friction profile (the
    `--mu-profile` syntax, `sim.friction.parse_mu_profile`) and `mu_knowledge` says what the
    controller is told of mu; other keywords are the controller's options (for `std`: the
    fields of `MPCConfig`). Returns the log and metrics.
    """
    task = get_scenario(scenario).with_overrides(speed_kmh=speed_kmh, mu=mu, severity=severity)
    if mu_profile is not None:
        task = task.with_friction(parse_mu_profile(mu_profile))
    params = None if plant_params is None else VehicleParams().with_overrides(plant_params)
    ctrl, the_plant = make_controller(controller, **controller_options), make_plant(plant, params)
    warning = outside_built_for(task)
    if warning is not None:
        log.warning(warning)
    return simulate(ctrl, task, plant=the_plant, mu_knowledge=mu_knowledge)
