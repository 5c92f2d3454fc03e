"""Identification: known parameters recovered from plants whose true values are known, the
same numbers per seed, and a fit that cannot converge refused."""

from __future__ import annotations

import numpy as np
import pytest

from tests.sim.stub_plant import LinearSingleTrack
from tubempc.errors import InvalidInputError
from tubempc.sim.identify import identify, linear_commands, steady_gain_model
from tubempc.sim.plants import PlantReport, make_plant
from tubempc.vehicle import VehicleParams

OVERRIDES = {"C_f": -8.0e4, "C_r": -6.5e4, "steer_tau": 0.08, "delta_rate_max": 0.45}


@pytest.fixture(scope="module")
def two_track():
    params = VehicleParams().with_overrides(OVERRIDES)
    return identify(make_plant("two-track", params), seed=1,
                    plant_params=tuple(OVERRIDES.items())), params


def test_two_track_with_overrides_is_recovered(two_track):
    """True values: the overrides (the two-track tyres' small-slip slope B C D is C_f, C_r at
    the static load). Tolerances: stiffness 3 % (the Magic Formula's curvature and the load
    transfer act even at 0.1 g), lag and rate limit 1 %, mass and geometry exact (reported)."""
    ident, params = two_track
    for name in ("C_f", "C_r"):
        assert ident.estimate(name).value == pytest.approx(getattr(params, name), rel=0.03)
        assert ident.estimate(name).se > 0
    assert ident.estimate("steer_tau").value == pytest.approx(0.08, rel=0.01)
    assert ident.estimate("delta_rate_max").value == pytest.approx(0.45, rel=0.01)
    assert ident.estimate("delta_max").value == pytest.approx(params.delta_max, rel=0.01)
    assert ident.estimate("m").value == params.m and ident.estimate("m").source == "plant"
    assert ident.r2_r > 0.99 and ident.r2_v_y > 0.99
    assert ident.steady_gain_model == pytest.approx(ident.steady_gain_plant, rel=0.03)
    assert dict(ident.truth)["C_f"] == params.C_f


def test_the_limit_per_mu_is_the_ramp_steers_peak(two_track):
    """Independent check: each limit lies within the friction circle (<= 1.05 mu g) and above
    0.85 mu g (the two-track plant's measured ratios at 0.3-0.85 are 0.91-1.0)."""
    ident, _ = two_track
    mus = [mu for mu, _ in ident.limits]
    assert mus == [0.3, 0.6, 0.85]
    for mu, a in ident.limits:
        assert 0.85 * mu * 9.81 < a < 1.05 * mu * 9.81


def test_the_identified_car_records_its_source(two_track):
    ident, _ = two_track
    car = ident.car("car.toml")
    assert car.source.plant == "two-track" and car.source.seed == 1
    assert dict(car.source.plant_params) == OVERRIDES
    assert car.params.C_f == ident.estimate("C_f").value


def test_the_linear_stub_plant_is_recovered_and_unobserved_limits_are_reported():
    """The stub is the linear single-track model itself (Euler at dt / 50): stiffness within
    0.5 %, the lag within 1 %; it has no angle or rate limit, so those are the plant's
    reported values (source "plant"). Same seed, same numbers (exact)."""
    truth = VehicleParams(C_f=-6.0e4, C_r=-9.0e4, steer_tau=0.06)
    ident = identify(LinearSingleTrack(truth), seed=2)
    assert ident.estimate("C_f").value == pytest.approx(truth.C_f, rel=0.005)
    assert ident.estimate("C_r").value == pytest.approx(truth.C_r, rel=0.005)
    assert ident.estimate("steer_tau").value == pytest.approx(0.06, rel=0.01)
    assert ident.estimate("delta_rate_max").source == "plant"
    assert ident.steady_gain_plant == pytest.approx(
        steady_gain_model(truth, 80 / 3.6), rel=0.01)


def test_same_seed_same_fit_and_another_seed_another_excitation(two_track):
    ident, params = two_track
    again = identify(make_plant("two-track", params), seed=1)
    assert again.estimates == ident.estimates and again.limits == ident.limits
    a, b = (linear_commands(0.01, np.random.default_rng(seed)) for seed in (5, 6))
    assert not np.array_equal(a, b)


class _Deaf(LinearSingleTrack):
    """A plant that does not turn: no yaw rate, no lateral velocity whatever the steering."""

    def step(self, delta_cmd: float, dt: float, *, mu: float, v_target: float) -> PlantReport:
        return PlantReport(0.0, 0.0, 0.0, self.v_x, 0.0, 0.0, delta_cmd, 0.0)


def test_a_fit_that_cannot_converge_is_refused():
    with pytest.raises(InvalidInputError, match="identify: "):
        identify(_Deaf(), seed=0)
