"""Embedded nonlinear MPC (a peer): the `nmpc` problem solved as it is deployed in cars, by
acados' real-time iteration.

The same task, model and weights as `control.nmpc` (Magic Formula single-track model with the
preview point's kinematics and the steering actuator, 2 RK4 sub-steps per Ts, the Std MPC's
corridor, yaw-rate bound, angle and rate limits, Table I cost with `r_scale` on the input
weights), written for acados (the optional extra `acados`):
- state x = [e_y, e_phi, v_y, r, delta, u_last] (6,): `nmpc`'s five and the previous command,
  so that the increment u_i - u_{i-1} is a stage quantity; input u, the commanded angle;
- discrete dynamics x+ = [RK4^2(z, u), u] (acados' DISCRETE integrator: the same map as
  `nmpc`'s multiple shooting), stage parameters p_i = [v_x, mu, L_pre, rho_i, Q0 (3), R_u,
  R_du] set at run time, so one build serves every speed, friction, curvature and weight;
- the cost as an EXTERNAL stage cost in the parameters (its exact Hessian, constant), acados'
  scaling of stage costs by the step length undone, so that the objective is `nmpc`'s;
- the soft bounds |e_y| <= corridor and |r| <= yaw_rate_factor mu g / v_x on x_1..x_N as
  nonlinear rows normalised as the QP's slacks (e_y / corridor, (r -+ r_bound) /
  YAW_RATE_SCALE) with its exact-penalty weights; unlike `nmpc`'s one slack per state over
  the whole horizon, acados has one per stage (the same solution while no bound is violated);
- one SQP iteration per step (SQP_RTI; `rti_iterations` more on request), Gauss-Newton (the
  dynamics' curvature dropped), FULL_CONDENSING_HPIPM in its SPEED mode, warm-started from
  the shifted previous plan (the multipliers as they are). A failed solve falls back like
  `nmpc`'s (shifted plan, then hold) and restarts the solver cold.

The generated C code is built once per structure: the key hashes everything that shapes it
(this module's and `nmpc`'s source, the vehicle parameters, N, Ts, the constraint and slack
settings, the acados and CasADi versions, the platform). It is kept under the user's cache
directory (`$XDG_CACHE_HOME/tubempc/acados/<key>`, else `~/.cache/tubempc/acados/<key>`),
built in a temporary directory beside it and renamed into place, so that processes building
at once each get a whole build and one of them is kept. The solver is called through ctypes
on the generated library and acados' C interface directly, the argument tuples built once
(some 50 calls, about 30 us of a step of about 330 us on the shared 2 cores; acados' Cython
wrapper would need Cython and a longer build): the step, not the wrapper, is what is timed.
acados' own libraries are loaded first (RTLD_LOCAL), so the generated library finds them by
their names without LD_LIBRARY_PATH; loaded RTLD_GLOBAL, blasfeo's BLAS symbols took the place
of torch's and a later training crashed (signal 11).
"""

from __future__ import annotations

import contextlib
import ctypes
import hashlib
import inspect
import io
import json
import logging
import math
import os
import platform
import shutil
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

import numpy as np

from tubempc.control.interface import (
    Command,
    Diagnostics,
    Fallback,
    FromOptions,
    NominalTimes,
    Observation,
)
from tubempc.control.lifting import TABLE_I, MPCWeights
from tubempc.control.mpc import YAW_RATE_SCALE, ConstraintSet
from tubempc.control.nmpc import N_Z, SUBSTEPS, rk4_step
from tubempc.control.qp import QPStatus
from tubempc.errors import InvalidInputError, require
from tubempc.vehicle.nominal import N_X, NominalSettings
from tubempc.vehicle.params import GRAVITY, VehicleParams, check_positive

