"""The peers: each against an independent computation (the true path, closed-form geometry, a
long-horizon Std MPC, the paper's linear model), their fallbacks, and the registry and CLI."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from tubempc.control import PEERS, MPCWeights, make_controller
from tubempc.control.geometric import local_path, understeer_gradient
from tubempc.control.interface import Fallback, Observation
from tubempc.control.mpc import ConstraintSet
from tubempc.control.qp import QPStatus
from tubempc.errors import InvalidInputError
from tubempc.experiments.cli import main
from tubempc.reference.paths import s_curve
from tubempc.reference.preview import curvature_preview, tracking_errors
from tubempc.sim.closed_loop import simulate
from tubempc.sim.scenarios import get_scenario
from tubempc.vehicle.nominal import continuous_matrices
from tubempc.vehicle.params import VehicleParams

P = VehicleParams()


def _obs(x, v_x=20.0, rho=None, n=10, u_prev=0.0, delta=0.0):
    rho = np.zeros(n) if rho is None else np.asarray(rho, dtype=float)
    return Observation(np.asarray(x, dtype=float), v_x, 0.85, rho, u_prev, delta)


@pytest.mark.parametrize("s0, offset, dpsi", [(60.0, 0.4, 0.05), (95.0, -0.7, -0.08),
                                              (130.0, 0.1, 0.0)])
def test_local_path_lies_on_the_true_path(s0, offset, dpsi):
    """Rebuilt from e_y,p, e_phi,p and the previewed curvature alone, the local path lies on
    the true S-bend: within 1 cm and 3 mrad ahead of the CG (2 s of preview; the error of
    interpolating the curvature samples), within 2 cm behind (extrapolated)."""
    path = s_curve(0.02, 80.0, 20.0, 60.0)
    v, t_pre, Ts, n = 20.0, 0.2, 0.05, 40
    X, Y = path.position(s0)
    psi0 = float(path.heading(s0))
    X, Y, psi = X - offset * math.sin(psi0), Y + offset * math.cos(psi0), psi0 + dpsi
    err = tracking_errors(X, Y, psi, v, path, t_pre, s0)
    obs = _obs([err.e_y, err.e_phi, 0.0, 0.0], v,
               curvature_preview(path, err.s_preview, v, Ts, n))
    pts = local_path(obs, t_pre * v, v * Ts)
    c, s = math.cos(psi), math.sin(psi)
    world = np.column_stack((X + c * pts[:, 0] - s * pts[:, 1], Y + s * pts[:, 0] + c * pts[:, 1]))
    proj = np.array([path.project(p, s0 + x) for p, x in zip(world, pts[:, 0], strict=True)])
    ahead = pts[:, 0] > 0
    assert np.abs(proj[ahead, 1]).max() < 0.01 and np.abs(proj[:, 1]).max() < 0.02
    heading = np.array([float(path.heading(sp)) for sp in proj[:, 0]]) - psi
    assert np.abs(heading - pts[:, 2])[ahead].max() < 3e-3
    assert pts[-1, 0] > t_pre * v + 0.9 * n * v * Ts  # it reaches (about) the preview's end


def test_pure_pursuit_equals_the_closed_form_on_a_straight_path():
    """Straight path, CG offset e, no heading error: the look-ahead point is at lateral -e and
    distance L_d from the rear axle, so kappa = -2 e / L_d^2 and
    delta = atan(L kappa) + K_us v^2 kappa (Coulter 1992)."""
    v, e = 20.0, 0.3
    ctrl = make_controller("pure-pursuit")
    L_d = max(ctrl.config.k_v * v, ctrl.config.L_min)
    kappa = -2 * e / L_d**2
    want = math.atan(P.wheelbase * kappa) + understeer_gradient(P) * v * v * kappa
    got = ctrl.step(_obs([e, 0.0, 0.0, 0.0], v, n=ctrl.horizon)).steering
    assert got == pytest.approx(want, rel=1e-6)
    # the understeer gradient itself: m / L (l_r / C_f - l_f / C_r) with Table I's axles
    assert understeer_gradient(P) == pytest.approx(1530 / 2.78 * (1.68 - 1.10) / 5e4)


def test_stanley_equals_the_closed_form_on_a_straight_path():
    """Straight path: the front axle's offset is e_y,p - (L_pre - l_f) sin(e_phi) across a line
    of heading -e_phi, so delta = -e_phi - atan(k e_fa / (k_soft + v)) - k_yaw r."""
    v, e_y, e_phi, r = 25.0, 0.2, 0.04, 0.03
    ctrl = make_controller("stanley", k_yaw=0.1)
    L_pre = ctrl.nominal.t_pre * v
    e_fa = e_y - (L_pre - P.l_f) * math.sin(e_phi)
    cfg = ctrl.config
    want = -e_phi - math.atan(cfg.k * e_fa / (cfg.k_soft + v)) - 0.1 * r
    got = ctrl.step(_obs([e_y, e_phi, 0.0, r], v, n=ctrl.horizon)).steering
    assert got == pytest.approx(want, abs=2e-4)  # the nearest of 0.25-m path samples


def test_preview_lqr_equals_an_unconstrained_long_horizon_std_mpc():
    """The preview LQR's first input is the limit of the finite-horizon optimum: the Std MPC
    with the same weights, horizon 200, loose constraints and the preview padded with zeros
    (the LQR's assumption beyond its register) gives the same input to 1e-6 rad."""
    v = 22.0
    lqr = make_controller("preview-lqr")
    scale = lqr.config.r_scale
    w = MPCWeights(R_u=1200.0 * scale, R_du=20.0 * scale, N_p=200, N_c=200)
    mpc = make_controller("std", weights=w, constraints=ConstraintSet(100.0, 100.0))
    rng = np.random.default_rng(3)
    for _ in range(3):
        x = rng.normal(0.0, [0.01, 0.002, 0.01, 0.002])  # small: the rate limit stays idle
        rho = rng.normal(0.0, 4e-4, lqr.horizon)
        u_prev = float(rng.normal(0.0, 0.001))
        u_lqr = lqr.step(_obs(x, v, rho, u_prev=u_prev)).steering
        cmd = mpc.step(_obs(x, v, np.concatenate((rho, np.zeros(200 - rho.size))),
                            u_prev=u_prev))
        assert cmd.diagnostics.status == QPStatus.SOLVED
        assert abs(cmd.steering - u_prev) < 0.02  # the rate limit (0.03 rad) was not active
        assert u_lqr == pytest.approx(cmd.steering, abs=1e-7)  # |u - u_prev| ~ 1e-3


def test_nmpc_model_linearises_to_the_papers_matrices():
    """At zero slip on a straight path the NMPC's single-track model has the Jacobian of
    Eq. (3)-(4) with the preview point's L_pre r term (rigid-body kinematics), and the actuator
    row (u - delta) / tau; the Magic Formula's slope is Table I's stiffness."""
    ca = pytest.importorskip("casadi")
    from tubempc.control.nmpc import single_track_rhs

    v, t_pre = 25.0, 0.2
    z, u = ca.SX.sym("z", 5), ca.SX.sym("u")
    f = single_track_rhs(ca, z, u, v, 0.85, 0.0, t_pre * v, P)
    J = ca.Function("J", [z, u], [ca.jacobian(f, ca.vertcat(z, u))])
    got = np.array(J(np.zeros(5), 0.0))
    A, B, _ = continuous_matrices(v, P, t_pre, "rigid-body")
    np.testing.assert_allclose(got[:4, :4], A, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(got[:4, 4], B[:, 0], rtol=1e-9)  # d/d delta (the state)
    np.testing.assert_allclose(got[4], [0, 0, 0, 0, -1 / P.steer_tau, 1 / P.steer_tau])


def test_nmpc_solves_within_the_limits_and_starts_at_the_measurement():
    pytest.importorskip("casadi")
    ctrl = make_controller("nmpc")
    res = simulate(ctrl, get_scenario("dlc-80-0.85"), duration=4.0)
    log = res.log
    assert (log["qp_status"] == QPStatus.SOLVED).all() and (log["fallback"] == 0).all()
    assert log["iterations"].min() >= 1
    np.testing.assert_allclose(res.plans[:, 0, :], log[["e_y", "e_phi", "v_y", "r"]],
                               atol=1e-7)  # x_0 = the measured state
    u = res.input_plans
    assert np.abs(u).max() <= P.delta_max + 1e-7
    steps = np.diff(np.column_stack((log["delta_cmd"].shift(1).fillna(0.0), u)), axis=1)
    assert np.abs(steps).max() <= P.delta_rate_max * 0.05 + 1e-6  # |du| <= rate Ts
    assert res.metrics.violation_steps == 0 and not res.metrics.diverged


def test_nmpc_failure_is_counted_and_falls_back():
    """IPOPT stopped after one iteration is a failed solve: with no plan the command is held
    (like the Std MPC), and the step says so; the next solved step clears it."""
    pytest.importorskip("casadi")
    ctrl = make_controller("nmpc", max_iter=1)
    cmd = ctrl.step(_obs([0.3, 0.05, 0.2, 0.1], 22.0, np.full(10, 5e-3), u_prev=0.01))
    d = cmd.diagnostics
    assert d.status == QPStatus.FAILED and d.fallback == Fallback.HOLD
    assert cmd.steering == 0.01
    good = make_controller("nmpc")
    obs = _obs([0.3, 0.05, 0.2, 0.1], 22.0, np.full(10, 5e-3), u_prev=0.01)
    first = good.step(obs)
    assert first.diagnostics.status == QPStatus.SOLVED
    good._solver = _FailingIpopt()
    shifted = good.step(obs)  # a failed solve with a plan left: its second input
    assert shifted.diagnostics.fallback == Fallback.SHIFTED_PLAN
    assert shifted.steering == pytest.approx(first.diagnostics.u_plan[1])


class _FailingIpopt:
    """A stand-in for the CasADi solver that reports a failed solve."""

    def __call__(self, **kwargs):
        return {"x": np.full(kwargs["x0"].size, np.nan), "lam_x": 0, "lam_g": 0}

    def stats(self):
        return {"success": False, "return_status": "Restoration_Failed", "iter_count": 7}


@pytest.mark.parametrize("name", PEERS)
def test_peers_refuse_non_finite_observations_and_unknown_options(name):
    if name == "nmpc":
        pytest.importorskip("casadi")
    ctrl = make_controller(name)
    with pytest.raises(InvalidInputError, match="observation"):
        ctrl.step(_obs([math.nan, 0, 0, 0], n=ctrl.horizon))
    with pytest.raises(InvalidInputError, match="bogus"):
        make_controller(name, bogus=1)


def test_every_peer_runs_from_the_cli(tmp_path, capsys):
    for name in PEERS:
        out = tmp_path / f"{name}.json"
        assert main(["simulate", "--controller", name, "--scenario", "dlc-100-0.3",
                     "--json", str(out)]) == 0
        m = json.loads(out.read_text())
        assert m["controller"] == name and not m["diverged"]
        assert 0.0 < m["rmse_e_y_m"] < 0.5 and 0.0 < m["rmse_e_y_cg_m"] < 0.5
