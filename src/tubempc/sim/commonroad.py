"""CommonRoad's published vehicle models as plants: `commonroad-std` and `commonroad-mb`.

Both call the right-hand sides of `commonroad-vehicle-models` (import name `vehiclemodels`)
unchanged: `vehicle_dynamics_std` (single-track drift model, 9 states: Pacejka tires with
combined slip, one spinning wheel per axle) and `vehicle_dynamics_mb` (multi-body model,
29 states: sprung mass with roll and pitch, unsprung axles, four wheels). In front of them sits
our steering actuator (as `vehicle.plant.plant_rhs`: target = clip(delta_cmd, +-delta_max),
rate = clip((target - delta) / steer_tau, +-delta_rate_max), fed to CommonRoad as the steering
velocity u1), and a PI speed loop on v_x gives their acceleration input u2 once per control
interval. Fixed-step RK4 at `dt_int` = 1 ms, against 0.25 ms over 6-s sine steers at 25 m/s up
to 0.7 g (mu 1) and to the limit (mu 0.3): ST position < 1e-9 m, yaw rate < 1e-10 rad/s; MB
position < 1 mm, yaw rate < 1e-4 rad/s, a_y < 1e-3 m/s^2 (only first-order convergence: their
Magic Formula shifts switch with sign(camber), and the MB camber sits at ~1e-17 rad when
driving straight). 1 ms also keeps RK4 stable on the wheel-spin mode (|lambda| ~ 14000 / v
1/s on the ST model, ~470 1/s on the MB model at 15 m/s): stable above ~5 m/s (2 ms: only
above ~10 m/s). A 10-s drive costs ~0.45 s (ST) and ~1.0 s (MB) of wall time.

Parameters: CommonRoad vehicle 2 (BMW 320i, `parameters_vehicle2`) and its tire set (ADAMS
handbook, `parameters_tire.yaml`, kept) with Table I's m, l_f, l_r, I_z (`VehicleParams`) in
its m, a, b, I_z. The MB model keeps the preset's unsprung masses (63.8 kg per axle), so its
sprung mass is m - 127.6 kg = 1402.4 kg; its spring, damper, anti-roll and compliant-joint
rates and the sprung roll and pitch inertias are scaled by m_s / m_s,preset = 1.452, so the
heavier car rides and rolls like the preset BMW (same roll angle per g, about the same
natural frequencies).
Their steering-velocity limits (+-0.4 rad/s) would bind inside our 0.6 rad/s: both steering
constraints are widened to twice ours (+-1.2 rad/s; the angle limit stays +-1.066 rad > our
0.5). Their acceleration limit (a_max v_switch / v = 84.2 / v m/s^2 above 7.3 m/s, 2.4 m/s^2
at 35 m/s) is applied to the PI output itself (their `acceleration_constraints`), so what
`longitudinal_input` reports is what they use; holding speed through a ramp steer up to and
past the limit needs < 1.5 m/s^2 (15 to 35 m/s), so it does not clip in normal driving.

What differs from Table I (and from `VehicleParams`, which the two-track plant follows):
- Cornering stiffness: their K_y = p_ky1 F_z (p_ky1 = -21.92 per unit load, the linear part
  of their Magic Formula, independent of mu). ST, static axle loads 9071 / 5939 N:
  C_f = -1.99e5 N/rad, C_r = -1.30e5 N/rad (Table I: -5.0e4 both; 4.0x and 2.6x). Stiffness
  proportional to the axle load makes the linear ST car neutral-steer (l_r / C_f = l_f / C_r:
  K_us = 0; Table I: 6.4e-3 rad/(m/s^2) understeer). `axle_cornering_stiffness` computes them.
- Tire peaks: p_dy1 = 1.049 (lateral), p_dx1 = 1.174 (longitudinal) at mu = MU_REF = 1 (the
  package names no road friction for them), no load sensitivity of the friction (ours: p_Dy2
  = -0.10). Measured steady limit of the ST plant (slow ramp steer at 20 m/s): a_y / (mu g) =
  0.996 at mu 1.0, 1.009 at mu 0.85, 1.046 at mu 0.3 (the tests; at higher mu the limit needs
  more steering, whose drag the rear drive force takes from the rear's lateral grip).
- A slip-induced side force of their tire set (S_Vy,kappa, r_vy1 = -0.028) at the free-rolling
  slip: with zero steering the car drifts 1.7 cm to the right over 50 m.
- Rear-wheel drive (their T_se = 0; ours front), brake split 0.66 front (ours 0.7), wheel radius
  0.344 m (ours 0.31), wheel inertia 1.7 kg m^2 (ST: one wheel per axle), sprung CG height
  h_s = 0.614 m (ours h_cg 0.55), tracks 1.387 / 1.364 m (ours 1.55), no drag or rolling
  resistance (so the speed loop has no feedforward; a small longitudinal force at zero slip,
  their S_vx shift, which they add inside the sine, acts as a resistance the integral takes).
- MB only: roll about 0.17 rad per g; an inner wheel lifts off near 0.85 g on mu 1 (narrower
  track, higher CG than ours), where their tire formula turns a negative load into a reversed
  force and the model rolls over numerically. The plant reports lift-off (F_z < 0) and roll-over
  (|roll| > ROLL_OVER) as a divergence.

Friction: the road's mu scales the peak-setting tire coefficients by mu / MU_REF (Pacejka's
friction scaling lambda_mu: p_dx1, p_dy1 and the camber-induced vertical shifts p_vy1, p_vy3,
which are proportional to it in MF 2002); the small-slip stiffnesses stay (B = K / (C D)). A
parameter object per mu value is cached. Wheel loads: the MB model's vertical tire forces are
its tire-spring compressions times K_zt (`mb_wheel_loads`, their four formulas read out of the
state); the ST model has axle loads only and reports none.
"""