N_S = N_Z + 1  # acados state: nmpc's five and the previous command u_last
U_LAST = N_Z  # index of u_last in the state
N_P = 9  # stage parameters: v_x, mu, L_pre, rho, Q0 (3), R_u, R_du
H_SPAN = 100.0  # [-] the open side of the normalised yaw-rate rows (10 rad/s: never reached)
PACKAGE = "comma-deps-acados"
_ACADOS_LIBS = ("libblasfeo.so", "libhpipm.so", "libqpOASES_e.so.3.1", "libacados.so")
_log = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class AcadosNMPCConfig(FromOptions):
    """`nmpc`'s task and weights (`r_scale` on R_u and R_du), HPIPM's iteration limit and the
    SQP iterations per step."""

    nominal: NominalSettings = field(default_factory=NominalSettings)
    params: VehicleParams = field(default_factory=VehicleParams)
    weights: MPCWeights = TABLE_I  # Table I's horizon: the gains were decided at it
    constraints: ConstraintSet = field(default_factory=ConstraintSet)
    r_scale: float = 0.01  # [-] on R_u and R_du (`nmpc`'s tuned value; docs/peers-tuning.md)
    slack_linear: float = 1e4  # the QP's exact-penalty weights (`MPCConfig`)
    slack_quadratic: float = 1e2
    qp_iter_max: int = 50  # HPIPM iterations per QP
    rti_iterations: int = 1  # [-] SQP iterations per step (1: real-time iteration)

    def __post_init__(self) -> None:
        for name, kind in (("nominal", NominalSettings), ("params", VehicleParams),
                           ("weights", MPCWeights), ("constraints", ConstraintSet)):
            require(isinstance(getattr(self, name), kind), name,
                    f"must be {kind.__name__}, got {getattr(self, name)!r}")
        for name in ("r_scale", "slack_linear", "slack_quadratic"):
            check_positive(getattr(self, name), name)
        for name in ("qp_iter_max", "rti_iterations"):
            value = getattr(self, name)
            require(bool(isinstance(value, int | np.integer) and not isinstance(value, bool)
                         and value >= 1), name, f"must be an integer >= 1, got {value!r}")
        require(self.weights.N_c == self.weights.N_p, "weights",
                f"the NMPC plans N_c = N_p inputs, got N_p = {self.weights.N_p}, "
                f"N_c = {self.weights.N_c}")


def _acados() -> Any:
    """The `acados` package (its libraries loaded, RTLD_LOCAL) or the one-line error."""
    try:
        import acados  # untyped: ignore_missing_imports in pyproject.toml
        import acados.acados_template  # noqa: F401 - needs CasADi
    except ImportError:
        raise InvalidInputError("acados-nmpc: needs acados; install the extra: pip install "
                                "'tubempc[acados]' (or leave 'acados-nmpc' out of "
                                "[controllers] peers)") from None
    for lib in _ACADOS_LIBS:
        ctypes.CDLL(os.path.join(acados.LIB_DIR, lib), mode=ctypes.RTLD_LOCAL)
    return acados


def cache_root() -> Path:
    """Where built solvers are kept: `$XDG_CACHE_HOME/tubempc/acados`, else
    `~/.cache/tubempc/acados`."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(Path.home(), ".cache")
    return Path(base) / "tubempc" / "acados"


def _package_version(name: str) -> str:
    try:
        return version(name)
    except PackageNotFoundError:
        return "unknown"


def casadi_version() -> str:
    """The CasADi that generates the code (the vendored copy and a registry one share the
    import name, and the files of the last installed are the ones imported)."""
    import casadi

    return str(casadi.CasadiMeta.version())


def build_key(cfg: AcadosNMPCConfig) -> str:
    """Hex digest of everything that shapes the generated code (module docstring); the run-time
    parameters (speed, friction, curvature, weights) are not in it."""
    sources = [Path(inspect.getfile(f)).read_bytes() for f in (build_key, rk4_step)]
    shape = {"params": asdict(cfg.params), "N": cfg.weights.N_p,
             "Ts": cfg.nominal.Ts, "constraints": asdict(cfg.constraints),
             "slack": [cfg.slack_linear, cfg.slack_quadratic], "qp_iter_max": cfg.qp_iter_max,
             "acados": _package_version(PACKAGE), "casadi": casadi_version(),
             "platform": [sys.platform, platform.machine(), platform.python_version()],
             "sources": [hashlib.sha256(s).hexdigest() for s in sources]}
    return hashlib.sha256(json.dumps(shape, sort_keys=True).encode()).hexdigest()[:20]


def model_name(key: str) -> str:
    """The generated code's C prefix for a build key."""
    return f"tubempc_nmpc_{key[:12]}"


