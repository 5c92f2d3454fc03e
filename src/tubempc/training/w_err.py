"""The remaining error of the residual over the horizon, W_err (Sec. IV-A/B), and the
baselines the network is measured against: the loop's filtering emulated on recorded plans,
the per-step statistics, their coverage, the open-loop error and a least-squares fit.
"""

from __future__ import annotations

import numpy as np

from tubempc.control.bound import DisturbanceBound, bound_from_samples, utilisation
from tubempc.learning.features import Feature
from tubempc.learning.inference import ResidualModel
from tubempc.learning.lowpass import check_alpha
from tubempc.learning.residual import (
    ActuatorPreview,
    filter_horizon,
    horizon_features,
    learned_rollout,
)
from tubempc.training.dataset import Dataset
from tubempc.vehicle.nominal import N_X, NominalSettings
from tubempc.vehicle.params import VehicleParams
from tubempc.vehicle.speed_grid import SPEED_GRID, grid_speed


def residual_errors(model: ResidualModel | None, ds: Dataset, rows: np.ndarray, alpha: float,
                    N_p: int, params: VehicleParams = VehicleParams()) -> np.ndarray:
    """w_{k+i} - W_f(k)[i] on the episodes of the `rows` mask, emulating the loop on the
    recorded plans: from k = 0 with the filter at rest, features along the latest solved plan
    shifted by its age (none at the start or once it has run out, as in the controller);
    `model` None: the zero predictor (the raw w). (m, N_p, 4) for the m steps whose whole
    horizon lies inside their episode. The `mismatch` features take the recorded actual angle
    at k and the recorded preview-point curvatures of k..k+N_p-1 (the last held) for the
    previewed ones."""
    check_alpha(alpha)
    mismatch = model is not None and model.info.config.features == "mismatch"
    Ts = float(ds.meta["nominal"]["Ts"])
    out = []
    for ep in np.unique(ds.episode[rows]):
        idx = np.flatnonzero(ds.episode == ep)
        xi, w = ds.xi[idx], ds.w[idx]
        prev: np.ndarray | None = None  # filter state
        plan_at: int | None = None  # row of the latest solved plan
        plan: tuple[np.ndarray, np.ndarray] | None
        for k in range(len(idx)):
            if model is None:
                W_f = np.zeros((N_p, N_X))
            else:
                plan = None if plan_at is None else (ds.plan_x[idx[plan_at]],
                                                     ds.plan_u[idx[plan_at]])
                age = 0 if plan_at is None else k - plan_at
                if plan is not None and age > plan[1].shape[0]:
                    plan = None  # the plan has run out and was dropped (CondensedMPC)
                u_prev = xi[k - 1, Feature.DELTA_F] if k > 0 else 0.0  # applied command
                actuator = None
                if mismatch:
                    rho = ds.rho[idx[np.minimum(np.arange(k, k + N_p), len(idx) - 1)]]
                    actuator = ActuatorPreview(float(ds.delta[idx[k]]), rho, Ts,
                                               params.steer_tau, params.delta_rate_max)
                feats = horizon_features(xi[k, :N_X], None if plan is None else plan[0],
                                         None if plan is None else plan[1], age, u_prev,
                                         xi[k, Feature.V_X], xi[k, Feature.MU], N_p, actuator)
                W_f = filter_horizon(prev, model.predict32(feats), alpha)
                prev = W_f
            if np.isfinite(ds.plan_x[idx[k]]).all():  # solved at k (fallback plans have NaN)
                plan_at = k
            if k + N_p <= len(idx):
                out.append(w[k:k + N_p] - W_f)
    return np.array(out).reshape(-1, N_p, N_X)


def estimate_w_err(errors_val: np.ndarray, nominal: NominalSettings, params: VehicleParams,
                   provenance: dict[str, object], plant: str,
                   operating_point_val: tuple[np.ndarray, np.ndarray] | None = None
                   ) -> DisturbanceBound:
    """W_err per horizon step, every statistic of |errors| (m, N_p, 4) from validation data
    collected on `plant`; with the rows' (utilisation, mu), each (m,), also the boxes by
    operating point and by operating point and friction."""
    u, mu = (None, None) if operating_point_val is None else operating_point_val
    return bound_from_samples("W_err", errors_val, nominal, params, provenance, plant, u, mu)


def residual_error_operating_point(ds: Dataset, rows: np.ndarray, N_p: int
                                   ) -> tuple[np.ndarray, np.ndarray]:
    """|v_x r| / (mu g) and mu at step k of each row of `residual_errors(.., rows, .., N_p,
    ..)`, in its order, each (m,)."""
    u, mu = [np.empty(0)], [np.empty(0)]
    for ep in np.unique(ds.episode[rows]):
        idx = np.flatnonzero(ds.episode == ep)
        xi = ds.xi[idx[:max(0, len(idx) - N_p + 1)]]  # the steps whose horizon fits
        u.append(utilisation(xi[:, Feature.V_X], xi[:, Feature.R], xi[:, Feature.MU]))
        mu.append(xi[:, Feature.MU])
    return np.concatenate(u), np.concatenate(mu)


