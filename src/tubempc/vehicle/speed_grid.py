"""The speed grid: per-speed models, QPs and tubes are built and cached at speeds rounded to it."""

from __future__ import annotations

SPEED_GRID = 0.05  # [m/s] the default grid spacing (`MPCConfig.speed_grid`)


def grid_key(v_x: float, grid: float) -> int:
    """Index of the grid speed nearest `v_x` [m/s] on a grid of spacing `grid` [m/s]."""
    return round(v_x / grid)


def grid_speed(v_x: float, grid: float) -> float:
    """`v_x` [m/s] rounded to the grid of spacing `grid` [m/s]: grid_key(v_x, grid) * grid."""
    return grid_key(v_x, grid) * grid
