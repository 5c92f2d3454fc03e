"""What the shipped artefacts were built for, and the warning for a task outside it.

The packaged W_phys and model were measured on the collection envelope (`training.collect.
Envelope`: 30-120 km/h, mu 0.2-1.0; a test keeps the two equal), and the controllers were
tuned inside it. A scenario outside still runs (degradation is worth measuring), but the user
is told that its numbers are an extrapolation.
"""

from __future__ import annotations

from tubempc.sim.scenarios import Scenario

BUILT_FOR_SPEED_KMH = (30.0, 120.0)  # [km/h] reference speeds of the collection envelope
BUILT_FOR_MU = (0.2, 1.0)  # [-] road friction of the collection envelope


def outside_built_for(scenario: Scenario) -> str | None:
    """A one-line warning when `scenario`'s speed or friction lies outside what the shipped
    plant tables, W_phys and model were built for; None inside."""
    (v_lo, v_hi), (mu_lo, mu_hi) = BUILT_FOR_SPEED_KMH, BUILT_FOR_MU
    mus = (scenario.mu, scenario.mu_design)
    if v_lo <= scenario.speed_kmh <= v_hi and all(mu_lo <= m <= mu_hi for m in mus):
        return None
    return (f"warning: {scenario.id} at {scenario.speed_kmh:g} km/h, mu {min(mus):g} lies "
            f"outside what the shipped W_phys, model and tuning were built for ({v_lo:g}-"
            f"{v_hi:g} km/h, mu {mu_lo:g}-{mu_hi:g}): its numbers are an extrapolation")
