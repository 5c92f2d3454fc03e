"""The residual over the horizon (Eq. 9-10): features along the plan, the filter, the kernel.

Horizon features. At step k the network is evaluated along the previous plan shifted to start
at k: slot i = 0..N_p-1 takes the state x_bar_{k+i|k-a} (slot 0 the measured x_k) and the input
u_{k+i|k-a} of the plan made a steps ago (the last available entries held beyond its end), with
the measured v_x and the known mu, all fixed before the QP.

Filter (Eq. 9 across control steps k, for each predicted instant): the estimate of the residual
at time k+i is an exponential average of its successive predictions,
    W_f(k)[i] = alpha W_f(k-1)[i+1] + (1 - alpha) W_hat(k)[i],
with W_f(k-1)[N_p] := W_f(k-1)[N_p-1] (the slot entering the horizon starts from its neighbour)
and W_f(-1) = 0 (the filter at rest when the controller starts).

The `mismatch` features (learning.features) add per slot the actual road-wheel angle, propagated
from the measured one through the plant's actuator law delta' = clip((u - delta) / tau,
-rate_max, rate_max) over each step with the slot's input, solved exactly (`actuator_step`),
and the previewed curvature rho_i, rho_{i+1} (the last held).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from tubempc.learning.features import N_FEATURES, Feature
from tubempc.vehicle.nominal import N_X


@dataclass(frozen=True)
class ActuatorPreview:
    """What the `mismatch` features need beyond the paper's: the measured actual angle, the
    previewed curvature and the actuator law (module docstring)."""

    delta: float  # [rad] actual road-wheel angle now
    rho: np.ndarray  # (N_p,) [1/m] previewed curvature
    Ts: float  # [s] step
    tau: float  # [s] actuator time constant
    rate_max: float  # [rad/s] actuator rate limit


@njit(cache=True)
def actuator_step(delta: float, u: float, Ts: float, tau: float, rate_max: float) -> float:
    """The angle [rad] after Ts [s] under delta' = clip((u - delta) / tau, +-rate_max) with the
    command u held: rate-limited until |u - delta| = rate_max tau, the lag after that."""
    e = u - delta
    a = abs(e)
    if a <= rate_max * tau:  # the limit never binds: the first-order lag alone
        return delta + e * (1.0 - math.exp(-Ts / tau))
    t1 = (a - rate_max * tau) / rate_max  # [s] when the limit stops binding
    if t1 >= Ts:
        return delta + math.copysign(rate_max * Ts, e)
    return delta + math.copysign(a - rate_max * tau * math.exp(-(Ts - t1) / tau), e)


def horizon_features(x: np.ndarray, plan_x: np.ndarray | None, plan_u: np.ndarray | None,
                     age: int, u_prev: float, v_x: float, mu: float, N_p: int,
                     actuator: ActuatorPreview | None = None) -> np.ndarray:
    """xi (N_p, 7) along the plan made `age` >= 0 steps ago (plan_x (N_p+1, 4), plan_u (N_c,));
    without a plan (None) the measured state x (4,) and u_prev [rad] are held. With `actuator`
    the `mismatch` features: xi (N_p, 10)."""
    xi = np.empty((N_p, N_FEATURES if actuator is None else len(Feature)))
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
    if actuator is not None:
        delta = actuator.delta
        for i in range(N_p):
            xi[i, Feature.DELTA_ACTUAL] = delta
            delta = actuator_step(delta, xi[i, Feature.DELTA_F], actuator.Ts, actuator.tau,
                                  actuator.rate_max)
        xi[:, Feature.RHO] = actuator.rho
        xi[:-1, Feature.RHO_NEXT] = actuator.rho[1:]
        xi[-1, Feature.RHO_NEXT] = actuator.rho[-1]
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
                             biases: tuple[np.ndarray, ...], xi: np.ndarray, delta: float,
                             rho: np.ndarray, Ts: float, tau: float, rate_max: float
                             ) -> np.ndarray:
    """The compiled hot path of filter_horizon(previous, predict32(horizon_features(...)),
    alpha) (equal, tested): plan_x (0, 4) and plan_u (0,) mean no plan, previous (0, 4) a
    filter at rest; xi (N_p, 7) float32 is the caller's buffer for the features, or
    (N_p, 10) for the `mismatch` ones, which use delta, rho, Ts, tau and rate_max
    (`ActuatorPreview`; ignored otherwise)."""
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
    if xi.shape[1] > N_FEATURES:
        for i in range(N_p):
            xi[i, Feature.DELTA_ACTUAL] = delta
            u = u_prev if plan_u.shape[0] == 0 else plan_u[min(age + i, plan_u.shape[0] - 1)]
            delta = actuator_step(delta, u, Ts, tau, rate_max)
            xi[i, Feature.RHO] = rho[i]
            xi[i, Feature.RHO_NEXT] = rho[min(i + 1, N_p - 1)]
    w_hat = mlp_forward32(xi, weights, biases)
    w_f = np.empty((N_p, N_X))
    for i in range(N_p):
        for j in range(N_X):
            w_f[i, j] = (1.0 - alpha) * np.float64(w_hat[i, j])
            if previous.shape[0] > 0:
                w_f[i, j] += alpha * previous[min(i + 1, N_p - 1), j]
    return w_f


@njit(cache=True)
def learned_rollout(x: np.ndarray, u: np.ndarray, rho: np.ndarray, A_d: np.ndarray,
                    B_d: np.ndarray, E_d: np.ndarray, v_x: float, mu: float,
                    previous: np.ndarray, alpha: float, weights: tuple[np.ndarray, ...],
                    biases: tuple[np.ndarray, ...], weights_out_in: tuple[np.ndarray, ...],
                    hidden: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The learned model rolled out and linearised along the horizon (`paper` features):
    x_{i+1} = A_d x_i + B_d u_i + E_d rho_i + w_i, w_i = alpha W_f(k-1)[i+1] + (1 - alpha)
    w_hat(x_i, u_i, v_x, mu) (Eq. 9; previous (0, 4): the filter at rest), from x (4,) with
    the inputs u (N_p,) [rad] and curvature rho (N_p,) [1/m]. Returns the states X
    (N_p+1, 4), the residuals w (N_p, 4) and J (N_p, 4, 5) = (1 - alpha) d w_hat / d[x, u] at
    each (x_i, u_i): the exact ReLU Jacobian (slope 0 at a zero pre-activation), reverse mode
    over the active units only. `weights`/`biases` are `kernel_layers` (W^T (in, out)
    float32), `weights_out_in` the same W (out, in) C-contiguous; `hidden` a float32 buffer
    (L-1, N_p, max width) for the hidden activations. Equals `ResidualModel.predict32` and
    `jacobian` (tested)."""
    N_p = u.shape[0]
    last = len(weights) - 1
    X = np.empty((N_p + 1, N_X))
    X[0] = x
    w = np.empty((N_p, N_X))
    xi = np.empty(N_FEATURES, dtype=np.float32)
    for i in range(N_p):  # forward, one state after the other
        for j in range(N_X):
            xi[j] = X[i, j]
        xi[Feature.DELTA_F] = u[i]
        xi[Feature.V_X] = v_x
        xi[Feature.MU] = mu
        h_in = xi
        for layer in range(last):
            Wt, b = weights[layer], biases[layer]
            n = Wt.shape[1]
            h = hidden[layer, i]  # C-contiguous (a slice would not be: no SIMD)
            for c in range(n):
                h[c] = b[c]
            for r in range(Wt.shape[0]):  # the input's width (the buffer may be wider)
                a = h_in[r]
                if a != 0.0:
                    for c in range(n):
                        h[c] += a * Wt[r, c]
            for c in range(n):
                if h[c] < 0.0:
                    h[c] = 0.0
            h_in = h
        Wt = weights[last]
        for j in range(N_X):
            acc = np.float32(biases[last][j])
            for r in range(Wt.shape[0]):
                acc += h_in[r] * Wt[r, j]
            w[i, j] = (1.0 - alpha) * np.float64(acc)
            if previous.shape[0] > 0:
                w[i, j] += alpha * previous[min(i + 1, N_p - 1), j]
        for j in range(N_X):
            acc64 = B_d[j, 0] * u[i] + E_d[j, 0] * rho[i] + w[i, j]
            for k in range(N_X):
                acc64 += A_d[j, k] * X[i, k]
            X[i + 1, j] = acc64
    J = np.empty((N_p, N_X, N_X + 1))
    first = weights_out_in[0]  # (width, n_features): the columns of x and u are 0..4
    width = hidden.shape[2]
    G = np.empty((N_X, width), dtype=np.float32)
    G_next = np.empty((N_X, width), dtype=np.float32)
    for i in range(N_p):  # reverse mode: G (4, width) = d w_hat / d h, output layer down
        W_last = weights_out_in[last]
        n = W_last.shape[1]
        for j in range(N_X):
            for c in range(n):
                G[j, c] = W_last[j, c] if hidden[last - 1, i, c] > 0.0 else 0.0
        for layer in range(last - 1, 0, -1):
            W = weights_out_in[layer]  # (out, in): h_layer+1 = relu(W h_layer + b)
            n_in = W.shape[1]
            for j in range(N_X):
                for c in range(n_in):
                    G_next[j, c] = 0.0
            for r in range(W.shape[0]):
                if hidden[layer, i, r] > 0.0:  # one pass over the row for the four outputs
                    g0, g1, g2, g3 = G[0, r], G[1, r], G[2, r], G[3, r]
                    for c in range(n_in):
                        v = W[r, c]
                        G_next[0, c] += g0 * v
                        G_next[1, c] += g1 * v
                        G_next[2, c] += g2 * v
                        G_next[3, c] += g3 * v
            for j in range(N_X):
                for c in range(n_in):
                    G[j, c] = G_next[j, c] if hidden[layer - 1, i, c] > 0.0 else 0.0
        for j in range(N_X):
            for k in range(N_X + 1):
                acc = np.float32(0.0)
                for c in range(first.shape[0]):
                    acc += G[j, c] * first[c, k]
                J[i, j, k] = (1.0 - alpha) * np.float64(acc)
    return X, w, J
