"""The tube (Eq. 11-13), its margins and the Tube-MPC, against enumeration, sampling, closed
forms and forced solver failures."""

import itertools
from dataclasses import replace

import numpy as np
import pytest

from tubempc.control import Fallback, Observation, make_controller
from tubempc.control.bound import bound_from_samples, default_w_phys_path, load_bound
from tubempc.control.condensed import CondensedQP
from tubempc.control.lifting import MPCWeights
from tubempc.control.lqr import dlqr
from tubempc.control.mpc import CONSTRAINED_STATES
from tubempc.control.qp import QPStatus
from tubempc.control.tube import LQRWeights, build_tube
from tubempc.control.tube_mpc import TubeMPC, TubeMPCConfig
from tubempc.control.zonotope import box_tube_support
from tubempc.errors import InvalidInputError
from tubempc.vehicle import VehicleParams, nominal_model
from tubempc.vehicle.nominal import NominalSettings

N = MPCWeights().N_p  # [-] the controllers' horizon: previews are N long

V = 80 / 3.6


def _error_vertices(A_K, w_bar):
    """Every x~_1..x~_N from x~_0 = 0 with each w_j at a vertex of its box: (V, N+1, 4)."""
    N = len(w_bar)
    signs = np.array(list(itertools.product((-1.0, 1.0), repeat=4)))
    out = []
    for seq in itertools.product(range(16), repeat=N):
        x, traj = np.zeros(4), [np.zeros(4)]
        for j, s in enumerate(seq):
            x = A_K @ x + signs[s] * w_bar[j]
            traj.append(x)
        out.append(traj)
    return np.array(out)


def test_margins_equal_vertex_enumeration_4d():
    """Independent check: the margins are maxima over all 16^3 vertex sequences of the
    disturbance (a linear function is maximised at a vertex), with per-step boxes; rtol 1e-12.
    """
    m = nominal_model(V)
    w_bar = np.array([[0.02, 0.001, 0.03, 0.01], [0.01, 0.002, 0.02, 0.02],
                      [0.03, 0.0005, 0.01, 0.015]])
    tube = build_tube(m.A_d, m.B_d, w_bar, LQRWeights(R=10.0), N_c=3,
                      constrained_states=CONSTRAINED_STATES)
    X = _error_vertices(tube.A_K, w_bar)
    k = tube.K[0]
    for i in range(1, 4):
        np.testing.assert_allclose(tube.state_margin[i - 1], np.abs(X[:, i][:, [0, 3]]).max(0),
                                   rtol=1e-12)
        np.testing.assert_allclose(tube.half_width[i], np.abs(X[:, i]).max(0), rtol=1e-12)
    np.testing.assert_allclose(tube.input_margin, np.abs(X[:, :3] @ k).max(0), rtol=1e-12,
                               atol=1e-15)
    # The applied increment's ancillary part K (x~_j - x~_{j-1}), j = 1, 2; none at j = 0.
    rate = np.abs((X[:, 1:3] - X[:, 0:2]) @ k).max(0)
    np.testing.assert_allclose(tube.rate_margin, np.concatenate(([0.0], rate)), rtol=1e-12)


def test_held_last_input_takes_the_largest_margin_of_its_steps():
    """N_p = 3, N_c = 2: u_1 is applied at steps 1 and 2, so its margin is the larger of
    max |K x~_1| and max |K x~_2| over all vertex sequences; rtol 1e-12."""
    m = nominal_model(V)
    w_bar = np.array([[0.02, 0.001, 0.03, 0.01]] * 3)
    tube = build_tube(m.A_d, m.B_d, w_bar, LQRWeights(R=10.0), N_c=2,
                      constrained_states=CONSTRAINED_STATES)
    X = _error_vertices(tube.A_K, w_bar)
    k = tube.K[0]
    assert tube.input_margin[0] == 0.0
    assert tube.input_margin[1] == pytest.approx(np.abs(X[:, 1:3] @ k).max(), rel=1e-12)
    assert tube.input_margin[1] > np.abs(X[:, 1] @ k).max()  # step 2 is the binding one


