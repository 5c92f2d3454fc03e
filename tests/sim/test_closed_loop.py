"""The Std MPC closed loop and the metrics."""

import math

import numpy as np
import pandas as pd
import pytest

import tubempc
from tubempc.control import Fallback, QPStatus
from tubempc.sim.metrics import LOG_COLUMNS, episode_metrics

CONTRACT_KEYS = (
    "controller", "scenario", "speed_kmh", "mu", "rmse_e_y_m", "max_e_y_m", "rmse_e_y_cg_m",
    "max_e_y_cg_m", "rmse_e_phi_rad", "step_time_mean_ms", "step_time_p50_ms",
    "step_time_p99_ms", "violation_steps", "clipped_steps", "slack_steps", "fallback_steps",
    "infeasible_steps",
)


@pytest.mark.parametrize("sid", ["dlc-80-0.85", "tune-dlc-90-0.6", "tune-scurve-70-1.0"])
def test_std_mpc_completes_with_bounded_error(sid):
    res = tubempc.run("std", sid)
    log, m = res.log, res.metrics
    assert set(CONTRACT_KEYS) <= set(m.record())
    assert np.isfinite(log.drop(columns=["slack"]).to_numpy(dtype=float)).all()
    assert m.max_e_y_m < 0.5 and m.max_e_y_cg_m < 0.5
    assert m.rmse_e_phi_rad < 0.03
    assert m.infeasible_steps == 0 and m.fallback_steps == 0
    # The car really drove the maneuver: it reached the end of the path.
    assert log["s_cg"].iloc[-1] > res.scenario.path().length - 2 * res.scenario.v_x
    assert abs(log["v_x"] - res.scenario.v_x).max() * 3.6 < 0.5  # PID holds the speed


def test_same_run_gives_same_metrics():
    a = tubempc.run("std", "dlc-100-0.3").log
    b = tubempc.run("std", "dlc-100-0.3").log
    cols = [c for c in LOG_COLUMNS if not c.endswith("time_ms")]
    pd.testing.assert_frame_equal(a[cols], b[cols])


def _synthetic_log():
    t = np.arange(4) * 0.05
    return pd.DataFrame({
        "t": t, "e_y": [0.0, 0.3, -0.6, 0.1], "e_y_cg": [0.0, 0.1, 0.2, -0.2],
        "e_phi": [0.0, 0.01, -0.02, 0.0], "r": [0.0, -0.3, 0.2, 0.5], "v_x": [20.0] * 4,
        "delta_cmd": [0.0, 0.01, 0.0, -0.01], "a_y": [0.0, 1.0, -2.0, 0.5],
        "step_time_ms": [1.0, 2.0, 3.0, 4.0], "actuator_limited": [False, True, False, False],
        "slack": [0.0, 0.0, 0.2, math.nan],
        "fallback": [0, 0, 0, int(Fallback.SHIFTED_PLAN)],
        "qp_status": [0, 0, 0, int(QPStatus.INFEASIBLE)],
        "tightening_floored": [False, False, True, False], "propagated": [False] * 4,
        "mu": [0.5] * 4,
    })


def test_violations_counted_at_the_road_mu_of_each_step():
    log = _synthetic_log()
    log["mu"] = [0.5, 1.5, 0.5, 1.5]  # yaw bounds 0.245, 0.736, 0.245, 0.736 rad/s
    m = episode_metrics(log, controller="std", scenario="x", speed_kmh=72.0, mu=0.5,
                        corridor=0.5, yaw_rate_factor=1.0)
    assert m.violation_steps == 1  # only step 2 (|e_y| 0.6); |r| 0.3 and 0.5 fit at 1.5
    assert m.peak_a_y_over_mu_g == pytest.approx(2.0 / (0.5 * 9.81))


def test_metrics_against_hand_computation():
    m = episode_metrics(_synthetic_log(), controller="std", scenario="x", speed_kmh=72.0,
                        mu=0.5, corridor=0.5, yaw_rate_factor=1.0)
    # Hand values: RMSE e_y = sqrt((0.09 + 0.36 + 0.01) / 4); yaw bound 0.5 * 9.81 / 20 = 0.245.
    assert m.rmse_e_y_m == pytest.approx(math.sqrt(0.46 / 4), rel=1e-12)
    assert m.max_e_y_m == pytest.approx(0.6)
    assert m.rmse_e_y_cg_m == pytest.approx(math.sqrt(0.09 / 4), rel=1e-12)
    assert m.max_e_y_cg_m == pytest.approx(0.2)
    assert m.rmse_e_phi_rad == pytest.approx(math.sqrt(5e-4 / 4), rel=1e-12)
    assert m.violation_steps == 3  # steps 1 (|r| 0.3), 2 (|e_y| 0.6 > 0.5), 3 (r 0.5 > 0.245)
    assert m.clipped_steps == 1
    assert m.slack_steps == 1
    assert m.fallback_steps == 1
    assert m.infeasible_steps == 1
    assert m.floored_steps == 1
    assert m.feasibility_rate == pytest.approx(0.5)  # steps 0, 1: solved without slack
    assert m.max_slack == pytest.approx(0.2)
    assert m.step_time_mean_ms == pytest.approx(2.5)
    assert m.step_time_p50_ms == pytest.approx(2.5)
    assert m.step_time_p99_ms == pytest.approx(3.97)  # linear interpolation, numpy default
    assert m.steering_rate_rms_rad_s == pytest.approx(math.sqrt((0.04 + 0.04 + 0.04) / 3))


def test_a_non_finite_command_never_reaches_the_plant():
    """Fault injection (hardening): a controller returning NaN stops the run with a numerical
    error naming it; the plant never steps on it."""
    from tubempc.control import make_controller
    from tubempc.control.interface import Command
    from tubempc.errors import NumericalError
    from tubempc.sim.closed_loop import simulate
    from tubempc.sim.plants import make_plant
    from tubempc.sim.scenarios import get_scenario

    class Broken:
        def __init__(self):
            inner = make_controller("std")
            self.name, self.horizon = "broken", inner.horizon
            self.sample_time, self.preview_time = inner.sample_time, inner.preview_time

        def reset(self):
            pass

        def step(self, obs):
            return Command(math.nan)

    plant, stepped = make_plant(), []
    original = plant.step
    plant.step = lambda *a, **k: stepped.append(a) or original(*a, **k)
    with pytest.raises(NumericalError, match="broken: non-finite steering command nan"):
        simulate(Broken(), get_scenario("dlc-80-0.85"), plant=plant)
    assert stepped == []
