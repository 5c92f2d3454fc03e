"""The one-call Python API: `tubempc.run(controller, scenario, **overrides)`."""

from __future__ import annotations

from tubempc.control import make_controller
from tubempc.sim.closed_loop import SimResult, simulate
from tubempc.sim.scenarios import get_scenario


def run(controller: str = "std", scenario: str = "dlc-80-0.85", *,
        speed_kmh: float | None = None, mu: float | None = None,
        **controller_options: object) -> SimResult:
    """Simulate a registered controller on a registered scenario.

    `speed_kmh` / `mu` override the scenario (lane changes rescale); other keywords are the
    controller's options (for `std`: the fields of `MPCConfig`). Returns the log and metrics.
    """
    task = get_scenario(scenario).with_overrides(speed_kmh=speed_kmh, mu=mu)
    return simulate(make_controller(controller, **controller_options), task)
