"""The acados peer against independent computations: its generated dynamics against `nmpc`'s
CasADi model, its iterated real-time iteration against IPOPT on `nmpc`'s problem, a closed
loop beside `nmpc`, the build cache, its fallbacks and the message without the extra.

Every test builds into one temporary cache directory of the session (XDG_CACHE_HOME), never
the user's."""

from __future__ import annotations

import builtins
import ctypes
import subprocess
import sys
import time
from dataclasses import replace

import numpy as np
import pytest

pytest.importorskip("acados.acados_template")
ca = pytest.importorskip("casadi")

from tubempc.control import acados_nmpc, make_controller  # noqa: E402
from tubempc.control.acados_nmpc import N_P, N_S, AcadosNMPCConfig, build_key  # noqa: E402
from tubempc.control.interface import Fallback, Observation  # noqa: E402
from tubempc.control.lifting import TABLE_I, MPCWeights  # noqa: E402
from tubempc.control.nmpc import SUBSTEPS, rk4_step  # noqa: E402
from tubempc.control.qp import QPStatus  # noqa: E402
from tubempc.errors import InvalidInputError  # noqa: E402
from tubempc.experiments.cli import main  # noqa: E402
from tubempc.sim.closed_loop import simulate  # noqa: E402
from tubempc.sim.scenarios import get_scenario  # noqa: E402
from tubempc.vehicle.params import VehicleParams  # noqa: E402


@pytest.fixture(scope="session")
def cache_dir(tmp_path_factory):
    """The session's build cache (XDG_CACHE_HOME) for every test of this module."""
    root = tmp_path_factory.mktemp("xdg-cache")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("XDG_CACHE_HOME", str(root))
        yield root


@pytest.fixture(scope="session")
def controller(cache_dir):
    """The default controller, built once per session."""
    return make_controller("acados-nmpc")


def _obs(x, v_x=22.0, mu=0.85, rho=0.004, u_prev=0.01, delta=0.008, n=10):
    return Observation(np.asarray(x, dtype=float), v_x, mu, np.full(n, rho), u_prev, delta)


def _casadi_function(built, suffix, n_out):
    """A CasADi-generated C function of the built library, called through ctypes."""
    lib = ctypes.CDLL(str(built.library))
    f = getattr(lib, f"{built.name}{suffix}")
    sizes = [ctypes.c_int() for _ in range(4)]
    getattr(lib, f"{built.name}{suffix}_work")(*[ctypes.byref(s) for s in sizes])
    D = ctypes.POINTER(ctypes.c_double)

    def call(*args):
        args = [np.ascontiguousarray(a, dtype=float) for a in args]
        out = np.zeros(n_out)
        argv = (D * max(sizes[0].value, len(args)))(*[a.ctypes.data_as(D) for a in args])
        resv = (D * max(sizes[1].value, 1))(out.ctypes.data_as(D))
        iw = (ctypes.c_int * max(sizes[2].value, 1))()
        w = (ctypes.c_double * max(sizes[3].value, 1))()
        assert f(argv, resv, iw, w, 0) == 0
        return out

    return call


def test_generated_dynamics_equal_the_nmpc_casadi_model(controller):
    """The compiled discrete map x+ = [RK4^2(z, u), u] equals `nmpc`'s CasADi RK4 (evaluated
    symbolically-numerically by CasADi) on random states, inputs, speeds, frictions and
    curvatures: within 1e-9."""
    phi = _casadi_function(controller.build, "_dyn_disc_phi_fun", N_S)
    p, Ts, t_pre = controller.params, controller.nominal.Ts, controller.nominal.t_pre
    rng = np.random.default_rng(7)
    worst = 0.0
    for _ in range(100):
        x = rng.uniform([-0.5, -0.2, -1.5, -0.6, -0.1, -0.1], [0.5, 0.2, 1.5, 0.6, 0.1, 0.1])
        u = rng.uniform(-0.15, 0.15)
        v_x, mu, rho = rng.uniform(5, 40), rng.uniform(0.2, 1.2), rng.uniform(-0.03, 0.03)
        z = ca.DM(x[:5])
        for _ in range(SUBSTEPS):
            z = rk4_step(ca, z, u, v_x, mu, rho, t_pre * v_x, p, Ts / SUBSTEPS)
        expected = np.append(np.asarray(z).ravel(), u)
        par = np.r_[v_x, mu, t_pre * v_x, rho, rng.uniform(1, 50, 5)]  # weights: unused here
        assert par.size == N_P
        worst = max(worst, float(np.abs(phi(x, [u], par) - expected).max()))
    assert worst < 1e-9


