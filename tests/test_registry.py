"""The one registry type (`tubempc.registry.Registry`) behind controllers, plants and
scenarios: the same methods and the same errors for the three, and the public namespace
`tubempc` (what a script needs, loaded on first use)."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

import tubempc
from tubempc.control.interface import CONTROLLERS
from tubempc.errors import InvalidInputError
from tubempc.registry import Registry
from tubempc.sim.plants import PLANTS
from tubempc.sim.scenarios import SCENARIOS, Scenario, scenarios

KINDS = [(CONTROLLERS, "controller"), (PLANTS, "plant"), (SCENARIOS, "scenario")]
IDS = [kind for _, kind in KINDS]


@pytest.fixture
def scratch():
    """A registry of its own, so that registering leaves the package's unchanged."""
    return Registry[str]("widget")


@pytest.mark.parametrize("registry, kind", KINDS, ids=IDS)
def test_an_unknown_name_is_refused_naming_the_known_ones(registry, kind):
    known = ", ".join(registry.names())
    for call in (lambda: registry.make("nope"), lambda: registry.summary("nope")):
        with pytest.raises(InvalidInputError) as info:
            call()
        assert str(info.value).startswith(f"{kind}: unknown 'nope'; known: {known}")


@pytest.mark.parametrize("registry, kind", KINDS, ids=IDS)
def test_a_name_that_is_not_a_string_is_refused(registry, kind):
    with pytest.raises(InvalidInputError, match=f"^{kind}: must be a name \\(str\\), got 5$"):
        registry.make(5)


@pytest.mark.parametrize("registry, kind", KINDS, ids=IDS)
def test_a_taken_name_is_refused_and_the_registry_is_unchanged(registry, kind):
    before = registry.names()
    first = before[0]
    with pytest.raises(InvalidInputError, match=f"^{kind}: '{first}' is already registered$"):
        registry.register(first, lambda *a, **o: None)
    assert registry.names() == before


@pytest.mark.parametrize("registry, kind", KINDS, ids=IDS)
@pytest.mark.parametrize("name", ["", "a:b", 5, None])
def test_a_bad_name_is_refused(registry, kind, name):
    before = registry.names()
    with pytest.raises(InvalidInputError, match=f"^{kind}: name must be a non-empty string "
                                                f"without ':', got {name!r}$"):
        registry.register(name, lambda *a, **o: None)
    assert registry.names() == before


@pytest.mark.parametrize("registry, kind", KINDS, ids=IDS)
def test_a_factory_that_is_not_callable_is_refused(registry, kind):
    with pytest.raises(InvalidInputError, match=f"^{kind}: factory for 'x' must be callable"):
        registry.register("x", 5)
    assert "x" not in registry


def test_names_are_sorted_and_complete():
    assert CONTROLLERS.names() == sorted(CONTROLLERS.names())
    assert {"std", "tube", "tube-dnn", "tube-dnn-paper", "tube-dnn-ltv", "pure-pursuit",
            "stanley", "preview-lqr", "nmpc", "acados-nmpc", "std+feedforward",
            "tube+uncut"} <= set(CONTROLLERS.names())
    assert PLANTS.names() == ["commonroad-mb", "commonroad-std", "two-track"]
    ids = [s.id for s in scenarios()]
    assert SCENARIOS.names() == sorted(ids) and list(SCENARIOS) == ids  # iterating: in order
    assert ids[:2] == ["dlc-80-0.85", "dlc-100-0.3"]


def test_every_name_has_a_summary():
    for registry, _ in KINDS:
        assert all(isinstance(registry.summary(n), str) and registry.summary(n)
                   for n in registry.names())
    assert CONTROLLERS.summary("std+feedforward").endswith(
        "(preset: std with feedforward=True)")
    assert CONTROLLERS.base("std+feedforward") == "std" and CONTROLLERS.base("std") == "std"
    assert SCENARIOS.summary("dlc-80-0.85") == tubempc.get_scenario("dlc-80-0.85").summary


def test_a_user_factory_round_trip(scratch):
    made = []

    def factory(*args: object, **options: object) -> str:
        made.append((args, options))
        return "widget"

    scratch.register("mine", factory, "my widget")
    assert scratch.names() == ["mine"] and "mine" in scratch
    assert scratch.summary("mine") == "my widget"
    assert scratch.make("mine", 1, size=np.float32(0.9), count=np.int64(3)) == "widget"
    (args, options), = made
    assert args == (1,) and options == {"size": 0.9, "count": 3}  # NumPy numbers: Python ones
    assert type(options["size"]) is float and type(options["count"]) is int
    with pytest.raises(InvalidInputError, match="^widget: unknown 'mod:f'; known: mine$"):
        scratch.make("mod:f")  # no `members`: the kind takes no module:factory


