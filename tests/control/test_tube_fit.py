"""The tube that follows the plan and fits (`follow_plan`, `fit_share`; docs/method.md): its
margins against an LP over the disturbance sequence, the cut at a known step, the boxes the
plan's operating points pick, and a closed loop that needs no slack."""

import numpy as np
import pytest
from scipy.optimize import linprog

from tubempc.control import MPCWeights, Observation, make_controller
from tubempc.control.bound import default_w_phys_path, load_bound
from tubempc.control.mpc import CONSTRAINED_STATES
from tubempc.control.tube import LQRWeights, TubeMaps, build_tube, cut_to_fit, tube_of
from tubempc.control.tube_mpc import TubeMPC, TubeMPCConfig
from tubempc.errors import InvalidInputError
from tubempc.sim.closed_loop import simulate
from tubempc.sim.scenarios import get_scenario
from tubempc.vehicle import nominal_model
from tubempc.vehicle.params import GRAVITY

V = 90 / 3.6
N_P, N_C = 6, 5


def _lp_max(A_K, w_bar, c_of_w):
    """Independent check: max of the linear function c . vec(w) over the boxes |w_j| <= w_bar_j
    by an LP (HiGHS), where `c_of_w` (n_w,) comes from simulating the error recursion."""
    res = linprog(-c_of_w, bounds=[(-b, b) for b in w_bar.ravel()], method="highs")
    assert res.status == 0
    return -res.fun


def _error_response(A_K, n):
    """x~_i as a matrix over vec(w_0..w_{n-1}), by running x~_{i+1} = A_K x~_i + w_i on the
    unit disturbances: (n+1, 4, 4 n)."""
    out = np.zeros((n + 1, 4, 4 * n))
    for i in range(n):
        out[i + 1] = A_K @ out[i]
        out[i + 1][:, 4 * i:4 * i + 4] += np.eye(4)
    return out


def test_per_step_margins_equal_an_lp_over_a_hand_built_box_sequence():
    """TubeMaps and tube_of on a box sequence that changes at every step equal an LP over the
    disturbance sequence for every state, input and increment margin; atol 1e-10."""
    m = nominal_model(V)
    tube = build_tube(m.A_d, m.B_d, np.zeros((N_P, 4)), LQRWeights(), N_C, CONSTRAINED_STATES)
    w_bar = np.array([[0.01, 0.0004, 0.01, 0.003], [0.03, 0.0008, 0.05, 0.01],
                      [0.05, 0.001, 0.12, 0.02], [0.02, 0.0006, 0.03, 0.008],
                      [0.06, 0.002, 0.2, 0.03], [0.01, 0.0002, 0.01, 0.002]])
    maps = TubeMaps.of(tube.K, tube.A_K, N_P, N_C, CONSTRAINED_STATES)
    state, inp, rate = maps.margins(w_bar)
    direct = tube_of(tube.K, tube.A_K, w_bar, N_C, CONSTRAINED_STATES)
    X = _error_response(tube.A_K, N_P)
    k = tube.K[0]
    for i in range(1, N_P + 1):
        for col, c in enumerate(CONSTRAINED_STATES):
            lp = _lp_max(tube.A_K, w_bar, X[i][c])
            assert state[i - 1, col] == pytest.approx(lp, abs=1e-10)
            assert direct.state_margin[i - 1, col] == pytest.approx(lp, abs=1e-10)
    per_step = [_lp_max(tube.A_K, w_bar, k @ X[j]) for j in range(N_P)]
    expected = np.array(per_step[:N_C])
    expected[-1] = max(per_step[N_C - 1:])  # the held last input covers steps N_C-1..N_P-1
    np.testing.assert_allclose(inp, expected, atol=1e-10)
    lp_rate = [0.0] + [_lp_max(tube.A_K, w_bar, k @ (X[j] - X[j - 1])) for j in range(1, N_C)]
    np.testing.assert_allclose(rate, lp_rate, atol=1e-10)
    np.testing.assert_allclose(direct.input_margin, inp, atol=1e-12)
    np.testing.assert_allclose(direct.rate_margin, rate, atol=1e-12)


def test_cut_to_fit_holds_from_the_first_step_that_does_not_fit():
    """Exact: margins 0.1 i of a bound whose room is 0.5 at share 0.5 fit up to i = 2 (0.2 <=
    0.25) and are held at 0.2 from step index 2 on; a second bound whose room shrinks (the
    yaw rate under a path's demand) is cut where 0.5 room is first passed; a first step that
    does not fit leaves no tightening."""
    margin = np.column_stack((0.1 * np.arange(1, 7), np.full(6, 0.04)))
    room = np.column_stack((np.full(6, 0.5), [0.2, 0.2, 0.2, 0.07, 0.2, 0.2]))
    cut, held = cut_to_fit(margin, room, 0.5)
    np.testing.assert_array_equal(cut[:, 0], [0.1, 0.2, 0.2, 0.2, 0.2, 0.2])
    np.testing.assert_array_equal(cut[:, 1], [0.04, 0.04, 0.04, 0.04, 0.04, 0.04])
    np.testing.assert_array_equal(held, [2, 3])
    cut, held = cut_to_fit(np.full((3, 1), 0.3), np.array([0.5]), 0.5)
    np.testing.assert_array_equal(cut[:, 0], 0.0)
    assert held.tolist() == [0]
    cut, held = cut_to_fit(np.full((3, 1), 0.1), np.array([0.5]), 0.5)
    assert held.tolist() == [3] and cut[:, 0].tolist() == [0.1] * 3


