"""The hot-path implementations against their plain counterparts: the DAQP workspace against a
fresh DAQP solve and quadprog, the cached tightened bounds against computing them, the compiled
residual kernel and forward against the NumPy functions."""

import numpy as np
import pytest

from tubempc.control import Observation, make_controller
from tubempc.control.bound import bound_from_samples
from tubempc.control.lifting import MPCWeights
from tubempc.control.qp import DAQP_INF, DAQPWorkspace, QPStatus, solve_qp_stacked
from tubempc.control.tube_mpc import TubeMPC, TubeMPCConfig
from tubempc.learning.config import TrainingConfig, TrainingHistory
from tubempc.learning.features import Feature, n_features
from tubempc.learning.inference import ModelInfo, ResidualModel
from tubempc.learning.residual import (
    ActuatorPreview,
    filter_horizon,
    horizon_features,
    mlp_forward32,
    residual_sequence_kernel,
)
from tubempc.learning.standardiser import Standardiser
from tubempc.vehicle import VehicleParams
from tubempc.vehicle.nominal import NominalSettings

N = MPCWeights().N_p  # [-] the controllers' horizon: previews are N long

ARRAY_FIELDS = ("u_lo", "u_hi", "y_lo", "y_hi", "du_max")  # of QPBounds


def _random_qp(rng, n, m):
    M = rng.normal(size=(n, n))
    H = M @ M.T + n * np.eye(n)
    A = rng.normal(size=(m, n))
    hi = np.concatenate((np.full(n, 2.0), rng.uniform(0.1, 1.0, m)))
    return H, A, hi, -hi


def test_workspace_equals_a_fresh_solve_and_quadprog_in_any_order():
    """One workspace over a sequence of problems (and an infeasible one in the middle) gives
    what a fresh daqp.solve and quadprog give for each: no state carried between solves."""
    rng = np.random.default_rng(3)
    H, A, upper, lower = _random_qp(rng, 8, 20)
    ws = DAQPWorkspace(H, A)
    for k in range(30):
        f = rng.normal(size=8) * 5
        if k == 12:  # infeasible: a simple bound above its upper side
            lo = lower.copy()
            lo[0] = 3.0
            assert ws.solve(f, upper, lo).status == QPStatus.INFEASIBLE
            continue
        got = ws.solve(f, upper, lower)
        cold = solve_qp_stacked(H, f, A, upper, lower, "daqp")
        slow = solve_qp_stacked(H, f, A, upper, lower, "quadprog")
        assert got.status == QPStatus.SOLVED
        np.testing.assert_allclose(got.z, cold.z, atol=1e-12)
        np.testing.assert_allclose(got.z, slow.z, atol=1e-9)
        np.testing.assert_array_equal(got.active, cold.active)


@pytest.mark.parametrize("case", ["row lo > hi", "row against box", "lb > ub"])
def test_workspace_reports_infeasible_problems(case):
    """The cases of test_qp: crossed bounds (which DAQP's model API does not check itself) and
    a row that the box cannot reach; the workspace solves normally afterwards."""
    H, f, A = np.eye(2), np.array([-1.0, -1.0]), np.array([[1.0, 1.0]])
    upper, lower = np.full(3, DAQP_INF), np.full(3, -DAQP_INF)
    if case == "row lo > hi":
        lower[2], upper[2] = 1.0, 0.0
    elif case == "row against box":
        lower[2], lower[:2], upper[:2] = 3.0, -1.0, 1.0
    else:
        lower[:2], upper[:2] = (0.5, -1.0), (0.0, 1.0)
    ws = DAQPWorkspace(H, A)
    res = ws.solve(f, upper, lower)
    assert res.status == QPStatus.INFEASIBLE and np.isnan(res.z).all()
    assert solve_qp_stacked(H, f, A, upper, lower, "daqp").status == QPStatus.INFEASIBLE
    free = np.full(3, DAQP_INF)
    np.testing.assert_allclose(ws.solve(f, free, -free).z, [1.0, 1.0], atol=1e-12)


def test_absent_sides_at_daqp_infinity_are_absent():
    H = np.eye(2)
    ws = DAQPWorkspace(H, np.ones((1, 2)))
    upper = np.array([DAQP_INF, DAQP_INF, DAQP_INF])
    res = ws.solve(np.array([-3.0, -1.0]), upper, -upper)
    np.testing.assert_allclose(res.z, [3.0, 1.0], atol=1e-12)


