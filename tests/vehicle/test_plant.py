"""Nonlinear plant: physical facts, each against an independent computation."""

import math

import numpy as np
import pytest

from tubempc.errors import NumericalError
from tubempc.vehicle import (
    GRAVITY,
    Plant,
    PlantState,
    SpeedPID,
    SpeedPIDState,
    VehicleParams,
    initial_plant_state,
    speed_pid_step,
)
from tubempc.vehicle.handling import max_steady_lateral_acceleration
from tubempc.vehicle.tire import tire_forces

P = VehicleParams()
PLANT = Plant(P)
TS = 0.05


def _drive(state, v_ref, steer_of_t, mu, seconds):
    """Closed speed loop with a given steering schedule; returns the states and a_y (T, ...)."""
    pid, pid_state, states, a_y = SpeedPID(), SpeedPIDState(), [state], []
    for k in range(round(seconds / TS)):
        torque, pid_state = speed_pid_step(pid, pid_state, v_ref, state[PlantState.V_X], TS, P)
        step = PLANT.step(state, steer_of_t(k * TS), torque, mu, TS)
        state = step.state
        states.append(state)
        a_y.append(step.a_y)
    return np.array(states), np.array(a_y)


def test_zero_steer_on_straight_keeps_lateral_states_zero():
    states, _ = _drive(initial_plant_state(0, 0, 0, 22.2, P), 22.2, lambda t: 0.0, 0.85, 5.0)
    assert np.max(np.abs(states[:, [PlantState.V_Y, PlantState.R, PlantState.Y]])) < 1e-12
    assert np.abs(states[-1, PlantState.X] - 5.0 * 22.2) < 0.5  # 22.2 m/s for 5 s is ~111 m


@pytest.mark.parametrize("mu", [0.3, 0.85])
def test_small_slip_axle_stiffness_equals_table_one(mu):
    # Perturb v_y at zero steer and read the axle forces back from the rigid-body equations:
    # m (v_y' + r v_x) = F_f + F_r, I_z r' = l_f F_f - l_r F_r (independent of the tire code).
    v_x, v_y = 22.2, 1e-3
    x = initial_plant_state(0, 0, 0, v_x, P)
    x[PlantState.V_Y] = v_y
    d = PLANT.rhs(x, 0.0, 0.0, mu)
    total = P.m * d[PlantState.V_Y]  # r = 0
    moment = P.I_z * d[PlantState.R]
    F_r = (P.l_f * total - moment) / P.wheelbase
    F_f = total - F_r
    alpha = math.atan(v_y / v_x)
    assert F_f / alpha == pytest.approx(P.C_f, rel=2e-3)
    assert F_r / alpha == pytest.approx(P.C_r, rel=2e-3)


def test_steady_low_acceleration_yaw_gain_matches_linear_bicycle():
    v, delta = 80 / 3.6, 0.01
    states, a_y = _drive(initial_plant_state(0, 0, 0, v, P), v, lambda t: delta, 0.85, 8.0)
    K_us = P.m / P.wheelbase * (P.l_r / -P.C_f - P.l_f / -P.C_r)  # [rad/(m/s^2)]
    r_linear = v * delta / (P.wheelbase + K_us * v**2)
    assert abs(a_y[-1]) < 0.15 * 0.85 * GRAVITY  # low lateral acceleration
    assert states[-1, PlantState.R] == pytest.approx(r_linear, rel=0.05)


@pytest.mark.parametrize("mu", [0.3, 0.85])
def test_max_steady_lateral_acceleration_near_mu_g(mu):
    a_max = max_steady_lateral_acceleration(mu)
    assert 0.85 * mu * GRAVITY <= a_max <= 1.05 * mu * GRAVITY


def _peak_axle_force(dfz, mu):
    """Peak lateral force [N] of the front axle with +-dfz lateral transfer (brute-force grid)."""
    fz0 = P.static_wheel_loads()[0]
    alphas = np.linspace(0.0, 0.8, 4001)
    args = (P.mf_C_y, P.mf_E_y, P.mf_p_Ky2, P.mf_p_Dy2, P.mf_C_x, P.mf_E_x, P.mf_Kx_per_Fz,
            P.mf_p_Dx2, P.mf_B_x_alpha, P.mf_B_y_kappa)
    forces = [abs(sum(tire_forces(a, 0.0, fz0 + s * dfz, fz0, -P.C_f / 2, mu, *args)[1]
                      for s in (-1.0, 1.0))) for a in alphas]
    return max(forces)


@pytest.mark.parametrize("mu", [0.3, 0.85])
def test_load_transfer_lowers_axle_peak_force(mu):
    fz0 = P.static_wheel_loads()[0]
    no_transfer = _peak_axle_force(0.0, mu)
    assert no_transfer == pytest.approx(2 * mu * fz0, rel=0.01)  # peak near mu F_z
    assert _peak_axle_force(0.3 * fz0, mu) < 0.995 * no_transfer
    assert _peak_axle_force(0.6 * fz0, mu) < _peak_axle_force(0.3 * fz0, mu)


