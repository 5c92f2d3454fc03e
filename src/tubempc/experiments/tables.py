"""What the report's tables share with the ablation's section: the paper's reductions, the
state components' labels, and a cell."""

from __future__ import annotations

PAPER_REDUCTION_PCT = {"dlc-80-0.85": 71.8, "dlc-100-0.3": 51.7}  # Tables III-IV, vs Tube-MPC
COMPONENTS = ("e_y [m]", "e_phi [rad]", "v_y [m/s]", "r [rad/s]")


def cell(value: object, scale: float, paper: float | None) -> str:
    """A table cell: `value` times `scale` (and the paper's in brackets); "-" if none."""
    if not isinstance(value, int | float):
        return "-"
    ours = f"{float(value) * scale:.2f}"
    return ours if paper is None else f"{ours} ({paper * scale:.2f})"
