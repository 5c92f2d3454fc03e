"""Calibration through the tool chain: `tubempc identify`, `--vehicle` on the commands and in
configs and grids, the refusals, the structural rule, and reproduce's calibration record."""

from __future__ import annotations

import json
import types

import pytest

from tubempc.errors import InvalidInputError
from tubempc.experiments import calibrate
from tubempc.experiments.cli import main
from tubempc.experiments.config import config_from_dict, config_to_toml, load_config
from tubempc.experiments.sweep import cases_from_grid, controller_options
from tubempc.vehicle import VehicleParams
from tubempc.vehicle.calibration import Car, StructuralChoices, load_car, save_car


@pytest.fixture(scope="module")
def identified(tmp_path_factory):
    """`tubempc identify` on the built-in plant: the file and its fit figure."""
    out = tmp_path_factory.mktemp("identify") / "car.toml"
    assert main(["identify", "--plant", "two-track", "--seed", "3", "--out", str(out)]) == 0
    return out


def test_identify_writes_a_calibration_file_and_its_figure(identified, capsys):
    """On the two-track plant the identified stiffness is Table I's within 3 % (the Done-when
    bar is 10 %)."""
    car = load_car(identified)
    assert car.source.plant == "two-track" and car.source.seed == 3
    for name in ("C_f", "C_r"):
        assert getattr(car.params, name) == pytest.approx(getattr(VehicleParams(), name),
                                                          rel=0.03)
    assert dict(car.fit)["r2_r"] > 0.99
    assert (identified.parent / "car-fit.png").stat().st_size > 0
    assert "# | C_f |" in identified.read_text()  # the fit table rides along as a comment


@pytest.mark.parametrize(("argv", "named"), [
    (["identify", "--plant", "no-such-plant", "--out", "{tmp}/c.toml"], "plant: unknown"),
    (["identify", "--plant-param", "C_f=nan", "--out", "{tmp}/c.toml"], "--plant-param C_f"),
    (["identify", "--plant-param", "mass=-5", "--out", "{tmp}/c.toml"], "--plant-param mass"),
    (["simulate", "--controller", "std", "--scenario", "dlc-80-0.85", "--vehicle",
      "{tmp}/missing.toml"], "--vehicle: vehicle file"),
    (["simulate", "--controller", "std", "--scenario", "dlc-80-0.85", "--vehicle",
      "{tmp}/w.json"], "not a TOML calibration file"),
])
def test_bad_input_is_one_line_and_exit_2(argv, named, tmp_path, capsys):
    (tmp_path / "w.json").write_text('{"w_bar": {"q90": [[0, 0, 0, 0]]}}')
    assert main([a.replace("{tmp}", str(tmp_path)) for a in argv]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and named in err


def test_a_w_file_measured_with_another_car_is_refused_by_name(identified, capsys):
    """The packaged W_phys was measured with Table I: the identified car's tube refuses it."""
    assert main(["simulate", "--controller", "tube", "--scenario", "dlc-80-0.85", "--vehicle",
                 str(identified)]) == 2
    err = capsys.readouterr().err
    assert "other vehicle parameters: table1 (Table I)" in err and "bound --vehicle" in err


def test_simulate_with_a_car_runs_and_table1_is_the_default(identified, tmp_path):
    js = {v: tmp_path / f"{v}.json" for v in ("default", "table1", "car")}
    args = ["simulate", "--controller", "std", "--scenario", "tune-dlc-60-0.5", "--json"]
    assert main([*args, str(js["default"])]) == 0
    assert main([*args, str(js["table1"]), "--vehicle", "table1"]) == 0
    assert main([*args, str(js["car"]), "--vehicle", str(identified)]) == 0
    m = {k: json.loads(p.read_text()) for k, p in js.items()}
    assert m["default"]["rmse_e_y_m"] == m["table1"]["rmse_e_y_m"]
    assert m["car"]["rmse_e_y_m"] != m["table1"]["rmse_e_y_m"]  # it predicts with another car


def test_config_and_grid_take_a_vehicle(identified, tmp_path):
    config = config_from_dict({"vehicle": str(identified)})
    path = tmp_path / "config.toml"
    path.write_text(config_to_toml(config))
    assert load_config(path) == config and config_from_dict({}).vehicle == "auto"
    with pytest.raises(InvalidInputError, match="vehicle"):
        config_from_dict({"vehicle": str(tmp_path / "none.toml")})
    cases = cases_from_grid({"controllers": ["std", {"name": "std", "label": "std-car",
                                                     "vehicle": str(identified)}],
                             "scenarios": ["dlc-80-0.85"]})
    by = {c.controller: c for c in cases}
    assert by["std"].vehicle == "table1" and controller_options(by["std"]) == {}
    assert controller_options(by["std-car"])["params"] == load_car(identified).params
    assert by["std"].key("code") != by["std-car"].key("code")


def _fake_metrics(table):
    """A `simulate` stand-in returning metrics by (preview kinematics, scenario)."""
    class Result:
        def __init__(self, metrics):
            self.metrics = metrics

    def fake(ctrl, scenario, plant):
        rmse, cg, viol = table(ctrl.nominal.preview_kinematics, scenario.id)
        return Result(types.SimpleNamespace(rmse_e_y_m=rmse, rmse_e_y_cg_m=cg,
                                            violation_steps=viol, diverged=False))
    return fake


@pytest.mark.parametrize(("table", "chosen"), [
    # rigid-body better in the worst case by far: chosen
    (lambda k, s: (0.01, 0.02, 0) if k == "rigid-body" else (0.05, 0.05, 0), "rigid-body"),
    # rigid-body better on the mean but worse in the worst case: paper
    (lambda k, s: ((0.001, 0.001, 0) if k == "rigid-body" and s != "tune-dlc-120-0.9" else
                   (0.2, 0.2, 0) if k == "rigid-body" else (0.05, 0.05, 0)), "paper"),
    # within 5 %: a tie keeps the paper's model
    (lambda k, s: (0.0490, 0.0490, 0) if k == "rigid-body" else (0.05, 0.05, 0), "paper"),
    # a violation is a failure, whatever the RMSE
    (lambda k, s: ((0.01, 0.01, 3) if k == "rigid-body" and s == "tune-circle-80-0.6"
                   else (0.01, 0.01, 0) if k == "rigid-body" else (0.05, 0.05, 0)), "paper"),
])
def test_the_structural_rule_judges_the_worst_case(table, chosen, monkeypatch):
    monkeypatch.setattr(calibrate, "simulate", _fake_metrics(table))
    choice = calibrate.choose_structure(Car("x"), "two-track")
    assert choice.choices.preview_kinematics == chosen
    assert set(choice.candidates) == {"paper", "rigid-body"}
    assert len(choice.candidates["paper"]["scenarios"]) == 7


def test_reproduction_uses_table1_on_two_track_and_the_calibrated_car_elsewhere(tmp_path):
    stiff = Car("c", VehicleParams(C_f=-1.9e5), StructuralChoices("rigid-body"))
    save_car(stiff, tmp_path / "c.toml")
    stage = {"car_toml": (tmp_path / "c.toml").read_text()}
    car, used = calibrate.car_for_reproduction("auto", "two-track", stage)
    assert car.is_table1 and used == "table1"
    car, used = calibrate.car_for_reproduction("auto", "commonroad-std", stage)
    assert used == "calibrated" and car.params == stiff.params
    assert car.choices.preview_kinematics == "rigid-body"