def _nmpc_cost(ctrl, obs, U):
    """`nmpc`'s objective (slacks zero) of the inputs U along its CasADi model."""
    p, w, Ts = ctrl.params, ctrl.config.weights, ctrl.nominal.Ts
    z = ca.DM(np.append(obs.x, obs.delta))
    cost, u_last = 0.0, obs.u_prev
    for i, u in enumerate(U):
        for _ in range(SUBSTEPS):
            z = rk4_step(ca, z, u, obs.v_x, obs.mu, obs.rho[i], ctrl.nominal.t_pre * obs.v_x, p,
                     Ts / SUBSTEPS)
        e = np.asarray(z).ravel()
        cost += (w.Q0[0] * e[0] ** 2 + w.Q0[1] * e[1] ** 2 + w.Q0[2] * e[2] ** 2
                 + ctrl.config.r_scale * (w.R_u * u ** 2 + w.R_du * (u - u_last) ** 2))
        u_last = u
    return cost


@pytest.mark.parametrize("x, rho", [([0.2, 0.02, 0.1, 0.05], 0.004),
                                    ([-0.1, -0.03, 0.2, -0.02], -0.006),
                                    ([0.05, 0.0, -0.1, 0.1], 0.0)])
def test_iterated_rti_converges_to_the_ipopt_solution(cache_dir, x, rho):
    """Iterated to convergence (30 SQP iterations), the acados solution is IPOPT's on `nmpc`'s
    problem: planned inputs within 1e-3 rad and predicted e_y within 0.2 mm (IPOPT stops at
    tol 1e-6, where the objective is flat in the last inputs); `nmpc`'s objective at the
    acados plan is no higher than at IPOPT's and lower by < 2e-4 (measured: 5e-5 to 9e-5, of
    1.3 to 18); it is a fixed point (one more iteration moves
    the plan by < 1e-6 rad: Gauss-Newton converges linearly, HPIPM stops at its tolerance)."""
    obs = _obs(x, rho=rho)
    ipopt = make_controller("nmpc").step(obs).diagnostics
    ctrl = make_controller("acados-nmpc", rti_iterations=30)
    d = ctrl.step(obs).diagnostics
    assert d.status is QPStatus.SOLVED and d.fallback is Fallback.NONE
    assert np.abs(d.u_plan - ipopt.u_plan).max() < 1e-3
    assert np.abs(d.x_pred[:, 0] - ipopt.x_pred[:, 0]).max() < 2e-4
    ours, theirs = _nmpc_cost(ctrl, obs, d.u_plan), _nmpc_cost(ctrl, obs, ipopt.u_plan)
    assert theirs - 2e-4 < ours <= theirs + 1e-9
    once_more = make_controller("acados-nmpc", rti_iterations=31).step(obs).diagnostics
    assert np.abs(once_more.u_plan - d.u_plan).max() < 1e-6
    assert np.allclose(d.x_pred[0], x, atol=1e-12)  # the plan starts at the measurement


def test_closed_loop_tracks_like_the_ipopt_nmpc(controller):
    """On the conventional lane change (dlc-80-0.85) the real-time iteration runs without
    fallback or divergence and tracks the preview point like `nmpc` (RMSE e_y within 10 %),
    each step faster than IPOPT's p50."""
    scenario = get_scenario("dlc-80-0.85")
    ours = simulate(controller, scenario).metrics
    ipopt = simulate(make_controller("nmpc"), scenario).metrics
    assert not ours.diverged and ours.fallback_steps == 0
    assert abs(ours.rmse_e_y_m - ipopt.rmse_e_y_m) < 0.1 * ipopt.rmse_e_y_m
    assert abs(ours.rmse_e_y_cg_m - ipopt.rmse_e_y_cg_m) < 0.1 * ipopt.rmse_e_y_cg_m
    assert ours.step_time_p50_ms < ipopt.step_time_p50_ms


def test_second_construction_reuses_the_build(controller, cache_dir):
    """The session's build is found in the cache under XDG_CACHE_HOME: no code generation, in
    well under a second; the run-time parameters (weights, r_scale, iterations) share it."""
    assert controller.build.directory.parent == cache_dir / "tubempc" / "acados"
    t0 = time.perf_counter()
    again = make_controller("acados-nmpc", r_scale=0.1, weights=replace(TABLE_I, Q0=(10, 10, 1)),
                            rti_iterations=2)
    assert time.perf_counter() - t0 < 1.0
    assert not again.build.generated and again.build.directory == controller.build.directory
    assert not any(p.name.startswith(".") for p in controller.build.directory.parent.iterdir())


