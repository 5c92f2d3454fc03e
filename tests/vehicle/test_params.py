"""VehicleParams: Table I defaults and validation that names the field."""

import math

import pytest

from tubempc import VehicleParams, nominal_model
from tubempc.errors import InvalidInputError
from tubempc.vehicle.params import check_mu


def test_table_one_defaults():
    p = VehicleParams()
    assert (p.m, p.l_f, p.l_r, p.I_z, p.C_f, p.C_r) == (1530.0, 1.10, 1.68, 2315.3, -5.0e4, -5.0e4)
    front, rear = p.static_wheel_loads()
    assert 2 * (front + rear) == pytest.approx(p.m * 9.81, rel=1e-12)  # loads carry the weight


@pytest.mark.parametrize("field, value", [
    ("m", 0.0), ("m", -1.0), ("I_z", 0.0), ("l_f", -0.1), ("wheel_inertia", 0.0),
    ("C_f", 5.0e4), ("roll_stiffness_front", 1.2), ("mf_E_y", 1.0), ("steer_tau", 0.0),
    ("m", math.nan), ("h_cg", math.inf),
])
def test_invalid_field_is_named(field, value):
    with pytest.raises(InvalidInputError, match=field):
        VehicleParams(**{field: value})


@pytest.mark.parametrize("mu", [0.0, -0.3, 1.51, math.nan])
def test_mu_outside_range_is_refused(mu):
    with pytest.raises(InvalidInputError, match="mu"):
        check_mu(mu)


@pytest.mark.parametrize("mu", [0.01, 0.3, 1.5])
def test_mu_inside_range_is_accepted(mu):
    assert check_mu(mu) == mu


@pytest.mark.parametrize("kwargs, name", [
    ({"Ts": 0.0}, "Ts"), ({"Ts": -0.05}, "Ts"), ({"t_pre": 0.0}, "t_pre"),
    ({"preview_kinematics": "cg"}, "preview_kinematics"),
])
def test_nominal_model_refuses_bad_settings(kwargs, name):
    with pytest.raises(InvalidInputError, match=name):
        nominal_model(22.2, **kwargs)


def test_nominal_model_refuses_non_positive_speed():
    with pytest.raises(InvalidInputError, match="v_x"):
        nominal_model(0.0)
