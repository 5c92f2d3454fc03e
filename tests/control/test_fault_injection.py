"""Fault injection (issue 15, item 4): the QP solver failing or returning NaN, the network
returning NaN or inf, an observation with NaN or inf. Each is counted (a fallback and a status
in the diagnostics, so in `fallback_steps` / `infeasible_steps`) or refused cleanly
(`InvalidInputError` naming the field); a non-finite steering command never reaches the plant.

Faults are injected where they arise: the raw solver's return values (under the adapter's
checks), the network's forward, the observation's fields."""

from __future__ import annotations

import math
import re
from dataclasses import replace

import daqp
import numpy as np
import pytest

from tubempc.control import Fallback, Observation, make_controller
from tubempc.control import qp as qp_module
from tubempc.control import tube_dnn as tube_dnn_module
from tubempc.control.qp import QPStatus
from tubempc.errors import InvalidInputError
from tubempc.learning.inference import ResidualModel
from tubempc.vehicle.params import VehicleParams

V = 22.0
DELTA_MAX = VehicleParams().delta_max
MPC = ("std", "tube", "tube-dnn", "tube-dnn+iterations", "tube-dnn-ltv")
SOLVER_FAULTS = ("infeasible", "failed", "raises", "nan", "inf")


def _obs(n: int, x=(0.2, 0.01, 0.05, 0.02), **fields: object) -> Observation:
    values = {"x": np.asarray(x, dtype=float), "v_x": V, "mu": 0.85,
              "rho": np.full(n, 0.003), "u_prev": 0.01, "delta": 0.01}
    values.update(fields)
    return Observation(**values)  # type: ignore[arg-type]


class _Faults:
    """Which fault the raw solver shows now (None: it answers truly)."""

    def __init__(self) -> None:
        self.fault: str | None = None

    def corrupt(self, z: np.ndarray, fval: float, exitflag: int, info: dict) -> tuple:
        """The raw answer (z, fval, exitflag, info) as the faulty solver gives it."""
        if self.fault == "raises":
            raise RuntimeError("injected solver crash")
        if self.fault == "infeasible":
            return z, fval, -1, info  # DAQP_EXIT_INFEASIBLE
        if self.fault == "failed":
            return z, fval, -4, info  # DAQP's iteration limit
        if self.fault in ("nan", "inf"):  # "optimal", with a non-finite solution
            bad = np.array(z, dtype=float)
            bad[0] = np.nan if self.fault == "nan" else np.inf
            return bad, fval, 1, info
        return z, fval, exitflag, info


class _FaultyModel:
    """Stands in for `daqp.Model` (the hot path's workspace): the real one, answers corrupted."""

    def __init__(self, faults: _Faults) -> None:
        self._real, self._faults = _REAL_MODEL(), faults

    def __getattr__(self, name: str) -> object:
        return getattr(self._real, name)

    def __setattr__(self, name: str, value: object) -> None:
        if name.startswith("_"):
            object.__setattr__(self, name, value)
        else:
            setattr(self._real, name, value)

    def solve(self) -> tuple:
        return self._faults.corrupt(*self._real.solve())


_REAL_MODEL, _REAL_SOLVE = daqp.Model, daqp.solve


@pytest.fixture
def faults(monkeypatch) -> _Faults:
    """A switchable fault in DAQP, for the workspaces built from now on and the one-off solves
    (the LTV QP)."""
    f = _Faults()
    monkeypatch.setattr(qp_module.daqp, "Model", lambda: _FaultyModel(f))
    monkeypatch.setattr(qp_module.daqp, "solve",
                        lambda *a, **k: f.corrupt(*_REAL_SOLVE(*a, **k)))
    return f


def _finite_and_within_limits(steering: float) -> bool:
    return math.isfinite(steering) and abs(steering) <= DELTA_MAX


@pytest.mark.parametrize("fault", SOLVER_FAULTS)
@pytest.mark.parametrize("name", MPC)
def test_solver_fault_falls_back_counted_then_recovers(name, fault, faults):
    ctrl = make_controller(name)
    n, N_c = ctrl.horizon, ctrl.config.weights.N_c
    first = ctrl.step(_obs(n))
    assert first.diagnostics.status == QPStatus.SOLVED
    faults.fault = fault
    cmds = [ctrl.step(_obs(n, x=(0.25, 0.0, 0.0, 0.0))) for _ in range(N_c + 1)]
    assert all(_finite_and_within_limits(c.steering) for c in cmds)
    assert all(c.diagnostics.status != QPStatus.SOLVED for c in cmds)
    no_plan = Fallback.HOLD if name == "std" else Fallback.FEEDBACK
    assert [c.diagnostics.fallback for c in cmds] == (
        [Fallback.SHIFTED_PLAN] * (N_c - 1) + [no_plan, no_plan])
    faults.fault = None
    assert ctrl.step(_obs(n)).diagnostics.status == QPStatus.SOLVED


