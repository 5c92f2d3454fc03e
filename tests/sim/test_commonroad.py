"""CommonRoad's ST drift and multi-body models behind the plant protocol: straight driving,
linear cornering against the single-track closed form, friction scaling of the limit, our
actuator, divergence, input validation, the registry, the MB wheel loads and the step size."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
import vehiclemodels.utils.tire_model as tire_model
from vehiclemodels.vehicle_dynamics_mb import vehicle_dynamics_mb

from tubempc.errors import InvalidInputError
from tubempc.sim.commonroad import (
    CommonRoadMBPlant,
    CommonRoadSTPlant,
    mb_wheel_loads,
)
from tubempc.sim.plants import make_plant
from tubempc.vehicle.params import GRAVITY, VehicleParams

PLANTS = [CommonRoadSTPlant, CommonRoadMBPlant]
TS = 0.05  # [s] control interval


def _drive(plant, steer, n: int, *, mu: float, v: float, stop_on_divergence: bool = True):
    """`n` control intervals of `steer(k)` [rad] from straight rolling at `v`; the reports."""
    reports = [plant.reset(0.0, 0.0, 0.0, v)]
    for k in range(n):
        reports.append(plant.step(steer(k), TS, mu=mu, v_target=v))
        if stop_on_divergence and reports[-1].diverged:
            break
    return reports


@pytest.mark.parametrize("cls", PLANTS)
def test_straight_driving_holds_speed_and_line(cls) -> None:
    """Physical fact: 25 m/s straight ahead for 2 s covers v t = 50 m (tolerance 0.02 m: the PI
    holds v_x within 1e-3 m/s); v_x within 0.1 m/s throughout. Y and psi stay ~0: tolerance
    0.05 m and 2e-3 rad, because their tire set has a slip-induced side force (Magic Formula
    S_Vy,kappa, r_vy1 = -0.028) at the free-rolling slip, measured 1.7 cm and 7e-4 rad."""
    reports = _drive(cls(), lambda k: 0.0, 40, mu=0.85, v=25.0)
    end = reports[-1]
    assert end.diverged == ""
    assert max(abs(r.v_x - 25.0) for r in reports) < 0.1
    assert end.X == pytest.approx(50.0, abs=0.02)
    assert abs(end.Y) < 0.05 and abs(end.psi) < 2e-3
    assert end.delta == 0.0 and not end.actuator_limited


def test_mb_wheel_loads_carry_the_weight_and_match_the_model() -> None:
    """Three checks of the MB wheel loads. (1) Physical fact: at the static equilibrium of reset
    and in steady cornering (vertical equilibrium) they sum to m g (rel. 1e-6 and 1e-3). (2) In
    a left turn (a_y > 0) the outer, right (ISO -y) wheels carry more. (3) Independent check of
    the readout: the F_z that `vehicle_dynamics_mb` itself passes to its tire model (recorded
    by wrapping `tire_model.formula_lateral`) equal `mb_wheel_loads` to 1e-9 relative."""
    plant = CommonRoadMBPlant()
    weight = plant.params.m * GRAVITY
    rest = plant.reset(0.0, 0.0, 0.0, 20.0)
    assert sum(rest.wheel_loads) == pytest.approx(weight, rel=1e-6)
    reports = _drive(plant, lambda k: 0.02, 60, mu=1.0, v=20.0)
    end = reports[-1]
    fl, fr, rl, rr = end.wheel_loads
    assert end.a_y > 2.0 and fr > fl + 500.0 and rr > rl + 500.0
    assert sum(end.wheel_loads) == pytest.approx(weight, rel=1e-3)

    seen: list[float] = []
    original = tire_model.formula_lateral

    def recording(alpha, gamma, F_z, p):
        seen.append(F_z)
        return original(alpha, gamma, F_z, p)

    x = list(plant._x)
    expected = mb_wheel_loads(x, plant.cr_params)
    mp = pytest.MonkeyPatch()
    mp.setattr(tire_model, "formula_lateral", recording)
    try:
        vehicle_dynamics_mb(list(x), [0.0, 0.0], plant.cr_params)
    finally:
        mp.undo()
    their_lf, their_rf, their_lr, their_rr = seen  # their names are mirrored (ISO FR, FL, ...)
    np.testing.assert_allclose([their_rf, their_lf, their_rr, their_lr], expected, rtol=1e-9)


def test_st_small_angle_cornering_matches_the_linear_single_track() -> None:
    """Steady state of delta_cmd = 0.01 rad at 20 m/s on mu 1 (a_y ~ 1.4 m/s^2, 0.15 g).
    Independent check: the linear single-track closed form with the cornering stiffnesses
    computed for this parameter set (their K_y = p_ky1 F_z at the static axle loads, checked
    first against a finite difference of their own `formula_lateral`):
    r = v delta / (L + K_us v^2), K_us = m / L (l_r / |C_f| - l_f / |C_r|) (= 0 here: neutral
    steer) within 1.5 %, and the axle slip angles alpha = F_y / C (F_yf = m v r l_r / L, F_yr =
    m v r l_f / L) within 3 %. Tolerances: at |alpha| ~ 0.007 rad their Magic Formula is 0.7 %
    below its tangent, the rear drive force (combined slip) and the slip-induced side force
    add < 1 %."""
    plant = CommonRoadSTPlant()
    P = plant.params
    C_f, C_r = plant.cornering_stiffness()
    p = plant.cr_params
    L = P.l_f + P.l_r
    for C, load in ((C_f, P.m * GRAVITY * P.l_r / L), (C_r, P.m * GRAVITY * P.l_f / L)):
        h = 1e-6
        slope = (tire_model.formula_lateral(h, 0, load, p.tire)[0]
                 - tire_model.formula_lateral(-h, 0, load, p.tire)[0]) / (2 * h)
        assert slope == pytest.approx(C, rel=1e-6)
    assert C_f == pytest.approx(-1.99e5, rel=0.01) and C_r == pytest.approx(-1.30e5, rel=0.01)

    end = _drive(plant, lambda k: 0.01, 100, mu=1.0, v=20.0)[-1]
    v, r, delta = end.v_x, end.r, end.delta
    assert delta == pytest.approx(0.01, abs=1e-9)
    K_us = P.m / L * (P.l_r / abs(C_f) - P.l_f / abs(C_r))
    assert r == pytest.approx(v * delta / (L + K_us * v**2), rel=0.015)
    alpha_f = (end.v_y + P.l_f * r) / v - delta
    alpha_r = (end.v_y - P.l_r * r) / v
    assert alpha_f == pytest.approx(P.m * v * r * P.l_r / L / C_f, rel=0.03)
    assert alpha_r == pytest.approx(P.m * v * r * P.l_f / L / C_r, rel=0.03)
    assert end.a_y == pytest.approx(r * v, rel=1e-3)  # steady: dv_y/dt = 0


def test_mb_small_angle_cornering_is_close_to_the_st_model() -> None:
    """The MB plant at the same small steer: yaw rate within 3 % of the ST closed form
    v delta / L (measured +0.8 %: its camber and per-wheel loads, absent from the ST model)."""
    plant = CommonRoadMBPlant()
    end = _drive(plant, lambda k: 0.01, 100, mu=1.0, v=20.0)[-1]
    L = plant.params.l_f + plant.params.l_r
    assert end.r == pytest.approx(end.v_x * end.delta / L, rel=0.03)


def _ramp_limit(mu: float, v: float = 20.0, rate: float = 0.01) -> tuple[float, float]:
    """Largest lateral acceleration [m/s^2] (0.5-s moving average) on a ramp steer of `rate`
    [rad/s] at `v`, stopped 3 % past the peak; and the largest |acceleration input|."""
    plant = CommonRoadSTPlant()
    plant.reset(0.0, 0.0, 0.0, v)
    a_y, accel = [], 0.0
    for k in range(2000):
        rep = plant.step(rate * TS * (k + 1), TS, mu=mu, v_target=v)
        assert rep.diverged == ""
        a_y.append(rep.a_y)
        accel = max(accel, abs(rep.longitudinal_input))
        smooth = np.convolve(a_y, np.ones(10) / 10, mode="valid")
        if len(smooth) > 20 and smooth[-1] < 0.97 * smooth.max():
            return float(smooth.max()), accel
    raise AssertionError("no peak of a_y on the ramp")


@pytest.mark.slow
def test_friction_scales_the_steady_limit(record_property) -> None:
    """Quasi-steady ramp steer (0.01 rad/s at 20 m/s; 0.005 rad/s gives the same peaks to
    1e-3). The largest a_y at mu 0.3 over that at mu 1.0 equals 0.3 within 10 %: measured
    +5 %, because at the higher mu the limit needs a larger steering angle (delta ~ L mu g /
    v^2), whose drag the rear drive force must overcome, and combined slip takes that from the
    lateral grip. Also: their acceleration constraint (84.2 / v m/s^2) never clips the speed
    loop (largest input < half of it). Prints and records a_y / (mu g) at mu 0.3, 0.85, 1.0."""
    limits = {}
    for mu in (0.3, 0.85, 1.0):
        a_max, accel = _ramp_limit(mu)
        assert accel < 0.5 * 11.5 * 7.319 / 20.0
        limits[mu] = a_max / (mu * GRAVITY)
        record_property(f"st_limit_ay_over_mu_g_{mu}", round(limits[mu], 4))
    print("commonroad-std steady limit a_y/(mu g):",
          {mu: round(v, 3) for mu, v in limits.items()})
    ratio = limits[0.3] * 0.3 / limits[1.0]
    assert ratio == pytest.approx(0.3, rel=0.10)
    for value in limits.values():
        assert 0.9 < value < 1.1  # their peak coefficient p_dy1 = 1.049 at MU_REF = 1


@pytest.mark.parametrize("cls", PLANTS)
def test_actuator_lag_and_rate_limit(cls) -> None:
    """A 0.1 rad step: the initial rate (0.1 / tau = 2 rad/s) exceeds the 0.6 rad/s limit, so
    delta = rate_max t until t1 = (0.1 - tau rate_max) / rate_max = 0.117 s, then the
    first-order lag delta = 0.1 - tau rate_max exp(-(t - t1) / tau) (closed form; tolerance
    1e-6 rad: RK4 is exact on the ramp and ~1e-8 on the exponential). `actuator_limited` while
    the rate limit acts at the start of an RK4 step (intervals 1-3), not after. An angle
    command beyond delta_max: the angle stops at delta_max and the limit is reported."""
    P = VehicleParams()
    tau, rate_max = P.steer_tau, P.delta_rate_max
    t1 = (0.1 - tau * rate_max) / rate_max
    reports = _drive(cls(), lambda k: 0.1, 6, mu=1.0, v=20.0)
    for k, rep in enumerate(reports[1:], start=1):
        t = k * TS
        expected = rate_max * t if t <= t1 else 0.1 - tau * rate_max * math.exp(-(t - t1) / tau)
        assert rep.delta == pytest.approx(expected, abs=1e-6)
        assert rep.actuator_limited == (k <= 3)
    reports = _drive(cls(), lambda k: 0.8, 40, mu=0.3, v=15.0)
    assert reports[-1].diverged == "" and all(r.actuator_limited for r in reports[1:])
    assert max(r.delta for r in reports) <= P.delta_max
    assert reports[-1].delta == pytest.approx(P.delta_max, abs=1e-9)


@pytest.mark.parametrize("cls", PLANTS)
def test_violent_steering_on_ice_spins_out(cls) -> None:
    """A slalom of +-0.3 rad commands, reversed every 0.75 s, at 35 m/s on mu 0.3 (the rate
    limit makes it a +-0.23 rad triangle, ~20x the angle the grip can use): the rear lets go
    on a reversal and the car spins (body sideslip beyond 30 deg, measured after ~3.5 s) within
    6 s; the report says so. (A constant 0.3 rad only makes these cars plough: the front
    saturates first.)"""
    reports = _drive(cls(), lambda k: 0.3 if (k // 15) % 2 == 0 else -0.3, 120, mu=0.3,
                     v=35.0)
    assert "spin-out" in reports[-1].diverged
    assert len(reports) < 121


def test_mb_reports_wheel_lift_off_before_it_rolls_over() -> None:
    """Violent steering on mu 1 at 30 m/s: the inner wheels of the MB model lift (negative
    vertical tire force, where their tire formula reverses its force) and the plant stops."""
    reports = _drive(CommonRoadMBPlant(), lambda k: 0.1, 60, mu=1.0, v=30.0)
    end = reports[-1]
    assert "wheel lift-off" in end.diverged or "roll-over" in end.diverged
    assert all(math.isfinite(r.a_y) for r in reports)


@pytest.mark.parametrize("cls", PLANTS)
def test_non_finite_state_gives_a_nan_report(cls) -> None:
    """A state CommonRoad's rhs cannot evaluate (infinite yaw angle: math domain error) ends
    in a report of NaNs saying why, not in an exception; later steps say the same."""
    plant = cls()
    plant.reset(0.0, 0.0, 0.0, 20.0)
    plant._x[4] = math.inf
    for _ in range(2):
        rep = plant.step(0.0, TS, mu=1.0, v_target=20.0)
        assert "non-finite" in rep.diverged and math.isnan(rep.X) and math.isnan(rep.a_y)


@pytest.mark.parametrize("cls", PLANTS)
def test_bad_inputs_are_refused(cls) -> None:
    plant = cls()
    plant.reset(0.0, 0.0, 0.0, 20.0)
    with pytest.raises(InvalidInputError, match="dt: must be a multiple"):
        plant.step(0.0, 0.0505, mu=1.0, v_target=20.0)
    for bad in (math.nan, math.inf):
        with pytest.raises(InvalidInputError, match="delta_cmd"):
            plant.step(bad, TS, mu=1.0, v_target=20.0)
    for mu in (0.0, -0.5, 2.0, math.nan):
        with pytest.raises(InvalidInputError, match="mu"):
            plant.step(0.0, TS, mu=mu, v_target=20.0)
    for v in (0.0, -5.0, math.nan):
        with pytest.raises(InvalidInputError, match="v_x"):
            plant.reset(0.0, 0.0, 0.0, v)
    with pytest.raises(InvalidInputError, match="dt_int"):
        cls(dt_int=2e-3)


def test_both_plants_through_the_registry() -> None:
    """Built by name; `params` is the VehicleParams passed (what files fingerprint), and its
    Table I mass, geometry and yaw inertia reach CommonRoad's parameter set."""
    for name, cls in (("commonroad-std", CommonRoadSTPlant), ("commonroad-mb", CommonRoadMBPlant)):
        plant = make_plant(name)
        assert isinstance(plant, cls) and plant.name == name
        assert plant.params == VehicleParams()
        heavy = VehicleParams(m=1800.0, l_f=1.2, I_z=2600.0)
        plant = make_plant(name, heavy, dt_int=5e-4)
        assert plant.params is heavy and plant.dt_int == 5e-4
        p = plant.cr_params
        assert (p.m, p.a, p.b, p.I_z) == (1800.0, 1.2, heavy.l_r, 2600.0)
        assert p.m_s + p.m_uf + p.m_ur == pytest.approx(1800.0, rel=1e-12)
        assert p.steering.v_max >= 2 * heavy.delta_rate_max
        rep = plant.reset(0.0, 0.0, 0.0, 20.0)
        assert rep.diverged == ""


