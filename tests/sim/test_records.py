"""The loop's typed records: a step record per step, the episode metrics with their parts,
and the flat CONTRACT JSON written from them and read back."""

import json
import math
from dataclasses import fields

import numpy as np
import pytest

from tubempc.control import make_controller
from tubempc.control.lifting import MPCWeights
from tubempc.sim.closed_loop import simulate
from tubempc.sim.metrics import (
    LOG_COLUMNS,
    EpisodeMetrics,
    StepRecord,
    log_frame,
    steps_of,
)
from tubempc.sim.scenarios import get_scenario

CONTRACT_KEYS = ("controller", "scenario", "speed_kmh", "mu", "rmse_e_y_m", "max_e_y_m",
                 "rmse_e_y_cg_m", "max_e_y_cg_m", "rmse_e_phi_rad", "step_time_mean_ms",
                 "step_time_p50_ms", "step_time_p99_ms", "violation_steps", "clipped_steps",
                 "slack_steps", "fallback_steps", "infeasible_steps", "diverged", "plant",
                 "severity", "peak_a_y_over_mu_g", "feasibility_rate", "floored_steps")


@pytest.fixture(scope="module")
def tube_run():
    return simulate(make_controller("tube"), get_scenario("dlc-80-0.85"), duration=3.0)


def test_the_log_is_the_steps_and_back(tube_run):
    steps = tube_run.steps
    assert len(steps) == len(tube_run.log) == tube_run.metrics.steps == 60
    assert all(isinstance(s, StepRecord) for s in steps)
    assert tuple(tube_run.log.columns) == LOG_COLUMNS == tuple(f.name for f in
                                                               fields(StepRecord))
    np.testing.assert_array_equal(tube_run.log["e_y"], [s.e_y for s in steps])
    assert steps_of(log_frame(steps)) == steps


def test_the_record_is_flat_contract_json_and_reads_back(tube_run):
    m = tube_run.metrics
    record = m.record()
    assert all(k in record for k in CONTRACT_KEYS)
    assert all(not isinstance(v, dict | list | tuple) for v in record.values())  # flat
    assert m.tube is not None and m.prediction is not None and m.friction is not None
    assert record["tube_containment_i1"] == m.tube.containment_i1
    assert record["pred_rmse_e_y_iN_m"] == m.prediction.e_y_iN_m
    assert record["mu_profile"] == m.friction.mu_profile == "constant"
    n_p = len(m.tube.corridor)
    assert n_p == MPCWeights().N_p
    assert record[f"tightening_corridor_i{n_p}_frac"] == m.tube.corridor[-1]
    assert record["tightening_steering_j0_frac"] == m.tube.steering[0]
    text = json.dumps(record)  # NaN (no severity, no friction change) written as NaN
    back = EpisodeMetrics.from_record(json.loads(text))
    assert json.dumps(back.record()) == text
    assert back.friction is not None and math.isnan(back.friction.mu_delay_s)
    assert back.tube == m.tube and back.prediction == m.prediction


def test_a_controller_without_a_model_or_tube_has_neither_part():
    m = simulate(make_controller("pure-pursuit"), get_scenario("dlc-80-0.85"),
                 duration=2.0).metrics
    assert m.prediction is None and m.tube is None and m.friction is not None
    record = m.record()
    assert not any(k.startswith(("pred_rmse_", "tube_", "tightening_")) for k in record)
    assert EpisodeMetrics.from_record(record).record().keys() == record.keys()


def test_a_record_without_a_contract_key_is_refused():
    m = simulate(make_controller("std"), get_scenario("dlc-80-0.85"), duration=1.0).metrics
    record = m.record()
    del record["violation_steps"]
    with pytest.raises(ValueError, match="violation_steps"):
        EpisodeMetrics.from_record(record)
