"""Std MPC against the linear model as plant: the steady-arc offset the paper's cost leaves."""

from dataclasses import replace

import numpy as np
import pytest

from tubempc.control import ConstraintSet, Fallback, MPCWeights, Observation, make_controller
from tubempc.control.lifting import TABLE_I
from tubempc.control.qp import QPStatus
from tubempc.errors import InvalidInputError
from tubempc.vehicle.nominal import NominalSettings

N = MPCWeights().N_p  # [-] the controllers' horizon: previews are N long

V = 80 / 3.6
RHO = 0.8 * 0.85 * 9.81 / V**2  # a 0.8 mu g arc at 80 km/h, mu 0.85


def _steady_offset(R_u, feedforward=False):
    loose = ConstraintSet(corridor=5.0, yaw_rate_factor=5.0)  # no state constraint active
    ctrl = make_controller("std", weights=replace(TABLE_I, R_u=R_u), constraints=loose,
                           feedforward=feedforward,
                           nominal=NominalSettings(preview_kinematics="paper"))  # Table I's
    model = ctrl.nominal.model(V, ctrl.params)
    x, u = np.zeros(4), 0.0
    for _ in range(400):
        u = ctrl.step(Observation(x, V, 0.85, np.full(ctrl.horizon, RHO), u, 0.0)).steering
        x = model.A_d @ x + model.B_d[:, 0] * u + model.E_d[:, 0] * RHO
    return x[0]


def test_absolute_steering_penalty_leaves_steady_arc_offset():
    # FINDINGS: ~37 cm with R_u = 1200, ~2 cm with R_u -> 0 (linear model as plant).
    assert abs(_steady_offset(1200.0)) == pytest.approx(0.37, abs=0.02)
    assert abs(_steady_offset(0.0)) < 0.04


def test_steady_state_feedforward_removes_the_offset():
    """Penalising steering, e_phi and v_y relative to their steady-state values for the
    curvature (beyond the paper) leaves no offset on the arc even with R_u = 1200."""
    assert abs(_steady_offset(1200.0, feedforward=True)) < 1e-3


def test_unknown_option_is_refused_by_name():
    with pytest.raises(InvalidInputError, match="corridoor"):
        make_controller("std", corridoor=0.4)


def test_solver_failure_falls_back_to_shifted_plan_then_hold(monkeypatch):
    ctrl = make_controller("std")
    obs = Observation(np.array([0.2, 0.0, 0.0, 0.0]), V, 0.85, np.zeros(N), 0.0, 0.0)
    first = ctrl.step(obs)
    assert first.diagnostics.fallback == Fallback.NONE
    plan = ctrl._plan.u.copy()

    from dataclasses import replace

    from tubempc.control.condensed import CondensedQP
    real = CondensedQP.solve

    def failing(self, *args, **kwargs):
        return replace(real(self, *args, **kwargs), status=QPStatus.FAILED)

    monkeypatch.setattr(CondensedQP, "solve", failing)
    fallbacks = [ctrl.step(obs) for _ in range(plan.size)]
    assert [c.diagnostics.fallback for c in fallbacks[:-1]] == [Fallback.SHIFTED_PLAN] * (
        plan.size - 1)
    np.testing.assert_allclose([c.steering for c in fallbacks[:-1]], plan[1:], atol=0)
    assert fallbacks[-1].diagnostics.fallback == Fallback.HOLD
    assert fallbacks[-1].steering == obs.u_prev