def test_wheel_loads_against_hand_formulas():
    from tubempc.vehicle.plant import plant_parameter_vector, wheel_loads

    p = plant_parameter_vector(P)
    a_x, a_y = 1.5, 4.0  # accelerating in a left turn
    fl, fr, rl, rr = wheel_loads(a_x, a_y, p)
    assert fl + fr + rl + rr == pytest.approx(P.m * GRAVITY, rel=1e-12)  # weight carried
    assert fr > fl and rr > rl  # a left turn loads the right (outer) wheels
    front_static, rear_static = P.static_wheel_loads()
    long = P.m * a_x * P.h_cg / P.wheelbase  # acceleration unloads the front axle
    assert fl + fr == pytest.approx(2 * front_static - long, rel=1e-12)
    assert (fr - fl) / 2 == pytest.approx(
        P.m * a_y * P.h_cg * P.roll_stiffness_front / P.track_f, rel=1e-12)
    assert (rr - rl) / 2 == pytest.approx(
        P.m * a_y * P.h_cg * (1 - P.roll_stiffness_front) / P.track_r, rel=1e-12)
    # roll moment balance: the transfers carry m a_y h about the roll axis
    assert (fr - fl) / 2 * P.track_f + (rr - rl) / 2 * P.track_r == pytest.approx(
        P.m * a_y * P.h_cg, rel=1e-12)


def test_plant_load_transfer_follows_the_lagged_acceleration():
    # In a steady left turn the lag state equals the body a_y, and the front axle then
    # produces less lateral force than without transfer (degressive tires).
    v = 80 / 3.6
    states, a_y = _drive(initial_plant_state(0, 0, 0, v, P), v, lambda t: 0.06, 0.85, 6.0)
    assert states[-1, PlantState.A_Y_LT] == pytest.approx(a_y[-1], rel=1e-3)
    x = states[-1].copy()
    d_with = PLANT.rhs(x, 0.06, 0.0, 0.85)
    x[PlantState.A_Y_LT] = 0.0
    d_without = PLANT.rhs(x, 0.06, 0.0, 0.85)
    assert abs(d_with[PlantState.V_Y] + x[PlantState.R] * x[PlantState.V_X]) < abs(
        d_without[PlantState.V_Y] + x[PlantState.R] * x[PlantState.V_X])


def test_coasting_slows_the_car_at_the_resistance_rate():
    v = 27.0
    x = initial_plant_state(0, 0, 0, v, P)
    x1 = PLANT.step(x, 0.0, 0.0, 0.85, 1.0).state
    assert x1[PlantState.V_X] < v
    # Independent: (drag + rolling resistance) / (m + 4 J / R^2), rotating mass included.
    resist = 0.5 * P.rho_air * P.cd_area * v**2 + P.rolling_resistance * P.m * GRAVITY
    decel = resist / (P.m + 4 * P.wheel_inertia / P.wheel_radius**2)
    assert (v - x1[PlantState.V_X]) / 1.0 == pytest.approx(decel, rel=0.05)


def test_speed_pid_holds_reference_through_lane_change_steering():
    # Sine steer of two periods at ~0.7 mu g at 80 km/h (the shape of a double lane change).
    v, mu = 80 / 3.6, 0.85
    steer = lambda t: 0.08 * math.sin(2 * math.pi * (t - 1.0) / 2.5) if 1.0 < t < 6.0 else 0.0  # noqa: E731
    states, a_y = _drive(initial_plant_state(0, 0, 0, v, P), v, steer, mu, 8.0)
    assert np.max(np.abs(a_y)) > 0.5 * mu * GRAVITY
    assert np.max(np.abs(states[:, PlantState.V_X] - v)) * 3.6 < 0.5


def test_speed_pid_step_response_settles():
    v0, v1 = 70 / 3.6, 80 / 3.6
    states, _ = _drive(initial_plant_state(0, 0, 0, v0, P), v1, lambda t: 0.0, 0.85, 6.0)
    assert abs(states[-1, PlantState.V_X] - v1) < 0.05
    assert np.max(states[:, PlantState.V_X]) < v1 + 0.3  # little overshoot


def test_rk4_step_is_converged():
    v = 22.2
    x = initial_plant_state(0, 0, 0, v, P)
    coarse = PLANT.step(x, 0.05, 300.0, 0.5, TS).state
    fine = Plant(P, dt=2.5e-4).step(x, 0.05, 300.0, 0.5, TS).state
    np.testing.assert_allclose(coarse, fine, rtol=0, atol=1e-6)


def test_actuator_limits_angle_and_rate():
    x = initial_plant_state(0, 0, 0, 22.2, P)
    step = PLANT.step(x, 0.3, 0.0, 0.85, TS)
    assert step.actuator_limited
    assert step.state[PlantState.DELTA] == pytest.approx(P.delta_rate_max * TS, rel=1e-9)
    small = PLANT.step(x, 1e-4, 0.0, 0.85, TS)
    assert not small.actuator_limited


def test_non_finite_input_raises():
    x = initial_plant_state(0, 0, 0, 22.2, P)
    with pytest.raises(NumericalError, match="non-finite"):
        PLANT.step(x, math.nan, 0.0, 0.85, TS)
