"""Names and sizes of the residual model's input xi (Eq. 7) and target w (Eq. 6).

Two feature sets (`TrainingConfig.features`, recorded in the model file):
- `paper`: Eq. (7), the tracking state, the commanded road-wheel angle, v_x and mu (7 columns);
- `mismatch` (beyond the paper, docs/method.md): `paper` plus the inputs that explain most of the
  one-step residual on our plant: the actual road-wheel angle (the 50-ms actuator lags the
  command) and the preview point's curvature now and one step ahead (10 columns). Along the
  horizon the actual angle is propagated through the actuator model from the measured one
  (`learning.residual`), the curvatures come from the preview.
"""

from __future__ import annotations

from enum import IntEnum

from tubempc.errors import require
from tubempc.vehicle.nominal import N_X, TrackingState


class Feature(IntEnum):
    """Column indices of the feature vector xi, Eq. (7); the first four are the state x; the
    last three only in the `mismatch` set."""

    E_Y = 0  # [m] lateral error of the preview point, e_y,p
    E_PHI = 1  # [rad] heading error at the preview point, e_phi,p
    V_Y = 2  # [m/s] lateral velocity of the CG
    R = 3  # [rad/s] yaw rate
    DELTA_F = 4  # [rad] front road-wheel angle (commanded)
    V_X = 5  # [m/s] longitudinal speed
    MU = 6  # [-] road friction coefficient
    DELTA_ACTUAL = 7  # [rad] actual road-wheel angle at the step's start (`mismatch`)
    RHO = 8  # [1/m] curvature at the preview point (`mismatch`)
    RHO_NEXT = 9  # [1/m] curvature at the next step's preview point (`mismatch`)


FEATURE_SETS: dict[str, tuple[str, ...]] = {
    "paper": tuple(f.name.lower() for f in Feature if f <= Feature.MU),
    "mismatch": tuple(f.name.lower() for f in Feature),
}
N_FEATURES = len(FEATURE_SETS["paper"])  # 7, input dimension of Table II
N_RESIDUAL = N_X  # 4, residual dimension (Table II): w has the components of the state x
FEATURE_NAMES: tuple[str, ...] = FEATURE_SETS["paper"]
RESIDUAL_NAMES: tuple[str, ...] = tuple(s.name.lower() for s in TrackingState)


def check_feature_set(name: object) -> str:
    """Validate a feature-set name (`FEATURE_SETS`)."""
    require(isinstance(name, str) and name in FEATURE_SETS, "features",
            f"must be one of {', '.join(FEATURE_SETS)}, got {name!r}")
    return str(name)


def n_features(feature_set: str) -> int:
    """Number of columns of xi in `feature_set`."""
    return len(FEATURE_SETS[check_feature_set(feature_set)])