def _ocp(template: Any, cfg: AcadosNMPCConfig, name: str) -> Any:
    """The acados OCP of the module docstring (an `AcadosOcp`)."""
    import casadi as ca

    p, c = cfg.params, cfg.constraints
    N, Ts = cfg.weights.N_p, cfg.nominal.Ts
    x = ca.SX.sym("x", N_S)
    u = ca.SX.sym("u", 1)
    par = ca.SX.sym("p", N_P)
    v_x, mu, L_pre, rho = par[0], par[1], par[2], par[3]
    q, R_u, R_du = par[4:7], par[7], par[8]
    z = x[:N_Z]
    for _ in range(SUBSTEPS):  # RK4, u and rho held over Ts
        z = rk4_step(ca, z, u, v_x, mu, rho, L_pre, p, Ts / SUBSTEPS)
    r_bound = c.yaw_rate_factor * mu * GRAVITY / v_x
    tracking = q[0] * x[0] ** 2 + q[1] * x[1] ** 2 + q[2] * x[2] ** 2  # Q0 on [e_y, e_phi, v_y]
    # the soft rows, normalised as the QP's slacks: |e_y| <= corridor, |r| <= r_bound
    h = ca.vertcat(x[0] / c.corridor, (x[3] - r_bound) / YAW_RATE_SCALE,
                   (x[3] + r_bound) / YAW_RATE_SCALE)

    model = template.AcadosModel()
    model.name, model.x, model.u, model.p = name, x, u, par
    model.disc_dyn_expr = ca.vertcat(z, u)
    model.cost_expr_ext_cost = tracking + R_u * u[0] ** 2 + R_du * (u[0] - x[U_LAST]) ** 2
    model.cost_expr_ext_cost_e = tracking
    model.con_h_expr = model.con_h_expr_e = h

    ocp = template.AcadosOcp()
    ocp.model = model
    ocp.dims.N = N
    ocp.parameter_values = np.zeros(N_P)
    ocp.cost.cost_type = ocp.cost.cost_type_e = "EXTERNAL"
    con = ocp.constraints
    con.x0 = np.zeros(N_S)
    con.idxbu, con.lbu, con.ubu = np.array([0]), np.array([-p.delta_max]), np.array([p.delta_max])
    rate = p.delta_rate_max * Ts
    con.C = np.zeros((1, N_S))
    con.C[0, U_LAST] = -1.0
    con.D, con.lg, con.ug = np.ones((1, 1)), np.array([-rate]), np.array([rate])
    con.lh = con.lh_e = np.array([-1.0, -H_SPAN, 0.0])
    con.uh = con.uh_e = np.array([1.0, 0.0, H_SPAN])
    con.idxsh = con.idxsh_e = np.arange(3)
    for suffix in ("", "_e"):  # the exact penalty of `nmpc` on each stage's slacks
        for side in ("l", "u"):
            setattr(ocp.cost, f"z{side}{suffix}", np.full(3, cfg.slack_linear))
            setattr(ocp.cost, f"Z{side}{suffix}", np.full(3, cfg.slack_quadratic))
    opts = ocp.solver_options
    opts.tf = N * Ts
    opts.integrator_type = "DISCRETE"
    opts.nlp_solver_type = "SQP_RTI"
    opts.hessian_approx = "GAUSS_NEWTON"
    opts.qp_solver = "FULL_CONDENSING_HPIPM"
    opts.qp_solver_iter_max = cfg.qp_iter_max
    opts.hpipm_mode = "SPEED"
    opts.print_level = 0
    return ocp


