"""Friction profiles, what the controller is told of mu, and the online estimator."""

import math

import numpy as np
import pytest

import tubempc
from tubempc.control import make_controller
from tubempc.control.lifting import MPCWeights
from tubempc.control.nmpc import axle_lateral_force
from tubempc.errors import InvalidInputError
from tubempc.experiments.cli import main
from tubempc.sim.closed_loop import simulate
from tubempc.sim.friction import (
    FrictionProfile,
    MuEstimator,
    change_delay,
    parse_mu_profile,
)
from tubempc.sim.scenarios import DROP_SCENARIOS, get_scenario
from tubempc.vehicle import VehicleParams
from tubempc.vehicle.params import GRAVITY

from .stub_plant import LinearSingleTrack

N = MPCWeights().N_p  # [-] the controllers' horizon: previews are N long


@pytest.mark.parametrize("spec", ["step:0.3@mid", "step:0.25@120", "patch:0.4@mid+30",
                                  "ramp:0.5@80.5+60"])
def test_profile_specs_round_trip(spec):
    assert parse_mu_profile(spec).spec() == spec
    assert parse_mu_profile(parse_mu_profile(spec).spec()) == parse_mu_profile(spec)


@pytest.mark.parametrize("spec, match", [
    ("drop:0.3", "not constant"), ("step:x", "does not parse"), ("step:0", "road friction"),
    ("step:2.0", "road friction"), ("patch:0.3@10", "needs a length"),
    ("ramp:0.3@10+-5", "needs a length"), ("step:0.3@-4", "station"),
    ("step:0.3@10+5", "no length"), ("step:nan", "road friction"),
])
def test_bad_profile_specs_are_refused_by_name(spec, match):
    with pytest.raises(InvalidInputError, match=rf"^mu-profile: .*{match}"):
        parse_mu_profile(spec)


def test_profiles_by_hand():
    step, patch = FrictionProfile("step", 0.3), FrictionProfile("patch", 0.3, None, 20.0)
    ramp = FrictionProfile("ramp", 0.45, None, 40.0)
    assert [step.mu_at(s, 0.85, 100.0) for s in (99.9, 100.0, 500.0)] == [0.85, 0.3, 0.3]
    assert [patch.mu_at(s, 0.85, 100.0) for s in (99.9, 110.0, 120.0)] == [0.85, 0.3, 0.85]
    assert ramp.mu_at(110.0, 0.85, 100.0) == pytest.approx(0.85 - 0.25 * 0.4)
    assert ramp.mu_at(200.0, 0.85, 100.0) == pytest.approx(0.45)
    assert parse_mu_profile("constant") is None


def test_drop_scenarios_change_mid_maneuver_and_scale_to_the_low_mu():
    for sid in DROP_SCENARIOS:
        sc = get_scenario(sid)
        assert not sc.tuning and sc.mu == 0.85 and sc.friction.mu == 0.3
        path = sc.path()
        curved = path.s[np.abs(path.kappa) > 1e-9]
        station = sc.change_station(path)
        assert curved[0] < station < curved[-1]
        # the middle of the hold: the lane changes on both sides are straight there
        assert abs(float(np.interp(station, path.s, path.kappa))) < 1e-9
        assert sc.a_lat_peak == pytest.approx(
            sc.with_friction(None).with_overrides(mu=0.3).a_lat_peak)
    assert "mu 0.85 -> 0.3" in get_scenario(DROP_SCENARIOS[1]).describe()


def test_change_delay_by_hand():
    t = np.arange(6) * 0.5
    true = np.array([0.8, 0.8, 0.3, 0.3, 0.3, 0.3])
    known = np.array([0.8, 0.8, 0.8, 0.5, 0.34, 0.3])
    assert change_delay(t, true, known, 0.3) == pytest.approx(1.0)  # 0.34 at t = 2.0
    assert math.isnan(change_delay(t, true, np.full(6, 0.8), 0.3))
    assert math.isnan(change_delay(t, np.full(6, 0.8), known, 0.3))


def _axle_forces(p, mu, v_x, v_y, r, delta):
    """Forces of the estimator's model, from its published formula, and the (a_y, r') that
    produce them through the rigid-body balance (independent of the estimator's code)."""
    L = p.l_f + p.l_r
    a_f = math.atan((v_y + p.l_f * r) / v_x) - delta
    a_r = math.atan((v_y - p.l_r * r) / v_x)
    F_f = axle_lateral_force(np, a_f, -p.C_f, mu * p.m * GRAVITY * p.l_r / L, p.mf_C_y,
                             p.mf_E_y) * math.cos(delta)
    F_r = axle_lateral_force(np, a_r, -p.C_r, mu * p.m * GRAVITY * p.l_f / L, p.mf_C_y,
                             p.mf_E_y)
    return (F_f + F_r) / p.m, (p.l_f * F_f - p.l_r * F_r) / p.I_z


