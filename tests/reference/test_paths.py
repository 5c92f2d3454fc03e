"""Paths: geometry against closed forms and independent fits, projection round trips."""

import dataclasses
import math

import numpy as np
import pytest
import scipy.integrate
import scipy.special
from hypothesis import given, settings
from hypothesis import strategies as st

from tubempc.errors import InvalidInputError
from tubempc.reference import (
    DEFAULT_DS,
    Path,
    circle,
    double_lane_change,
    lane_change_length_for,
    path_from_curvature,
    s_curve,
    straight,
)


def normal(path: Path, s: float) -> np.ndarray:
    """Left unit normal (-sin psi, cos psi) at arc length s."""
    psi = path.heading(s)
    return np.array([-math.sin(psi), math.cos(psi)])


def fit_circle(x: np.ndarray, y: np.ndarray) -> tuple[float, float, float]:
    """Least-squares (Kasa) circle x^2 + y^2 + D x + E y + F = 0 -> centre x, centre y, radius."""
    A = np.column_stack([x, y, np.ones_like(x)])
    D, E, F = np.linalg.lstsq(A, -(x**2 + y**2), rcond=None)[0]
    return -D / 2, -E / 2, math.sqrt(D**2 / 4 + E**2 / 4 - F)


def circumcircle_curvature(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Signed curvature of the circle through each three consecutive points, `(n-2,)`."""
    ax, ay = x[1:-1] - x[:-2], y[1:-1] - y[:-2]
    bx, by = x[2:] - x[1:-1], y[2:] - y[1:-1]
    cross = ax * by - ay * bx
    return 2 * cross / (np.hypot(ax, ay) * np.hypot(bx, by) * np.hypot(ax + bx, ay + by))


def quintic_slope(t: np.ndarray, offset: float, L: float) -> np.ndarray:
    """dy/dx of offset * (6 t^5 - 15 t^4 + 10 t^3), t = x / L (written out independently)."""
    return offset / L * (30 * t**4 - 60 * t**3 + 30 * t**2)


# --- straight -----------------------------------------------------------------------------------

def test_straight_position_heading_exact():
    path = straight(100.0)
    s = np.array([-3.0, 0.0, 0.025, 37.3, 99.99, 100.0, 104.5])
    np.testing.assert_allclose(path.position(s), np.column_stack([s, np.zeros_like(s)]),
                               rtol=0, atol=1e-12)
    np.testing.assert_array_equal(path.heading(s), 0.0)
    np.testing.assert_array_equal(path.curvature(s), 0.0)
    assert path.length == 100.0
    assert np.max(np.diff(path.s)) <= DEFAULT_DS + 1e-12


def test_vectorised_shapes_and_scalar_path_agree():
    path = s_curve(0.03, 60.0, 10.0, 10.0)
    s = np.linspace(-5.0, path.length + 5.0, 12).reshape(3, 4)
    assert path.position(s).shape == (3, 4, 2)
    assert path.heading(s).shape == (3, 4)
    assert path.curvature(s).shape == (3, 4)
    for value in s.ravel():  # the float fast path equals np.interp to rounding
        assert path.heading(float(value)) == pytest.approx(np.interp(value, path.s, path.psi),
                                                           abs=1e-15)
        assert path.curvature(float(value)) == pytest.approx(
            np.interp(value, path.s, path.kappa, left=0.0, right=0.0), abs=1e-15)
    assert path.position(3.0).shape == (2,)


def test_arrays_read_only_and_frozen():
    path = straight(10.0)
    with pytest.raises(ValueError):
        path.x[0] = 1.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        path.name = "other"


# --- circle -------------------------------------------------------------------------------------

@pytest.mark.parametrize("radius", [25.0, -40.0])
def test_circle_fit_curvature_heading(radius):
    lead_in, arc = 10.0, 120.0
    path = circle(radius, arc, lead_in=lead_in)
    on_arc = path.s >= lead_in
    cx, cy, r = fit_circle(path.x[on_arc], path.y[on_arc])
    assert r == pytest.approx(abs(radius), rel=1e-6)  # independent least-squares fit
    assert (cx, cy) == pytest.approx((lead_in, radius), abs=1e-6)
    np.testing.assert_allclose(path.kappa[on_arc], 1 / radius, rtol=1e-12)
    np.testing.assert_array_equal(path.kappa[~on_arc], 0.0)
    np.testing.assert_array_equal(path.y[~on_arc], 0.0)
    assert path.psi[-1] - path.psi[0] == pytest.approx(arc / radius, rel=1e-12)
    assert path.length == pytest.approx(lead_in + arc, rel=1e-15)


def test_circle_extrapolates_along_end_tangent():
    path = circle(30.0, 50.0)
    psi_end = path.psi[-1]
    tangent = np.array([math.cos(psi_end), math.sin(psi_end)])
    np.testing.assert_allclose(path.position(path.length + 5.0),
                               path.position(path.length) + 5.0 * tangent, atol=1e-12)
    np.testing.assert_allclose(path.position(-2.0), [-2.0, 0.0], atol=1e-12)
    assert path.heading(path.length + 5.0) == psi_end
    assert path.heading(-2.0) == 0.0
    assert path.curvature(path.length + 5.0) == 0.0
    assert path.curvature(-1.0) == 0.0


# --- path_from_curvature ------------------------------------------------------------------------

def test_path_from_curvature_matches_circle_closed_form():
    R, x0, y0, psi0 = 40.0, 5.0, -2.0, 0.7
    s = np.linspace(0.0, 300.0, 6001)
    path = path_from_curvature(s, np.full_like(s, 1 / R), x0=x0, y0=y0, psi0=psi0)
    theta = s / R
    # closed form: centre at (x0, y0) + R n0, point at angle psi0 + theta
    x = x0 + R * (np.sin(psi0 + theta) - math.sin(psi0))
    y = y0 - R * (np.cos(psi0 + theta) - math.cos(psi0))
    np.testing.assert_allclose(path.x, x, rtol=0, atol=1e-9)
    np.testing.assert_allclose(path.y, y, rtol=0, atol=1e-9)
    np.testing.assert_allclose(path.psi, psi0 + theta, rtol=0, atol=1e-12)


def test_path_from_curvature_matches_clothoid_fresnel():
    """kappa = c s (exact under linear interpolation): position from Fresnel integrals."""
    c = 1e-4  # [1/m^2]
    s = np.linspace(0.0, 300.0, 6001)
    path = path_from_curvature(s, c * s)
    S, C = scipy.special.fresnel(s * math.sqrt(c / math.pi))
    scale = math.sqrt(math.pi / c)
    np.testing.assert_allclose(path.x, scale * C, rtol=0, atol=1e-6)
    np.testing.assert_allclose(path.y, scale * S, rtol=0, atol=1e-6)
    np.testing.assert_allclose(path.psi, c * s**2 / 2, rtol=0, atol=1e-12)


# --- s-curve ------------------------------------------------------------------------------------

def test_s_curve_against_bessel_closed_form():
    """Over one period x = lam cos(A) J0(A), y = lam sin(A) J0(A) with A = peak lam / (2 pi)."""
    peak, lam, lead_in, lead_out = 0.04, 80.0, 15.0, 5.0
    path = s_curve(peak, lam, lead_in, lead_out)
    A = peak * lam / (2 * math.pi)
    start = path.position(lead_in)
    end = path.position(lead_in + lam)
    np.testing.assert_allclose(end - start, lam * scipy.special.j0(A) * np.array(
        [math.cos(A), math.sin(A)]), rtol=0, atol=1e-6)
    np.testing.assert_allclose(start, [lead_in, 0.0], atol=1e-12)
    assert abs(path.psi[-1]) < 1e-12  # leaves parallel
    assert path.length == pytest.approx(lead_in + lam + lead_out, rel=1e-15)
    assert path.curvature(lead_in) == 0.0
    assert np.max(np.abs(path.kappa)) == pytest.approx(peak, rel=1e-6)


# --- double lane change -------------------------------------------------------------------------

def test_double_lane_change_levels_and_continuity():
    L, hold, lead_in, lead_out, offset = 40.0, 25.0, 30.0, 20.0, 3.5
    path = double_lane_change(L, hold, lead_in, lead_out, offset=offset)
    in_hold = (path.x >= lead_in + L) & (path.x <= lead_in + L + hold)
    assert np.count_nonzero(in_hold) > 100
    np.testing.assert_allclose(path.y[in_hold], offset, rtol=0, atol=1e-9)
    np.testing.assert_allclose(path.y[path.x <= lead_in], 0.0, rtol=0, atol=1e-9)
    np.testing.assert_allclose(path.y[path.x >= lead_in + 2 * L + hold], 0.0, rtol=0, atol=1e-9)
    assert path.x[-1] == pytest.approx(lead_in + 2 * L + hold + lead_out, rel=1e-15)
    # curvature is continuous: a step would jump by max|kappa| between two samples
    assert np.max(np.abs(np.diff(path.kappa))) < 0.02 * np.max(np.abs(path.kappa))
    for x_joint in (lead_in, lead_in + L, lead_in + L + hold, lead_in + 2 * L + hold):
        k = int(np.argmin(np.abs(path.x - x_joint)))
        assert path.kappa[k] == 0.0 and path.psi[k] == 0.0
    # arc length against adaptive quadrature of sqrt(1 + y'^2) over one change
    change, _ = scipy.integrate.quad(
        lambda x: math.sqrt(1 + quintic_slope(x / L, offset, L) ** 2), 0.0, L, epsabs=1e-13)
    assert path.length == pytest.approx(lead_in + hold + lead_out + 2 * change, rel=1e-12)
    # each chord is shorter than its arc by at most h^3 max|kappa|^2 / 24
    h = np.diff(path.s)
    shortfall = h - np.hypot(np.diff(path.x), np.diff(path.y))
    assert np.all(shortfall >= -1e-12)  # rounding of x ~ 100 m
    assert np.all(shortfall <= 1.01 * h**3 * np.max(np.abs(path.kappa)) ** 2 / 24 + 1e-15)


def test_double_lane_change_negative_offset_mirrors():
    left = double_lane_change(35.0, 10.0, 5.0, 5.0, offset=3.5)
    right = double_lane_change(35.0, 10.0, 5.0, 5.0, offset=-3.5)
    np.testing.assert_array_equal(right.y, -left.y)
    np.testing.assert_array_equal(right.kappa, -left.kappa)
    np.testing.assert_array_equal(right.s, left.s)


@pytest.mark.parametrize(("v_x", "a_lat"), [(80 / 3.6, 4.0), (60 / 3.6, 6.0), (30.0, 3.0)])
def test_lane_change_length_gives_peak_lateral_acceleration(v_x, a_lat):
    L = lane_change_length_for(v_x, a_lat)
    small_slope = math.sqrt(3.5 * 10 / math.sqrt(3) * v_x**2 / a_lat)
    assert 0.9 * small_slope < L < small_slope  # the slope factor only lowers the curvature
    path = double_lane_change(L, 20.0, 30.0, 30.0)
    kappa_fd = circumcircle_curvature(path.x, path.y)  # independent of the analytic table
    assert v_x**2 * np.max(np.abs(kappa_fd)) == pytest.approx(a_lat, rel=5e-3)
    assert v_x**2 * np.max(np.abs(path.kappa)) == pytest.approx(a_lat, rel=1e-4)


# --- projection ---------------------------------------------------------------------------------

ROUND_TRIP_PATHS = {
    "circle": circle(30.0, 90.0, lead_in=10.0),  # 172 deg: the projection stays unique
    "s_curve": s_curve(0.05, 60.0, 10.0, 10.0),
    "double_lane_change": double_lane_change(lane_change_length_for(80 / 3.6, 5.0), 20.0, 20.0,
                                             20.0),
}


@pytest.mark.parametrize("name", sorted(ROUND_TRIP_PATHS))
@settings(max_examples=300, deadline=None)
@given(fraction=st.floats(-0.05, 1.05), d_fraction=st.floats(-1.0, 1.0),
       hint_offset=st.one_of(st.none(), st.floats(-15.0, 15.0)))
def test_projection_round_trip(name, fraction, d_fraction, hint_offset):
    path = ROUND_TRIP_PATHS[name]
    d_max = min(5.0, 0.45 / np.max(np.abs(path.kappa)))  # inside 1 / (2 max|kappa|)
    s = fraction * path.length
    d = d_fraction * d_max
    point = path.position(s) + d * normal(path, s)
    hint = None if hint_offset is None else s + hint_offset
    s_back, d_back = path.project(point, s_hint=hint)
    assert s_back == pytest.approx(s, abs=1e-6)
    assert d_back == pytest.approx(d, abs=1e-6)


def test_projection_with_wrong_hint_falls_back_to_global():
    path = straight(300.0)
    assert path.project((250.0, -1.5), s_hint=10.0) == pytest.approx((250.0, -1.5), abs=1e-12)
    assert path.project((-7.0, 2.0), s_hint=150.0) == pytest.approx((-7.0, 2.0), abs=1e-12)
    assert path.project((310.0, 2.0), s_hint=-50.0) == pytest.approx((310.0, 2.0), abs=1e-12)


def test_projection_onto_end_extension_of_curling_path():
    """The arc turns 273 deg, so the start's extension also passes near this point."""
    path = circle(30.0, 150.0, lead_in=10.0)
    s = path.length + 13.0
    point = path.position(s) + 11.0 * normal(path, s)
    assert path.project(point) == pytest.approx((s, 11.0), abs=1e-9)


def test_projection_hint_selects_the_lap():
    R = 20.0
    lap = 2 * math.pi * R
    path = circle(R, 1.5 * lap)
    point = path.position(10.0) + 0.5 * normal(path, 10.0)
    sagitta = DEFAULT_DS**2 / (8 * R)  # the two laps' chords differ by up to this
    assert path.project(point, s_hint=10.0 + lap + 3.0) == pytest.approx((10.0 + lap, 0.5),
                                                                          abs=sagitta)
    assert path.project(point, s_hint=8.0) == pytest.approx((10.0, 0.5), abs=1e-6)


# --- invalid input ------------------------------------------------------------------------------

def _table(n: int = 5) -> dict[str, np.ndarray]:
    s = np.linspace(0.0, 1.0, n)
    return {"s": s, "x": s.copy(), "y": np.zeros(n), "psi": np.zeros(n), "kappa": np.zeros(n)}


@pytest.mark.parametrize(("change", "name"), [
    ({"s": np.array([0.0, 0.5, 0.5, 0.7, 1.0])}, "s"),
    ({"s": np.linspace(1.0, 2.0, 5)}, "s"),
    ({"x": np.zeros(4)}, "x"),
    ({"kappa": np.array([0.0, np.nan, 0.0, 0.0, 0.0])}, "kappa"),
    ({"psi": np.array([0.0, 0.0, 2 * np.pi, 0.0, 0.0])}, "psi"),
    ({"y": np.zeros((5, 1))}, "y"),
])
def test_path_table_validation(change, name):
    with pytest.raises(InvalidInputError, match=f"^{name}:"):
        Path(**(_table() | change))


@pytest.mark.parametrize(("build", "name"), [
    (lambda: straight(-1.0), "length"),
    (lambda: straight(10.0, ds=0.0), "ds"),
    (lambda: circle(0.0, 10.0), "radius"),
    (lambda: circle(10.0, -1.0), "arc_length"),
    (lambda: circle(10.0, 10.0, lead_in=-1.0), "lead_in"),
    (lambda: circle(math.inf, 10.0), "radius"),
    (lambda: s_curve(0.02, 0.0, 1.0, 1.0), "wavelength"),
    (lambda: s_curve(0.0, 10.0, 1.0, 1.0), "peak_curvature"),
    (lambda: s_curve(0.02, 10.0, 1.0, -1.0), "lead_out"),
    (lambda: double_lane_change(0.0, 10.0, 1.0, 1.0), "lane_change_length"),
    (lambda: double_lane_change(30.0, -1.0, 1.0, 1.0), "hold_length"),
    (lambda: double_lane_change(30.0, 10.0, 1.0, 1.0, offset=0.0), "offset"),
    (lambda: lane_change_length_for(0.0, 4.0), "v_x"),
    (lambda: lane_change_length_for(20.0, math.nan), "a_lat_peak"),
    (lambda: path_from_curvature([0.0, 1.0], [0.0]), "kappa"),
    (lambda: path_from_curvature([1.0, 2.0], [0.0, 0.0]), "s_grid"),
    (lambda: path_from_curvature([0.0, 1.0], [0.0, 0.0], psi0=math.nan), "psi0"),
    (lambda: straight(10.0).project((1.0, 2.0, 3.0)), "point"),
    (lambda: straight(10.0).project((math.nan, 0.0)), "point"),
    (lambda: straight(10.0).project((1.0, 0.0), s_hint=math.inf), "s_hint"),
])
def test_constructor_validation(build, name):
    with pytest.raises(InvalidInputError, match=f"^{name}:"):
        build()