def test_the_key_follows_the_structure_not_the_run_time_parameters():
    base = AcadosNMPCConfig()
    assert build_key(base) == build_key(AcadosNMPCConfig(r_scale=1.0, rti_iterations=3))
    assert build_key(base) != build_key(AcadosNMPCConfig(params=VehicleParams(m=1900.0)))
    assert build_key(base) != build_key(AcadosNMPCConfig(weights=MPCWeights(N_p=8, N_c=8)))
    assert build_key(base) != build_key(AcadosNMPCConfig(slack_linear=1e3))


def test_cache_root_is_the_users_cache_directory(monkeypatch, tmp_path):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert acados_nmpc.cache_root() == tmp_path / "xdg" / "tubempc" / "acados"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert acados_nmpc.cache_root() == tmp_path / "home" / ".cache" / "tubempc" / "acados"


def test_a_build_lost_to_another_process_keeps_the_winner(cache_dir, monkeypatch):
    """Two processes building at once: the one whose rename fails (the directory exists) uses
    the other's build and leaves no temporary directory behind."""
    cfg = AcadosNMPCConfig()
    winner = acados_nmpc.built_solver(acados_nmpc._acados(), cfg)
    real_isfile = type(winner.library).is_file
    calls = []

    def is_file_once_missing(path):  # the first look finds nothing: a build starts
        calls.append(path)
        return False if len(calls) == 1 else real_isfile(path)

    monkeypatch.setattr(type(winner.library), "is_file", is_file_once_missing)
    monkeypatch.setattr(acados_nmpc, "_generate_and_build",
                        lambda acados, cfg, name, out: (out / "partial").write_text("x"))
    loser = acados_nmpc.built_solver(acados_nmpc._acados(), cfg)
    assert loser.directory == winner.directory and not (winner.directory / "partial").exists()
    assert not any(p.name.startswith(".") for p in winner.directory.parent.iterdir())


def test_failed_solves_fall_back_to_the_shifted_plan_then_hold(cache_dir, monkeypatch):
    ctrl = make_controller("acados-nmpc")
    obs = _obs([0.1, 0.0, 0.0, 0.0])
    plan = ctrl.step(obs).diagnostics.u_plan
    monkeypatch.setattr(ctrl._c, "solve", lambda: 4)  # ACADOS_QP_FAILURE
    first = ctrl.step(obs)
    assert first.diagnostics.fallback is Fallback.SHIFTED_PLAN
    assert first.diagnostics.status is QPStatus.FAILED and first.steering == plan[1]
    for _ in range(plan.size - 2):
        ctrl.step(obs)
    held = ctrl.step(obs)
    assert held.diagnostics.fallback is Fallback.HOLD and held.steering == obs.u_prev


def test_without_the_extra_one_line_names_what_to_install(monkeypatch, capsys, tmp_path):
    real_import = builtins.__import__

    def no_acados(name, *args, **kwargs):
        if name == "acados" or name.startswith("acados."):
            raise ImportError(f"No module named {name!r}")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_acados)
    with pytest.raises(InvalidInputError, match=r"pip install 'tubempc\[acados\]'"):
        make_controller("acados-nmpc")
    code = main(["simulate", "--controller", "acados-nmpc", "--scenario", "dlc-80-0.85",
                 "--json", str(tmp_path / "m.json")])
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1 and "tubempc[acados]" in err


def test_the_package_imports_without_acados():
    """With `acados` unimportable, the package, the controllers and the CLI import and the
    other controllers are made."""
    script = ("import sys\n"
              "class Block:\n"
              "    def find_spec(self, name, path=None, target=None):\n"
              "        if name.split('.')[0] == 'acados':\n"
              "            raise ImportError(name)\n"
              "sys.meta_path.insert(0, Block())\n"
              "import tubempc, tubempc.experiments.cli\n"
              "from tubempc.control import make_controller\n"
              "make_controller('std')\n"
              "print('ok')\n")
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          timeout=120, check=False)
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", proc.stderr


def test_training_after_building_the_solver_does_not_crash(cache_dir):
    """With acados' libraries loaded RTLD_GLOBAL, blasfeo's BLAS symbols replaced torch's and
    `reproduce --quick` died in training (signal 11) once the peer had been built."""
    import subprocess
    import sys

    code = ("from tubempc.control import make_controller; make_controller('acados-nmpc'); "
            "import torch; net = torch.nn.Sequential(torch.nn.Linear(7, 64), torch.nn.ReLU(), "
            "torch.nn.Linear(64, 4)); opt = torch.optim.Adam(net.parameters()); "
            "x = torch.randn(256, 7)\n"
            "for _ in range(3):\n"
            "    loss = net(x).pow(2).mean(); opt.zero_grad(); loss.backward(); opt.step()\n"
            "print('trained')")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0 and proc.stdout.strip() == "trained", proc.stderr[-500:]
