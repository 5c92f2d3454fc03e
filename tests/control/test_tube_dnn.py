"""The Tube-DNN-MPC: the residual it feeds the QP, its tube, its refusals, the closed loop."""

import numpy as np
import pytest

from tubempc.control import Fallback, Observation, make_controller
from tubempc.control.bound import w_err_of
from tubempc.control.lifting import MPCWeights
from tubempc.errors import InvalidInputError
from tubempc.learning.residual import filter_horizon, horizon_features
from tubempc.vehicle import NominalSettings, VehicleParams
from tubempc.vehicle.speed_grid import grid_speed

N = MPCWeights().N_p  # [-] the controllers' horizon: previews are N long

V = 90 / 3.6


def _obs(x, u_prev=0.0):
    return Observation(np.asarray(x, dtype=float), V, 0.6, np.full(N, 0.003), u_prev, 0.0)


def test_residual_sequence_is_the_filtered_network_along_the_shifted_plan(small_model_file):
    """Independent recomputation of W_f(k) from the plan, the network and Eq. 9; and the QP
    solved with it equals the controller's plan (atol 1e-12)."""
    path, model, _ = small_model_file
    ctrl = make_controller("tube-dnn", model_file=path)
    first = _obs([0.1, 0.01, 0.0, 0.0])
    xi0 = horizon_features(first.x, None, None, 1, 0.0, V, 0.6, N)
    W = filter_horizon(None, model.predict32(xi0), 0.9)
    cmd = ctrl.step(first)
    np.testing.assert_allclose(ctrl._w_f, W, atol=1e-12)
    plan = ctrl._plan
    second = _obs([0.12, 0.008, 0.05, 0.01], cmd.steering)
    xi1 = horizon_features(second.x, plan.x_pred, plan.u, 1, cmd.steering, V, 0.6, N)
    W = filter_horizon(W, model.predict32(xi1), 0.9)
    ctrl.step(second)
    np.testing.assert_allclose(ctrl._w_f, W, atol=1e-12)
    qp, tube = ctrl.qp_at(V), ctrl.tube_at(V)
    sol = qp.solve(second.x, second.u_prev, W, second.rho, ctrl.tightened_bounds(second, tube))
    np.testing.assert_allclose(ctrl._plan.u, sol.u, atol=1e-12)


def test_tube_uses_w_err_per_horizon_step(small_model_file):
    path, model, _ = small_model_file
    ctrl = make_controller("tube-dnn", model_file=path)
    w_err = w_err_of(model, "m").horizon("q90", N, joint=True)  # the default since round 6
    np.testing.assert_array_equal(ctrl._w_bar, w_err)
    tube = ctrl.tube_at(V)
    # X~_1 is the box W_err[0]; X~_2 adds A_K W_err[0] to the box W_err[1].
    np.testing.assert_allclose(tube.half_width[1], w_err[0], rtol=1e-12)
    np.testing.assert_allclose(tube.half_width[2],
                               np.abs(tube.A_K) @ w_err[0] + w_err[1], rtol=1e-12)


def test_reset_puts_the_filter_at_rest(small_model_file):
    ctrl = make_controller("tube-dnn", model_file=small_model_file[0])
    a = ctrl.step(_obs([0.1, 0.0, 0.0, 0.0])).steering
    ctrl.step(_obs([0.2, 0.0, 0.0, 0.0]))
    ctrl.reset()
    assert ctrl.step(_obs([0.1, 0.0, 0.0, 0.0])).steering == a


def test_refusals_name_the_problem(small_model_file, tmp_path):
    path = small_model_file[0]
    with pytest.raises(InvalidInputError, match="alpha"):
        make_controller("tube-dnn", model_file=path, alpha=0.5)
    from tubempc.vehicle import NominalSettings
    with pytest.raises(InvalidInputError, match="t_pre"):
        make_controller("tube-dnn", model_file=path, nominal=NominalSettings(t_pre=0.3))
    with pytest.raises(InvalidInputError, match="no such file|not found|missing"):
        make_controller("tube-dnn", model_file=tmp_path / "none.safetensors")


def test_solver_failure_falls_back(small_model_file, monkeypatch):
    from dataclasses import replace

    from tubempc.control.condensed import CondensedQP
    from tubempc.control.qp import QPStatus

    ctrl = make_controller("tube-dnn", model_file=small_model_file[0])
    ctrl.step(_obs([0.1, 0.0, 0.0, 0.0]))
    real = CondensedQP.solve
    monkeypatch.setattr(CondensedQP, "solve", lambda self, *a, **k: replace(
        real(self, *a, **k), status=QPStatus.FAILED))
    kinds = [ctrl.step(_obs([0.1, 0.0, 0.0, 0.0])).diagnostics.fallback for _ in range(N)]
    assert kinds == [Fallback.SHIFTED_PLAN] * (N - 1) + [Fallback.FEEDBACK]


