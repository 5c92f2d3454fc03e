"""The residual over the horizon (Eq. 9-10) and its remaining error W_err (Sec. IV-A/B).

Horizon features. At step k the network is evaluated along the previous plan shifted to start
at k: slot i = 0..N_p-1 takes the state x_bar_{k+i|k-a} (slot 0 the measured x_k) and the input
u_{k+i|k-a} of the plan made a steps ago (the last available entries held beyond its end), with
the measured v_x and the known mu, all fixed before the QP.

Filter (Eq. 9 across control steps k, for each predicted instant): the estimate of the residual
at time k+i is an exponential average of its successive predictions,
    W_f(k)[i] = alpha W_f(k-1)[i+1] + (1 - alpha) W_hat(k)[i],
with W_f(k-1)[N_p] := W_f(k-1)[N_p-1] (the slot entering the horizon starts from its neighbour)
and W_f(-1) = 0 (the filter at rest when the controller starts).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from tubempc.control.bound import DisturbanceBound, bound_from_samples
from tubempc.learning.dataset import Dataset
from tubempc.learning.features import N_FEATURES, Feature
from tubempc.learning.inference import ResidualModel
from tubempc.learning.lowpass import check_alpha
from tubempc.vehicle.nominal import N_X, NominalSettings
from tubempc.vehicle.params import VehicleParams


def horizon_features(x: np.ndarray, plan_x: np.ndarray | None, plan_u: np.ndarray | None,
                     age: int, u_prev: float, v_x: float, mu: float, N_p: int) -> np.ndarray:
    """xi (N_p, 7) along the plan made `age` >= 0 steps ago (plan_x (N_p+1, 4), plan_u (N_c,));
    without a plan (None) the measured state x (4,) and u_prev [rad] are held."""
    xi = np.empty((N_p, N_FEATURES))
    if plan_x is None or plan_u is None:
        xi[:, :N_X] = x
        xi[:, Feature.DELTA_F] = u_prev
    else:  # rows age, age + 1, ... of the plan, its last row held once it runs out
        rows = plan_x[age:age + N_p]
        xi[:len(rows), :N_X] = rows
        xi[len(rows):, :N_X] = plan_x[-1]
        xi[0, :N_X] = x
        inputs = plan_u[age:age + N_p]
        xi[:len(inputs), Feature.DELTA_F] = inputs
        xi[len(inputs):, Feature.DELTA_F] = plan_u[-1]
    xi[:, Feature.V_X] = v_x
    xi[:, Feature.MU] = mu
    return xi


def filter_horizon(previous: np.ndarray | None, w_hat: np.ndarray, alpha: float) -> np.ndarray:
    """W_f(k) (N_p, 4) from W_f(k-1) (None: at rest) and the new predictions W_hat(k)."""
    w_f = (1.0 - alpha) * w_hat
    if previous is not None:  # slot i takes slot i + 1 of the last step; the last is held
        w_f[:-1] += alpha * previous[1:]
        w_f[-1] += alpha * previous[-1]
    return w_f


@njit(cache=True)
def mlp_forward32(h: np.ndarray, weights: tuple[np.ndarray, ...], biases: tuple[np.ndarray, ...]
                  ) -> np.ndarray:
    """The compiled float32 forward of `kernel_layers`: h (n, 7) -> (n, 4), unchecked (the
    callers build finite inputs); equals `ResidualModel.predict32` (tested). In this module
    with its one caller: numba's file-based cache only sees changes to the defining file."""
    last = len(weights) - 1
    for i in range(last):
        h = h @ weights[i]
        b = biases[i]
        for r in range(h.shape[0]):
            for c in range(h.shape[1]):
                v = h[r, c] + b[c]
                h[r, c] = v if v > 0.0 else 0.0
    out = h @ weights[last]
    out += biases[last]
    return out


@njit(cache=True)
def residual_sequence_kernel(x: np.ndarray, plan_x: np.ndarray, plan_u: np.ndarray, age: int,
                             u_prev: float, v_x: float, mu: float, previous: np.ndarray,
                             alpha: float, weights: tuple[np.ndarray, ...],
                             biases: tuple[np.ndarray, ...], xi: np.ndarray) -> np.ndarray:
    """The compiled hot path of filter_horizon(previous, predict32(horizon_features(...)),
    alpha) (equal, tested): plan_x (0, 4) and plan_u (0,) mean no plan, previous (0, 4) a
    filter at rest; xi (N_p, 7) float32 is the caller's buffer for the features."""
    N_p = xi.shape[0]
    for i in range(N_p):
        if plan_x.shape[0] == 0:
            for j in range(N_X):
                xi[i, j] = x[j]
            xi[i, Feature.DELTA_F] = u_prev
        else:
            row = min(age + i, plan_x.shape[0] - 1)
            for j in range(N_X):
                xi[i, j] = x[j] if i == 0 else plan_x[row, j]
            xi[i, Feature.DELTA_F] = plan_u[min(age + i, plan_u.shape[0] - 1)]
        xi[i, Feature.V_X] = v_x
        xi[i, Feature.MU] = mu
    w_hat = mlp_forward32(xi, weights, biases)
    w_f = np.empty((N_p, N_X))
    for i in range(N_p):
        for j in range(N_X):
            w_f[i, j] = (1.0 - alpha) * np.float64(w_hat[i, j])
            if previous.shape[0] > 0:
                w_f[i, j] += alpha * previous[min(i + 1, N_p - 1), j]
    return w_f


