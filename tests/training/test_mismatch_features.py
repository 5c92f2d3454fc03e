"""The `mismatch` feature set (issue: a learned model that explains the mismatch): the data
carry the actual steering angle and the next curvature, training and the model file record the
set, and the Tube-DNN-MPC builds the same features along its plan as the data hold."""

from __future__ import annotations

import numpy as np
import pytest

from tubempc.control import make_controller
from tubempc.control.lifting import MPCWeights
from tubempc.errors import InvalidInputError
from tubempc.learning.config import TrainingConfig
from tubempc.learning.features import FEATURE_SETS, Feature
from tubempc.learning.model_file import load_model, save_model
from tubempc.sim.closed_loop import simulate
from tubempc.sim.scenarios import get_scenario
from tubempc.training.collect import EpisodeSpec, run_episodes, sample_episodes
from tubempc.training.pipeline import train_model
from tubempc.vehicle.nominal import NominalSettings
from tubempc.vehicle.params import VehicleParams

NOMINAL, PARAMS = NominalSettings(), VehicleParams()


def test_dataset_holds_the_actual_angle_and_the_next_curvature(small_dataset):
    ds = small_dataset
    spec: EpisodeSpec = sample_episodes(ds_envelope(ds), 1, 11, PARAMS)[0]
    data = run_episodes([spec], 1, hold_s=ds_envelope(ds).excitation_hold_s, progress=False)[0]
    rows = ds.episode == spec.index
    n = int(rows.sum())
    np.testing.assert_array_equal(ds.delta[rows], data.delta[:n])  # the plant's actual angle
    np.testing.assert_array_equal(ds.rho_next[rows], data.rho[1:n + 1])
    np.testing.assert_array_equal(ds.rho_next[rows][:-1], ds.rho[rows][1:])
    # the actuator lags the command: the two differ where the command moves
    assert np.abs(ds.delta - ds.xi[:, Feature.DELTA_F]).max() > 1e-3
    X = ds.features("mismatch")
    assert X.shape == (len(ds.w), 10)
    np.testing.assert_array_equal(X[:, :7], ds.features("paper"))


def ds_envelope(ds):
    from tubempc.training.collect import Envelope

    env = Envelope(speed_kmh=tuple(ds.meta["envelope"]["speed_kmh"]),
                   profile_share=ds.meta["envelope"]["profile_share"])
    assert env.as_dict() == ds.meta["envelope"]
    return env


@pytest.fixture(scope="module")
def mismatch_model(small_dataset, tmp_path_factory):
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        model, report = train_model(small_dataset, TrainingConfig(hidden=(32, 32), epochs=40,
                                                                  features="mismatch"),
                                    progress=False)
    finally:
        torch.set_num_threads(threads)
    path = tmp_path_factory.mktemp("mismatch") / "m.safetensors"
    save_model(path, model)
    return path, model, report


def test_training_records_the_feature_set_and_the_file_round_trips(mismatch_model):
    path, model, report = mismatch_model
    assert model.n_features == 10 and model.info.config.features == "mismatch"
    back = load_model(path, NOMINAL, PARAMS)
    assert back.info.config.features == "mismatch"
    xi = np.random.default_rng(0).normal(size=(5, 10)) * 0.01
    np.testing.assert_array_equal(back.predict(xi), model.predict(xi))
    with pytest.raises(InvalidInputError, match="xi"):
        model.predict(np.zeros((1, 7)))  # the paper's width is not this model's
    assert report.w_err.w_bar["q90"].shape == (MPCWeights().N_p, 4)
    assert set(report.rmse["test"]) == {"zero", "least_squares", "network"}


def test_feature_names_must_match_the_recorded_set(mismatch_model, tmp_path):
    import json

    from safetensors import safe_open
    from safetensors.numpy import save_file

    path = mismatch_model[0]
    with safe_open(path, framework="numpy") as f:
        meta, tensors = f.metadata(), {k: f.get_tensor(k) for k in f.keys()}
    header = json.loads(meta["tubempc"])
    header["feature_names"] = list(FEATURE_SETS["paper"])
    bad = tmp_path / "bad.safetensors"
    save_file(tensors, bad, {"tubempc": json.dumps(header)})
    with pytest.raises(InvalidInputError, match="bad.safetensors.*feature set 'mismatch'"):
        load_model(bad, NOMINAL, PARAMS)


def test_tube_dnn_runs_with_the_mismatch_model_on_both_paths(mismatch_model):
    """Along a closed loop the compiled kernel's residual equals the plain composition
    (features with the actuator preview, float32 forward, filter) at every step; the
    linearised variant refuses the set by name."""
    from tubempc.control.interface import Observation
    from tubempc.learning.residual import actuator_step, filter_horizon, horizon_features

    path, model = mismatch_model[0], mismatch_model[1]
    ctrl = make_controller("tube-dnn", model_file=path)
    res = simulate(ctrl, get_scenario("dlc-80-0.85"), duration=3.0)
    assert not res.metrics.diverged and res.metrics.fallback_steps == 0
    log = res.log
    ctrl.reset()
    previous, plan = None, None
    for k in range(0, len(log), 5):
        row = log.iloc[k]
        rho = np.linspace(row["rho"], 0.8 * row["rho"], ctrl.horizon)
        obs = Observation(row[["e_y", "e_phi", "v_y", "r"]].to_numpy(float), row["v_x"], 0.85,
                          rho, row["delta_cmd"], row["delta"])
        xi = horizon_features(obs.x, None if plan is None else plan.x_pred,
                              None if plan is None else plan.u, ctrl._plan_age + 1,
                              obs.u_prev, obs.v_x, obs.mu, ctrl.horizon,
                              ctrl.actuator_preview(obs))
        want = filter_horizon(previous, model.predict32(xi), ctrl.config.alpha)
        got = ctrl.residual_sequence(obs)
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-10)
        # slot 0 holds the measured angle, slot 1 the angle after slot 0's command
        assert xi[0, Feature.DELTA_ACTUAL] == row["delta"]
        assert xi[1, Feature.DELTA_ACTUAL] == actuator_step(
            row["delta"], xi[0, Feature.DELTA_F], 0.05, PARAMS.steer_tau, PARAMS.delta_rate_max)
        ctrl.solve_tube(obs, got)
        previous, plan = got, ctrl._plan
    with pytest.raises(InvalidInputError, match="paper's features only"):
        make_controller("tube-dnn-ltv", model_file=path)
    with pytest.raises(InvalidInputError, match="model_file.*paper's features"):
        make_controller("tube-dnn-paper", model_file=path)
    bad = Observation(np.zeros(4), 22.0, 0.85, np.zeros(3), 0.0, 0.0)  # a short preview
    for c in (ctrl, make_controller("tube-dnn", model_file=path, iterations=2)):
        c.prepare(21.5, 22.5)
        with pytest.raises(InvalidInputError, match="rho"):
            c.step(bad)