def test_cut_to_fit_caps_a_first_step_that_does_not_fit_at_the_share():
    """Exact: with `cap_first` a bound whose first step already exceeds the share is held at
    the share of its first step's room (0.25 of 0.5; 0.1 of a room of 0.2 that later grows),
    the other bounds are cut as without it, and the held step is still reported as 0."""
    margin = np.column_stack((np.full(4, 0.3), 0.1 * np.arange(1, 5), np.full(4, 0.3)))
    room = np.column_stack((np.full(4, 0.5), np.full(4, 0.5), [0.2, 0.2, 0.9, 0.9]))
    cut, held = cut_to_fit(margin, room, 0.5, cap_first=True)
    np.testing.assert_array_equal(cut[:, 0], [0.25] * 4)
    np.testing.assert_array_equal(cut[:, 1], [0.1, 0.2, 0.2, 0.2])
    np.testing.assert_array_equal(cut[:, 2], [0.1] * 4)
    assert held.tolist() == [0, 2, 0]
    dropped, held_too = cut_to_fit(margin, room, 0.5)
    np.testing.assert_array_equal(dropped[:, [0, 2]], 0.0)
    np.testing.assert_array_equal(dropped[:, 1], cut[:, 1])
    assert held_too.tolist() == held.tolist()


@pytest.mark.parametrize("cap", [False, True])
def test_a_first_step_that_does_not_fit_on_the_joint_box(cap):
    """At 115 km/h on mu 0.2 the joint W_phys box takes more than half the yaw-rate bound at
    i = 1: uncapped the bound is not tightened at all, capped it is tightened by half of mu g
    / v_x at every step; the cached bounds equal the plain computation either way."""
    ctrl = make_controller("tube+joint+cap-first" if cap else "tube+joint")
    v, mu = 115 / 3.6, 0.2
    obs = Observation(np.zeros(4), v, mu, np.zeros(ctrl.horizon), 0.0, 0.0)
    point = ctrl.point_for(obs)
    yaw = ctrl.config.constraints.yaw_rate_bound(mu, v)
    assert point.tube.state_margin[0, 1] > 0.5 * yaw  # the premise: step 1 does not fit
    fast, plain = ctrl.bounds(obs, point), ctrl.tightened_bounds(obs, point.tube)
    np.testing.assert_array_equal(fast.y_hi, plain.y_hi)
    np.testing.assert_allclose(fast.y_hi[:, 1], 0.5 * yaw if cap else yaw, rtol=1e-12)
    assert ctrl.tube_for(obs).held_from[1] == 0


def _follow(**options):
    return TubeMPC(TubeMPCConfig.from_options(bound=load_bound(default_w_phys_path()),
                                              operating_point=True, follow_plan=True,
                                              **options))


def test_plan_boxes_are_the_bins_of_each_steps_operating_point():
    """Without a plan, step i's box is that of the bin of v_x^2 |rho_i| / (mu g) (r = 0), and
    with a plan that of max(|v_x r_i|, v_x^2 |rho_i|) with r_i the shifted plan's; compared
    with the bound's own per-bin boxes (`DisturbanceBound.horizon`); exact."""
    ctrl = _follow(fit_share=0.5)
    mu, N = 0.6, ctrl.horizon
    utilisation = np.linspace(0.1, 1.3, N)  # crosses every bin edge 0.2 .. 1.0
    rho = utilisation * mu * GRAVITY / V**2
    obs = Observation(np.zeros(4), V, mu, rho, 0.0, 0.0)
    bound = ctrl.config.bound
    edges = np.array(bound.bins(False).edges)
    boxes, bins = ctrl.plan_boxes(obs)
    np.testing.assert_array_equal(bins, np.searchsorted(edges, utilisation, side="right"))
    for i, b in enumerate(bins):
        np.testing.assert_array_equal(boxes[i], bound.horizon("q90", N, int(b))[i])
    ctrl.step(Observation(np.array([0.0, 0.0, 0.0, 0.0]), V, mu, np.zeros(N), 0.0, 0.0))
    r_plan = ctrl._plan.x_pred[2:, 3]  # the plan's r_1.. seen from the next step
    obs = Observation(np.zeros(4), V, mu, np.zeros(N), 0.0, 0.0)
    _, bins = ctrl.plan_boxes(obs)
    u = np.abs(V * np.concatenate(([0.0], r_plan, [r_plan[-1]])))[:N] / (mu * GRAVITY)
    np.testing.assert_array_equal(bins, np.searchsorted(edges, u, side="right"))