def residual_errors(model: ResidualModel | None, ds: Dataset, rows: np.ndarray, alpha: float,
                    N_p: int) -> np.ndarray:
    """w_{k+i} - W_f(k)[i] on the episodes of the `rows` mask, emulating the loop on the
    recorded plans: from k = 0 with the filter at rest, features along the latest solved plan
    shifted by its age (none at the start or once it has run out, as in the controller);
    `model` None: the zero predictor (the raw w). (m, N_p, 4) for the m steps whose whole
    horizon lies inside their episode."""
    check_alpha(alpha)
    out = []
    for ep in np.unique(ds.episode[rows]):
        idx = np.flatnonzero(ds.episode == ep)
        xi, w = ds.xi[idx], ds.w[idx]
        prev, plan_at = None, None  # filter state; row of the latest solved plan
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
                feats = horizon_features(xi[k, :N_X], None if plan is None else plan[0],
                                         None if plan is None else plan[1], age, u_prev,
                                         xi[k, Feature.V_X], xi[k, Feature.MU], N_p)
                W_f = filter_horizon(prev, model.predict32(feats), alpha)
                prev = W_f
            if np.isfinite(ds.plan_x[idx[k]]).all():  # solved at k (fallback plans have NaN)
                plan_at = k
            if k + N_p <= len(idx):
                out.append(w[k:k + N_p] - W_f)
    return np.array(out).reshape(-1, N_p, N_X)


def estimate_w_err(errors_val: np.ndarray, nominal: NominalSettings, params: VehicleParams,
                   provenance: dict[str, object], plant: str) -> DisturbanceBound:
    """W_err per horizon step, every statistic of |errors| (m, N_p, 4) from validation data
    collected on `plant`."""
    return bound_from_samples("W_err", errors_val, nominal, params, provenance, plant)


def coverage(errors: np.ndarray, w_bar: np.ndarray) -> np.ndarray:
    """Share of |errors| (m, N_p, 4) inside the bound w_bar (N_p, 4), per step and component."""
    return (np.abs(errors) <= w_bar[None]).mean(axis=0)


def open_loop_error(model: ResidualModel | None, ds: Dataset, rows: np.ndarray,
                    nominal: NominalSettings, params: VehicleParams, N_p: int,
                    speed_grid: float = 0.05) -> np.ndarray:
    """Error x_{k+N_p} - x_hat of the N_p-step open-loop prediction from x_k under the applied
    inputs and recorded curvature, with the network's residual added along the predicted
    states (`model` None: the nominal model alone), every N_p-th step of the `rows` episodes;
    (m, 4)."""
    out = []
    for ep in np.unique(ds.episode[rows]):
        idx = np.flatnonzero(ds.episode == ep)
        xi, rho = ds.xi[idx], ds.rho[idx]
        for k in range(0, len(idx) - N_p, N_p):
            x = xi[k, :N_X].copy()
            for i in range(k, k + N_p):
                m = nominal.model(round(float(xi[i, Feature.V_X]) / speed_grid) * speed_grid,
                                  params)
                x_next = m.A_d @ x + m.B_d[:, 0] * xi[i, Feature.DELTA_F] + m.E_d[:, 0] * rho[i]
                if model is not None:
                    x_next += model.predict(np.concatenate((x, xi[i, N_X:])))
                x = x_next
            out.append(xi[k + N_p, :N_X] - x)
    return np.array(out).reshape(-1, N_X)


def least_squares_fit(xi: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Affine least-squares residual model w ~ [xi, 1] beta; beta (8, 4)."""
    X = np.hstack((xi, np.ones((len(xi), 1))))
    return np.linalg.lstsq(X, w, rcond=None)[0]


def least_squares_predict(beta: np.ndarray, xi: np.ndarray) -> np.ndarray:
    """w_hat (n, 4) of `least_squares_fit`."""
    return np.hstack((xi, np.ones((len(xi), 1)))) @ beta