from __future__ import annotations

import dataclasses
import math
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.optimize import fsolve
from vehiclemodels.init_mb import init_mb
from vehiclemodels.init_std import init_std
from vehiclemodels.parameters_vehicle2 import parameters_vehicle2
from vehiclemodels.utils.acceleration_constraints import acceleration_constraints
from vehiclemodels.vehicle_dynamics_mb import vehicle_dynamics_mb
from vehiclemodels.vehicle_dynamics_std import vehicle_dynamics_std
from vehiclemodels.vehicle_parameters import VehicleParameters

from tubempc.errors import InvalidInputError, NumericalError, require
from tubempc.sim.plants import PlantReport, divergence_reason
from tubempc.vehicle.params import GRAVITY, VehicleParams, check_mu, check_positive

MU_REF = 1.0  # [-] road friction the preset tire set represents
ROLL_OVER = 0.5  # [rad] |roll| of the MB sprung mass beyond this: rolled over
DT_INT = 1e-3  # [s] default RK4 step
_MU_CACHE_SIZE = 256  # friction values whose scaled parameters are kept

# Sprung-mass suspension quantities of the MB model scaled with the sprung mass.
_SPRUNG_SCALED = ("I_Phi_s", "I_y_s", "K_sf", "K_sdf", "K_sr", "K_sdr", "K_tsf", "K_tsr",
                  "K_ras", "K_rad")

Rhs = Callable[[list[float], list[float], VehicleParameters], list[float]]


@dataclass(frozen=True)
class SpeedPI:
    """PI on the speed error e = v_target - v_x; output: CommonRoad's acceleration u2 [m/s^2].

    About the two-track `SpeedPID` gains over m R (1500 N m/(m/s) and 1000 N m/m over
    474 kg m: 3.2 and 2.1), so the same ~0.3 s closed-loop time constant. No feedforward:
    their models have no resistances.
    """

    kp: float = 3.0  # [1/s]
    ki: float = 2.0  # [1/s^2]

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            require(isinstance(v, int | float) and math.isfinite(v) and v >= 0, f.name,
                    f"PI gain must be >= 0, got {v!r}")


