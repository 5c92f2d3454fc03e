"""The calibration file (car.toml): round trip, refusals by name, and controllers that predict
with the car it describes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tubempc.control import make_controller
from tubempc.control.geometric import understeer_gradient
from tubempc.errors import InvalidInputError
from tubempc.experiments.calibrate import controller_options
from tubempc.vehicle import VehicleParams
from tubempc.vehicle.calibration import (
    TABLE1_CAR,
    CalibrationSource,
    Car,
    StructuralChoices,
    car_label,
    load_car,
    resolve_car,
    save_car,
)

STIFF = VehicleParams(C_f=-1.99e5, C_r=-1.30e5, steer_tau=0.07)
CAR = Car("stiff.toml", STIFF, StructuralChoices("rigid-body"),
          CalibrationSource("commonroad-std", 3, (("mass", 1600.0),), (50.0, 80.0), (0.3, 1.0)),
          ((0.3, 3.07), (0.85, 8.41)), (("se_C_f", 50.6), ("r2_r", 0.9999)))


def test_round_trip_gives_an_equal_car(tmp_path):
    path = tmp_path / "stiff.toml"
    save_car(CAR, path, "a comment\nover two lines")
    assert load_car(path) == CAR
    assert load_car(path).params.fingerprint() == STIFF.fingerprint()


def test_table1_is_the_papers_car_and_the_default():
    assert resolve_car("table1") == resolve_car(None) == TABLE1_CAR
    assert TABLE1_CAR.is_table1 and not CAR.is_table1
    assert controller_options(TABLE1_CAR) == {}  # every controller's default: unchanged
    assert "table1" in car_label(VehicleParams().fingerprint())


def _write(tmp_path, text: str) -> str:
    path = tmp_path / "car.toml"
    path.write_text(text)
    return str(path)


MINIMAL = ('format = "tubempc-vehicle/1"\n[vehicle]\nm = 1530.0\nl_f = 1.1\nl_r = 1.68\n'
           'I_z = 2315.3\nC_f = -5e4\nC_r = -5e4\n')


@pytest.mark.parametrize(("text", "named"), [
    ("this is = not [toml", "not a TOML calibration file"),
    ('{"w_bar": {}}', "not a TOML calibration file"),  # a W file (JSON)
    ('format = "tubempc-vehicle/0"\n[vehicle]\nm = 1.0\n', "not a tubempc vehicle file"),
    (MINIMAL.replace("C_f = -5e4", "C_f = nan"), "C_f"),
    (MINIMAL.replace("m = 1530.0", "m = -1530.0"), "m: must be positive"),
    (MINIMAL.replace("C_r = -5e4", "C_r = 5e4"), "C_r: cornering stiffness must be negative"),
    (MINIMAL.replace("I_z = 2315.3\n", ""), "missing I_z"),
    (MINIMAL + "mass_typo = 1.0\n", "[vehicle] mass_typo: unknown key"),
    (MINIMAL + '[choices]\npreview_kinematics = "exact"\n', "preview_kinematics"),
    (MINIMAL + "[extra]\nx = 1\n", "extra: unknown table or key"),
    (MINIMAL + '[source]\nplant = "two-track"\nseed = -1\n', "seed"),
])
def test_bad_files_are_refused_by_name(tmp_path, text, named):
    with pytest.raises(InvalidInputError, match="vehicle file") as exc:
        load_car(_write(tmp_path, text))
    assert named in str(exc.value)


def test_a_minimal_file_keeps_table1_elsewhere(tmp_path):
    car = load_car(_write(tmp_path, MINIMAL))
    assert car.params == VehicleParams() and car.choices.preview_kinematics == "rigid-body"


def test_the_std_mpc_predicts_with_the_files_stiffness(tmp_path):
    """Independent check: the nominal model's steady yaw-rate gain r / delta (from A_c, B_c:
    x_ss = -A^-1 B delta on the v_y, r rows) equals the closed form v / (L + K_us v^2) with the
    file's stiffness (rtol 1e-9); the rigid-body choice adds L_pre r = t_pre v r to e_y'."""
    path = tmp_path / "stiff.toml"
    save_car(CAR, path)
    ctrl = make_controller("std", **controller_options(load_car(path)))
    v = 22.0  # [m/s] (the model cache rounds speeds to 1e-6 m/s)
    model = ctrl.nominal.model(v, ctrl.params)
    A, B = model.A_c[2:, 2:], model.B_c[2:, 0]
    gain = -np.linalg.solve(A, B)[1]
    p = STIFF
    k_us = p.m / p.wheelbase * (p.l_r / -p.C_f - p.l_f / -p.C_r)
    assert gain == pytest.approx(v / (p.wheelbase + k_us * v**2), rel=1e-9)
    assert model.A_c[0, 3] == pytest.approx(ctrl.nominal.t_pre * v, rel=1e-12)


@pytest.mark.parametrize("name", ["pure-pursuit", "stanley", "preview-lqr", "nmpc", "tube-dnn",
                                  "std+feedforward"])
def test_every_peer_predicts_with_the_car(name, tmp_path):
    """The peers take the car as their params (pure pursuit's K_us is the file's: ~0 for a
    neutral-steer car); tube-dnn refuses the packaged model, trained with Table I, by name."""
    options = controller_options(CAR)
    if name == "tube-dnn":
        with pytest.raises(InvalidInputError, match="other vehicle parameters: table1"):
            make_controller(name, **options)
        return
    pytest.importorskip("casadi") if name == "nmpc" else None
    ctrl = make_controller(name, **options)
    assert ctrl.params == STIFF and ctrl.nominal.preview_kinematics == "rigid-body"
    if name == "pure-pursuit":
        assert math.isclose(ctrl._k_us, understeer_gradient(STIFF))
