"""Preview-point errors against cars placed by hand on a straight line and on a circle."""

import math

import numpy as np
import pytest

from tubempc.errors import InvalidInputError
from tubempc.reference import DEFAULT_DS, circle, curvature_preview, straight, tracking_errors


def test_straight_line_offset_and_angle():
    path = straight(100.0)
    X, Y, psi, v_x, t_pre = 10.0, 0.5, 0.1, 20.0, 0.3  # L_pre = 6 m
    err = tracking_errors(X, Y, psi, v_x, path, t_pre)
    assert err.e_y == pytest.approx(0.5 + 6 * math.sin(0.1), abs=1e-12)
    assert err.e_phi == pytest.approx(0.1, abs=1e-12)
    assert err.rho == 0.0
    assert err.s_preview == pytest.approx(10 + 6 * math.cos(0.1), abs=1e-12)
    assert err.e_y_cg == pytest.approx(0.5, abs=1e-12)
    assert err.e_phi_cg == pytest.approx(0.1, abs=1e-12)
    assert err.s_cg == pytest.approx(10.0, abs=1e-12)
    assert tracking_errors(X, Y, psi, v_x, path, t_pre, s_hint=9.0) == err


def test_heading_error_is_wrapped():
    path = straight(50.0)
    err = tracking_errors(5.0, 0.0, 2 * math.pi + 0.1, 10.0, path, 0.0)
    assert err.e_phi == pytest.approx(0.1, abs=1e-12)
    assert err.e_phi_cg == pytest.approx(0.1, abs=1e-12)
    assert tracking_errors(5.0, 0.0, -math.pi, 10.0, path, 0.0).e_phi == math.pi  # (-pi, pi]
    assert tracking_errors(5.0, 0.0, math.pi, 10.0, path, 0.0).e_phi == math.pi


@pytest.mark.parametrize("radius", [50.0, -50.0])
def test_circle_preview_point_placed_analytically(radius):
    """Place the preview point at (s_p, d_p), the car L_pre behind it along its heading."""
    path = circle(radius, 300.0)
    s_p, d_p, heading_error, v_x, t_pre = 100.0, 0.4, 0.05, 20.0, 0.3
    L_pre = v_x * t_pre
    theta_p = s_p / radius  # path heading at s_p; centre at (0, radius)
    P = np.array([radius * math.sin(theta_p), radius * (1 - math.cos(theta_p))])
    P += d_p * np.array([-math.sin(theta_p), math.cos(theta_p)])
    psi = theta_p + heading_error
    X, Y = P - L_pre * np.array([math.cos(psi), math.sin(psi)])
    # the CG on the exact circle: angle around the centre and distance from it
    theta_cg = math.atan2(X, radius - Y) if radius > 0 else math.atan2(-X, Y - radius)
    e_y_cg = math.copysign(1.0, radius) * (abs(radius) - math.hypot(X, radius - Y))  # + = left

    sagitta = DEFAULT_DS**2 / (8 * abs(radius))  # sampled chords lie inside the exact circle
    for hint in (None, theta_cg * radius + 1.0):
        err = tracking_errors(X, Y, psi, v_x, path, t_pre, s_hint=hint)
        assert err.e_y == pytest.approx(d_p, abs=sagitta + 1e-9)
        assert err.e_phi == pytest.approx(heading_error, abs=1e-7)
        assert err.s_preview == pytest.approx(s_p, abs=1e-6)
        assert err.rho == pytest.approx(1 / radius, rel=1e-12)
        assert err.e_y_cg == pytest.approx(e_y_cg, abs=sagitta + 1e-9)
        assert err.e_phi_cg == pytest.approx(psi - theta_cg, abs=1e-7)
        assert err.s_cg == pytest.approx(theta_cg * radius, abs=1e-6)


def test_curvature_preview_on_circle():
    R, lead_in, arc = 40.0, 20.0, 100.0
    path = circle(R, arc, lead_in=lead_in)
    v_x, Ts, N = 20.0, 0.05, 10  # 1 m per step
    np.testing.assert_array_equal(curvature_preview(path, 50.0, v_x, Ts, N), np.full(N, 1 / R))
    np.testing.assert_array_equal(curvature_preview(path, 0.0, v_x, Ts, N), np.zeros(N))
    s = 118.5 + np.arange(N) * v_x * Ts  # the arc ends at 120 m
    expected = np.where(s <= lead_in + arc, 1 / R, 0.0)
    np.testing.assert_allclose(curvature_preview(path, 118.5, v_x, Ts, N), expected, rtol=1e-12)
    assert curvature_preview(path, 50.0, v_x, Ts, np.int64(3)).shape == (3,)


@pytest.mark.parametrize(("kwargs", "name"), [
    ({"X": math.inf}, "X"),
    ({"psi": math.nan}, "psi"),
    ({"v_x": -1.0}, "v_x"),
    ({"t_pre": math.nan}, "t_pre"),
    ({"t_pre": -0.1}, "t_pre"),
    ({"s_hint": math.nan}, "s_hint"),
])
def test_tracking_errors_validation(kwargs, name):
    args = {"X": 1.0, "Y": 0.0, "psi": 0.0, "v_x": 10.0, "path": straight(20.0), "t_pre": 0.3}
    with pytest.raises(InvalidInputError, match=f"^{name}:"):
        tracking_errors(**(args | kwargs))


@pytest.mark.parametrize(("kwargs", "name"), [
    ({"N": 0}, "N"),
    ({"N": 2.5}, "N"),
    ({"N": True}, "N"),
    ({"Ts": 0.0}, "Ts"),
    ({"v_x": -1.0}, "v_x"),
    ({"s_preview": math.nan}, "s_preview"),
])
def test_curvature_preview_validation(kwargs, name):
    args = {"path": straight(20.0), "s_preview": 1.0, "v_x": 10.0, "Ts": 0.05, "N": 10}
    with pytest.raises(InvalidInputError, match=f"^{name}:"):
        curvature_preview(**(args | kwargs))
