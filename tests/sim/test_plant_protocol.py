"""The plant protocol: the built-in plant behind it, a third-party plant through every entry
point, plant parameters independent of the controller's, divergence stops the loop."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

import tubempc
from tubempc.control import make_controller
from tubempc.errors import InvalidInputError
from tubempc.experiments.cli import main
from tubempc.sim.closed_loop import simulate
from tubempc.sim.plants import PlantReport, TwoTrackPlant, make_plant, plant_names
from tubempc.sim.scenarios import get_scenario
from tubempc.vehicle import VehicleParams

STUB = "tests.sim.stub_plant:make_linear_plant"


def test_two_track_plant_holds_speed_and_drives_straight() -> None:
    """Physical fact: 25 m/s straight ahead for 2 s covers 50 m (tolerance 0.1 m: the PID holds
    the speed within ~0.05 m/s); the pose stays on the x axis (1e-9 m: no lateral force)."""
    plant = TwoTrackPlant()
    rep = plant.reset(0.0, 0.0, 0.0, 25.0)
    for _ in range(40):
        rep = plant.step(0.0, 0.05, mu=0.85, v_target=25.0)
    assert rep.X == pytest.approx(50.0, abs=0.1)
    assert abs(rep.Y) < 1e-9 and abs(rep.psi) < 1e-9 and rep.diverged == ""
    assert rep.v_x == pytest.approx(25.0, abs=0.05)
    assert rep.wheel_loads is not None
    assert sum(rep.wheel_loads) == pytest.approx(VehicleParams().m * 9.81, rel=1e-9)


def test_two_track_actuator_lags_the_command() -> None:
    """The actual angle the plant reports follows the first-order actuator: after one 50-ms
    interval of a 0.01 rad step (rate limit not reached), delta = 0.01 (1 - exp(-Ts / tau)),
    tolerance 2e-5 rad (the body motion does not act on the actuator)."""
    plant = TwoTrackPlant()
    plant.reset(0.0, 0.0, 0.0, 20.0)
    rep = plant.step(0.01, 0.05, mu=1.0, v_target=20.0)
    tau = VehicleParams().steer_tau
    assert rep.delta == pytest.approx(0.01 * (1 - math.exp(-0.05 / tau)), abs=2e-5)


def test_registry_lists_the_plants_and_refuses_unknown_ones() -> None:
    assert {"two-track", "commonroad-std", "commonroad-mb"} <= set(plant_names())
    with pytest.raises(InvalidInputError, match="plant: unknown 'nope'"):
        make_plant("nope")
    with pytest.raises(InvalidInputError, match="no 'missing'"):
        make_plant("tests.sim.stub_plant:missing")


def test_plant_parameters_are_independent_of_the_controller() -> None:
    """A heavier plant under an unchanged controller: the errors change, the controller's
    model does not (its QP at a speed is the one of Table I)."""
    base = tubempc.run("std", "dlc-80-0.85")
    heavy = tubempc.run("std", "dlc-80-0.85", plant_params={"mass": 1836.0})
    assert heavy.metrics.rmse_e_y_cg_m > 1.2 * base.metrics.rmse_e_y_cg_m
    assert make_controller("std").params == VehicleParams()
    with pytest.raises(InvalidInputError, match="wheelbase_m: not a vehicle parameter"):
        tubempc.run("std", "dlc-80-0.85", plant_params={"wheelbase_m": 3.0})


def test_a_third_party_plant_runs_through_simulate_and_the_cli(tmp_path) -> None:
    """The linear single-track stub is the nominal model's own physics (no preview term), so
    the Std MPC tracks it with a fraction of the two-track plant's error."""
    result = simulate(make_controller("std"), get_scenario("dlc-80-0.85"),
                      plant=make_plant(STUB))
    assert result.metrics.plant == "linear-single-track"
    assert not result.metrics.diverged and result.metrics.steps > 100
    assert result.metrics.rmse_e_y_m < 0.2
    out = tmp_path / "m.json"
    assert main(["simulate", "--controller", "examples.own_controller:make_preview_lqr",
                 "--scenario", "dlc-80-0.85", "--plant", STUB, "--json", str(out)]) == 0
    metrics = json.loads(out.read_text())
    assert metrics["controller"] == "preview-lqr-example"
    assert metrics["plant"] == "linear-single-track"


class _SpinningPlant(TwoTrackPlant):
    """The built-in plant that reports a spin-out at its 30th interval."""

    def __init__(self) -> None:
        super().__init__()
        self.k = 0

    def step(self, delta_cmd: float, dt: float, *, mu: float, v_target: float) -> PlantReport:
        self.k += 1
        rep = super().step(delta_cmd, dt, mu=mu, v_target=v_target)
        if self.k == 30:
            return PlantReport(rep.X, rep.Y, rep.psi, rep.v_x, rep.v_y, rep.r, rep.delta,
                               rep.a_y, diverged="spin-out (test)")
        return rep


def test_divergence_stops_the_run_and_is_reported() -> None:
    result = simulate(make_controller("std"), get_scenario("dlc-80-0.85"), plant=_SpinningPlant())
    m = result.metrics
    assert m.diverged is True and m.diverged_reason == "spin-out (test)"
    assert m.steps == 30 and len(result.log) == 30 and result.plans.shape[0] == 30


def test_leaving_the_task_stops_the_run() -> None:
    """A controller that steers hard left forever leaves the lane: the loop stops at the first
    step with |e_y| > 2 m and says so."""

    class Left:
        name, horizon = "left", 1
        sample_time, preview_time = 0.05, 0.4  # [s] plain attributes meet the protocol

        def reset(self) -> None:
            pass

        def step(self, obs):  # the protocol's signature
            return tubempc.control.Command(0.05)

    m = simulate(Left(), get_scenario("dlc-80-0.85")).metrics
    assert m.diverged is True and m.diverged_reason.startswith("left the task")
    assert m.steps < 200 and np.isfinite(m.rmse_e_y_m)
