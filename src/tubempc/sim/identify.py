"""Identification of the single-track car a plant is (docs/method.md, "Calibration").

The plant is driven through the `Plant` protocol only (reset, step): small steering steps, a
random binary sequence (seeded) and a sine sweep in the linear range (about 0.1 g) at several
speeds; a low-speed full-lock step for the steering actuator's limits; a constant 4 mrad steer
at 80 km/h for the steady yaw-rate gain; and constant-speed ramp steers up to the limit at
several speeds and frictions. Fitted:
- axle cornering stiffnesses C_f, C_r (N/rad, the paper's sign) by output error: the linear
  single-track model (Eq. 3 rows v_y, r), driven by the measured road-wheel angle at each
  record's mean speed, against the measured v_y and r (scipy `least_squares`, started from the
  equation-error fit m a_y = C_f alpha_f + C_r alpha_r, I_z r' = l_f C_f alpha_f - l_r C_r
  alpha_r); standard errors from the Jacobian at the optimum (residuals taken as white, so
  they are a lower bound);
- the actuator lag steer_tau from delta_{k+1} = a delta_k + (1 - a) delta_cmd,k (a =
  exp(-dt / tau)) on unlimited samples; its angle and rate limits from the full-lock step (the
  plant's reported values where the step shows no limit);
- the steady lateral limit per mu: the largest |a_y| of the 80 km/h ramp steer at that mu.
m, l_f, l_r, I_z are the plant's (`Plant.params`; every plant reports them).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Protocol, runtime_checkable

import numpy as np
import scipy.linalg
from scipy.optimize import least_squares

from tubempc.errors import InvalidInputError, require
from tubempc.sim.plants import Plant
from tubempc.vehicle.calibration import CalibrationSource, Car
from tubempc.vehicle.params import GRAVITY, VehicleParams

log = logging.getLogger(__name__)

DT = 0.01  # [s] sample interval of the linear-range and actuator manoeuvres
RAMP_DT = 0.05  # [s] sample interval of the ramp steers
LINEAR_SPEEDS_KMH = (50.0, 80.0, 110.0)  # [km/h] linear-range manoeuvres
LINEAR_MU = 1.0  # [-] road of the linear-range manoeuvres (stiffness does not depend on mu)
LINEAR_A_Y = 1.0  # [m/s^2] kinematic lateral acceleration of the linear-range steering
ACTUATOR_SPEED_KMH = 20.0  # [km/h] full-lock step (a_y stays below ~0.7 g at 0.5 rad)
ACTUATOR_COMMAND = 1.0  # [rad] beyond any road-wheel limit of a road car
GAIN_SPEED_KMH, GAIN_STEER, GAIN_MU, GAIN_HOLD = 80.0, 0.004, 0.85, 6.0  # steady yaw gain
RAMP_RUNS = ((50.0, 0.85), (80.0, 0.85), (110.0, 0.85), (80.0, 0.3), (80.0, 0.6))  # km/h, mu
RAMP_LIMIT_SPEED_KMH = 80.0  # [km/h] the ramp steers whose peak is the limit per mu
RAMP_TIME = 20.0  # [s] to reach the linear model's steer for 1.2 mu g
MIN_PEAK_SHARE = 0.3  # [-] of mu g: below it a ramp's |a_y| is settling noise, not a peak
PEAK_GAIN, PLATEAU_S = 0.001, 10.0  # a ramp whose peak grew < 0.1 % in 10 s has saturated
MIN_R2 = 0.5  # a fit explaining less of the yaw rate has not converged
WARN_R2 = 0.95  # a fit explaining less of either response is said to be poor


@dataclass(frozen=True)
class Record:
    """One manoeuvre as the plant reported it, (T,) arrays sampled every `dt` [s]."""

    name: str
    mu: float  # [-]
    dt: float  # [s]
    delta_cmd: np.ndarray  # [rad] steering command held over each interval
    v_x: np.ndarray  # [m/s]
    v_y: np.ndarray  # [m/s]
    r: np.ndarray  # [rad/s]
    delta: np.ndarray  # [rad] actual road-wheel angle
    a_y: np.ndarray  # [m/s^2]
    limited: np.ndarray  # bool: the actuator limited the interval ending here
    diverged: str  # "" or why the plant stopped


@dataclass(frozen=True)
class Estimate:
    """An identified parameter: value, standard error (nan if none) and where it came from."""

    value: float
    se: float
    source: str  # "fitted" or "plant" (reported by the plant)


@dataclass(frozen=True)
class Identification:
    """What `identify` measured and fitted."""

    plant: str
    seed: int
    plant_params: tuple[tuple[str, float], ...]
    params: VehicleParams  # the identified car (other fields: the plant's)
    estimates: tuple[tuple[str, Estimate], ...]  # per VehicleParams field
    r2_r: float  # R^2 of the yaw-rate response (linear-range records, output error)
    r2_v_y: float  # R^2 of the lateral-velocity response
    steady_gain_plant: float  # [1/s] measured r / delta at GAIN_SPEED_KMH
    steady_gain_model: float  # [1/s] the identified model's v / (L + K_us v^2) there
    limits: tuple[tuple[float, float], ...]  # (mu, largest steady |a_y| [m/s^2])
    linear: tuple[Record, ...]  # the linear-range records ...
    predicted: tuple[tuple[np.ndarray, np.ndarray], ...]  # ... and the model's (v_y, r)
    ramps: tuple[Record, ...]
    truth: tuple[tuple[str, float], ...]  # the plant's own values where it has them

    def estimate(self, name: str) -> Estimate:
        """The estimate of one VehicleParams field."""
        return dict(self.estimates)[name]

    def car(self, name: str) -> Car:
        """The identified car (paper kinematics until a choice is made)."""
        fit = [(f"se_{k}", e.se) for k, e in self.estimates if e.source == "fitted"]
        fit += [("r2_r", self.r2_r), ("r2_v_y", self.r2_v_y),
                ("steady_gain_plant_1ps", self.steady_gain_plant),
                ("steady_gain_model_1ps", self.steady_gain_model)]
        speeds = sorted({*LINEAR_SPEEDS_KMH, *(v for v, _ in RAMP_RUNS), ACTUATOR_SPEED_KMH})
        mus = sorted({LINEAR_MU, GAIN_MU, *(m for _, m in RAMP_RUNS)})
        src = CalibrationSource(self.plant, self.seed, self.plant_params, tuple(speeds),
                                tuple(mus))
        return Car(name, self.params, source=src, limits=self.limits,
                   fit=tuple((k, v) for k, v in fit if math.isfinite(v)))


@runtime_checkable
class ReportsCorneringStiffness(Protocol):
    """Optional on a plant whose tyres are not `params.C_f`, `params.C_r` (CommonRoad's)."""

    def cornering_stiffness(self) -> tuple[float, float]:
        """(C_f, C_r) [N/rad] of its axles, the paper's sign."""


def true_parameters(plant: Plant) -> dict[str, float]:
    """The plant's own values of the identified fields (its cornering stiffness where it
    reports it, else its `params`')."""
    p = plant.params
    truth = {k: float(getattr(p, k)) for k in ("m", "l_f", "l_r", "I_z", "C_f", "C_r",
                                               "steer_tau", "delta_max", "delta_rate_max")}
    if isinstance(plant, ReportsCorneringStiffness):
        truth["C_f"], truth["C_r"] = (float(c) for c in plant.cornering_stiffness())
    return truth


def drive(plant: Plant, name: str, commands: np.ndarray, v_kmh: float, mu: float, dt: float,
          *, stop_past_peak: bool = False) -> Record:
    """Reset `plant` straight at `v_kmh` and follow `commands` [rad], one per `dt` [s], on
    `mu`, the speed loop holding `v_kmh`; stops where the plant diverges (and, with
    `stop_past_peak`, once the peak exceeds MIN_PEAK_SHARE mu g, where |a_y| falls below 0.8
    of it or v_x below 0.8 v, sliding, or the peak has not grown by PEAK_GAIN for PLATEAU_S:
    saturated)."""
    v = v_kmh / 3.6
    rep = plant.reset(0.0, 0.0, 0.0, v)
    rows = [(0.0, rep.v_x, rep.v_y, rep.r, rep.delta, rep.a_y, False)]
    best, since_best, reason = 0.0, 0, ""
    for cmd in commands:
        rep = plant.step(float(cmd), dt, mu=mu, v_target=v)
        if rep.diverged:
            reason = rep.diverged
            break
        rows.append((float(cmd), rep.v_x, rep.v_y, rep.r, rep.delta, rep.a_y,
                     rep.actuator_limited))
        since_best += 1
        if abs(rep.a_y) > (1.0 + PEAK_GAIN) * best:
            since_best = 0
        best = max(best, abs(rep.a_y))
        if stop_past_peak and best > MIN_PEAK_SHARE * mu * GRAVITY and (
                abs(rep.a_y) < 0.8 * best or rep.v_x < 0.8 * v or since_best * dt > PLATEAU_S):
            break
    a = np.array(rows, dtype=float)
    cmd = np.append(a[1:, 0], a[-1, 0])  # the command held over the interval after sample k
    return Record(name, mu, dt, cmd, a[:, 1], a[:, 2], a[:, 3], a[:, 4], a[:, 5],
                  a[:, 6].astype(bool), reason)


def linear_commands(amplitude: float, rng: np.random.Generator, dt: float = DT) -> np.ndarray:
    """Rest, steps of +-`amplitude` [rad], a random binary sequence (holds 0.1-0.6 s) and a
    0.2-2.5 Hz sine sweep; (T,) commands every `dt`."""
    def hold(value: float, seconds: float) -> np.ndarray:
        return np.full(round(seconds / dt), value)

    holds: list[float] = []
    signs: list[float] = []
    while sum(holds) < 6.0:
        holds.append(rng.uniform(0.1, 0.6))
        signs.append(rng.choice((-1.0, 1.0)))
    t = np.arange(round(8.0 / dt)) * dt
    f0, f1 = 0.2, 2.5  # [Hz] linear sweep, phase 2 pi (f0 t + (f1 - f0) t^2 / (2 T))
    sweep = amplitude * np.sin(2 * np.pi * (f0 * t + (f1 - f0) * t**2 / (2 * 8.0)))
    return np.concatenate([hold(0.0, 1.0), hold(amplitude, 2.5), hold(-amplitude, 2.5),
                           hold(0.0, 1.0), *[hold(s * amplitude, h)
                                             for s, h in zip(signs, holds, strict=True)],
                           hold(0.0, 0.5), sweep, hold(0.0, 1.0)])


def _lateral_matrices(v_x: float, p: VehicleParams, C_f: float, C_r: float
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Rows v_y, r of Eq. (3)-(4): [v_y, r]' = A [v_y, r] + B delta."""
    m, Iz, lf, lr = p.m, p.I_z, p.l_f, p.l_r
    A = np.array([[(C_f + C_r) / (m * v_x), (C_f * lf - C_r * lr) / (m * v_x) - v_x],
                  [(C_f * lf - C_r * lr) / (Iz * v_x), (C_f * lf**2 + C_r * lr**2) / (Iz * v_x)]])
    B = np.array([-C_f / m, -C_f * lf / Iz])
    return A, B


def predict(rec: Record, p: VehicleParams, C_f: float, C_r: float
            ) -> tuple[np.ndarray, np.ndarray]:
    """The linear model's (v_y, r) along `rec` from its first sample, driven by the measured
    road-wheel angle (the interval's mean) at the record's mean speed; (T,) each."""
    A, B = _lateral_matrices(float(np.mean(rec.v_x)), p, C_f, C_r)
    M = np.zeros((3, 3))
    M[:2, :2], M[:2, 2] = A, B
    Phi = scipy.linalg.expm(M * rec.dt)
    Ad, Bd = Phi[:2, :2], Phi[:2, 2]
    u = 0.5 * (rec.delta[:-1] + rec.delta[1:])
    x = np.empty((len(rec.delta), 2))
    x[0] = rec.v_y[0], rec.r[0]
    for k in range(len(u)):
        x[k + 1] = Ad @ x[k] + Bd * u[k]
    return x[:, 0], x[:, 1]


def _equation_error(records: Sequence[Record], p: VehicleParams) -> np.ndarray:
    """(C_f, C_r) from the force and moment balances, least squares (the starting point)."""
    rows, rhs = [], []
    for rec in records:
        r_dot = np.gradient(rec.r, rec.dt)
        a_f = (rec.v_y + p.l_f * rec.r) / rec.v_x - rec.delta
        a_r = (rec.v_y - p.l_r * rec.r) / rec.v_x
        s_ay, s_rd = np.std(rec.a_y) or 1.0, np.std(r_dot) or 1.0
        rows += [np.column_stack([a_f, a_r]) / (p.m * s_ay),
                 np.column_stack([p.l_f * a_f, -p.l_r * a_r]) / (p.I_z * s_rd)]
        rhs += [rec.a_y / s_ay, r_dot / s_rd]
    X, y = np.vstack(rows), np.concatenate(rhs)
    coef, _, rank, _ = np.linalg.lstsq(X, y, rcond=None)
    if rank < 2 or not np.isfinite(coef).all():
        raise InvalidInputError("identify: the linear-range data do not determine C_f and C_r "
                                "(rank-deficient equation-error fit)")
    return coef


def fit_stiffness(records: Sequence[Record], p: VehicleParams
                  ) -> tuple[Estimate, Estimate, tuple[tuple[np.ndarray, np.ndarray], ...]]:
    """Output-error fit of (C_f, C_r) on the linear-range records, with standard errors and
    the predicted (v_y, r) per record."""
    scale = 1e5  # [N/rad] the optimiser works in units of 1e5 N/rad
    start = _equation_error(records, p)
    if not (start < 0).all():  # a sign the paper's model cannot have: start from the mean
        start = np.full(2, -abs(float(np.mean(start))) or -scale)
    s_vy = [np.std(rec.v_y) or 1.0 for rec in records]
    s_r = [np.std(rec.r) or 1.0 for rec in records]

    def residuals(z: np.ndarray) -> np.ndarray:
        out = []
        for rec, a, b in zip(records, s_vy, s_r, strict=True):
            v_y, r = predict(rec, p, z[0] * scale, z[1] * scale)
            out += [(v_y - rec.v_y) / a, (r - rec.r) / b]
        return np.concatenate(out)

    lo, hi = -100.0, -1e-3  # C in [-1e7, -100] N/rad
    z0 = np.clip(start / scale, lo * 0.99, hi * 1.01)
    sol = least_squares(residuals, z0, bounds=([lo, lo], [hi, hi]), x_scale="jac")
    if sol.status <= 0 or not np.isfinite(sol.x).all() or np.isclose(sol.x, [lo, hi]).any():
        raise InvalidInputError(f"identify: the cornering-stiffness fit did not converge "
                                f"({sol.message})")
    J, n = sol.jac, sol.fun.size
    s2 = float(sol.fun @ sol.fun) / max(n - 2, 1)
    try:
        cov = np.linalg.inv(J.T @ J) * s2
    except np.linalg.LinAlgError:
        raise InvalidInputError("identify: C_f and C_r are not identifiable from the data "
                                "(singular Jacobian)") from None
    se = np.sqrt(np.diag(cov)) * scale
    C = sol.x * scale
    preds = tuple(predict(rec, p, C[0], C[1]) for rec in records)
    return (Estimate(float(C[0]), float(se[0]), "fitted"),
            Estimate(float(C[1]), float(se[1]), "fitted"), preds)


def r_squared(measured: Sequence[np.ndarray], predicted: Sequence[np.ndarray]) -> float:
    """1 - SS_res / SS_tot over the pooled samples."""
    y, yhat = np.concatenate(measured), np.concatenate(predicted)
    ss_tot = float(np.sum((y - y.mean()) ** 2))
    return 1.0 - float(np.sum((y - yhat) ** 2)) / ss_tot if ss_tot > 0 else math.nan


def fit_lag(records: Sequence[Record]) -> Estimate:
    """steer_tau [s] from delta_{k+1} = a delta_k + (1 - a) delta_cmd,k on samples the
    actuator did not limit."""
    x, y = [], []
    for rec in records:
        ok = ~rec.limited[1:]
        x.append((rec.delta_cmd[:-1] - rec.delta[:-1])[ok])
        y.append(np.diff(rec.delta)[ok])
    X, Y = np.concatenate(x), np.concatenate(y)
    require(float(X @ X) > 0, "identify", "no steering excitation to fit the actuator lag")
    b = float(X @ Y) / float(X @ X)  # 1 - a
    if not 0.0 < b < 1.0:
        raise InvalidInputError(f"identify: the actuator-lag fit did not converge (1 - a = "
                                f"{b:.3g}, expected in (0, 1))")
    res = Y - b * X
    se_b = math.sqrt(float(res @ res) / max(len(Y) - 1, 1) / float(X @ X))
    dt = records[0].dt
    tau = -dt / math.log(1.0 - b)
    dtau_db = dt / ((1.0 - b) * math.log(1.0 - b) ** 2)
    return Estimate(tau, abs(dtau_db) * se_b, "fitted")


def fit_limits(rec: Record, tau: float, p: VehicleParams) -> tuple[Estimate, Estimate]:
    """Angle and rate limits from the full-lock step: the largest angle reached if it stops
    short of the command, the steepest slope if it stays below the lag's own (cmd / tau);
    the plant's reported value where the step shows no limit."""
    reached = float(np.max(np.abs(rec.delta)))
    angle = (Estimate(reached, math.nan, "fitted") if reached < 0.98 * ACTUATOR_COMMAND
             else Estimate(p.delta_max, math.nan, "plant"))
    slope = np.abs(np.diff(rec.delta)) / rec.dt
    top = float(np.max(slope)) if slope.size else 0.0
    near = slope[slope > 0.95 * top]
    rate = (Estimate(float(np.median(near)), float(np.std(near)), "fitted")
            if 0 < top < 0.5 * ACTUATOR_COMMAND / tau
            else Estimate(p.delta_rate_max, math.nan, "plant"))
    return angle, rate


def steady_gain_model(p: VehicleParams, v_x: float) -> float:
    """r / delta [1/s] of the linear single-track model in a steady turn at `v_x` [m/s]:
    v / (L + K_us v^2), K_us = m / L (l_r / -C_f - l_f / -C_r)."""
    L = p.wheelbase
    k_us = p.m / L * (p.l_r / -p.C_f - p.l_f / -p.C_r)
    return v_x / (L + k_us * v_x**2)


def ramp_commands(p: VehicleParams, v_kmh: float, mu: float) -> np.ndarray:
    """A ramp from 0 reaching the linear model's steer for 1.2 mu g after RAMP_TIME, run up to
    2.5x as long (the loop stops once the car slides)."""
    v = v_kmh / 3.6
    delta_lin = 1.2 * mu * GRAVITY / (v * steady_gain_model(p, v))
    n = round(2.5 * RAMP_TIME / RAMP_DT)
    return np.minimum(np.arange(1, n + 1) * RAMP_DT * delta_lin / RAMP_TIME, p.delta_max)


def identify(plant: Plant, *, seed: int = 0,
             plant_params: Sequence[tuple[str, float]] = ()) -> Identification:
    """Drive `plant` through the identification manoeuvres and fit its single-track car."""
    require(isinstance(seed, int) and not isinstance(seed, bool) and seed >= 0, "seed",
            f"must be a non-negative integer, got {seed!r}")
    rng = np.random.default_rng(seed)
    p0 = plant.params
    linear = []
    for v_kmh in LINEAR_SPEEDS_KMH:
        amplitude = LINEAR_A_Y * p0.wheelbase / (v_kmh / 3.6) ** 2
        rec = drive(plant, f"linear-{v_kmh:.0f}", linear_commands(amplitude, rng), v_kmh,
                    LINEAR_MU, DT)
        if rec.diverged:
            raise InvalidInputError(f"identify: the plant diverged in the linear range at "
                                    f"{v_kmh:.0f} km/h ({rec.diverged}): cannot fit")
        linear.append(rec)
    C_f, C_r, preds = fit_stiffness(linear, p0)
    r2_r = r_squared([rec.r for rec in linear], [pr[1] for pr in preds])
    r2_v_y = r_squared([rec.v_y for rec in linear], [pr[0] for pr in preds])
    if not r2_r >= MIN_R2:
        raise InvalidInputError(f"identify: the fit did not converge (yaw-rate R^2 {r2_r:.2f} "
                                f"< {MIN_R2})")
    if min(r2_r, r2_v_y) < WARN_R2:
        log.warning("identify: the linear single-track model explains %s poorly (R^2 yaw rate "
                    "%.3f, lateral velocity %.3f): its stiffness is an effective one",
                    plant.name, r2_r, r2_v_y)
    tau = fit_lag(linear)
    step = drive(plant, "actuator", np.r_[np.zeros(50), np.full(200, ACTUATOR_COMMAND),
                                          np.zeros(100)], ACTUATOR_SPEED_KMH, 1.0, DT)
    angle, rate = fit_limits(step, tau.value, p0)
    est = {k: Estimate(float(getattr(p0, k)), math.nan, "plant")
           for k in ("m", "l_f", "l_r", "I_z")}
    est |= {"C_f": C_f, "C_r": C_r, "steer_tau": tau, "delta_max": angle,
            "delta_rate_max": rate}
    params = replace(p0, **{k: e.value for k, e in est.items()})
    gain_rec = drive(plant, "steady-gain", np.full(round(GAIN_HOLD / DT), GAIN_STEER),
                     GAIN_SPEED_KMH, GAIN_MU, DT)
    tail = slice(-round(0.5 / DT), None)
    gain_plant = float(np.mean(gain_rec.r[tail]) / np.mean(gain_rec.delta[tail]))
    gain_model = steady_gain_model(params, float(np.mean(gain_rec.v_x[tail])))
    ramps = tuple(drive(plant, f"ramp-{v:.0f}-{mu}", ramp_commands(params, v, mu), v, mu,
                        RAMP_DT, stop_past_peak=True) for v, mu in RAMP_RUNS)
    limits = tuple(sorted((rec.mu, float(np.max(np.abs(rec.a_y)))) for rec, (v, _)
                          in zip(ramps, RAMP_RUNS, strict=True) if v == RAMP_LIMIT_SPEED_KMH))
    return Identification(plant.name, seed, tuple(plant_params), params,
                          tuple(est.items()), r2_r, r2_v_y, gain_plant, gain_model, limits,
                          tuple(linear), preds, ramps, tuple(true_parameters(plant).items()))
