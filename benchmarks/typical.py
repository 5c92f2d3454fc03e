"""The Tube-DNN-MPC step as a typical Python implementation writes it: a cvxpy problem with
parameters (the sparse MPC form), built once per speed point and re-solved (OSQP or Clarabel),
and the residual network as a torch eager module. Same model, horizon features, filter, tightened
bounds and QP as `tubempc`'s controller, so its solution must equal ours (checked in `latency`).
"""

from __future__ import annotations

import cvxpy as cp
import numpy as np
import torch

from tubempc.control import Observation
from tubempc.control.mpc import SpeedPoint
from tubempc.control.tube_dnn import TubeDNNMPC
from tubempc.learning.residual import filter_horizon, horizon_features

SOLVER_OPTIONS = {  # tight enough for the 1e-4 agreement the benchmark checks; OSQP's default
    # scaling (10 passes) hit its iteration limit on some slack-active steps, 100 passes did not
    "OSQP": {"eps_abs": 1e-7, "eps_rel": 1e-7, "max_iter": 100_000, "polish": True,
             "scaling": 100, "check_termination": 5},
    "CLARABEL": {},  # defaults: 1e-8 gaps
}


class TypicalTubeDNN:
    """`TubeDNNMPC.step` the usual way; `step` returns the planned inputs (N_c,) or None."""

    def __init__(self, reference: TubeDNNMPC, solver: str) -> None:
        self.reference, self.solver = reference, solver
        self.options = SOLVER_OPTIONS[solver]
        model = reference.config.model
        layers: list[torch.nn.Module] = []
        for i, (W, b) in enumerate(model.layers):
            lin = torch.nn.Linear(W.shape[1], W.shape[0])
            with torch.no_grad():
                lin.weight.copy_(torch.from_numpy(np.array(W)))
                lin.bias.copy_(torch.from_numpy(np.array(b)))
            layers.append(lin)
            if i < len(model.layers) - 1:
                layers.append(torch.nn.ReLU())
        self.net = torch.nn.Sequential(*layers).float().eval()
        self.xi_mean, self.xi_std = model.xi_scaler.mean, model.xi_scaler.std
        self.w_mean, self.w_std = model.w_scaler.mean, model.w_scaler.std
        self._problems: dict[int, tuple] = {}
        self.failures = 0
        self.reset()

    def reset(self) -> None:
        """Forget the plan; filter at rest."""
        self._plan_x: np.ndarray | None = None
        self._plan_u: np.ndarray | None = None
        self._age = 0
        self._w_f: np.ndarray | None = None

    def _problem(self, point: SpeedPoint) -> tuple:
        """The QP in the sparse form cvxpy users write (states as variables, the dynamics as
        equalities): the same minimiser as the condensed one, and OSQP converges on it (on
        the condensed form it stalls at ~5e-3 rad)."""
        cached = self._problems.get(id(point.qp))  # the tube enters through parameters
        if cached is not None:
            return cached
        qp = point.qp
        Lf, w = qp.lifted, qp.weights
        N_p, N_c, n_c = Lf.N_p, Lf.N_c, len(qp.constrained_states)
        A, B, E = Lf.Acal[:4], Lf.Bcal[:4, 0], Lf.Ecal[:4, 0]  # one step of Eq. (15)
        par = {"x0": cp.Parameter(4), "u_prev": cp.Parameter(), "W": cp.Parameter(N_p * 4),
               "rho": cp.Parameter(N_p), "u_lo": cp.Parameter(N_c), "u_hi": cp.Parameter(N_c),
               "y_lo": cp.Parameter(N_p * n_c), "y_hi": cp.Parameter(N_p * n_c),
               "du_max": cp.Parameter(N_c)}
        x, u, s = cp.Variable((N_p + 1, 4)), cp.Variable(N_c), cp.Variable(n_c)
        du = cp.hstack([u[0] - par["u_prev"], u[1:] - u[:-1]])
        W = cp.reshape(par["W"], (N_p, 4), order="C")
        cons = [x[0] == par["x0"]]
        cons += [x[i + 1] == A @ x[i] + B * u[min(i, N_c - 1)] + W[i] + E * par["rho"][i]
                 for i in range(N_p)]
        g_u, g_ephi, g_vy = qp.feedforward  # the steady-state references (zero: the paper's)
        rho = par["rho"]
        y_ref = cp.vstack([np.zeros(N_p), g_ephi * rho, g_vy * rho]).T  # of x_1..x_{N_p}
        cost = (cp.sum_squares((x[1:, :3] - y_ref) @ np.diag(np.sqrt(w.Q0)))
                + w.R_u * cp.sum_squares(u - g_u * rho[:N_c])
                + w.R_du * cp.sum_squares(du) + qp.slack_linear * cp.sum(s)
                + 0.5 * qp.slack_quadratic * cp.sum_squares(s))
        soft = cp.vstack([cp.multiply(np.array(qp.state_scale), s)] * N_p)
        x_c = x[1:, list(qp.constrained_states)]
        cons += [u >= par["u_lo"], u <= par["u_hi"], du <= par["du_max"], du >= -par["du_max"],
                 s >= 0, x_c - soft <= cp.reshape(par["y_hi"], (N_p, n_c), order="C"),
                 x_c + soft >= cp.reshape(par["y_lo"], (N_p, n_c), order="C")]
        problem = cp.Problem(cp.Minimize(cost), cons)
        if not problem.is_dpp():  # would recompile on every solve: not the typical use
            raise RuntimeError("the typical problem is not DPP")
        cached = self._problems[id(point.qp)] = (problem, par, u, x)
        return cached

    def step(self, obs: Observation) -> np.ndarray | None:
        """One step; the shifted plan is kept (age + 1) when the solver fails."""
        ref = self.reference
        point = ref.point_for(obs)  # the tube ours plans with (its operating point's)
        N_p = ref.config.weights.N_p
        xi = horizon_features(obs.x, self._plan_x, self._plan_u, self._age + 1, obs.u_prev,
                              obs.v_x, obs.mu, N_p)
        with torch.no_grad():
            z = torch.from_numpy(((xi - self.xi_mean) / self.xi_std).astype(np.float32))
            w_hat = self.net(z).numpy().astype(np.float64) * self.w_std + self.w_mean
        self._w_f = filter_horizon(self._w_f, w_hat, ref.config.alpha)
        b = ref.tightened_bounds(obs, point.tube)  # type: ignore[arg-type]
        problem, par, u, x = self._problem(point)
        for name, value in (("x0", obs.x), ("u_prev", obs.u_prev), ("W", self._w_f.ravel()),
                            ("rho", obs.rho), ("u_lo", b.u_lo), ("u_hi", b.u_hi),
                            ("y_lo", b.y_lo.ravel()), ("y_hi", b.y_hi.ravel()),
                            ("du_max", b.du_max)):
            par[name].value = value
        problem.solve(solver=self.solver, warm_start=True, **self.options)
        if problem.status != cp.OPTIMAL:
            self.failures += 1
            self._age += 1
            return None
        self._plan_x = np.array(x.value)
        self._plan_u = np.array(u.value)
        self._age = 0
        return self._plan_u