@pytest.mark.parametrize("scenario", ["dlc-80-0.85", "dlc-100-0.3"])
def test_tube_dnn_completes_the_evaluation_scenarios(scenario, small_model_file):
    import tubempc

    res = tubempc.run("tube-dnn", scenario, model_file=small_model_file[0])
    m = res.metrics
    assert np.isfinite(res.log[["e_y", "e_phi", "delta_cmd"]].to_numpy()).all()
    assert m.controller == "tube-dnn" and m.tube is not None and 0 <= m.tube.containment <= 1
    for count in (m.violation_steps, m.slack_steps, m.fallback_steps, m.infeasible_steps):
        assert 0 <= count <= m.steps


def test_packaged_model_matches_the_current_model_settings():
    """The shipped model loads under the default nominal settings and vehicle parameters (the
    loader refuses any mismatch), carries its W_err and provenance, and drives the loop."""
    from tubempc.control.tube_dnn import default_model_path
    from tubempc.learning.model_file import load_model
    from tubempc.vehicle import NominalSettings, VehicleParams

    model = load_model(default_model_path(), NominalSettings(), VehicleParams())
    assert model.info.config.hidden == (256, 256, 256) and model.info.config.epochs == 1000
    assert w_err_of(model, "packaged").rows == N
    assert {"dataset", "rmse", "coverage_test"} <= set(model.info.provenance)
    ctrl = make_controller("tube-dnn")
    assert np.isfinite(ctrl.step(_obs([0.1, 0.0, 0.0, 0.0])).steering)


def _constant_network(model):
    """The model with a zero output layer: w_hat is the constant s_w b + m_w, J = 0."""
    import dataclasses

    layers = list(model.layers)
    W, b = layers[-1]
    layers[-1] = (np.zeros_like(W), np.linspace(-0.5, 0.5, b.size))
    return dataclasses.replace(model, layers=tuple(layers))


def _controller(model, bound=None, **options):
    from tubempc.control.tube_dnn import TubeDNNConfig, TubeDNNMPC

    bound = w_err_of(model, "test") if bound is None else bound
    return TubeDNNMPC(TubeDNNConfig(model=model, bound=bound,
                                    alpha=float(bound.provenance.get("alpha", 0.9)), **options))


def _episode(ctrl, n=6):
    out, u = [], 0.0
    for k in range(n):
        cmd = ctrl.step(_obs([0.1 - 0.01 * k, 0.005, 0.02, 0.01], u))
        out.append(cmd)
        u = cmd.steering
    return out


@pytest.mark.parametrize("options", [{"iterations": 3}, {"plan": "learned"},
                                     {"iterations": 3, "plan": "learned"}])
def test_options_reduce_to_the_paper_step_for_a_constant_residual(small_model_file, options):
    """With w_hat constant (J = 0, features irrelevant) re-evaluation cannot move the plan and
    the learned plan's LTV prediction is the LTI one with that residual: the same commands
    and plans as the offset step (both without the filter, alpha 0, and the same tube)."""
    from tubempc.control.bound import w_err_rollout_of

    model = _constant_network(small_model_file[1])
    bound = w_err_rollout_of(model, "test")  # alpha 0
    plain, other = (_episode(_controller(model, bound)),
                    _episode(_controller(model, bound, **options)))
    for a, b in zip(plain, other, strict=True):
        assert b.steering == pytest.approx(a.steering, abs=1e-10)
        np.testing.assert_allclose(b.diagnostics.x_pred, a.diagnostics.x_pred, atol=1e-10)


def test_iteration_reaches_a_fixed_point(small_model_file):
    """Iterated to a tight tolerance, the plan reproduces itself: the network re-evaluated along
    it (filter from the same W_f(k-1)) and the QP solved again give the same inputs."""
    from tubempc.control.qp import QPStatus

    model = small_model_file[1]
    ctrl = _controller(model, iterations=30, tolerance=1e-10)
    first = _obs([0.1, 0.01, 0.0, 0.0])
    ctrl.step(first)
    previous = ctrl._w_f.copy()
    second = _obs([0.12, 0.008, 0.05, 0.01], ctrl._plan.u[0])
    ctrl.step(second)
    plan = ctrl._plan
    xi = horizon_features(second.x, plan.x_pred, plan.u, 0, second.u_prev, V, 0.6, N)
    w = filter_horizon(previous, model.predict32(xi), ctrl.config.alpha)
    point = ctrl.point_at(V)
    again = point.qp.solve(second.x, second.u_prev, w, second.rho, ctrl.bounds(second, point))
    assert again.status == QPStatus.SOLVED
    np.testing.assert_allclose(again.u, plan.u, atol=1e-8)