def test_margins_equal_closed_form_for_a_constant_box_2d_and_4d():
    """With W_j = W the state margin is Eq. (13)'s sum_j ||diag(w) (A_K^j)^T a||_1; in 2-D
    (lateral position and velocity of a double integrator) and on the vehicle; rtol 1e-12."""
    m = nominal_model(V)
    w = np.array([0.04, 0.0005, 0.02, 0.007])
    tube = build_tube(m.A_d, m.B_d, np.tile(w, (10, 1)), LQRWeights(), N_c=10,
                      constrained_states=CONSTRAINED_STATES)
    for i in range(1, 11):
        powers = [np.linalg.matrix_power(tube.A_K, j) for j in range(i)]
        for c, state in enumerate((0, 3)):
            a = np.eye(4)[state]
            assert tube.state_margin[i - 1, c] == pytest.approx(
                box_tube_support(powers, w, a), rel=1e-12)
    A2 = np.array([[1.0, 0.05], [0.0, 1.0]])
    B2 = np.array([[0.00125], [0.05]])
    K2, _ = dlqr(A2, B2, np.eye(2), np.array([[1.0]]))
    A_K2 = A2 + B2 @ K2
    w2 = np.array([0.01, 0.02])
    signs = np.array(list(itertools.product((-1.0, 1.0), repeat=2)))
    for a in np.random.default_rng(1).normal(size=(5, 2)):
        brute = max(a @ sum(np.linalg.matrix_power(A_K2, 2 - j) @ (signs[s[j]] * w2)
                            for j in range(3)) for s in itertools.product(range(4), repeat=3))
        powers = [np.linalg.matrix_power(A_K2, j) for j in range(3)]
        assert box_tube_support(powers, w2, a) == pytest.approx(brute, rel=1e-12)


def test_sampled_error_trajectories_stay_in_the_tube():
    """x~+ = A_K x~ + w, w drawn from W (half the draws at vertices), 10^4 steps in 1000
    horizons of 10: every x~_i lies within the state margins and K x~_i within the input
    margins (support functions are exact upper bounds; tolerance 1e-12)."""
    m = nominal_model(100 / 3.6)
    w = np.array([0.04, 0.0005, 0.02, 0.007])
    tube = build_tube(m.A_d, m.B_d, np.tile(w, (10, 1)), LQRWeights(), N_c=10,
                      constrained_states=CONSTRAINED_STATES)
    rng = np.random.default_rng(3)
    for _ in range(1000):
        x = np.zeros(4)
        for i in range(10):
            assert abs(tube.K[0] @ x) <= tube.input_margin[i] + 1e-12
            draw = rng.choice([-1.0, 1.0], 4) if rng.random() < 0.5 else rng.uniform(-1, 1, 4)
            x = tube.A_K @ x + w * draw
            assert (np.abs(x[[0, 3]]) <= tube.state_margin[i] + 1e-12).all()


def test_gain_is_schur_stable_and_matches_the_dare():
    """K from the tube equals -(R + B'PB)^-1 B'PA with scipy's P; |eig(A_K)| < 1."""
    import scipy.linalg

    m = nominal_model(V)
    weights = LQRWeights()
    tube = build_tube(m.A_d, m.B_d, np.zeros((10, 4)), weights, N_c=10,
                      constrained_states=CONSTRAINED_STATES)
    P = scipy.linalg.solve_discrete_are(m.A_d, m.B_d, np.diag(weights.Q), [[weights.R]])
    K = -np.linalg.solve(weights.R + m.B_d.T @ P @ m.B_d, m.B_d.T @ P @ m.A_d)
    np.testing.assert_allclose(tube.K, K, rtol=1e-9)
    assert max(abs(np.linalg.eigvals(tube.A_K))) < 1.0


def _bound(w_row, nominal=NominalSettings(), params=VehicleParams()):
    samples = np.tile(np.asarray(w_row), (5, 1)) * np.linspace(0.2, 1.0, 5)[:, None]
    return bound_from_samples("W_phys", samples, nominal, params, {"test": True})