def _generate_and_build(acados: Any, cfg: AcadosNMPCConfig, name: str, out: Path) -> None:
    """Code generation and compilation of the solver into the empty directory `out`."""
    import acados.acados_template as template

    talk = io.StringIO()
    env = {"ACADOS_SOURCE_DIR": acados.DIR, "ACADOS_PYTHON_INTERFACE_PATH": acados.TEMPLATE_DIR,
           "TERA_PATH": acados.TERA_PATH}  # where acados' template looks for itself
    saved = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    try:
        with contextlib.redirect_stdout(talk):  # acados' progress notes go to the log
            ocp = _ocp(template, cfg, name)
            ocp.code_export_directory = str(out)
            template.AcadosOcpSolver.generate(ocp, json_file=str(out / "ocp.json"))
            template.AcadosOcpSolver.build(str(out), with_cython=False, verbose=False)
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    _log.debug("acados code generation: %s", talk.getvalue())
    if not _library(out, name).is_file():
        raise RuntimeError(f"acados-nmpc: building the solver in {out} failed")


@dataclass(frozen=True)
class BuiltSolver:
    """A built solver on disk: its directory, C prefix, and whether this call generated it."""

    directory: Path
    name: str
    generated: bool  # False: found in the cache
    seconds: float  # [s] to find or build it

    @property
    def library(self) -> Path:
        """The generated shared library."""
        return _library(self.directory, self.name)


def _library(directory: Path, name: str) -> Path:
    """The generated shared library of the C prefix `name` in `directory`."""
    return directory / f"libacados_ocp_solver_{name}.so"


def built_solver(acados: Any, cfg: AcadosNMPCConfig) -> BuiltSolver:
    """The cached build for `cfg`'s structure, generated and built first when missing."""
    t0 = time.perf_counter()
    key = build_key(cfg)
    name = model_name(key)
    final = cache_root() / key
    if _library(final, name).is_file():
        return BuiltSolver(final, name, False, time.perf_counter() - t0)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{key}-", dir=final.parent))
    try:
        _generate_and_build(acados, cfg, name, tmp)
        try:
            os.rename(tmp, final)  # atomic; fails when another process was first
        except OSError:
            if not final.is_dir():
                raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    built = BuiltSolver(final, name, True, time.perf_counter() - t0)
    if not built.library.is_file():  # only a directory changed by hand can lack it
        raise RuntimeError(f"acados-nmpc: {final} holds no built solver; remove it to rebuild")
    _log.info("acados-nmpc: built the solver in %s (%.1f s)", final, built.seconds)
    return built


