"""Nominal model (Eq. 2-5): hand values, ZOH against fine RK4, caching, rigid-body option."""

import numpy as np
import pytest

from tubempc import VehicleParams, nominal_model


def test_matrices_match_hand_values_at_22_2():
    # Hand computation at v_x = 22.2 m/s with Table I (independent of the code's formulas):
    # (Cf+Cr)/(m v) = -1e5/33966 ; (Cf lf - Cr lr)/(m v) = 29000/33966 ; etc.
    M = nominal_model(22.2, preview_kinematics="paper")  # Eq. 2a as printed
    A_hand = np.array([
        [0.0, 22.2, 1.0, 0.0],
        [0.0, 0.0, 0.0, 1.0],
        [0.0, 0.0, -2.9441206, 0.8537949 - 22.2],
        [0.0, 0.0, 0.5642061, -3.9225940],
    ])
    B_hand = np.array([[0.0], [0.0], [32.679739], [23.755021]])
    np.testing.assert_allclose(M.A_c, A_hand, rtol=0, atol=2e-6)
    np.testing.assert_allclose(M.B_c, B_hand, rtol=0, atol=2e-6)
    np.testing.assert_allclose(M.E_c.ravel(), [0.0, -22.2, 0.0, 0.0], atol=0)


def _rk4_hold(A, B, E, x0, u, rho, Ts, n):
    f = lambda x: A @ x + B[:, 0] * u + E[:, 0] * rho  # noqa: E731
    h, x = Ts / n, x0.copy()
    for _ in range(n):
        k1 = f(x); k2 = f(x + h / 2 * k1); k3 = f(x + h / 2 * k2); k4 = f(x + h * k3)  # noqa: E702
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


@pytest.mark.parametrize("v_x", [16.7, 22.2, 27.8, 33.3])
@pytest.mark.parametrize("kin", ["paper", "rigid-body"])
def test_zoh_equals_fine_rk4_of_continuous_model(v_x, kin):
    M = nominal_model(v_x, preview_kinematics=kin)
    rng = np.random.default_rng(0)
    for _ in range(5):
        x0 = rng.normal(size=4) * [0.3, 0.05, 0.5, 0.2]
        u, rho = rng.normal() * 0.05, rng.normal() * 0.01
        exact = _rk4_hold(M.A_c, M.B_c, M.E_c, x0, u, rho, M.Ts, 2000)
        zoh = M.A_d @ x0 + M.B_d[:, 0] * u + M.E_d[:, 0] * rho
        np.testing.assert_allclose(zoh, exact, rtol=0, atol=1e-10)


def test_cache_ignores_rounding_error_and_arrays_are_read_only():
    a, b = nominal_model(22.2), nominal_model(22.2 + 1e-12)
    assert a is b
    assert nominal_model(22.3) is not a
    with pytest.raises(ValueError):
        a.A_d[0, 0] = 1.0


def test_rigid_body_kinematics_adds_preview_term_only():
    paper = nominal_model(25.0, t_pre=0.3, preview_kinematics="paper")
    rigid = nominal_model(25.0, t_pre=0.3, preview_kinematics="rigid-body")
    diff = rigid.A_c - paper.A_c
    expected = np.zeros((4, 4))
    expected[0, 3] = 0.3 * 25.0  # L_pre r
    np.testing.assert_allclose(diff, expected, atol=0)


def test_other_params_change_the_model():
    heavy = nominal_model(22.2, VehicleParams(m=2000.0))
    assert heavy.B_c[2, 0] == pytest.approx(5.0e4 / 2000.0)