def test_tightened_bounds_subtract_the_margins():
    ctrl = make_controller("tube+uncut")  # the margins whole (the default cuts them to fit)
    obs = Observation(np.zeros(4), V, 0.85, np.zeros(N), 0.0, 0.0)
    tube = ctrl.tube_at(V)
    b = ctrl.tightened_bounds(obs, tube)
    u_lo, u_hi, y_lo, y_hi, du, floored = b.u_lo, b.u_hi, b.y_lo, b.y_hi, b.du_max, b.floored
    c = ctrl.config.constraints
    np.testing.assert_allclose(y_hi[:, 0], np.maximum(c.corridor - tube.state_margin[:, 0], 0))
    np.testing.assert_allclose(y_hi[:, 1], np.maximum(
        c.yaw_rate_bound(0.85, V) - tube.state_margin[:, 1], 0))
    np.testing.assert_allclose(u_hi, 0.5 - tube.input_margin)
    np.testing.assert_allclose(du, 0.03 - tube.rate_margin)
    assert du[0] == 0.03 and not floored and (u_lo == -u_hi).all() and (y_lo == -y_hi).all()


def test_a_huge_bound_floors_the_input_authority_and_says_so():
    big = _bound([0.2, 0.0084, 0.55, 0.29])  # the scratch prototype's componentwise max
    ctrl = TubeMPC(TubeMPCConfig(bound=big, statistic="max", fit_share=None))  # uncut
    obs = Observation(np.zeros(4), V, 0.85, np.zeros(N), 0.0, 0.0)
    b = ctrl.tightened_bounds(obs, ctrl.tube_at(V))
    u_hi, y_hi, du, floored = b.u_hi, b.y_hi, b.du_max, b.floored
    assert floored and (u_hi >= 0.05 - 1e-12).all() and (du >= 0.003 - 1e-12).all()
    assert y_hi[-1, 0] == 0.0  # the corridor is exhausted at i = N_p
    cmd = ctrl.step(obs)
    assert cmd.diagnostics.tightening_floored and np.isfinite(cmd.steering)


def test_solver_failure_falls_back_to_corrected_shifted_plan_then_feedback(monkeypatch):
    ctrl = make_controller("tube")
    obs = Observation(np.array([0.2, 0.0, 0.0, 0.0]), V, 0.85, np.full(N, 0.002), 0.0, 0.0)
    assert ctrl.step(obs).diagnostics.fallback == Fallback.NONE
    plan = ctrl._plan
    real = CondensedQP.solve

    def failing(self, *args, **kwargs):
        return replace(real(self, *args, **kwargs), status=QPStatus.FAILED)

    monkeypatch.setattr(CondensedQP, "solve", failing)
    moved = Observation(np.array([0.25, 0.01, 0.1, 0.02]), V, 0.85, np.full(N, 0.002), 0.0, 0.0)
    cmds = [ctrl.step(moved) for _ in range(plan.u.size)]
    K = ctrl.tube_at(V).K[0]
    for age, cmd in enumerate(cmds[:-1], start=1):
        assert cmd.diagnostics.fallback == Fallback.SHIFTED_PLAN
        expected = plan.u[age] + K @ (moved.x - plan.x_pred[age])  # Chisci's candidate
        assert cmd.steering == pytest.approx(np.clip(expected, -0.5, 0.5), abs=1e-12)
        np.testing.assert_array_equal(cmd.diagnostics.x_pred[:N + 1 - age],
                                      plan.x_pred[age:])
        assert np.isnan(cmd.diagnostics.x_pred[N + 1 - age:]).all()
    assert cmds[-1].diagnostics.fallback == Fallback.FEEDBACK
    assert cmds[-1].steering == pytest.approx(K @ moved.x, abs=1e-12)