def commonroad_parameters(params: VehicleParams) -> VehicleParameters:
    """CommonRoad vehicle 2 with Table I's m, l_f, l_r, I_z, the MB suspension scaled with the
    sprung mass and the steering constraints widened to twice our actuator's (module doc)."""
    base = parameters_vehicle2()
    m_s = params.m - base.m_uf - base.m_ur  # [kg] sprung mass, preset unsprung masses kept
    require(m_s > 0, "m", f"must exceed the unsprung masses ({base.m_uf + base.m_ur:.1f} kg)")
    k = m_s / base.m_s
    steering = dataclasses.replace(
        base.steering, min=min(base.steering.min, -2 * params.delta_max),
        max=max(base.steering.max, 2 * params.delta_max),
        v_min=min(base.steering.v_min, -2 * params.delta_rate_max),
        v_max=max(base.steering.v_max, 2 * params.delta_rate_max))
    return dataclasses.replace(base, m=params.m, m_s=m_s, a=params.l_f, b=params.l_r,
                               I_z=params.I_z, steering=steering,
                               **{n: k * getattr(base, n) for n in _SPRUNG_SCALED})


def friction_scaled(p: VehicleParameters, mu: float) -> VehicleParameters:
    """`p` with the tire's friction coefficients scaled by mu / MU_REF."""
    s = mu / MU_REF
    t = p.tire
    tire = dataclasses.replace(t, p_dx1=s * t.p_dx1, p_dy1=s * t.p_dy1, p_vy1=s * t.p_vy1,
                               p_vy3=s * t.p_vy3)
    return dataclasses.replace(p, tire=tire)


def axle_cornering_stiffness(p: VehicleParameters) -> tuple[float, float]:
    """Small-slip cornering stiffness (C_f, C_r) [N/rad] of the ST model's axles, the paper's
    sign (negative): their K_y = p_ky1 F_z at the static axle loads m g b / L, m g a / L."""
    w = p.m * GRAVITY / (p.a + p.b)
    return p.tire.p_ky1 * w * p.b, p.tire.p_ky1 * w * p.a


def mb_wheel_loads(x: list[float], p: VehicleParameters) -> tuple[float, float, float, float]:
    """Vertical tire forces (FL, FR, RL, RR) [N], ISO sides (left: +y), of the MB state: tire
    compression (unsprung heights and roll, 0-based states 16, 21, 13, 18) times K_zt, as
    `vehicle_dynamics_mb` computes them. Their wheel names are mirrored: their "left" wheels
    sit at -T/2 (their wheel speeds v_x + T r / 2), so their (LF, RF, LR, RR) is our (FR, FL,
    RR, RL)."""
    cf, sf = p.R_w * (math.cos(x[13]) - 1.0), 0.5 * p.T_f * math.sin(x[13])
    cr, sr = p.R_w * (math.cos(x[18]) - 1.0), 0.5 * p.T_r * math.sin(x[18])
    return ((x[16] + cf + sf) * p.K_zt, (x[16] + cf - sf) * p.K_zt,
            (x[21] + cr + sr) * p.K_zt, (x[21] + cr - sr) * p.K_zt)


def _rk4(rhs: Rhs, x: list[float], target: float, accel: float, p: VehicleParameters,
         act: tuple[float, float], h: float, n: int) -> tuple[list[float], int]:
    """`n` RK4 steps of `h` [s]: CommonRoad's rhs with our actuator's steering velocity from
    each stage's angle (target [rad], act = (steer_tau [s], delta_rate_max [rad/s])) and the
    acceleration held; also the count of steps at whose start the rate limit acted. (Their rhs
    clamps negative wheel speeds of the list it is given in place: a projection we keep.)"""
    tau, rate_max = act
    n_limited = 0
    for _ in range(n):
        rate = (target - x[2]) / tau
        if abs(rate) > rate_max:
            n_limited += 1
        k1 = rhs(x, [min(max(rate, -rate_max), rate_max), accel], p)
        x2 = [a + 0.5 * h * b for a, b in zip(x, k1, strict=True)]
        rate = min(max((target - x2[2]) / tau, -rate_max), rate_max)
        k2 = rhs(x2, [rate, accel], p)
        x3 = [a + 0.5 * h * b for a, b in zip(x, k2, strict=True)]
        rate = min(max((target - x3[2]) / tau, -rate_max), rate_max)
        k3 = rhs(x3, [rate, accel], p)
        x4 = [a + h * b for a, b in zip(x, k3, strict=True)]
        rate = min(max((target - x4[2]) / tau, -rate_max), rate_max)
        k4 = rhs(x4, [rate, accel], p)
        x = [a + h / 6.0 * (b + 2.0 * c + 2.0 * d + e)
             for a, b, c, d, e in zip(x, k1, k2, k3, k4, strict=True)]
        if not math.isfinite(sum(x)):
            break
    return x, n_limited