def test_invalid_options_are_refused(small_model_file):
    for options, name in (({"iterations": 0}, "iterations"), ({"tolerance": -1.0}, "tolerance"),
                          ({"linearise": True}, "linearise")):  # a controller, not a flag
        with pytest.raises(InvalidInputError, match=name):
            make_controller("tube-dnn", model_file=small_model_file[0], **options)


def test_learned_plan_follows_the_rollout_linearised_by_finite_differences(small_model_file):
    """The learned plan's prediction equals stepping x_{i+1} = A_d x_i + B_d u_i + E_d rho_i +
    w_hat(z_i) + dw_i, where z_i are the states and inputs of the model rolled out (here, by
    `predict` in a loop) from x_k under the shifted previous plan, and dw_i the network's
    change from z_i to [x_i, u_i] by central differences of `predict` (not the Jacobian code):
    to first order, since the plan moves a little from the rollout."""
    model = small_model_file[1]
    ctrl = make_controller("tube-dnn-ltv", model_file=small_model_file[0])
    first = _obs([0.1, 0.01, 0.0, 0.0])
    ctrl.step(first)
    prev_plan = ctrl._plan
    second = _obs([0.11, 0.009, 0.02, 0.005], prev_plan.u[0])
    ctrl.step(second)
    plan = ctrl._plan
    m = ctrl.nominal.model(grid_speed(V, ctrl.config.speed_grid), ctrl.params)
    u_roll = np.append(prev_plan.u[1:], prev_plan.u[-1])
    x_roll = [second.x.copy()]
    for i in range(N):
        z = np.concatenate((x_roll[i], [u_roll[i], V, 0.6]))
        x_roll.append(m.A_d @ x_roll[i] + m.B_d[:, 0] * u_roll[i] + m.E_d[:, 0] * second.rho[i]
                      + model.predict(z))
    x = second.x.copy()
    for i in range(N):
        z = np.concatenate((x_roll[i], [u_roll[i], V, 0.6]))
        d = np.concatenate((x - x_roll[i], [plan.u[i] - u_roll[i]], [0.0, 0.0]))
        h = 1e-6
        dw = (model.predict(z + h * d) - model.predict(z - h * d)) / (2 * h)
        x = (m.A_d @ x + m.B_d[:, 0] * plan.u[i] + m.E_d[:, 0] * second.rho[i]
             + model.predict(z) + dw)
        np.testing.assert_allclose(plan.x_pred[i + 1], x, atol=1e-6)


def test_learned_rollout_kernel_equals_predict_and_the_jacobian(small_model_file):
    """`learned_rollout` (compiled, float32, reverse mode over the active units) against the
    float64 `predict` stepped in a loop and `ResidualModel.jacobian`, with and without the
    filter."""
    from tubempc.learning.residual import learned_rollout

    model = small_model_file[1]
    m = NominalSettings().model(V, VehicleParams())
    Wt, b = model.kernel_layers
    out_in = tuple(np.ascontiguousarray(W.T) for W in Wt)
    hidden = np.empty((len(Wt) - 1, 10, max(W.shape[1] for W in Wt)), dtype=np.float32)
    rng = np.random.default_rng(3)
    for alpha, previous in ((0.0, np.zeros((0, 4))), (0.7, 0.01 * rng.normal(size=(10, 4)))):
        x0 = np.array([0.1, 0.01, 0.05, 0.02])
        u, rho = 0.02 * rng.normal(size=10), 0.004 * rng.normal(size=10)
        X, w, J = learned_rollout(x0, u, rho, m.A_d, m.B_d, m.E_d, V, 0.6, previous, alpha,
                                  Wt, b, out_in, hidden)
        x = x0
        for i in range(10):
            z = np.concatenate((x, [u[i], V, 0.6]))
            w_i = (1 - alpha) * model.predict(z)
            if previous.size:
                w_i += alpha * previous[min(i + 1, 9)]
            np.testing.assert_allclose(w[i], w_i, rtol=1e-4, atol=1e-6)
            x = m.A_d @ x + m.B_d[:, 0] * u[i] + m.E_d[:, 0] * rho[i] + w[i]
            np.testing.assert_allclose(X[i + 1], x, atol=1e-12)
            np.testing.assert_allclose(J[i], (1 - alpha) * model.jacobian(z, range(5)),
                                       rtol=1e-4, atol=1e-6)