def test_a_registered_controller_runs_through_the_public_names():
    """register_controller / make_controller are the registry's methods: a user's factory
    registered once is made by name, options passed on (then removed again)."""
    def make(**options: object):
        return tubempc.make_controller("std", **options)

    tubempc.register_controller("test-registry-std", make, "Std MPC again")
    try:
        assert "test-registry-std" in CONTROLLERS.names()
        controller = tubempc.make_controller("test-registry-std", feedforward=np.bool_(True))
        assert controller.config.feedforward is True
    finally:
        del CONTROLLERS._entries["test-registry-std"]


def test_a_user_module_factory_round_trip_for_controllers_and_plants():
    plant = tubempc.make_plant("tests.sim.stub_plant:make_linear_plant")
    assert plant.name == "linear-single-track"
    controller = tubempc.make_controller("tubempc.control.std_mpc:make_std_mpc", feedforward=True)
    assert controller.name == "std" and controller.config.feedforward is True
    for registry, kind in KINDS[:2]:
        with pytest.raises(InvalidInputError, match=f"^{kind}: module 'tests.sim.stub_plant' "
                                                    "has no 'missing'$"):
            registry.make("tests.sim.stub_plant:missing")
        with pytest.raises(InvalidInputError, match=f"^{kind}: 'builtins:dict' returned a "
                                                    f"dict, not a {kind}"):
            registry.make("builtins:dict")


def test_a_scenario_is_registered_and_made_with_overrides():
    task = Scenario("test-registry-dlc", "dlc", 70.0, 0.6, 0.7, False, "a test's lane change")
    assert tubempc.register_scenario(task) is task
    try:
        assert tubempc.get_scenario("test-registry-dlc") is task
        faster = SCENARIOS.make("test-registry-dlc", speed_kmh=np.int64(90))
        assert faster.speed_kmh == 90.0 and faster.id == task.id
        with pytest.raises(InvalidInputError, match="^speed: unknown option; known: mu, "
                                                    "severity, speed_kmh$"):
            tubempc.get_scenario("test-registry-dlc", speed=90)
        with pytest.raises(InvalidInputError, match="^scenario: 'test-registry-dlc' is "
                                                    "already registered$"):
            tubempc.register_scenario(task)
    finally:
        del SCENARIOS._entries["test-registry-dlc"]
    with pytest.raises(InvalidInputError, match="^scenario: must be a Scenario"):
        tubempc.register_scenario("dlc-80-0.85")


def test_the_public_names_resolve():
    assert sorted(tubempc.__all__) == sorted([
        "run", "simulate", "SimResult", "make_controller", "make_plant", "get_scenario",
        "Scenario", "Observation", "Command", "Diagnostics", "Controller", "VehicleParams",
        "nominal_model", "__version__", "register_controller", "register_plant",
        "register_scenario"])
    for name in tubempc.__all__:
        assert getattr(tubempc, name) is not None
    from tubempc.sim.closed_loop import simulate

    assert tubempc.simulate is simulate and tubempc.make_controller == CONTROLLERS.make
    assert tubempc.make_plant("two-track").name == "two-track"
    with pytest.raises(AttributeError, match="has no attribute 'solve_qp'"):
        tubempc.solve_qp  # noqa: B018


@pytest.mark.parametrize("module", ["tubempc.control", "tubempc.sim"])
def test_the_subpackages_export_no_internals(module):
    import importlib

    exported = set(importlib.import_module(module).__all__)
    assert not exported & {"lifted_matrices", "solve_qp", "QPResult", "Lifted", "CondensedQP",
                           "MPCSolution", "QPBounds", "build_condensed_qp", "build_tube",
                           "max_lateral_acceleration"}
    for name in exported:
        assert getattr(importlib.import_module(module), name) is not None


def test_importing_tubempc_loads_no_numerical_library():
    code = ("import sys, tubempc; "
            "print('torch' in sys.modules, 'scipy' in sys.modules, 'numpy' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.split()
    assert out == ["False", "False", "False"]