class _CommonRoadPlant(ABC):
    """The shared loop: actuator, PI speed loop, RK4 over CommonRoad's rhs, reports."""

    name: str
    _rhs: Rhs  # CommonRoad's right-hand side f(x, u, p)
    _n_states: int

    def __init__(self, params: VehicleParams | None = None, *, dt_int: float = DT_INT,
                 pi: SpeedPI = SpeedPI()) -> None:
        require(isinstance(dt_int, float) and 0 < dt_int <= 1e-3, "dt_int",
                f"RK4 step must lie in (0, 1 ms] (wheel-spin mode), got {dt_int!r}")
        require(isinstance(pi, SpeedPI), "pi", f"must be a SpeedPI, got {pi!r}")
        self.params = VehicleParams() if params is None else params
        self.dt_int, self.pi = dt_int, pi
        self.cr_params = commonroad_parameters(self.params)
        self._by_mu: dict[float, VehicleParameters] = {}
        self._x: list[float] = [math.nan] * self._n_states
        self._integral = 0.0  # [m] integral of the speed error

    def _p(self, mu: float) -> VehicleParameters:
        """The parameters at friction `mu`, cached."""
        p = self._by_mu.get(mu)
        if p is None:
            if len(self._by_mu) >= _MU_CACHE_SIZE:
                self._by_mu.clear()
            p = self._by_mu[mu] = friction_scaled(self.cr_params, mu)
        return p

    def reset(self, X: float, Y: float, psi: float, v_x: float) -> PlantReport:
        """Straight-line rolling at `v_x` [m/s] from the pose (X, Y [m], psi [rad])."""
        check_positive(v_x, "v_x")
        for value, name in ((X, "X"), (Y, "Y"), (psi, "psi")):
            require(isinstance(value, int | float) and math.isfinite(value), name,
                    f"must be finite, got {value!r}")
        self._x = self._initial_state(float(X), float(Y), float(psi), float(v_x))
        self._integral = 0.0
        return self._report(0.0, 0.0, MU_REF, False)

    def step(self, delta_cmd: float, dt: float, *, mu: float, v_target: float) -> PlantReport:
        """RK4 over `dt` [s] (a multiple of `dt_int`) following `delta_cmd` [rad] on friction
        `mu` with the PI's acceleration (updated once, at the start) holding `v_target`."""
        check_mu(mu)
        check_positive(dt, "dt")
        n = max(1, round(dt / self.dt_int))
        require(abs(n * self.dt_int - dt) < 1e-9, "dt", f"must be a multiple of {self.dt_int}")
        if not (isinstance(delta_cmd, int | float) and math.isfinite(delta_cmd)):
            raise InvalidInputError(f"delta_cmd: must be finite, got {delta_cmd!r}")
        require(isinstance(v_target, int | float) and math.isfinite(v_target), "v_target",
                f"must be finite, got {v_target!r}")
        if not math.isfinite(sum(self._x)):
            return self._diverged("")
        p = self._p(float(mu))
        accel = self._speed_loop(float(v_target), dt, p)
        P = self.params
        target = min(max(float(delta_cmd), -P.delta_max), P.delta_max)
        try:
            x, n_limited = _rk4(self._rhs, self._x, target, accel, p,
                                (P.steer_tau, P.delta_rate_max), self.dt_int, n)
        except (ArithmeticError, ValueError) as exc:  # math domain error, division by zero
            return self._diverged(f" ({self._rhs.__name__}: {exc})")
        self._x = x
        if not math.isfinite(sum(x)):
            return self._diverged("")
        return self._report(target, accel, float(mu), n_limited > 0 or target != delta_cmd)

    def _speed_loop(self, v_target: float, dt: float, p: VehicleParameters) -> float:
        """One PI update [m/s^2], clipped by CommonRoad's own acceleration constraints at the
        current speed; anti-windup by conditional integration as in `speed_pid_step`."""
        error = v_target - self._body()[0]
        integral = self._integral + error * dt
        raw = self.pi.kp * error + self.pi.ki * integral
        accel = acceleration_constraints(self._x[3], raw, p.longitudinal)
        if accel != raw and (raw - accel) * error > 0:
            integral = self._integral
        self._integral = integral
        return float(accel)

    def _report(self, target: float, accel: float, mu: float, limited: bool) -> PlantReport:
        """The report of the current state; a_y from the derivative there (inputs held)."""
        x, P = self._x, self.params
        rate = min(max((target - x[2]) / P.steer_tau, -P.delta_rate_max), P.delta_rate_max)
        try:
            f = self._rhs(list(x), [rate, accel], self._p(mu))
        except (ArithmeticError, ValueError) as exc:
            return self._diverged(f" ({self._rhs.__name__}: {exc})")
        v_x, v_y, r = self._body()
        a_y = self._lateral_acceleration(f)
        reason = divergence_reason(v_x, v_y, r, math.isfinite(a_y)) or self._extra_divergence()
        return PlantReport(x[0], x[1], x[4], v_x, v_y, r, x[2], a_y, limited, accel,
                           self._wheel_loads(), reason)

    def _diverged(self, detail: str) -> PlantReport:
        """Mark the state non-finite; the report of NaNs saying so."""
        self._x = [math.nan] * self._n_states
        return PlantReport(*(math.nan,) * 8,
                           diverged=divergence_reason(0.0, 0.0, 0.0, False) + detail)

    @abstractmethod
    def _initial_state(self, X: float, Y: float, psi: float, v_x: float) -> list[float]:
        """CommonRoad's state for straight-line rolling at `v_x` from the pose."""

    @abstractmethod
    def _body(self) -> tuple[float, float, float]:
        """Body-frame (v_x, v_y [m/s], r [rad/s]) at the CG."""

    @abstractmethod
    def _lateral_acceleration(self, f: list[float]) -> float:
        """Body-frame lateral acceleration of the CG [m/s^2] from the derivative `f`."""

    def _wheel_loads(self) -> tuple[float, float, float, float] | None:
        """Vertical tire forces (FL, FR, RL, RR) [N], None where the model has none."""
        return None

    def _extra_divergence(self) -> str:
        """A model-specific reason the plant cannot go on ("" while it can)."""
        return ""

    def cornering_stiffness(self) -> tuple[float, float]:
        """(C_f, C_r) [N/rad] of this plant's axles at small slip and static loads
        (`axle_cornering_stiffness`; the MB model's four wheels sum to the same values)."""
        return axle_cornering_stiffness(self.cr_params)


