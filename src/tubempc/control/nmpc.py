"""Nonlinear MPC (a peer): a physical tire model instead of the learned residual.

The field's standard answer near the handling limit (e.g. Falcone et al. 2007, IEEE TCST
15(3); Brown, Funke, Erlien & Gerdes 2017, Control Eng. Practice 61): the same task as the Std
MPC (horizon N_p, Ts, corridor, yaw-rate bound, steering angle and rate limits, Table I cost)
on a nonlinear single-track model with
- the preview point's exact kinematics on a curved path (e_y, e_phi of Sec. II-A, the L_pre r
  term included) and curvature rho_i held over step i,
- axle forces from Pacejka's Magic Formula F_y = -D sin(C atan(B a - E (B a - atan(B a)))),
  D = mu F_z (static axle load), B C D = |C_f|, |C_r| of Table I (the peak follows the known mu,
  the slope is the nominal model's), C and E of the plant's tire family,
- the first-order steering actuator delta' = (u - delta) / tau as a state (the plant reports
  the actual angle), u the commanded angle.
Multiple shooting, one RK4 step of 2 sub-steps per Ts; the state bounds are soft with the QP's
exact-penalty slack (one per constrained state over the whole horizon, weights
slack_linear s + slack_quadratic s^2 / 2, `control.constraint_rows`); solved by IPOPT (CasADi,
the optional extra `nmpc`) warm-started from the shifted previous solution (the last step's
multipliers as they are). A solve that fails falls back like the QP controllers (the shifted
plan, then the held command) and its status is counted the same way.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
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
from tubempc.control.qp import QPStatus
from tubempc.errors import InvalidInputError, require
from tubempc.vehicle.nominal import N_X, NominalSettings
from tubempc.vehicle.params import GRAVITY, VehicleParams, check_positive

N_Z = N_X + 1  # NMPC state: the tracking state and the actual road-wheel angle
SUBSTEPS = 2  # RK4 sub-steps per control interval
_ACCEPTED = ("Solve_Succeeded", "Solved_To_Acceptable_Level")
_log = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class NMPCConfig(FromOptions):
    """The Std MPC's task and weights (`r_scale` on R_u and R_du), IPOPT's iteration limit."""

    nominal: NominalSettings = field(default_factory=NominalSettings)
    params: VehicleParams = field(default_factory=VehicleParams)
    weights: MPCWeights = TABLE_I  # Table I's horizon: the gains were decided at it
    constraints: ConstraintSet = field(default_factory=ConstraintSet)
    r_scale: float = 0.01  # [-] on R_u and R_du (chosen on the tuning scenarios)
    slack_linear: float = 1e4  # the QP's exact-penalty weights (`MPCConfig`)
    slack_quadratic: float = 1e2
    max_iter: int = 100  # IPOPT iterations per step

    def __post_init__(self) -> None:
        for name, kind in (("nominal", NominalSettings), ("params", VehicleParams),
                           ("weights", MPCWeights), ("constraints", ConstraintSet)):
            require(isinstance(getattr(self, name), kind), name,
                    f"must be {kind.__name__}, got {getattr(self, name)!r}")
        for name in ("r_scale", "slack_linear", "slack_quadratic"):
            check_positive(getattr(self, name), name)
        require(isinstance(self.max_iter, int | np.integer) and not isinstance(self.max_iter, bool)
                and self.max_iter >= 1, "max_iter",
                f"must be an integer >= 1, got {self.max_iter!r}")
        require(self.weights.N_c == self.weights.N_p, "weights",
                f"the NMPC plans N_c = N_p inputs, got N_p = {self.weights.N_p}, "
                f"N_c = {self.weights.N_c}")


def _casadi() -> Any:
    try:
        import casadi
    except ImportError:
        raise InvalidInputError("nmpc: needs CasADi; install the extra: pip install "
                                "'tubempc[nmpc]' (or leave 'nmpc' out of [controllers] "
                                "peers)") from None
    return casadi


def single_track_rhs(ca: Any, z: Any, u: Any, v_x: Any, mu: Any, rho: Any, L_pre: Any,
                     p: VehicleParams) -> Any:
    """dz/dt of z = [e_y, e_phi, v_y, r, delta] (module docstring) for the input u, speed v_x
    [m/s], friction mu, curvature rho [1/m] and preview distance L_pre [m]; `ca` is CasADi."""
    e_y, e_phi, v_y, r, delta = z[0], z[1], z[2], z[3], z[4]
    L = p.l_f + p.l_r
    Fz_f, Fz_r = p.m * GRAVITY * p.l_r / L, p.m * GRAVITY * p.l_f / L
    a_f = ca.atan((v_y + p.l_f * r) / v_x) - delta
    a_r = ca.atan((v_y - p.l_r * r) / v_x)
    F_f = axle_lateral_force(ca, a_f, -p.C_f, mu * Fz_f, p.mf_C_y, p.mf_E_y)
    F_r = axle_lateral_force(ca, a_r, -p.C_r, mu * Fz_r, p.mf_C_y, p.mf_E_y)
    v_p = v_y + L_pre * r  # lateral velocity of the preview point (body frame)
    s_dot = (v_x * ca.cos(e_phi) - v_p * ca.sin(e_phi)) / (1 - rho * e_y)
    return ca.vertcat(v_x * ca.sin(e_phi) + v_p * ca.cos(e_phi),
                      r - rho * s_dot,
                      (F_f * ca.cos(delta) + F_r) / p.m - v_x * r,
                      (p.l_f * F_f * ca.cos(delta) - p.l_r * F_r) / p.I_z,
                      (u - delta) / p.steer_tau)


def rk4_step(ca: Any, z: Any, u: Any, v_x: Any, mu: Any, rho: Any, L_pre: Any, p: VehicleParams,
         h: float) -> Any:
    """One classical Runge-Kutta step of length h [s] of `single_track_rhs`, u and rho held."""
    k1 = single_track_rhs(ca, z, u, v_x, mu, rho, L_pre, p)
    k2 = single_track_rhs(ca, z + 0.5 * h * k1, u, v_x, mu, rho, L_pre, p)
    k3 = single_track_rhs(ca, z + 0.5 * h * k2, u, v_x, mu, rho, L_pre, p)
    k4 = single_track_rhs(ca, z + h * k3, u, v_x, mu, rho, L_pre, p)
    return z + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def axle_lateral_force(ca: Any, alpha: Any, K: float, D: Any, C: float, E: float) -> Any:
    """Axle lateral force [N]: -D sin(C atan(B a - E (B a - atan(B a)))), B = K / (C D), at
    slip angle a [rad] (positive: the axle's velocity points left of the wheel), stiffness K
    [N/rad], peak D [N]; `ca` is CasADi or NumPy (both broadcast)."""
    Ba = K / (C * D) * alpha
    return -D * ca.sin(C * ca.atan(Ba - E * (Ba - ca.atan(Ba))))


class NMPC(NominalTimes):
    """IPOPT on the nonlinear single-track model; one NLP built per controller, speed, mu,
    curvature and initial state being its parameters."""

    name = "nmpc"

    def __init__(self, config: NMPCConfig) -> None:
        self.config = config
        self.nominal, self.params = config.nominal, config.params
        self.horizon = config.weights.N_p
        self._ca = _casadi()
        self._solver, self._sizes = self._build()
        self.reset()

    def reset(self) -> None:
        """Forget the previous solution (the warm start)."""
        self._guess: np.ndarray | None = None
        self._lam_x: np.ndarray | None = None
        self._lam_g: np.ndarray | None = None
        self._plan: tuple[np.ndarray, np.ndarray] | None = None  # (Z (N+1, 5), U (N,))
        self._plan_age = 0

    def _build(self) -> tuple[Any, tuple[int, int]]:
        ca, cfg, p = self._ca, self.config, self.params
        N, Ts, w = cfg.weights.N_p, cfg.nominal.Ts, cfg.weights
        Z = ca.SX.sym("Z", N_Z, N + 1)
        U = ca.SX.sym("U", N)
        S = ca.SX.sym("S", 2)  # slacks of |e_y| and |r| over the horizon, normalised
        par = ca.SX.sym("par", N_Z + 4 + N)  # z0, u_prev, v_x, mu, L_pre, rho
        z0, u_prev, v_x, mu, L_pre = (par[:N_Z], par[N_Z], par[N_Z + 1], par[N_Z + 2],
                                      par[N_Z + 3])
        rho = par[N_Z + 4:]
        h = Ts / SUBSTEPS
        r_bound = cfg.constraints.yaw_rate_factor * mu * GRAVITY / v_x
        cost = cfg.slack_linear * ca.sum1(S) + 0.5 * cfg.slack_quadratic * ca.sumsqr(S)
        g, lbg, ubg = [Z[:, 0] - z0], [0.0] * N_Z, [0.0] * N_Z
        u_last = u_prev
        R_u, R_du = cfg.r_scale * w.R_u, cfg.r_scale * w.R_du
        for i in range(N):
            z = Z[:, i]
            for _ in range(SUBSTEPS):  # RK4, u and rho held
                z = rk4_step(ca, z, U[i], v_x, mu, rho[i], L_pre, p, h)
            g.append(Z[:, i + 1] - z)
            lbg += [0.0] * N_Z
            ubg += [0.0] * N_Z
            nxt = Z[:, i + 1]
            cost += (w.Q0[0] * nxt[0] ** 2 + w.Q0[1] * nxt[1] ** 2 + w.Q0[2] * nxt[2] ** 2
                     + R_u * U[i] ** 2 + R_du * (U[i] - u_last) ** 2)
            # soft |e_y| <= corridor, |r| <= r_bound (slack normalised as in the QP)
            corridor = cfg.constraints.corridor
            g += [nxt[0] - corridor * S[0], nxt[0] + corridor * S[0],
                  nxt[3] - YAW_RATE_SCALE * S[1] - r_bound,
                  nxt[3] + YAW_RATE_SCALE * S[1] + r_bound, U[i] - u_last]
            lbg += [-ca.inf, -corridor, -ca.inf, 0.0, -p.delta_rate_max * Ts]
            ubg += [corridor, ca.inf, 0.0, ca.inf, p.delta_rate_max * Ts]
            u_last = U[i]
        x = ca.vertcat(ca.vec(Z), U, ca.vec(S))
        nlp = {"x": x, "f": cost, "g": ca.vertcat(*g), "p": par}
        opts = {"print_time": False, "ipopt.print_level": 0, "ipopt.sb": "yes",
                "ipopt.max_iter": cfg.max_iter, "ipopt.warm_start_init_point": "yes",
                "ipopt.tol": 1e-6}
        solver = ca.nlpsol("nmpc", "ipopt", nlp, opts)
        self._lbg, self._ubg = np.array(lbg, dtype=float), np.array(ubg, dtype=float)
        n_z = N_Z * (N + 1)
        lbx = np.full(x.shape[0], -np.inf)
        ubx = np.full(x.shape[0], np.inf)
        lbx[n_z:n_z + N], ubx[n_z:n_z + N] = -p.delta_max, p.delta_max
        lbx[n_z + N:] = 0.0
        self._lbx, self._ubx = lbx, ubx
        return solver, (n_z, N)

    def step(self, obs: Observation) -> Command:
        """Solve the NLP from the measured state and actual steering angle; apply u_0."""
        v_x, u_prev, delta = float(obs.v_x), float(obs.u_prev), float(obs.delta)
        x = np.asarray(obs.x, dtype=float)
        rho = np.asarray(obs.rho, dtype=float)
        N = self.horizon
        if not (x.shape == (N_X,) and rho.shape == (N,) and v_x > 0 and float(obs.mu) > 0
                and np.isfinite(np.concatenate((x, rho, [v_x, u_prev, delta, obs.mu]))).all()):
            raise InvalidInputError(f"observation: x (4,), rho ({N},), v_x > 0, mu > 0, u_prev "
                                    f"and delta must be finite, got x={obs.x!r}, "
                                    f"v_x={obs.v_x!r}, mu={obs.mu!r}")
        z0 = np.append(x, delta)
        par = np.concatenate((z0, [u_prev, v_x, float(obs.mu), self.nominal.t_pre * v_x], rho))
        n_z = self._sizes[0]
        guess = self._initial_guess(z0, u_prev)
        kwargs: dict[str, Any] = {"x0": guess, "p": par, "lbx": self._lbx, "ubx": self._ubx,
                                  "lbg": self._lbg, "ubg": self._ubg}
        if self._lam_x is not None:
            kwargs.update(lam_x0=self._lam_x, lam_g0=self._lam_g)
        t0 = time.perf_counter()
        try:
            sol = self._solver(**kwargs)
        except RuntimeError as exc:  # a solver error is a failed solve, not an exception
            _log.debug("IPOPT raised %r", exc)
            return self._fall_back(obs, time.perf_counter() - t0, 0)
        solve_time = time.perf_counter() - t0
        stats = self._solver.stats()
        solved = bool(stats.get("success")) or stats.get("return_status") in _ACCEPTED
        sol_x = np.asarray(sol["x"]).ravel()
        if solved and np.isfinite(sol_x).all():
            Zs = sol_x[:n_z].reshape(N + 1, N_Z)
            Us = sol_x[n_z:n_z + N]
            slack = float(sol_x[n_z + N:].max(initial=0.0))
            self._guess = sol_x
            self._lam_x, self._lam_g = np.asarray(sol["lam_x"]).ravel(), np.asarray(
                sol["lam_g"]).ravel()
            self._plan, self._plan_age = (Zs, Us), 0
            return Command(float(Us[0]), Diagnostics(solve_time, QPStatus.SOLVED,
                                                     int(stats["iter_count"]), 0, slack,
                                                     Fallback.NONE, Zs[:, :N_X].copy(),
                                                     False, Us.copy()))
        return self._fall_back(obs, solve_time, int(stats.get("iter_count", 0)))

    def _initial_guess(self, z0: np.ndarray, u_prev: float) -> np.ndarray:
        """The previous solution shifted by one step (last state and input repeated), or the
        measured state held with the previous input."""
        N, n_z = self.horizon, self._sizes[0]
        if self._guess is None:
            Z = np.tile(z0, (N + 1, 1))
            U = np.full(N, u_prev)
            S = np.zeros(2)
        else:
            old = self._guess
            Zo = old[:n_z].reshape(N + 1, N_Z)
            Z = np.vstack((z0, Zo[2:], Zo[-1:]))
            Uo = old[n_z:n_z + N]
            U = np.append(Uo[1:], Uo[-1])
            S = old[n_z + N:]
        return np.concatenate((Z.ravel(), U, S.ravel()))

    def _fall_back(self, obs: Observation, solve_time: float, iterations: int) -> Command:
        """The shifted previous plan while one lasts, else the held command (as `std`)."""
        self._lam_x = self._lam_g = None
        self._guess = None
        if self._plan is not None and self._plan_age + 1 < self._plan[1].size:
            self._plan_age += 1
            Z, U = self._plan
            age = self._plan_age
            x_pred = np.full((Z.shape[0], N_X), np.nan)
            x_pred[:Z.shape[0] - age] = Z[age:, :N_X]
            u_plan = np.full(U.size, np.nan)
            u_plan[:U.size - age] = U[age:]
            return Command(float(U[age]), Diagnostics(solve_time, QPStatus.FAILED, iterations,
                                                      0, math.nan, Fallback.SHIFTED_PLAN,
                                                      x_pred, False, u_plan))
        self._plan = None
        return Command(float(obs.u_prev), Diagnostics(solve_time, QPStatus.FAILED, iterations,
                                                      0, math.nan, Fallback.HOLD))


def make_nmpc(**options: object) -> NMPC:
    """Factory for the registry: options are `NMPCConfig` fields."""
    return NMPC(NMPCConfig.from_options(**options))