def test_estimator_finds_a_saturated_tire_and_keeps_its_belief_in_the_linear_range():
    p, Ts = VehicleParams(), 0.05
    est = MuEstimator(p, 0.85, Ts)
    v_x, delta = 25.0, 0.03
    r, v_y = 0.0, 0.0
    for _ in range(4):  # linear range: every mu above ~0.2 explains these forces
        a_y, r_dot = _axle_forces(p, 0.85, v_x, -0.02, 0.01, 0.004)
        r = r + r_dot * Ts
        median, sigma = est.update(v_x, -0.02, r, 0.004, a_y)
    assert abs(median - 0.85) < 0.02
    est = MuEstimator(p, 0.85, Ts)
    for k in range(6):  # 0.4 mu at large slip: front axle past its peak
        v_y, r_k = -0.6, 0.12 + 0.01 * k
        a_y, r_dot = _axle_forces(p, 0.4, v_x, v_y, r_k, delta + 0.05)
        est._r_prev = r_k - r_dot * Ts  # the reported yaw rate one step ago
        median, sigma = est.update(v_x, v_y, r_k, delta + 0.05, a_y)
    assert abs(median - 0.4) <= 0.02 and sigma < 0.05


def test_the_loop_tells_each_knowledge_and_steps_the_plant_on_the_road_mu():
    seen = {}

    class Recording(LinearSingleTrack):
        def step(self, delta_cmd, dt, *, mu, v_target):
            seen.setdefault("plant", []).append(mu)
            return super().step(delta_cmd, dt, mu=mu, v_target=v_target)

    sc = get_scenario("dlc-80-0.85-drop-0.3")
    for knowledge in ("oracle", "stale", "estimated"):
        seen.clear()
        res = simulate(make_controller("std"), sc, plant=Recording(), mu_knowledge=knowledge)
        log = res.log
        assert seen["plant"] == log["mu"].tolist()
        assert log["mu"].iloc[0] == 0.85 and log["mu"].iloc[-1] == 0.3
        station = sc.change_station(sc.path())
        np.testing.assert_array_equal(log["mu"], np.where(log["s_cg"] < station, 0.85, 0.3))
        m = res.metrics.friction
        assert m is not None
        assert m.mu_profile == "step:0.3@mid" and m.mu_knowledge == knowledge
        if knowledge == "oracle":
            np.testing.assert_array_equal(log["mu_known"], log["mu"])
            assert m.mu_delay_s == 0.0 and m.mu_known_rmse == 0.0
        elif knowledge == "stale":
            assert (log["mu_known"] == 0.85).all() and math.isnan(m.mu_delay_s)
        else:
            assert log["mu_sigma"].gt(0).all() and 0 < m.mu_known_rmse < 0.55


def test_estimated_mu_follows_a_drop_on_the_two_track_plant():
    """The drop of dlc-100-0.85-drop-0.3 is found within 0.05 once the car turns on the new mu
    (Stanley: no learned model involved; 1.3 s in the committed run), and on a constant road
    the estimate stays within 0.05 of the truth (RMSE)."""
    drop = tubempc.run("stanley", "dlc-100-0.85-drop-0.3", mu_knowledge="estimated").metrics
    assert drop.friction is not None and drop.friction.mu_delay_s < 2.0
    assert not drop.diverged
    steady = tubempc.run("std", "dlc-80-0.85", mu_knowledge="estimated").metrics
    assert steady.friction is not None and steady.friction.mu_known_rmse < 0.05


def test_simulate_cli_takes_a_profile_and_a_knowledge(tmp_path, capsys):
    out = tmp_path / "m.json"
    assert main(["simulate", "--controller", "std", "--scenario", "dlc-80-0.85",
                 "--mu-profile", "patch:0.4@100+30", "--mu-knowledge", "stale",
                 "--json", str(out)]) == 0
    import json
    m = json.loads(out.read_text())
    assert m["mu_profile"] == "patch:0.4@100+30" and m["mu_knowledge"] == "stale"
    assert main(["simulate", "--controller", "std", "--scenario", "dlc-80-0.85",
                 "--mu-profile", "step:x"]) == 2
    assert capsys.readouterr().err.strip().startswith("tubempc: error: --mu-profile:")


def test_the_yaw_rate_bound_of_an_uncertain_mu_is_taken_k_sigmas_lower():
    """An observation with mu 0.8 +- 0.1 and k = 2 gets the bounds of a certain mu 0.6; k = 0
    (the default, chosen on the tuning twins) ignores sigma; the floor holds at 0.05."""
    from dataclasses import replace

    from tubempc.control.interface import Observation

    obs = Observation(np.zeros(4), 25.0, 0.8, np.zeros(N), 0.0, 0.0, 0.1)
    assert make_controller("tube").config.mu_margin_sigmas == 0.0
    for name, k in (("tube", 2.0), ("std", 0.0), ("tube-dnn", 1.0)):
        ctrl = make_controller(name, mu_margin_sigmas=k)
        b = ctrl.nominal_bounds(obs)
        expected = ctrl.config.constraints.yaw_rate_bound(0.8 - k * 0.1, 25.0)
        np.testing.assert_allclose(b.y_hi[:, 1], expected, rtol=1e-12)
        point = ctrl.point_at(25.0)
        certain = replace(obs, mu=0.8 - k * 0.1, mu_sigma=0.0)
        np.testing.assert_allclose(ctrl.bounds(obs, point).y_hi,
                                   ctrl.bounds(certain, point).y_hi, rtol=1e-12)
    floor = make_controller("tube", mu_margin_sigmas=2.0).config.bounded_mu(
        replace(obs, mu_sigma=1.0))
    assert floor == 0.05
    with pytest.raises(InvalidInputError, match="mu_margin_sigmas"):
        make_controller("std", mu_margin_sigmas=-1.0)