class CommonRoadSTPlant(_CommonRoadPlant):
    """CommonRoad's single-track drift model (`vehicle_dynamics_std`) behind our actuator.

    State (theirs): X, Y [m], delta [rad], v [m/s] (CG speed), psi [rad], r [rad/s],
    beta [rad] (CG sideslip), omega_f, omega_r [rad/s] (wheel speeds).
    """

    name = "commonroad-std"
    _rhs = staticmethod(vehicle_dynamics_std)
    _n_states = 9

    def _initial_state(self, X: float, Y: float, psi: float, v_x: float) -> list[float]:
        """Their `init_std`: wheels rolling at v / R_w."""
        return init_std([X, Y, 0.0, v_x, psi, 0.0, 0.0], self.cr_params)

    def _body(self) -> tuple[float, float, float]:
        v, beta = self._x[3], self._x[6]
        return v * math.cos(beta), v * math.sin(beta), self._x[5]

    def _lateral_acceleration(self, f: list[float]) -> float:
        """a_y = dv_y/dt + r v_x with v_y = v sin(beta): v' sin(beta) + v cos(beta)(beta' + r)."""
        v, r, beta = self._x[3], self._x[5], self._x[6]
        return f[3] * math.sin(beta) + v * math.cos(beta) * (f[6] + r)