def test_st_ten_second_drive_is_fast() -> None:
    """The brief's budget: 200 control intervals (10 s) on the ST plant in under 5 s wall
    (measured ~0.45 s)."""
    plant = CommonRoadSTPlant()
    start = time.perf_counter()
    _drive(plant, lambda k: 0.02 * math.sin(2 * math.pi * 0.5 * k * TS), 200, mu=0.85, v=25.0)
    assert time.perf_counter() - start < 5.0


@pytest.mark.slow
@pytest.mark.parametrize("cls, pos_tol, r_tol", [(CommonRoadSTPlant, 1e-7, 1e-8),
                                                 (CommonRoadMBPlant, 3e-3, 3e-4)])
def test_default_step_agrees_with_a_four_times_finer_one(cls, pos_tol, r_tol) -> None:
    """dt_int = 1 ms against 0.25 ms over a 3-s sine steer to ~0.7 g at 25 m/s. ST: RK4's
    h^4 error, measured < 1e-9 m. MB: measured < 1 mm and 1e-4 rad/s; it converges only to
    first order because their Magic Formula shifts switch with sign(camber) and the camber
    sits at ~1e-17 rad in straight driving. Tolerances: ~3-100x the measured."""
    def trajectory(dt_int: float) -> np.ndarray:
        reports = _drive(cls(dt_int=dt_int),
                         lambda k: 0.04 * math.sin(2 * math.pi * 0.5 * k * TS), 60, mu=1.0,
                         v=25.0)
        assert reports[-1].diverged == ""
        return np.array([(r.X, r.Y, r.r) for r in reports])

    fine, default = trajectory(2.5e-4), trajectory(1e-3)
    assert np.abs(default[:, :2] - fine[:, :2]).max() < pos_tol
    assert np.abs(default[:, 2] - fine[:, 2]).max() < r_tol