def test_non_finite_observation_is_refused_before_the_filter_moves(small_model_file):
    ctrl = make_controller("tube-dnn", model_file=small_model_file[0])
    ctrl.step(_obs([0.1, 0.0, 0.0, 0.0]))
    w_f = ctrl._w_f.copy()
    for bad in (_obs([np.nan, 0.0, 0.0, 0.0]), Observation(np.zeros(4), V, np.nan,
                                                            np.zeros(N), 0.0, 0.0)):
        with pytest.raises(InvalidInputError):
            ctrl.step(bad)
        np.testing.assert_array_equal(ctrl._w_f, w_f)
    with pytest.raises(InvalidInputError, match="v_x"):
        make_controller("std").step(Observation(np.zeros(4), np.nan, 0.6, np.zeros(N), 0.0, 0.0))
    with pytest.raises(InvalidInputError, match="solver"):
        make_controller("tube-dnn-ltv", model_file=small_model_file[0], solver="quadprog")
    with pytest.raises(InvalidInputError, match="feedforward"):
        make_controller("std", feedforward="false")


def test_paper_controller_by_name_is_the_default_step_and_refuses_the_extensions(
        small_model_file):
    path, _, _ = small_model_file
    paper = make_controller("tube-dnn-paper", model_file=path)
    dnn = make_controller("tube-dnn", model_file=path, operating_point=False,
                          feedforward=False)
    assert paper.name == "tube-dnn-paper"
    obs = Observation(np.array([0.1, 0.01, 0.05, 0.02]), 22.0, 0.85, np.full(N, 0.002), 0.0, 0.0)
    for _ in range(3):  # the same commands and plans, step after step
        a, b = paper.step(obs), dnn.step(obs)
        assert a.steering == b.steering
        np.testing.assert_array_equal(a.diagnostics.x_pred, b.diagnostics.x_pred)
    for option in ({"feedforward": True}, {"iterations": 2}, {"operating_point": True},
                   {"friction_bands": True}):
        with pytest.raises(InvalidInputError, match="not an option of the paper"):
            make_controller("tube-dnn-paper", model_file=path, **option)
    # Pinned, not inherited from tube-dnn's defaults.
    cfg = paper.config
    assert (cfg.iterations, cfg.feedforward, cfg.operating_point) == (1, False, False)
    assert type(paper).step is type(dnn).step  # the affine residual, not the LTV plan
    assert cfg.nominal.preview_kinematics == "rigid-body"  # its model file's (round 5)
    with pytest.raises(InvalidInputError, match="preview_kinematics"):  # not the model's
        make_controller("tube-dnn-paper", model_file=path,
                        nominal=NominalSettings(preview_kinematics="paper"))


def test_tube_dnn_plans_with_the_operating_point_tube_as_an_option():
    """With `operating_point` (the default until the tube that fits, docs/method.md) tube-dnn
    takes W_err's box of the step's utilisation bin |v_x r| / (mu g), the paper's controller
    the global box (the packaged model, whose bins hold enough samples to differ); the
    default now is the paper's global box cut to fit, the paper's controller uncut."""
    from tubempc.control.mpc import CONSTRAINED_STATES
    from tubempc.control.tube import build_tube

    default, paper = make_controller("tube-dnn"), make_controller("tube-dnn-paper")
    assert not default.config.operating_point and default.config.fit_share == 0.5
    assert paper.config.fit_share is None and not paper.config.operating_point
    dnn = make_controller("tube-dnn", operating_point=True, fit_share=None)
    assert not dnn.config.friction_bands
    cfg, v_x, mu = dnn.config, 22.0, 0.85
    model = cfg.nominal.model(v_x, cfg.params)

    def margin(w_bar):
        return build_tube(model.A_d, model.B_d, w_bar, cfg.lqr, cfg.weights.N_c,
                          CONSTRAINED_STATES).state_margin

    margins = []
    for utilisation in (0.1, 0.9):  # far from and near the limit
        obs = Observation(np.array([0.0, 0.0, 0.0, utilisation * mu * 9.81 / v_x]), v_x, mu,
                          np.zeros(N), 0.0, 0.0)
        b = cfg.bound.operating_point.bin_of(utilisation, mu)
        margins.append(dnn.tube_for(obs).state_margin)
        np.testing.assert_allclose(margins[-1], margin(
            cfg.bound.horizon(cfg.statistic, cfg.weights.N_p, b)), rtol=1e-12)
        np.testing.assert_allclose(paper.tube_for(obs).state_margin,
                                   margin(cfg.bound.horizon(cfg.statistic, N)), rtol=1e-12)
    assert not np.allclose(margins[0], margins[1])  # the bins' boxes differ