def test_bound_file_round_trip_and_refusals(tmp_path):
    from tubempc.control.bound import save_bound

    b = _bound([0.05, 0.001, 0.03, 0.01])
    path = tmp_path / "w.json"
    save_bound(b, path)
    back = load_bound(path)
    for k in b.w_bar:
        np.testing.assert_array_equal(back.w_bar[k], b.w_bar[k])
    assert back.provenance == {"test": True} and back.samples == 5
    with pytest.raises(InvalidInputError, match="no such file"):
        load_bound(tmp_path / "missing.json")
    (tmp_path / "bad.json").write_bytes(path.read_bytes()[:40])
    with pytest.raises(InvalidInputError, match="not a readable bound file"):
        load_bound(tmp_path / "bad.json")
    (tmp_path / "other.json").write_text('{"format": "something else"}')
    with pytest.raises(InvalidInputError, match="not a tubempc-bound-1 file"):
        load_bound(tmp_path / "other.json")
    with pytest.raises(InvalidInputError, match="t_pre"):
        TubeMPCConfig(bound=back, nominal=NominalSettings(t_pre=0.3))
    with pytest.raises(InvalidInputError, match="vehicle parameters"):
        TubeMPCConfig(bound=back, params=VehicleParams(m=1600.0))
    with pytest.raises(InvalidInputError, match="statistic"):
        TubeMPCConfig(bound=back, statistic="q50")


def test_statistics_are_max_and_quantiles():
    """Independent check: numpy's max and 'higher' percentile of |w| per component."""
    rng = np.random.default_rng(0)
    w = rng.normal(size=(1000, 4))
    b = bound_from_samples("W_phys", w, NominalSettings(), VehicleParams(), {})
    np.testing.assert_array_equal(b.w_bar["max"][0], np.abs(w).max(0))
    np.testing.assert_array_equal(b.w_bar["q95"][0],
                                  np.percentile(np.abs(w), 95, axis=0, method="higher"))
    assert (b.w_bar["q90"] <= b.w_bar["q99"]).all() and (b.w_bar["q99"] <= b.w_bar["max"]).all()


def test_packaged_w_phys_matches_the_current_model_settings():
    b = load_bound(default_w_phys_path())
    b.check_settings(NominalSettings(), VehicleParams())  # raises on a mismatch
    assert b.name == "W_phys" and b.samples > 10_000 and b.rows == 1
    assert {"envelope", "episodes", "seed"} <= set(b.provenance)


@pytest.mark.parametrize("scenario", ["dlc-80-0.85", "dlc-100-0.3"])
def test_tube_mpc_completes_the_evaluation_scenarios(scenario):
    import tubempc

    res = tubempc.run("tube", scenario)
    m = res.metrics
    assert np.isfinite(res.log[["e_y", "e_phi", "v_y", "r", "delta_cmd"]].to_numpy()).all()
    for key in ("violation_steps", "clipped_steps", "slack_steps", "fallback_steps",
                "infeasible_steps", "floored_steps"):
        assert isinstance(getattr(m, key), int) and 0 <= getattr(m, key) <= m.steps
    assert m.tube is not None
    for share in (m.feasibility_rate, m.tube.containment, m.tube.containment_i1,
                  m.tube.containment_iN):
        assert 0.0 <= share <= 1.0
    assert 0 < m.tube.corridor_i1_frac < m.tube.corridor_iN_frac
    assert res.tube_half_width.shape == (m.steps, N + 1, 4)


