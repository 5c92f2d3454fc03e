"""The whole pipeline per plant: a third-party plant and a user's controller through
`reproduce --quick`; CommonRoad's plants with a model trained on them; artefacts refused on
another plant."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tubempc.control import make_controller
from tubempc.control.bound import default_w_phys_path, load_bound
from tubempc.errors import InvalidInputError
from tubempc.experiments.calibrate import controller_options
from tubempc.experiments.cli import main
from tubempc.sim.closed_loop import simulate
from tubempc.sim.plants import make_plant
from tubempc.sim.scenarios import get_scenario
from tubempc.vehicle.calibration import load_car

STUB = "tests.sim.stub_plant:make_linear_plant"
OWN = "examples.own_controller:make_preview_lqr"


def _quick_config(tmp_path, plant: str, extra: list[str]) -> str:
    """The --quick configuration on `plant` with `extra` controllers beside the three (and no
    peers)."""
    from tubempc.experiments.config import config_to_toml, quick_config

    text = config_to_toml(quick_config()).replace('plant = "two-track"', f'plant = "{plant}"')
    extra_line = "extra = [" + ", ".join(f'"{e}"' for e in extra) + "]"
    text = "\n".join("peers = []" if line.startswith("peers = ") else
                      extra_line if line.startswith("extra = ") else line
                      for line in text.splitlines())
    path = tmp_path / "quick.toml"
    path.write_text(text)
    return str(path)


@pytest.mark.slow
def test_stub_plant_and_own_controller_run_through_reproduce(tmp_path):
    out = tmp_path / "run"
    # the learned plan beside them: built on the run's model, not the packaged one (which the
    # check before the stages refused: it was measured on the two-track plant)
    assert main(["reproduce", "--config", _quick_config(tmp_path, STUB, [OWN, "tube-dnn-ltv"]),
                 "--out", str(out)]) == 0
    doc = json.loads((out / "results.json").read_text())
    assert doc["plant"]["name"] == "linear-single-track"
    for sid in ("dlc-80-0.85", "dlc-100-0.3"):
        by = doc["scenarios"][sid]
        assert set(by) == {"std", "tube", "tube-dnn", OWN, "tube-dnn-ltv"}
        assert all(m["plant"] == "linear-single-track" for m in by.values())
        assert by[OWN]["controller"] == "preview-lqr-example"
    # W_phys of the linear plant against its own linear model: only the preview kinematics
    # (L_pre r, absent from Eq. 2a) and the actuator lag remain, far below the two-track's.
    packaged = load_bound(default_w_phys_path()).w_bar["q90"][0]
    assert doc["w_phys"][2] < 0.5 * packaged[2]  # v_y mismatch per step
    assert "`examples.own_controller:make_preview_lqr`" in (out / "report.md").read_text()


def _small_config(tmp_path, plant: str) -> str:
    """`_quick_config` cut to one scenario, one severity and the Std MPC in the friction study:
    the same stages, a fifth of the closed loops."""
    lines = Path(_quick_config(tmp_path, plant, [])).read_text().splitlines()
    for key, value in (("scenarios", '["dlc-100-0.3"]'), ("conditions", '["dlc-100-0.3"]'),
                       ("severities", "[1.0]"), ("controllers", '["std"]')):
        first = next(i for i, line in enumerate(lines) if line.startswith(f"{key} = "))
        lines[first] = f"{key} = {value}"  # the first: the run's scenarios, not the friction's
    text = "\n".join(lines)
    path = tmp_path / "small.toml"
    path.write_text(text)
    return str(path)


@pytest.mark.slow
@pytest.mark.parametrize("plant", ["commonroad-std", "commonroad-mb"])
def test_commonroad_plants_train_and_run_the_tube_dnn(tmp_path, plant):
    """`reproduce --plant` calibrates on the CommonRoad plant and trains a model there (on
    `_small_config`: the quick run's stages, a fifth of its closed loops); `simulate` runs the
    Tube-DNN-MPC with it and the run's car there and refuses it on the two-track plant, naming
    the file."""
    out = tmp_path / plant
    assert main(["reproduce", "--config", _small_config(tmp_path, plant), "--out",
                 str(out)]) == 0
    doc = json.loads((out / "results.json").read_text())
    assert doc["plant"]["name"] == plant
    model = next((out / "stages").glob("train-*.safetensors"))
    metrics = tmp_path / "m.json"
    car = out / "car.toml"  # the calibrated car the run's model was trained for
    assert main(["simulate", "--plant", plant, "--controller", "tube-dnn", "--scenario",
                 "dlc-100-0.3", "--model", str(model), "--vehicle", str(car),
                 "--json", str(metrics)]) == 0
    m = json.loads(metrics.read_text())
    assert m["plant"] == plant and m["steps"] > 100
    with pytest.raises(InvalidInputError, match=f"measured on plant '{plant}', not on "
                                                "'two-track'"):
        simulate(make_controller("tube-dnn", model_file=model,
                                 **controller_options(load_car(car))),
                 get_scenario("dlc-100-0.3"),
                 plant=make_plant("two-track"))


def test_packaged_artefacts_are_refused_on_another_plant(capsys):
    assert main(["simulate", "--plant", STUB, "--controller", "tube", "--scenario",
                 "dlc-80-0.85"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "w_phys.json" in err[0]
    assert "measured on plant 'two-track', not on 'linear-single-track'" in err[0]


def test_train_refuses_data_of_another_plant(tmp_path, small_dataset, capsys):
    from tubempc.training.dataset import save_dataset

    data = tmp_path / "d.npz"
    save_dataset(small_dataset, data)
    assert main(["train", "--data", str(data), "--out", str(tmp_path / "m.safetensors"),
                 "--plant", "commonroad-std", "--epochs", "1"]) == 2
    assert "collected on plant 'two-track', not 'commonroad-std'" in capsys.readouterr().err
    assert not (tmp_path / "m.safetensors").exists()


def test_presets_fix_their_options_and_carry_their_name():
    ctrl = make_controller("tube-dnn+feedforward")
    assert ctrl.name == "tube-dnn+feedforward" and ctrl.config.feedforward is True
    with pytest.raises(InvalidInputError, match="feedforward: fixed by the preset"):
        make_controller("std+feedforward", feedforward=False)


def test_an_extra_controller_from_another_plant_is_refused_before_any_stage(tmp_path):
    out = tmp_path / "run"
    assert main(["reproduce", "--config", _quick_config(tmp_path, STUB, ["tube-dnn-paper"]),
                 "--out", str(out)]) == 2
    assert not (out / "stages").exists()