@pytest.mark.parametrize("name", ("std", "tube"))
def test_quadprog_fault_falls_back(name, monkeypatch):
    quadprog = pytest.importorskip("quadprog")
    ctrl = make_controller(name, solver="quadprog")
    n = ctrl.horizon
    assert ctrl.step(_obs(n)).diagnostics.status == QPStatus.SOLVED
    real = quadprog.solve_qp

    def nan_solution(*args: object) -> tuple:
        out = list(real(*args))
        out[0] = np.full_like(out[0], np.nan)
        return tuple(out)

    monkeypatch.setattr(quadprog, "solve_qp", nan_solution)
    cmd = ctrl.step(_obs(n))
    assert _finite_and_within_limits(cmd.steering)
    assert cmd.diagnostics.status == QPStatus.FAILED
    assert cmd.diagnostics.fallback == Fallback.SHIFTED_PLAN


def test_solver_faults_in_the_closed_loop_are_counted_in_the_metrics(faults):
    """Ten steps of a failing solver in a 3 s run: ten fallback and ten infeasible steps more
    than the same run without, and every applied command finite."""
    from tubempc.sim.closed_loop import simulate
    from tubempc.sim.scenarios import get_scenario

    scenario = get_scenario("dlc-80-0.85")
    clean = simulate(make_controller("std"), scenario, duration=3.0)
    solves = [0]
    real = faults.corrupt

    def count_then_corrupt(*answer: object) -> tuple:
        solves[0] += 1
        faults.fault = "nan" if 21 <= solves[0] <= 30 else None  # prepare's step is solve 1
        return real(*answer)

    faults.corrupt = count_then_corrupt  # type: ignore[method-assign]
    faulty = simulate(make_controller("std"), scenario, duration=3.0)
    assert np.isfinite(faulty.log["delta_cmd"]).all()
    for key in ("fallback_steps", "infeasible_steps"):
        assert getattr(faulty.metrics, key) == getattr(clean.metrics, key) + 10, key


def _nan_at(a: np.ndarray, value: float) -> np.ndarray:
    out = np.array(a, dtype=float)
    out[1, 2] = value
    return out


@pytest.mark.parametrize("value", (np.nan, np.inf, -np.inf))
@pytest.mark.parametrize("name", ("tube-dnn", "tube-dnn+iterations", "tube-dnn-ltv"))
def test_network_nan_or_inf_falls_back_counted_and_the_filter_restarts(name, value,
                                                                       monkeypatch):
    ctrl = make_controller(name)
    n, N_c = ctrl.horizon, ctrl.config.weights.N_c
    assert ctrl.step(_obs(n)).diagnostics.status == QPStatus.SOLVED
    real_kernel, real_predict = (tube_dnn_module.residual_sequence_kernel,
                                 ResidualModel.predict32)
    real_rollout = tube_dnn_module.learned_rollout
    monkeypatch.setattr(tube_dnn_module, "residual_sequence_kernel",
                        lambda *a: _nan_at(real_kernel(*a), value))
    monkeypatch.setattr(tube_dnn_module, "learned_rollout",  # the learned plan's states
                        lambda *a: (_nan_at(real_rollout(*a)[0], value), *real_rollout(*a)[1:]))
    monkeypatch.setattr(ResidualModel, "predict32",
                        lambda self, xi: _nan_at(real_predict(self, xi), value))
    cmds = [ctrl.step(_obs(n)) for _ in range(N_c)]
    assert all(_finite_and_within_limits(c.steering) for c in cmds)
    assert all(c.diagnostics.status == QPStatus.FAILED for c in cmds)
    assert [c.diagnostics.fallback for c in cmds] == (
        [Fallback.SHIFTED_PLAN] * (N_c - 1) + [Fallback.FEEDBACK])
    monkeypatch.undo()
    recovered = ctrl.step(_obs(n))
    assert recovered.diagnostics.status == QPStatus.SOLVED  # no NaN left in the filter
    assert np.isfinite(ctrl._w_f).all()


def test_a_non_finite_jacobian_falls_back_counted(monkeypatch):
    ctrl = make_controller("tube-dnn-ltv")
    n = ctrl.horizon
    assert ctrl.step(_obs(n)).diagnostics.status == QPStatus.SOLVED
    real = tube_dnn_module.learned_rollout
    monkeypatch.setattr(tube_dnn_module, "learned_rollout",
                        lambda *a: (*real(*a)[:2], real(*a)[2] * np.inf))
    cmd = ctrl.step(_obs(n))
    assert _finite_and_within_limits(cmd.steering)
    assert cmd.diagnostics.status == QPStatus.FAILED
    assert cmd.diagnostics.fallback == Fallback.SHIFTED_PLAN