class _CSolver:
    """The generated solver through ctypes: per-stage setters and getters on prepared
    buffers (the C functions of `<name>_acados_*` and acados' `ocp_nlp_*`); the argument
    tuples of the per-step calls are ctypes objects built once (ctypes' fast path)."""

    def __init__(self, acados: Any, built: BuiltSolver, N: int) -> None:
        lib = ctypes.CDLL(str(built.library))
        core = ctypes.CDLL(os.path.join(acados.LIB_DIR, "libacados.so"))
        vp, ci, cd = ctypes.c_void_p, ctypes.c_int, ctypes.c_double
        prefix = f"{built.name}_acados_"

        def fn(owner: ctypes.CDLL, symbol: str, restype: Any) -> Any:
            f = getattr(owner, symbol)
            f.restype = restype
            return f

        self._lib = lib
        self._capsule: ctypes.c_void_p | None = vp(fn(lib, prefix + "create_capsule", vp)())
        if fn(lib, prefix + "create", ci)(self._capsule) != 0:
            raise RuntimeError("acados-nmpc: creating the solver failed")
        nlp = {k: vp(fn(lib, prefix + f"get_nlp_{k}", vp)(self._capsule))
               for k in ("config", "dims", "in", "out", "solver")}
        self._solve = fn(lib, prefix + "solve", ci)
        self._reset = fn(lib, prefix + "reset", ci)
        self._free = fn(lib, prefix + "free", ci)
        self._free_capsule = fn(lib, prefix + "free_capsule", ci)
        params = fn(lib, prefix + "update_params", ci)
        out_set = fn(core, "ocp_nlp_out_set", None)
        out_get = fn(core, "ocp_nlp_out_get", None)
        con_set = fn(core, "ocp_nlp_constraints_model_set", ci)
        nlp_get = fn(core, "ocp_nlp_get", None)
        cost_set = fn(core, "ocp_nlp_cost_model_set", ci)
        one = cd(1.0)
        model = (nlp["config"], nlp["dims"], nlp["in"])
        for i in range(N):  # acados scales stage costs by the step length; `nmpc` does not
            cost_set(*model, ci(i), b"scaling", ctypes.byref(one))
        self.N = N
        self.X = np.zeros((N + 1, N_S))  # iterate buffers, C-contiguous rows
        self.U = np.zeros((N, 1))
        self.P = np.zeros((N + 1, N_P))
        self.x0 = np.zeros(N_S)
        self._qp_iter = ci(0)
        out = (nlp["config"], nlp["dims"], nlp["out"])

        def rows(a: np.ndarray, field: bytes) -> list[tuple[Any, ...]]:
            return [(*out, ci(i), ctypes.c_char_p(field), vp(a[i].ctypes.data))
                    for i in range(a.shape[0])]

        self._set_calls = [(out_set, args) for a, f in ((self.X, b"x"), (self.U, b"u"))
                           for args in rows(a, f)]
        self._get_calls = [(out_get, args) for a, f in ((self.X, b"x"), (self.U, b"u"))
                           for args in rows(a, f)]
        self._param_calls = [(params, (self._capsule, ci(i), vp(self.P[i].ctypes.data),
                                       ci(N_P))) for i in range(N + 1)]
        self._x0_calls = [(con_set, (*model, ci(0), ctypes.c_char_p(b), vp(self.x0.ctypes.data)))
                          for b in (b"lbx", b"ubx")]
        self._qp_iter_call = (nlp_get, (nlp["config"], nlp["solver"],
                                        ctypes.c_char_p(b"qp_iter"), ctypes.byref(self._qp_iter)))

    def set_parameters(self) -> None:
        """Copy `P` (N+1, 9) into the solver."""
        for f, args in self._param_calls:
            f(*args)

    def set_initial_state(self) -> None:
        """Fix x_0 to `x0` (6,)."""
        for f, args in self._x0_calls:
            f(*args)

    def set_iterate(self) -> None:
        """Copy `X` (N+1, 6) and `U` (N, 1) into the solver's iterate."""
        for f, args in self._set_calls:
            f(*args)

    def get_iterate(self) -> None:
        """Copy the solver's iterate into `X` and `U`."""
        for f, args in self._get_calls:
            f(*args)

    def solve(self) -> int:
        """One real-time iteration; acados' status (0: success)."""
        return int(self._solve(self._capsule))

    def qp_iterations(self) -> int:
        """HPIPM iterations of the last solve."""
        f, args = self._qp_iter_call
        f(*args)
        return int(self._qp_iter.value)

    def reset(self) -> None:
        """Zero the iterate, the multipliers and the QP solver's memory."""
        self._reset(self._capsule, ctypes.c_int(1))

    def __del__(self) -> None:
        capsule = getattr(self, "_capsule", None)
        if capsule is not None:
            self._free(capsule)
            self._free_capsule(capsule)
            self._capsule = None