def test_fitted_bounds_leave_the_room_and_the_step_reports_its_tube():
    """At a step near the limit on mu 0.3 (the boxes by utilisation exhaust the yaw-rate and
    rate bounds uncut), the cut bounds keep at least half the room of every bound, nothing is
    floored, and `tube_for` gives the sets of the step's boxes with the margins it applied.
    The room of the yaw rate is the bound less the path's steady yaw rate (`fit_path_room`)
    or the whole bound (the default)."""
    whole = _follow(fit_share=0.5)
    mu, N = 0.3, whole.horizon
    rho = np.full(N, 0.8 * mu * GRAVITY / V**2)
    obs = Observation(np.array([0.05, 0.0, 0.1, 0.8 * mu * GRAVITY / V]), V, mu, rho, 0.0, 0.0)
    b = whole.bounds(obs, whole.point_for(obs))
    assert not b.floored and (b.y_hi[:, 1] >= 0.5 * mu * GRAVITY / V - 1e-12).all()
    ctrl = _follow(fit_share=0.5, fit_path_room=True)
    mu, N = 0.3, ctrl.horizon
    rho = np.full(N, 0.8 * mu * GRAVITY / V**2)
    obs = Observation(np.array([0.05, 0.0, 0.1, 0.8 * mu * GRAVITY / V]), V, mu, rho, 0.0, 0.0)
    point = ctrl.point_for(obs)
    b = ctrl.bounds(obs, point)
    yaw = mu * GRAVITY / V
    room = yaw - V * rho
    assert not b.floored
    assert (b.y_hi[:, 0] >= 0.5 * 0.5 - 1e-12).all()
    assert (b.y_hi[:, 1] >= yaw - 0.5 * room - 1e-12).all()
    du_max = ctrl.params.delta_rate_max * ctrl.nominal.Ts
    assert (b.du_max >= 0.5 * du_max - 1e-12).all()
    tube = ctrl.tube_for(obs)
    boxes, _ = ctrl.plan_boxes(obs)
    np.testing.assert_allclose(tube.half_width[1], boxes[0], rtol=1e-12)  # X~_1 = W_0
    np.testing.assert_allclose(0.5 - tube.state_margin[:, 0], b.y_hi[:, 0], atol=1e-12)
    uncut = tube_of(tube.K, tube.A_K, boxes, ctrl.config.weights.N_c, CONSTRAINED_STATES)
    assert (uncut.rate_margin > 0.5 * du_max).any()  # the case needs the cut
    assert min(tube.held_from) < N


def test_options_are_refused_by_name():
    """Misuse is refused naming the option; follow_plan with the global box is that box."""
    cfg = TubeMPCConfig.from_options(bound=load_bound(default_w_phys_path()), follow_plan=True)
    assert not cfg.follows_plan
    with pytest.raises(InvalidInputError, match="fit_share"):
        _follow(fit_share=0.95)
    with pytest.raises(InvalidInputError, match="follow_plan"):
        _follow(nominal_state="propagated")
    with pytest.raises(InvalidInputError, match="fit_share"):
        make_controller("tube-dnn-paper", fit_share=0.5)
    with pytest.raises(InvalidInputError, match="fit_cap_first"):
        make_controller("tube-dnn-paper", fit_cap_first=True)
    with pytest.raises(InvalidInputError, match="fit_cap_first"):
        make_controller("tube", fit_cap_first="yes")


def test_closed_loop_with_the_fitted_tube_needs_no_slack_and_counts_what_it_holds():
    """A tuning lane change near the limit on mu 0.25 (70 km/h, severity 0.8): the Tube-MPC
    whose boxes follow the plan, cut to fit, solves every step without slack or floor, holds
    a bound on some steps and says so; its per-step corridor share stays within the fit."""
    m = simulate(make_controller("tube+plan-fit"), get_scenario("tune-dlc-70-0.25"),
                 duration=6.0).metrics
    assert m.feasibility_rate == 1.0 and m.floored_steps == 0 and not m.diverged
    assert m.tube is not None and m.tube.held_steps > 0
    assert len(m.tube.corridor) == MPCWeights().N_p and max(m.tube.corridor) <= 0.5 + 1e-12


@pytest.mark.parametrize("name", ["tube", "tube-dnn"])
def test_the_default_tube_controllers_plan_without_slack_on_a_tuning_lane_change(name):
    """The chosen default (the global box cut to fit half of each bound) on a tuning lane
    change (60 km/h, mu 0.5): every step solved without slack or floor, bounds held where
    the tube stops fitting, and no applied share of the corridor or the rate limit above
    0.5 (+1e-12)."""
    m = simulate(make_controller(name), get_scenario("tune-dlc-60-0.5")).metrics
    assert m.feasibility_rate == 1.0 and m.floored_steps == 0
    assert m.violation_steps == 0 and not m.diverged
    assert m.tube is not None and m.tube.held_steps > 0
    for bound, shares in (("corridor", m.tube.corridor), ("rate", m.tube.rate)):
        assert shares and max(shares) <= 0.5 + 1e-12, bound