def test_propagated_nominal_state_applies_K_times_the_error_and_reinitialises_outside():
    """Independent check: the command equals the QP solved from the previous plan's x_bar_1
    (with its nominal input as u_prev) plus K (x - x_bar_1); an error outside the hull of X~_1
    gives the re-initialised controller's command."""
    rho = np.full(N, 0.004)
    first = Observation(np.array([0.05, 0.01, 0.1, 0.02]), 25.0, 0.85, rho, 0.0, 0.0)
    ctrl = make_controller("tube", nominal_state="propagated")
    plan = ctrl.step(first).diagnostics
    assert not plan.propagated
    point = ctrl.point_at(25.0)
    x_bar, u_bar = plan.x_pred[1], float(plan.u_plan[0])
    error = 0.5 * point.tube.half_width[1]
    obs = replace(first, x=x_bar + error, u_prev=u_bar + 0.01)
    cmd = ctrl.step(obs)
    sol = point.qp.solve(x_bar, u_bar, None, rho, ctrl.bounds(obs, point), "daqp")
    assert sol.status == QPStatus.SOLVED and cmd.diagnostics.propagated
    assert cmd.steering == pytest.approx(float(sol.u[0]) + float(point.tube.K[0] @ error),
                                         abs=1e-12)
    ctrl.reset()
    ctrl.step(first)
    outside = replace(obs, x=x_bar + 1.5 * point.tube.half_width[1])
    measured = make_controller("tube")
    measured.step(first)
    cmd = ctrl.step(outside)
    assert not cmd.diagnostics.propagated
    assert cmd.steering == pytest.approx(measured.step(outside).steering, abs=1e-12)
    with pytest.raises(InvalidInputError, match="nominal_state"):
        make_controller("tube", nominal_state="drifting")
    with pytest.raises(InvalidInputError, match="nominal_state"):
        make_controller("tube-dnn-paper", nominal_state="propagated")


def test_joint_statistic_is_the_lowest_common_level_that_holds_jointly():
    """Independent check by direct counting: the q90 box holds >= 90 % of the samples in all
    components at once, and the box one level step lower does not."""
    from tubempc.control.bound import joint_statistic

    rng = np.random.default_rng(3)
    a = np.abs(rng.standard_t(3, size=(2000, 1, 4)) * [0.01, 0.001, 0.05, 0.02])
    box = joint_statistic(a, "q90")[0]
    held = np.mean((a[:, 0] <= box).all(axis=1))
    assert held >= 0.9
    levels = np.arange(90.0, 100.0 + 1e-9, 0.05)
    p = levels[[np.allclose(np.percentile(a[:, 0], q, axis=0, method="higher"), box)
                for q in levels].index(True)]
    assert p > 90.0  # the componentwise q90 box would hold less than 90 % jointly
    lower = np.percentile(a[:, 0], p - 0.05, axis=0, method="higher")
    assert np.mean((a[:, 0] <= lower).all(axis=1)) < 0.9
    np.testing.assert_array_equal(joint_statistic(a, "max"), a.max(axis=0))


def test_operating_point_boxes_round_trip_and_pick_the_bin(tmp_path):
    from tubempc.control.bound import UTILISATION_EDGES, bound_from_samples, save_bound

    rng = np.random.default_rng(0)
    u = rng.uniform(0.0, 1.3, 3000)
    w = rng.normal(size=(3000, 4)) * (0.01 + 0.05 * u)[:, None]  # wider near the limit
    b = bound_from_samples("W_phys", w, NominalSettings(), VehicleParams(), {}, "two-track", u)
    op = b.operating_point
    assert op.edges == UTILISATION_EDGES and sum(op.samples) == 3000
    widths = [box["q90"][0, 0] for box in op.w_bar]
    assert widths == sorted(widths) and widths[-1] > 3 * widths[0]
    assert [op.bin_of(x, 0.3) for x in (0.0, 0.19, 0.2, 0.99, 1.0, 5.0)] == [0, 0, 1, 4, 5, 5]
    save_bound(b, tmp_path / "w.json")
    again = load_bound(tmp_path / "w.json")
    for x, y in zip(again.operating_point.w_bar, op.w_bar, strict=True):
        np.testing.assert_array_equal(x["q95"], y["q95"])
    # the controller plans with the tube of the bin of max(|v r|, v^2 max|rho|) / (mu g)
    ctrl = make_controller("tube", w_phys_file=str(tmp_path / "w.json"), operating_point=True,
                           fit_share=None)  # the margins uncut
    obs = Observation(np.array([0.0, 0.0, 0.0, 0.1]), 25.0, 0.5, np.full(N, 0.001), 0.0, 0.0)
    expected = op.bin_of(max(25.0 * 0.1, 25.0**2 * 0.001) / (0.5 * 9.81), 0.5)
    assert expected == 2
    model = nominal_model(25.0)
    tube = build_tube(model.A_d, model.B_d, b.horizon("q90", N, expected), LQRWeights(),
                      ctrl.config.weights.N_c, CONSTRAINED_STATES)
    np.testing.assert_allclose(ctrl.tube_for(obs).state_margin, tube.state_margin, rtol=1e-12)
    straight = replace(obs, x=np.zeros(4), rho=np.zeros(N))  # bin 0: far from the limit
    assert ctrl.tube_for(straight).state_margin[-1, 0] < ctrl.tube_at(25.0).state_margin[-1, 0]
    save_bound(bound_from_samples("W_phys", w, NominalSettings(), VehicleParams(), {},
                                  "two-track"), tmp_path / "global.json")  # no utilisation
    with pytest.raises(InvalidInputError, match="no boxes by operating point"):
        make_controller("tube", operating_point=True, w_phys_file=str(tmp_path / "global.json"))