class AcadosNMPC(NominalTimes):
    """acados real-time iteration on `nmpc`'s nonlinear single-track model; one build per
    structure (cached on disk), speed, mu, curvature and weights its stage parameters."""

    name = "acados-nmpc"

    def __init__(self, config: AcadosNMPCConfig) -> None:
        self.config = config
        self.nominal, self.params = config.nominal, config.params
        self.horizon = config.weights.N_p
        acados = _acados()
        self.build = built_solver(acados, config)
        self._c = _CSolver(acados, self.build, self.horizon)
        w = config.weights
        self._c.P[:, 4:7] = w.Q0
        self._c.P[:, 7] = config.r_scale * w.R_u
        self._c.P[:, 8] = config.r_scale * w.R_du
        self.reset()

    def reset(self) -> None:
        """Forget the previous solution (the warm start) and the solver's multipliers."""
        self._c.reset()
        self._warm = False
        self._plan: tuple[np.ndarray, np.ndarray] | None = None  # (Z (N+1, 5), U (N,))
        self._plan_age = 0

    def step(self, obs: Observation) -> Command:
        """One real-time iteration from the measured state and actual steering angle; u_0."""
        v_x, u_prev, delta = float(obs.v_x), float(obs.u_prev), float(obs.delta)
        mu = float(obs.mu)
        x = np.asarray(obs.x, dtype=float)
        rho = np.asarray(obs.rho, dtype=float)
        N, c = self.horizon, self._c
        if not (x.shape == (N_X,) and rho.shape == (N,) and v_x > 0 and mu > 0
                and np.isfinite(np.concatenate((x, rho, [v_x, u_prev, delta, mu]))).all()):
            raise InvalidInputError(f"observation: x (4,), rho ({N},), v_x > 0, mu > 0, u_prev "
                                    f"and delta must be finite, got x={obs.x!r}, "
                                    f"v_x={obs.v_x!r}, mu={obs.mu!r}")
        c.x0[:N_X], c.x0[N_X], c.x0[U_LAST] = x, delta, u_prev
        c.P[:, 0], c.P[:, 1], c.P[:, 2] = v_x, mu, self.nominal.t_pre * v_x
        c.P[:N, 3] = rho
        self._initial_guess()
        c.set_parameters()
        c.set_initial_state()
        c.set_iterate()
        t0 = time.perf_counter()
        status = c.solve()
        for _ in range(self.config.rti_iterations - 1):
            if status != 0:
                break
            status = c.solve()
        solve_time = time.perf_counter() - t0
        c.get_iterate()
        if status == 0 and np.isfinite(c.X).all() and np.isfinite(c.U).all():
            self._warm = True
            Zs, Us = c.X[:, :N_Z].copy(), c.U[:, 0].copy()
            self._plan, self._plan_age = (Zs, Us), 0
            return Command(float(Us[0]), Diagnostics(solve_time, QPStatus.SOLVED,
                                                     c.qp_iterations(), 0, self._slack(v_x, mu),
                                                     Fallback.NONE, Zs[:, :N_X].copy(),
                                                     False, Us))
        _log.debug("acados status %d", status)
        return self._fall_back(obs, solve_time)

    def _initial_guess(self) -> None:
        """The previous solution shifted by one step (last state and input repeated), or the
        measured state held with the previous input; written into the solver's buffers."""
        c = self._c
        if self._warm:
            c.X[:-1] = np.vstack((c.x0, c.X[2:]))
            c.U[:-1] = c.U[1:]
        else:
            c.X[:] = c.x0
            c.U[:] = c.x0[U_LAST]

    def _slack(self, v_x: float, mu: float) -> float:
        """The plan's largest normalised slack (`nmpc`'s S): e_y over the corridor in corridor
        units, |r| over its bound in YAW_RATE_SCALE units, over x_1..x_N."""
        cons = self.config.constraints
        X = self._c.X[1:]
        over_y = (np.abs(X[:, 0]).max() - cons.corridor) / cons.corridor
        over_r = (np.abs(X[:, 3]).max() - cons.yaw_rate_bound(mu, v_x)) / YAW_RATE_SCALE
        return max(0.0, float(over_y), float(over_r))

    def _fall_back(self, obs: Observation, solve_time: float) -> Command:
        """The shifted previous plan while one lasts, else the held command (as `nmpc`)."""
        self._c.reset()
        self._warm = False
        if self._plan is not None and self._plan_age + 1 < self._plan[1].size:
            self._plan_age += 1
            Z, U = self._plan
            age = self._plan_age
            x_pred = np.full((Z.shape[0], N_X), np.nan)
            x_pred[:Z.shape[0] - age] = Z[age:, :N_X]
            u_plan = np.full(U.size, np.nan)
            u_plan[:U.size - age] = U[age:]
            return Command(float(U[age]), Diagnostics(solve_time, QPStatus.FAILED, 1, 0,
                                                      math.nan, Fallback.SHIFTED_PLAN,
                                                      x_pred, False, u_plan))
        self._plan = None
        return Command(float(obs.u_prev), Diagnostics(solve_time, QPStatus.FAILED, 1, 0,
                                                      math.nan, Fallback.HOLD))


def make_acados_nmpc(**options: object) -> AcadosNMPC:
    """Factory for the registry: options are `AcadosNMPCConfig` fields."""
    return AcadosNMPC(AcadosNMPCConfig.from_options(**options))
