"""The plan's open-loop prediction error (`sim.metrics.prediction_error`) against a direct
double loop over steps and horizon steps, and its metrics in a closed loop."""

import math

import numpy as np
import pytest

from tubempc.control import make_controller
from tubempc.sim.closed_loop import simulate
from tubempc.sim.metrics import prediction_error, prediction_metrics
from tubempc.sim.scenarios import get_scenario


def test_prediction_error_equals_a_direct_loop_over_steps_and_horizon():
    rng = np.random.default_rng(7)
    T, N = 23, 10
    x = rng.normal(size=(T, 4))
    plans = rng.normal(size=(T, N + 1, 4))
    plans[[2, 9, 10]] = np.nan  # steps without a plan (a fallback) are not counted
    expected = np.full((N, 4), np.nan)
    for i in range(1, N + 1):
        sq, n = np.zeros(4), 0
        for k in range(T - i):
            if np.isfinite(plans[k, i]).all():
                sq += (plans[k, i] - x[k + i]) ** 2
                n += 1
        expected[i - 1] = np.sqrt(sq / n)
    np.testing.assert_allclose(prediction_error(x, plans), expected, rtol=1e-13, atol=0)
    m = prediction_metrics(expected)
    assert m is not None
    assert m.e_y_i1_m == expected[0, 0]
    assert m.r_iN_radps == expected[-1, 3]
    assert m.record()["pred_rmse_r_iN_radps"] == expected[-1, 3]


def test_a_perfect_prediction_has_zero_error_and_no_plan_no_metrics():
    x = np.cumsum(np.ones((12, 4)), axis=0)
    plans = np.stack([x[np.minimum(np.arange(k, k + 4), 11)] for k in range(12)])
    assert np.allclose(prediction_error(x, plans), 0.0, atol=0)
    assert prediction_metrics(prediction_error(x, np.full((12, 4, 4), np.nan))) is None


@pytest.mark.parametrize("controller, planned", [("std", True), ("pure-pursuit", False)])
def test_every_controller_that_plans_reports_its_prediction_error(controller, planned):
    m = simulate(make_controller(controller), get_scenario("tune-dlc-60-0.5")).metrics
    p = m.prediction
    assert (p is not None) is planned
    assert ("pred_rmse_e_y_iN_m" in m.record()) is planned
    if p is not None:  # the nominal model errs more 10 steps out than one step out
        assert 0 < p.e_y_i1_m < p.e_y_iN_m < 1.0
        assert all(math.isfinite(v) for v in (p.e_phi_i1_rad, p.v_y_i1_mps, p.r_i1_radps))