def test_boxes_by_utilisation_and_friction_are_each_cells_joint_box_and_the_controller_picks_them(
        tmp_path):
    """Each (utilisation, friction band) bin holds the joint box of exactly its samples
    (selected here by hand, independently of the bin arithmetic); the controller with
    friction_bands plans with the tube of the mu it knows."""
    from tubempc.control.bound import (
        FRICTION_EDGES,
        UTILISATION_EDGES,
        bound_from_samples,
        joint_statistic,
        save_bound,
    )

    rng = np.random.default_rng(1)
    n = 12000
    u, mu = rng.uniform(0.0, 1.3, n), rng.uniform(0.2, 1.0, n)
    w = rng.normal(size=(n, 4)) * (mu * (0.01 + 0.05 * u))[:, None]  # scales with mu
    b = bound_from_samples("W_phys", w, NominalSettings(), VehicleParams(), {}, "two-track",
                           u, mu)
    fb = b.by_friction
    assert fb.friction_edges == FRICTION_EDGES and fb.edges == UTILISATION_EDGES
    assert len(fb.w_bar) == 18 and sum(fb.samples) == n
    u_lo, u_hi = (0.0, *UTILISATION_EDGES), (*UTILISATION_EDGES, np.inf)
    mu_lo, mu_hi = (0.0, *FRICTION_EDGES), (*FRICTION_EDGES, np.inf)
    for f in range(3):
        for j in range(6):
            cell = (u >= u_lo[j]) & (u < u_hi[j]) & (mu >= mu_lo[f]) & (mu < mu_hi[f])
            k = fb.bin_of(0.5 * (u_lo[j] + min(u_hi[j], 2.0)),
                          0.5 * (mu_lo[f] + min(mu_hi[f], 1.0)))
            assert k == f * 6 + j and fb.samples[k] == cell.sum()
            np.testing.assert_array_equal(fb.w_bar[k]["q90"],
                                          joint_statistic(np.abs(w[cell])[:, None], "q90"))
    # the same utilisation holds a smaller box on low friction
    low, high = (fb.w_bar[fb.bin_of(0.9, m)]["q90"][0, 3] for m in (0.3, 0.85))
    assert low < 0.6 * high
    save_bound(b, tmp_path / "w.json")
    again = load_bound(tmp_path / "w.json")
    assert again.by_friction.friction_edges == FRICTION_EDGES
    for x, y in zip(again.by_friction.w_bar, fb.w_bar, strict=True):
        np.testing.assert_array_equal(x["q95"], y["q95"])
    ctrl = make_controller("tube", w_phys_file=str(tmp_path / "w.json"), operating_point=True,
                           friction_bands=True, fit_share=None)
    model = nominal_model(25.0)
    for mu_known in (0.3, 0.85):
        obs = Observation(np.array([0.0, 0.0, 0.0, 0.1]), 25.0, mu_known, np.zeros(N), 0.0, 0.0)
        k = fb.bin_of(25.0 * 0.1 / (mu_known * 9.81), mu_known)
        tube = build_tube(model.A_d, model.B_d, b.horizon("q90", N, k, by_friction=True),
                          LQRWeights(), ctrl.config.weights.N_c, CONSTRAINED_STATES)
        np.testing.assert_allclose(ctrl.tube_for(obs).state_margin, tube.state_margin,
                                   rtol=1e-12)
    with pytest.raises(InvalidInputError, match="friction_bands: needs operating_point"):
        make_controller("tube", w_phys_file=str(tmp_path / "w.json"), friction_bands=True)
    save_bound(bound_from_samples("W_phys", w, NominalSettings(), VehicleParams(), {},
                                  "two-track", u), tmp_path / "no_mu.json")
    assert load_bound(tmp_path / "no_mu.json").by_friction is None
    with pytest.raises(InvalidInputError,
                       match="friction_bands.*no boxes by operating point and friction"):
        make_controller("tube", w_phys_file=str(tmp_path / "no_mu.json"), operating_point=True,
                        friction_bands=True)