def coverage(errors: np.ndarray, w_bar: np.ndarray) -> np.ndarray:
    """Share of |errors| (m, N_p, 4) inside the bound w_bar (N_p, 4), per step and component."""
    return (np.abs(errors) <= w_bar[None]).mean(axis=0)


def open_loop_error(model: ResidualModel | None, ds: Dataset, rows: np.ndarray,
                    nominal: NominalSettings, params: VehicleParams, N_p: int,
                    speed_grid: float = SPEED_GRID) -> np.ndarray:
    """Error x_{k+N_p} - x_hat of the N_p-step open-loop prediction from x_k under the applied
    inputs and recorded curvature, with the network's residual added along the predicted
    states (`model` None: the nominal model alone), every N_p-th step of the `rows` episodes;
    (m, 4)."""
    out = []
    feats = None if model is None else ds.features(model.info.config.features)
    for ep in np.unique(ds.episode[rows]):
        idx = np.flatnonzero(ds.episode == ep)
        xi, rho = ds.xi[idx], ds.rho[idx]
        for k in range(0, len(idx) - N_p, N_p):
            x = xi[k, :N_X].copy()
            for i in range(k, k + N_p):
                m = nominal.model(grid_speed(float(xi[i, Feature.V_X]), speed_grid),
                                  params)
                x_next = m.A_d @ x + m.B_d[:, 0] * xi[i, Feature.DELTA_F] + m.E_d[:, 0] * rho[i]
                if model is not None:  # the recorded inputs beyond the state
                    assert feats is not None  # set with the model
                    x_next += model.predict(np.concatenate((x, feats[idx[i], N_X:])))
                x = x_next
            out.append(xi[k + N_p, :N_X] - x)
    return np.array(out).reshape(-1, N_X)


def rollout_errors(model: ResidualModel, ds: Dataset, rows: np.ndarray,
                   nominal: NominalSettings, params: VehicleParams, N_p: int,
                   speed_grid: float = SPEED_GRID
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The error of the learned plan's model on the episodes of the `rows` mask: from each
    step k whose horizon lies inside its episode, the nominal model plus the network
    (`learned_rollout`, no filter, the speed point and mu of step k as in the controller)
    rolled out under the applied inputs and the recorded curvature. Returns the errors
    e_i = x_{k+i} - x_hat_{k+i}, i = 1..N_p, and their increments d_i = e_{i+1} - A_d e_i,
    i = 0..N_p-1 (e_0 = 0): what horizon step i adds to the error, the disturbance of the
    tube (`tube_of`); both (m, N_p, 4); and the dataset rows of the steps k (m,).
    `paper` features only."""
    Wt, b = model.kernel_layers
    weights_out_in = tuple(np.ascontiguousarray(W.T) for W in Wt)
    hidden = np.empty((len(Wt) - 1, N_p, max(W.shape[1] for W in Wt)), dtype=np.float32)
    no_filter = np.zeros((0, N_X))
    errors, increments, steps = [], [], []
    for ep in np.unique(ds.episode[rows]):
        idx = np.flatnonzero(ds.episode == ep)
        xi, rho = ds.xi[idx], ds.rho[idx]
        for k in range(len(idx) - N_p):
            v_x = float(xi[k, Feature.V_X])
            m = nominal.model(grid_speed(v_x, speed_grid), params)
            X, _, _ = learned_rollout(xi[k, :N_X].copy(), xi[k:k + N_p, Feature.DELTA_F].copy(),
                                      rho[k:k + N_p].copy(), m.A_d, m.B_d, m.E_d, v_x,
                                      float(xi[k, Feature.MU]), no_filter, 0.0, Wt, b,
                                      weights_out_in, hidden)
            e = np.zeros((N_p + 1, N_X))
            e[1:] = xi[k + 1:k + N_p + 1, :N_X] - X[1:]
            errors.append(e[1:])
            increments.append(e[1:] - e[:-1] @ m.A_d.T)
            steps.append(idx[k])
    return (np.array(errors).reshape(-1, N_p, N_X), np.array(increments).reshape(-1, N_p, N_X),
            np.array(steps, dtype=np.intp))


def least_squares_fit(xi: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Affine least-squares residual model w ~ [xi, 1] beta; beta (8, 4)."""
    X = np.hstack((xi, np.ones((len(xi), 1))))
    return np.linalg.lstsq(X, w, rcond=None)[0]


def least_squares_predict(beta: np.ndarray, xi: np.ndarray) -> np.ndarray:
    """w_hat (n, 4) of `least_squares_fit`."""
    return np.hstack((xi, np.ones((len(xi), 1)))) @ beta