@pytest.mark.parametrize("name", ["std", "tube"])
def test_cached_bounds_equal_the_plain_ones(name):
    ctrl = make_controller(name)
    for v, mu in ((16.7, 0.3), (22.2, 0.85), (33.3, 1.0), (27.8, 0.2)):
        obs = Observation(np.zeros(4), v, mu, np.zeros(N), 0.0, 0.0)
        point = ctrl.point_at(v)
        fast = ctrl.bounds(obs, point)
        if name == "tube":
            plain = ctrl.tightened_bounds(obs, point.tube)
        else:
            plain = ctrl.nominal_bounds(obs)
        for field in ARRAY_FIELDS:
            np.testing.assert_array_equal(getattr(fast, field), getattr(plain, field))
        assert fast.floored == plain.floored


def test_cached_bounds_keep_the_floor_and_the_exhausted_corridor():
    big = bound_from_samples("W_phys", np.tile([0.2, 0.0084, 0.55, 0.29], (5, 1)),
                             NominalSettings(), VehicleParams(), {"test": True})
    ctrl = TubeMPC(TubeMPCConfig(bound=big, statistic="max", fit_share=None))  # uncut
    obs = Observation(np.zeros(4), 22.2, 0.85, np.zeros(N), 0.0, 0.0)
    point = ctrl.point_at(22.2)
    fast, plain = ctrl.bounds(obs, point), ctrl.tightened_bounds(obs, point.tube)
    assert fast.floored and plain.floored and fast.y_hi[-1, 0] == 0.0
    for field in ARRAY_FIELDS:
        np.testing.assert_array_equal(getattr(fast, field), getattr(plain, field))


def test_prepare_builds_the_band_and_points_are_reused():
    ctrl = make_controller("tube")
    ctrl.prepare(22.0, 22.5)
    assert len(ctrl._points) == 11  # 22.00 .. 22.50 on the 0.05 m/s grid
    assert ctrl.point_at(22.21) is ctrl.point_at(22.19) and len(ctrl._points) == 11


@pytest.mark.slow
def test_residual_kernel_equals_features_forward_and_filter(small_model_file):
    """Equal (to float32 rounding) to filter_horizon(previous, predict32(horizon_features(...)),
    alpha) with and without a plan, with a plan older than its length, from a filter at rest."""
    model = small_model_file[1]
    weights, biases = model.kernel_layers
    rng = np.random.default_rng(5)
    plan_x, plan_u = rng.normal(size=(11, 4)) * 0.1, rng.normal(size=10) * 0.05
    x, previous = rng.normal(size=4) * 0.1, rng.normal(size=(10, 4)) * 0.01
    xi32 = np.empty((10, 7), dtype=np.float32)
    for age, plan, prev in ((1, True, None), (3, True, previous), (14, True, previous),
                            (1, False, previous), (1, False, None)):
        px, pu = (plan_x, plan_u) if plan else (None, None)
        expected = filter_horizon(prev, model.predict32(
            horizon_features(x, px, pu, age, 0.02, 25.0, 0.6, 10)), 0.9)
        got = residual_sequence_kernel(
            x, np.zeros((0, 4)) if px is None else px, np.zeros(0) if pu is None else pu, age,
            0.02, 25.0, 0.6, np.zeros((0, 4)) if prev is None else prev, 0.9, weights, biases,
            xi32, 0.0, np.zeros(0), 1.0, 1.0, 1.0)
        # numba's and NumPy's BLAS may round the float32 products differently: a few ulps
        np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-9)
        np.testing.assert_array_equal(xi32, horizon_features(x, px, pu, age, 0.02, 25.0, 0.6,
                                                             10).astype(np.float32))