def test_the_jointly_calibrated_global_box_holds_its_level_and_the_controller_takes_it(
        tmp_path):
    """Every bound holds its statistics jointly calibrated as well (counted here directly:
    the joint q90 box holds >= 90 % of the samples in all four components at once, where the
    componentwise one holds fewer); it survives the file; `joint_box` plans with it, a file
    without it is refused by name, and the boxes by operating point take no `joint_box`."""
    import json

    from tubempc.control.bound import save_bound

    rng = np.random.default_rng(4)
    w = rng.standard_t(4, size=(4000, 4)) * [0.003, 0.001, 0.1, 0.02]
    b = bound_from_samples("W_phys", w, NominalSettings(), VehicleParams(), {}, "two-track")
    comp, joint = b.w_bar["q90"][0], b.joint["q90"][0]
    assert np.mean((np.abs(w) <= comp).all(axis=1)) < 0.75  # about 0.9^4
    assert 0.9 <= np.mean((np.abs(w) <= joint).all(axis=1)) < 0.91
    assert (joint > comp).all()
    save_bound(b, tmp_path / "w.json")
    again = load_bound(tmp_path / "w.json")
    for s in b.joint:
        np.testing.assert_array_equal(again.joint[s], b.joint[s])
    ctrl = make_controller("tube", w_phys_file=str(tmp_path / "w.json"), joint_box=True)
    np.testing.assert_array_equal(ctrl.config.w_bar(), np.repeat(b.joint["q90"], N, axis=0))
    plain = make_controller("tube", w_phys_file=str(tmp_path / "w.json"))
    np.testing.assert_array_equal(plain.config.w_bar(), np.repeat(b.w_bar["q90"], N, axis=0))
    assert (ctrl.tube_at(25.0).state_margin > plain.tube_at(25.0).state_margin).all()
    doc = json.loads((tmp_path / "w.json").read_text())
    del doc["w_bar_joint"]
    (tmp_path / "old.json").write_text(json.dumps(doc))
    make_controller("tube", w_phys_file=str(tmp_path / "old.json"))  # the default needs none
    with pytest.raises(InvalidInputError, match="joint_box: .*old.json.* no jointly"):
        make_controller("tube", w_phys_file=str(tmp_path / "old.json"), joint_box=True)
    with pytest.raises(InvalidInputError, match="joint_box"):
        make_controller("tube-dnn-paper", joint_box=True)


def test_the_tube_dnn_sizes_its_global_box_jointly_by_default_and_the_paper_s_per_component():
    """Round 6's adoption: `tube-dnn` plans with the joint boxes of its model's W_err,
    `tube-dnn+componentwise` and `tube-dnn-paper` with the componentwise ones; `tube` keeps
    the componentwise W_phys box."""
    from tubempc.control.bound import w_err_of

    ctrl = make_controller("tube-dnn")
    w_err = w_err_of(ctrl.config.model, "the package's model")
    np.testing.assert_array_equal(ctrl.config.w_bar(), w_err.joint["q90"][:N])
    for name in ("tube-dnn+componentwise", "tube-dnn-paper"):
        np.testing.assert_array_equal(make_controller(name).config.w_bar(),
                                      w_err.w_bar["q90"][:N])
    assert (w_err.joint["q90"][:N] > w_err.w_bar["q90"][:N]).all()
    assert not make_controller("tube").config.joint_box