# MB states solved for at reset (sprung height, pitch, unsprung heights, wheel speeds) and
# the derivatives that vanish there (vertical and pitch accelerations, wheel accelerations).
_MB_SETTLE = [11, 8, 16, 21, 23, 24, 25, 26]
_MB_SETTLE_RHS = [12, 9, 17, 22, 23, 24, 25, 26]


class CommonRoadMBPlant(_CommonRoadPlant):
    """CommonRoad's multi-body model (`vehicle_dynamics_mb`, 29 states) behind our actuator.

    State (theirs, 0-based): 0-1 X, Y; 2 delta; 3 v_x; 4 psi; 5 r; 6-7 roll, roll rate;
    8-9 pitch, pitch rate; 10 v_y; 11-12 z, v_z of the sprung mass; 13-17 and 18-22 roll, roll
    rate, v_y, z, v_z of the front and rear unsprung masses; 23-26 wheel speeds (their LF, RF,
    LR, RR: ISO FR, FL, RR, RL, see `mb_wheel_loads`); 27-28 lateral compliance deflections.
    """

    name = "commonroad-mb"
    _rhs = staticmethod(vehicle_dynamics_mb)
    _n_states = 29

    def _initial_state(self, X: float, Y: float, psi: float, v_x: float) -> list[float]:
        """Their `init_mb`, then heights, pitch and wheel speeds at rest relative to the body
        (their init leaves the car ~2.5 cm above its static equilibrium and bouncing)."""
        p = self.cr_params
        x0 = init_mb([X, Y, 0.0, v_x, psi, 0.0, 0.0], p)

        def residual(z: np.ndarray) -> list[float]:
            x = list(x0)
            for i, value in zip(_MB_SETTLE, z, strict=True):
                x[i] = float(value)
            f = vehicle_dynamics_mb(x, [0.0, 0.0], p)
            return [f[i] for i in _MB_SETTLE_RHS]

        z, _, ok, msg = fsolve(residual, [x0[i] for i in _MB_SETTLE], full_output=True,
                               xtol=1e-12)
        if ok != 1:
            raise NumericalError(f"commonroad-mb: no static equilibrium at v_x {v_x}: {msg}")
        for i, value in zip(_MB_SETTLE, z, strict=True):
            x0[i] = float(value)
        return x0

    def _body(self) -> tuple[float, float, float]:
        return self._x[3], self._x[10], self._x[5]

    def _lateral_acceleration(self, f: list[float]) -> float:
        """Mass-weighted (sprung, front and rear unsprung) dv_y/dt + r v_x: the lateral tire
        forces over m, the acceleration of the whole car's centre of mass."""
        p, x = self.cr_params, self._x
        rv = x[5] * x[3]
        return (p.m_s * (f[10] + rv) + p.m_uf * (f[15] + rv) + p.m_ur * (f[20] + rv)) / (
            p.m_s + p.m_uf + p.m_ur)

    def _wheel_loads(self) -> tuple[float, float, float, float]:
        return mb_wheel_loads(self._x, self.cr_params)

    def _extra_divergence(self) -> str:
        """Roll-over, or a wheel off the ground (their tire model reverses its force there)."""
        roll = self._x[6]
        if abs(roll) > ROLL_OVER:
            return f"roll-over (|roll| {abs(roll):.2f} rad > {ROLL_OVER} rad)"
        loads = self._wheel_loads()
        if min(loads) < 0.0:
            wheel = ("FL", "FR", "RL", "RR")[loads.index(min(loads))]
            return (f"wheel lift-off ({wheel} vertical tire force {min(loads):.0f} N < 0: "
                    f"outside CommonRoad's tire model)")
        return ""