def random_model(features: str, seed: int = 0) -> ResidualModel:
    """An untrained model of the feature set (random weights of realistic scale)."""
    rng = np.random.default_rng(seed)
    n_in, hidden = n_features(features), (16, 16)
    sizes = (n_in, *hidden, 4)
    layers = tuple((rng.normal(size=(o, i)) / np.sqrt(i), rng.normal(size=o) * 0.1)
                   for i, o in zip(sizes[:-1], sizes[1:], strict=True))
    info = ModelInfo(TrainingConfig(hidden=hidden, features=features),
                     TrainingHistory((1.0,), (1.0,)), NominalSettings(),
                     VehicleParams().fingerprint(), "test")
    scale = np.array([0.1, 0.02, 0.2, 0.05, 0.02, 25.0, 0.6, 0.02, 0.005, 0.005])[:n_in]
    return ResidualModel(layers, Standardiser(np.zeros(n_in), scale),
                         Standardiser(np.zeros(4), np.full(4, 0.01)), info)


def test_residual_kernel_with_the_mismatch_features_equals_the_plain_path():
    """The `mismatch` features: the kernel's actual angle (propagated through the actuator law
    with the plan's inputs, the rate limit binding on a large step) and curvatures equal
    horizon_features', and so does the filtered forward."""
    model = random_model("mismatch")
    weights, biases = model.kernel_layers
    rng = np.random.default_rng(7)
    plan_x, plan_u = rng.normal(size=(11, 4)) * 0.1, rng.normal(size=10) * 0.05
    plan_u[3] = 0.4  # a step the rate limit (0.03 rad per step) cuts
    x, previous = rng.normal(size=4) * 0.1, rng.normal(size=(10, 4)) * 0.01
    rho = rng.normal(size=10) * 0.01
    act = ActuatorPreview(0.01, rho, 0.05, 0.05, 0.6)
    xi32 = np.empty((10, 10), dtype=np.float32)
    for age, plan, prev in ((1, True, None), (3, True, previous), (1, False, previous)):
        px, pu = (plan_x, plan_u) if plan else (None, None)
        xi = horizon_features(x, px, pu, age, 0.02, 25.0, 0.6, 10, act)
        expected = filter_horizon(prev, model.predict32(xi), 0.9)
        got = residual_sequence_kernel(
            x, np.zeros((0, 4)) if px is None else px, np.zeros(0) if pu is None else pu, age,
            0.02, 25.0, 0.6, np.zeros((0, 4)) if prev is None else prev, 0.9, weights, biases,
            xi32, act.delta, rho, act.Ts, act.tau, act.rate_max)
        np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-9)
        np.testing.assert_array_equal(xi32, xi.astype(np.float32))
    np.testing.assert_array_equal(xi[:, Feature.RHO], rho)
    np.testing.assert_array_equal(xi[:, Feature.RHO_NEXT], [*rho[1:], rho[-1]])


def test_actuator_propagation_equals_the_plants_actuator():
    """The horizon's actual angle against the two-track plant's own actuator state (its 1-ms
    RK4, the command held per 50-ms step), through small steps (the lag alone), steps where
    the rate limit binds for part of the step and steps where it binds throughout: within
    1e-6 rad (the plant integrates the clipped rate numerically; clipping the lag's step
    instead errs by 2e-3 rad here)."""
    from tubempc.vehicle.plant import Plant, PlantState, initial_plant_state

    p = VehicleParams()
    plant = Plant(p)
    commands = np.array([0.005, 0.02, 0.06, 0.10, 0.2, 0.2, 0.15, 0.0, -0.04, -0.05])
    state = initial_plant_state(0.0, 0.0, 0.0, 22.0, p)
    plant_delta = []
    for u in commands:
        plant_delta.append(float(state[PlantState.DELTA]))
        state = plant.step(state, float(u), 0.0, 0.85, 0.05).state
    act = ActuatorPreview(0.0, np.zeros(10), 0.05, p.steer_tau, p.delta_rate_max)
    xi = horizon_features(np.zeros(4), np.zeros((11, 4)), commands, 0, 0.0, 22.0, 0.85, 10, act)
    np.testing.assert_allclose(xi[:, Feature.DELTA_ACTUAL], plant_delta, atol=1e-6)
    moved = np.abs(np.diff(plant_delta))
    assert moved.max() == pytest.approx(p.delta_rate_max * 0.05, rel=1e-3)  # the limit bound


def test_compiled_forward_equals_predict32(small_model_file):
    model = small_model_file[1]
    xi = np.random.default_rng(2).normal(size=(50, 7)).astype(np.float32)
    np.testing.assert_allclose(mlp_forward32(xi, *model.kernel_layers),
                               model.predict32(xi.astype(np.float64)), rtol=1e-5, atol=1e-7)
