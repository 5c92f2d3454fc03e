"""Fuzz: the Python API (`tubempc.run`, `make_controller`, `make_plant`, `Scenario`,
`VehicleParams`, `register_controller`) with arguments of every type, NumPy numbers among
them: it returns, or raises InvalidInputError naming the argument; nothing else escapes."""

import dataclasses

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

import tubempc
from tests.fuzz.harness import check_api, fuzz_settings
from tubempc.control import MPCConfig, controller_names, make_controller, register_controller
from tubempc.control.interface import CONTROLLERS
from tubempc.sim.plants import make_plant
from tubempc.sim.scenarios import Scenario
from tubempc.vehicle import VehicleParams

NUMPY = st.one_of(st.integers(-10**6, 10**6).map(np.int64),
                  st.floats(allow_nan=True, allow_infinity=True, width=32).map(np.float32),
                  st.floats(allow_nan=True, allow_infinity=True).map(np.float64),
                  st.booleans().map(np.bool_))
ANY = st.one_of(st.none(), st.booleans(), st.integers(-10**20, 10**20),
                st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=6), NUMPY,
                st.lists(st.integers(0, 3), max_size=3), st.dictionaries(
                    st.text(max_size=3), st.integers(), max_size=2),
                st.sampled_from([object(), np.zeros(3), (1, 2), b"x", MPCConfig,
                                 VehicleParams()]))
SPEEDS = st.one_of(st.none(), st.sampled_from([60, 90.0, 5, 500, np.int64(90),
                                               np.float32(75.5)]), ANY)
MUS = st.one_of(st.none(), st.sampled_from([0.5, 1.0, 0.05, np.float32(0.5)]), ANY)
SEVERITIES = st.one_of(st.none(), st.sampled_from([0.7, 1.2, np.float64(0.9)]), ANY)


@fuzz_settings(80)
@given(speed=SPEEDS, mu=MUS, severity=SEVERITIES,
       controller=st.one_of(st.sampled_from(["std", "pure-pursuit", "stanley", "tube"]), ANY),
       scenario=st.one_of(st.sampled_from(["tune-dlc-60-0.5", "dlc-80-0.85"]), ANY),
       plant=st.one_of(st.just("two-track"), ANY),
       plant_params=st.one_of(st.none(), st.dictionaries(
           st.sampled_from(["mass", "l_f", "delta_max", "nope"]), ANY, max_size=2), ANY))
def test_run(speed, mu, severity, controller, scenario, plant, plant_params):
    check_api(lambda: tubempc.run(controller, scenario, speed_kmh=speed, mu=mu,
                                  severity=severity, plant=plant, plant_params=plant_params),
              ("speed_kmh", "mu", "severity", "controller", "scenario", "plant", "mass",
               "l_f", "delta_max", "nope", "m", "kind", "id"))


CONTROLLER_OPTIONS = {name: sorted(f.name for f in dataclasses.fields(cls)) for name, cls in (
    ("std", MPCConfig),)}


@fuzz_settings(120)
@given(name=st.sampled_from(["std", "tube", "tube-dnn", "pure-pursuit", "stanley",
                             "preview-lqr", "tube-dnn-paper", "tube-dnn+feedforward"]),
       options=st.dictionaries(st.sampled_from([
           "weights", "constraints", "nominal", "params", "speed_grid", "slack_linear",
           "slack_quadratic", "solver", "feedforward", "statistic", "lqr", "min_authority",
           "alpha", "iterations", "tolerance", "model_file", "w_phys_file", "horizon",
           "r_scale", "k", "k_yaw", "L_min", "L_max", "bogus"]), ANY, max_size=2))
def test_make_controller(name, options):
    check_api(lambda: make_controller(name, **options), (*options, "controller", "solver",
                                                          "model file", "bound file"))


@fuzz_settings(60)
@given(name=st.one_of(st.sampled_from(["two-track", "commonroad-std", "nope"]), ANY),
       params=st.one_of(st.none(), st.just(VehicleParams()), ANY))
def test_make_plant(name, params):
    check_api(lambda: make_plant(name, params), ("plant",))


FIELDS = [f.name for f in dataclasses.fields(VehicleParams)]


@fuzz_settings(60)
@given(values=st.dictionaries(st.sampled_from([*FIELDS, "mass", "nope"]), ANY, max_size=3),
       direct=st.booleans())
def test_vehicle_params(values, direct):
    """Direct construction (fields only) or `with_overrides` (aliases too)."""
    if direct:
        fields_only = {k: v for k, v in values.items() if k in FIELDS}
        check_api(lambda: VehicleParams(**fields_only), (*fields_only, "VehicleParams"))
    else:
        check_api(lambda: VehicleParams().with_overrides(values), (*values, "plant_params"))


@fuzz_settings(60)
@given(id_=st.one_of(st.just("x"), ANY), kind=st.one_of(st.sampled_from(
    ["dlc", "circle", "s-curve"]), ANY), speed=SPEEDS, mu=MUS, severity=SEVERITIES,
    tuning=st.one_of(st.booleans(), ANY))
def test_scenario(id_, kind, speed, mu, severity, tuning):
    """A Scenario is valid once built: its path is built too (the geometry's root finder)."""
    def build():
        s = Scenario(id_, kind, speed, mu, severity, tuning, "fuzz")
        return s.path()

    check_api(build, ("id", "kind", "speed_kmh", "mu", "severity", "tuning"))


@fuzz_settings(40)
@given(name=ANY, factory=st.one_of(ANY, st.just(len)))
def test_register_controller_refuses_what_is_not_a_name_and_a_callable(name, factory):
    before = set(CONTROLLERS.names())
    try:
        check_api(lambda: register_controller(name, factory), ("controller",))
    finally:
        for added in set(CONTROLLERS.names()) - before:
            del CONTROLLERS._entries[added]  # the registry has no removal: a test's own undo
    assert set(controller_names()) == before
