"""Names and sizes of the residual model's input xi (Eq. 7) and target w (Eq. 6)."""

from __future__ import annotations

from enum import IntEnum

from tubempc.vehicle.nominal import N_X, TrackingState


class Feature(IntEnum):
    """Column indices of the feature vector xi, Eq. (7); the first four are the state x."""

    E_Y = 0  # [m] lateral error of the preview point, e_y,p
    E_PHI = 1  # [rad] heading error at the preview point, e_phi,p
    V_Y = 2  # [m/s] lateral velocity of the CG
    R = 3  # [rad/s] yaw rate
    DELTA_F = 4  # [rad] front road-wheel angle
    V_X = 5  # [m/s] longitudinal speed
    MU = 6  # [-] road friction coefficient


N_FEATURES = len(Feature)  # 7, input dimension (Table II)
N_RESIDUAL = N_X  # 4, residual dimension (Table II): w has the components of the state x
FEATURE_NAMES: tuple[str, ...] = tuple(f.name.lower() for f in Feature)
RESIDUAL_NAMES: tuple[str, ...] = tuple(s.name.lower() for s in TrackingState)
