"""Vehicle parameters: Table I of the paper plus what the nonlinear plant needs.

Sign convention (the paper's): cornering stiffnesses are negative, lateral tire force
F_y = C * alpha with alpha = (v_y + l r) / v_x - delta (ISO axes: x forward, y left, z up).
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Mapping
from dataclasses import astuple, dataclass, fields, replace

import numpy as np

from tubempc.errors import InvalidInputError, plain, require

GRAVITY = 9.81  # [m/s^2]
MU_MAX = 1.5  # [-] largest road friction coefficient accepted


@dataclass(frozen=True)
class VehicleParams:
    """A mid-size sedan. Table I values are defaults; the rest is documented per field."""

    # --- Table I of the paper ---
    m: float = 1530.0  # [kg] mass, Table I
    l_f: float = 1.10  # [m] CG to front axle, Table I
    l_r: float = 1.68  # [m] CG to rear axle, Table I
    I_z: float = 2315.3  # [kg m^2] yaw inertia, Table I
    C_f: float = -5.0e4  # [N/rad] front axle cornering stiffness (negative), Table I
    C_r: float = -5.0e4  # [N/rad] rear axle cornering stiffness (negative), Table I
    # --- geometry and mass distribution (typical mid-size sedan, cf. CommonRoad vehicle 2) ---
    track_f: float = 1.55  # [m] front track width
    track_r: float = 1.55  # [m] rear track width
    h_cg: float = 0.55  # [m] CG height above ground
    roll_stiffness_front: float = 0.60  # [-] front share of total roll stiffness (understeer)
    load_transfer_tau: float = 0.05  # [s] first-order lag of load transfer (roll/pitch dynamics)
    # --- wheels and driveline ---
    wheel_radius: float = 0.31  # [m] rolling radius of a 205/55 R16 tire
    wheel_inertia: float = 1.2  # [kg m^2] per wheel, incl. brake disc and driveline share
    drive_split_front: float = 1.0  # [-] front share of the drive torque (front-wheel drive)
    brake_split_front: float = 0.7  # [-] front share of the brake torque (typical brake balance)
    drive_torque_max: float = 2000.0  # [N m] total drive torque at the wheels (~140 kW at 80 km/h)
    brake_torque_max: float = 6000.0  # [N m] total brake torque at the wheels (~1.2 g)
    # --- Magic Formula tire, per wheel (Pacejka, Tire and Vehicle Dynamics, 3rd ed., ch. 4) ---
    # Lateral: F_y0 = -D sin(C atan(B a - E (B a - atan(B a)))), D = mu_y(Fz) Fz, and
    # B = K_y(Fz) / (C D), so that B C D = K_y(Fz) whatever mu is (friction scales the peak only).
    mf_C_y: float = 1.45  # [-] lateral shape factor (PAC2002 car: 1.35); slide/peak 0.76
    mf_E_y: float = -1.0  # [-] lateral curvature factor (< 0: peak at ~2x the linear intercept)
    mf_p_Ky2: float = 2.0  # [-] load (x Fz0) of peak stiffness: K_y ~ sin(2 atan(Fz/(p Fz0)))
    mf_p_Dy2: float = -0.10  # [-] friction load sensitivity: mu_y = mu (1 + p (Fz/Fz0 - 1))
    mf_C_x: float = 1.65  # [-] longitudinal shape factor (PAC2002: 1.64)
    mf_E_x: float = 0.0  # [-] longitudinal curvature factor
    mf_Kx_per_Fz: float = 20.0  # [1] longitudinal slip stiffness per unit load (PAC2002: ~22)
    mf_p_Dx2: float = -0.05  # [-] longitudinal friction load sensitivity
    mf_B_x_alpha: float = 8.0  # [1/rad] combined slip: G_x = cos(atan(B_x_alpha alpha))
    mf_B_y_kappa: float = 8.0  # [-] combined slip: G_y = cos(atan(B_y_kappa kappa))
    # --- steering actuator (road-wheel angle) ---
    delta_max: float = 0.50  # [rad] road-wheel angle limit (~29 deg)
    delta_rate_max: float = 0.60  # [rad/s] road-wheel rate limit (540 deg/s hand wheel / 16:1)
    steer_tau: float = 0.05  # [s] first-order actuator time constant (EPS bandwidth ~3 Hz)
    # --- resistances ---
    rho_air: float = 1.225  # [kg/m^3] air density at sea level, 15 C
    cd_area: float = 0.66  # [m^2] drag coefficient x frontal area (0.30 x 2.2 m^2)
    rolling_resistance: float = 0.012  # [-] rolling resistance, passenger tire on asphalt

    def __post_init__(self) -> None:
        for f in fields(self):
            value = plain(getattr(self, f.name))  # a NumPy number is stored as a Python one
            object.__setattr__(self, f.name, value)
            require(isinstance(value, int | float) and not isinstance(value, bool)
                    and math.isfinite(value), f.name,
                    f"must be a finite number, got {value!r}")
        positive = ("m", "l_f", "l_r", "I_z", "track_f", "track_r", "h_cg", "load_transfer_tau",
                    "wheel_radius", "wheel_inertia", "drive_torque_max",
                    "brake_torque_max", "mf_C_y", "mf_p_Ky2",
                    "mf_C_x", "mf_Kx_per_Fz", "mf_B_x_alpha", "mf_B_y_kappa", "delta_max",
                    "delta_rate_max", "steer_tau", "rho_air")
        for name in positive:
            require(getattr(self, name) > 0, name, f"must be positive, got {getattr(self, name)}")
        for name in ("C_f", "C_r"):
            require(getattr(self, name) < 0, name,
                    f"cornering stiffness must be negative (paper's sign), "
                    f"got {getattr(self, name)}")
        for name in ("roll_stiffness_front", "drive_split_front", "brake_split_front"):
            require(0.0 <= getattr(self, name) <= 1.0, name, "must lie in [0, 1]")
        for name in ("mf_E_y", "mf_E_x"):
            require(getattr(self, name) < 1.0, name, "Magic Formula curvature factor must be < 1")
        require(self.mf_C_y < 2.0, "mf_C_y", "lateral shape factor must be < 2")
        require(self.mf_C_x < 2.0, "mf_C_x", "longitudinal shape factor must be < 2")
        require(-1.0 < self.mf_p_Dy2 <= 0.0, "mf_p_Dy2", "must lie in (-1, 0]")
        require(-1.0 < self.mf_p_Dx2 <= 0.0, "mf_p_Dx2", "must lie in (-1, 0]")
        require(self.cd_area >= 0, "cd_area", "must be non-negative")
        require(self.rolling_resistance >= 0, "rolling_resistance", "must be non-negative")

    @property
    def wheelbase(self) -> float:
        """l_f + l_r [m]."""
        return self.l_f + self.l_r

    def static_wheel_loads(self) -> tuple[float, float]:
        """Static vertical load of one front and one rear wheel [N]."""
        w = self.m * GRAVITY / self.wheelbase
        return 0.5 * w * self.l_r, 0.5 * w * self.l_f

    def as_tuple(self) -> tuple[float, ...]:
        """All fields in declaration order (for hashing and for the compiled plant)."""
        return astuple(self)

    def with_overrides(self, overrides: Mapping[str, float]) -> VehicleParams:
        """These parameters with some fields replaced (`--plant-param mass=1836`: `m` or its
        alias `mass`); unknown names are refused by name, values validated as usual."""
        require(isinstance(overrides, Mapping), "plant_params",
                f"must map parameter names to numbers, got {overrides!r}")
        known = {f.name for f in fields(self)}
        changes: dict[str, float] = {}
        for key, value in overrides.items():
            name = PARAM_ALIASES.get(key, key)
            require(name in known, key, f"not a vehicle parameter; known: "
                    f"{', '.join(sorted(known | set(PARAM_ALIASES)))}")
            value = plain(value)
            require(isinstance(value, int | float) and not isinstance(value, bool), key,
                    f"must be a number, got {value!r}")
            changes[name] = float(value)
        try:
            return replace(self, **changes)
        except InvalidInputError as exc:  # name the key as given: "mass", not "m"
            field, _, rest = str(exc).partition(": ")
            given = next((k for k in overrides if PARAM_ALIASES.get(k, k) == field), field)
            raise InvalidInputError(f"{given}: {rest}") from None

    def fingerprint(self) -> str:
        """SHA-256 (hex) of the field values as little-endian float64 (so 1530 and 1530.0 agree):
        artefacts record it and refuse other parameters."""
        return hashlib.sha256(np.asarray(self.as_tuple(), dtype="<f8").tobytes()).hexdigest()


PARAM_ALIASES = {"mass": "m", "inertia": "I_z"}  # readable names accepted by `with_overrides`


def check_mu(mu: float, name: str = "mu") -> float:
    """Validate a road friction coefficient in (0, 1.5] (a NumPy number too)."""
    mu = plain(mu)
    require(isinstance(mu, int | float) and math.isfinite(mu) and 0.0 < mu <= MU_MAX, name,
            f"road friction must lie in (0, {MU_MAX}], got {mu!r}")
    return float(mu)


def check_positive(value: float, name: str) -> float:
    """Validate a finite, strictly positive scalar (a sample time, a speed, a length; a NumPy
    number too)."""
    value = plain(value)
    require(isinstance(value, int | float) and not isinstance(value, bool)
            and math.isfinite(value) and value > 0, name,
            f"must be a finite positive number, got {value!r}")
    return float(value)
