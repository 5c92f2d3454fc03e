"""Scenario registry and geometry scaling."""

import json

import numpy as np
import pytest

from tubempc.errors import InvalidInputError
from tubempc.sim.scenarios import (
    EVALUATION_SCENARIOS,
    MAX_LATERAL_ACCELERATION,
    get_scenario,
    max_lateral_acceleration,
    scenarios,
)
from tubempc.vehicle.handling import max_steady_lateral_acceleration


def _peak_lateral_acceleration(scenario):
    """v^2 max kappa from the sampled positions (circumcircle of consecutive points)."""
    path = scenario.path()
    s = np.arange(0.0, path.length, 0.5)
    p = path.position(s)
    a, b, c = p[:-2], p[1:-1], p[2:]
    ab, bc, ca = (np.linalg.norm(b - a, axis=1), np.linalg.norm(c - b, axis=1),
                  np.linalg.norm(a - c, axis=1))
    cross = np.abs((b - a)[:, 0] * (c - a)[:, 1] - (b - a)[:, 1] * (c - a)[:, 0])
    kappa = 2 * cross / (ab * bc * ca)
    return scenario.v_x**2 * kappa.max()


@pytest.mark.parametrize("sid", ["dlc-80-0.85", "dlc-100-0.3", "tune-dlc-60-0.5",
                                 "tune-scurve-100-0.4", "tune-circle-80-0.6"])
def test_peak_lateral_acceleration_is_the_target_fraction(sid):
    sc = get_scenario(sid)
    target = sc.severity * max_lateral_acceleration(sc.mu)
    assert _peak_lateral_acceleration(sc) == pytest.approx(target, rel=0.01)


def test_overrides_rescale_the_lane_change():
    base = get_scenario("dlc-80-0.85")
    faster = base.with_overrides(speed_kmh=100.0, mu=0.5)
    assert faster.speed_kmh == 100.0 and faster.mu == 0.5
    assert faster.path().length > base.path().length
    target = faster.severity * max_lateral_acceleration(0.5)
    assert _peak_lateral_acceleration(faster) == pytest.approx(target, rel=0.01)


def test_registry_lists_evaluation_and_tuning_scenarios():
    ids = [s.id for s in scenarios()]
    assert set(EVALUATION_SCENARIOS) <= set(ids)
    tuning = scenarios(tuning=True)
    assert tuning and all(s.id.startswith("tune-") for s in tuning)
    assert all(not get_scenario(e).tuning for e in EVALUATION_SCENARIOS)
    assert all(0.3 <= s.severity <= 1.5 for s in scenarios())


def test_unknown_scenario_is_refused_with_the_known_ids():
    with pytest.raises(InvalidInputError, match="dlc-80-0.85"):
        get_scenario("dlc-80")


@pytest.mark.parametrize("mu", [0.3, 0.85])
def test_stored_limit_table_matches_the_plant(mu):
    # The stored table must be what the current plant measures (if not: `python -m
    # studies.handling --write`).
    assert max_steady_lateral_acceleration(mu) == pytest.approx(MAX_LATERAL_ACCELERATION[mu],
                                                                rel=1e-3)


def test_the_limit_table_is_the_studys_output_not_a_copy(tmp_path, monkeypatch, capsys):
    """The package reads the file `studies.handling --write` wrote, entry for entry, and the
    study writes the same file again on the current plant (into a temporary file here)."""
    from studies import difficulty, handling

    stored = json.loads(handling.LIMITS_FILE.read_text())
    monkeypatch.setattr(handling, "LIMITS_FILE", tmp_path / "limits.json")
    assert handling.main(["--write"]) == 0
    assert json.loads((tmp_path / "limits.json").read_text()) == stored
    assert {float(m): a for m, a in stored["max_lateral_acceleration_m_s2"].items()} \
        == MAX_LATERAL_ACCELERATION
    assert stored["source"] == "python -m studies.handling --write"
    matched = json.loads(difficulty.SEVERITIES_FILE.read_text())["severity"]
    assert {sid: get_scenario(sid).severity for sid in matched} == matched


def test_limit_interpolation_hits_table_entries():
    for mu, a in MAX_LATERAL_ACCELERATION.items():
        assert max_lateral_acceleration(mu) == pytest.approx(a, rel=1e-12)


@pytest.mark.parametrize("sid, paper_m", [("paper-80-0.85", 0.0970), ("paper-100-0.3", 0.3315)])
def test_difficulty_matched_scenarios_still_give_the_papers_std_error(sid, paper_m):
    """The registered severity (bisection, `python -m studies.difficulty`) still gives the
    paper's Std MPC (`std-paper`) RMSE e_y within 5 %: a change to the plant, the path or that
    Std MPC that moves it fails here (re-derive and re-register)."""
    from tubempc.control import make_controller
    from tubempc.sim.closed_loop import simulate

    m = simulate(make_controller("std-paper"), get_scenario(sid)).metrics
    assert m.rmse_e_y_m == pytest.approx(paper_m, rel=0.05)
    assert m.severity == get_scenario(sid).severity


def test_severity_override_rescales_the_path_and_is_validated():
    base = get_scenario("dlc-100-0.3")
    harder = base.with_overrides(severity=1.2)
    assert harder.a_lat_peak == pytest.approx(1.5 * base.a_lat_peak, rel=1e-12)
    assert harder.path().length < base.path().length
    for bad in (0.2, 1.6, float("nan")):
        with pytest.raises(InvalidInputError, match="severity"):
            base.with_overrides(severity=bad)