@pytest.mark.parametrize("name", ("tube-dnn", "tube-dnn+iterations", "tube-dnn-ltv"))
def test_a_real_overflowing_network_falls_back_instead_of_steering_nan(name):
    """The packaged network with its output bias at 1e300 (finite, as a model must be): its
    float32 forward overflows to inf (no monkeypatching); the controller falls back to
    u = K x."""
    ctrl = make_controller(name)
    model = ctrl.config.model
    *hidden, (W, b) = model.layers
    huge = ResidualModel((*hidden, (W, np.full_like(b, 1e300))), model.xi_scaler,
                         model.w_scaler, model.info)
    assert np.isinf(huge.predict32(np.tile([0.1, 0, 0, 0, 0, V, 0.85], (3, 1)))).all()
    bad = type(ctrl)(replace(ctrl.config, model=huge))
    cmd = bad.step(_obs(bad.horizon))
    assert _finite_and_within_limits(cmd.steering)
    assert cmd.diagnostics.fallback == Fallback.FEEDBACK
    assert cmd.diagnostics.status == QPStatus.FAILED


FIELDS = ("x", "v_x", "mu", "mu_sigma", "rho", "u_prev", "delta")
ALL = ("std", "tube", "tube-dnn", "tube-dnn+iterations", "tube-dnn-ltv", "pure-pursuit",
       "stanley", "preview-lqr", "nmpc")


def _with(obs: Observation, field: str, value: float) -> Observation:
    if field in ("x", "rho"):
        a = np.array(getattr(obs, field), dtype=float)
        a[1] = value
        return replace(obs, **{field: a})
    return replace(obs, **{field: value})


@pytest.mark.parametrize("name", ALL)
def test_a_non_finite_observation_is_refused_by_name_or_unused(name):
    """Each field NaN, +inf or -inf in turn: either `InvalidInputError` naming the observation
    and the field on one line, or a finite command (a field the controller does not use);
    the controller is unharmed (the next valid step solves)."""
    if name == "nmpc":
        pytest.importorskip("casadi")
    ctrl = make_controller(name)
    good = _obs(ctrl.horizon)
    for field in FIELDS:
        for value in (np.nan, np.inf, -np.inf):
            try:
                cmd = ctrl.step(_with(good, field, value))
            except InvalidInputError as exc:
                message = str(exc)
                assert "\n" not in message and message.startswith("observation"), message
                assert re.search(rf"\b{field}\b", message), message
            else:
                assert _finite_and_within_limits(cmd.steering), (field, value)
    cmd = ctrl.step(good)
    assert _finite_and_within_limits(cmd.steering)
    assert cmd.diagnostics.status == QPStatus.SOLVED


class _FaultyIpopt:
    """Stands in for the NMPC's CasADi solver: the real one, its answer corrupted."""

    def __init__(self, real: object, fault: str) -> None:
        self.real, self.fault = real, fault

    def __call__(self, **kwargs: object) -> dict:
        if self.fault == "raises":
            raise RuntimeError("injected solver crash")
        sol = dict(self.real(**kwargs))  # type: ignore[operator]
        if self.fault in ("nan", "inf"):
            x = np.array(sol["x"], dtype=float)
            x[3] = np.nan if self.fault == "nan" else np.inf
            sol["x"] = x
        return sol

    def stats(self) -> dict:
        stats = dict(self.real.stats())  # type: ignore[attr-defined]
        if self.fault in ("failed", "raises"):
            stats.update(success=False, return_status="Maximum_Iterations_Exceeded")
        return stats


@pytest.mark.parametrize("fault", ("failed", "raises", "nan", "inf"))
def test_nmpc_solver_fault_falls_back_counted(fault):
    pytest.importorskip("casadi")
    ctrl = make_controller("nmpc")
    n = ctrl.horizon
    assert ctrl.step(_obs(n)).diagnostics.status == QPStatus.SOLVED
    real = ctrl._solver
    ctrl._solver = _FaultyIpopt(real, fault)
    cmds = [ctrl.step(_obs(n)) for _ in range(n)]
    assert all(_finite_and_within_limits(c.steering) for c in cmds)
    assert all(c.diagnostics.status == QPStatus.FAILED for c in cmds)
    assert [c.diagnostics.fallback for c in cmds] == (
        [Fallback.SHIFTED_PLAN] * (n - 1) + [Fallback.HOLD])
    ctrl._solver = real
    assert ctrl.step(_obs(n)).diagnostics.status == QPStatus.SOLVED
