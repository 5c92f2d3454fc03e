"""Road friction that changes under the car, and what the controller knows of it.

A `FrictionProfile` changes the road's mu, along the arc length, from the scenario's mu to the
profile's: a `step` at a station, a `patch` of given length after which the road returns, or a
linear `ramp` over a length. The loop evaluates it at the CG's station once per control step
and hands that mu to the plant (all four wheels; at 100 km/h a 50-ms step moves the car 1.4 m,
so a change reaches the plant up to that late).

What the controller is told (`Observation.mu`, `Observation.mu_sigma`) is `MuKnowledge`:
- `oracle`: the true mu under the car (the paper's assumption);
- `stale`: the mu at the start, never updated;
- `estimated`: `MuEstimator`, a recursive Bayesian fit of the tire's peak from what the plant
  reports (lateral acceleration, yaw rate, actual steering angle, body slip): a posterior over
  a grid of mu values, each scored by how well a Magic Formula single-track model with that
  peak explains the measured axle forces, with a change-point prior so that it can follow a
  drop. It reports the posterior median and standard deviation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, cast

import numpy as np

from tubempc.errors import InvalidInputError, require
from tubempc.vehicle.params import GRAVITY, MU_MAX, VehicleParams, check_mu, check_positive

ProfileKind = Literal["step", "patch", "ramp"]
PROFILE_KINDS: tuple[ProfileKind, ...] = ("step", "patch", "ramp")
MuKnowledge = Literal["oracle", "stale", "estimated"]
MU_KNOWLEDGE: tuple[MuKnowledge, ...] = ("oracle", "stale", "estimated")
CONVERGED_MU = 0.05  # [-] the estimate has found the new mu once within this of it


@dataclass(frozen=True)
class FrictionProfile:
    """A change of the road's mu from the scenario's to `mu`, beginning at `station_m`."""

    kind: ProfileKind
    mu: float  # [-] after a step, inside a patch, at the end of a ramp
    station_m: float | None = None  # [m] arc length where the change begins; None: the
    # middle of the maneuver (halfway between the first and the last curved station)
    length_m: float = 0.0  # [m] of a patch or a ramp (0 for a step)

    def __post_init__(self) -> None:
        require(self.kind in PROFILE_KINDS, "mu-profile", f"kind must be one of "
                f"{', '.join(PROFILE_KINDS)}, got {self.kind!r}")
        check_mu(self.mu, "mu-profile")
        require(self.station_m is None or (isinstance(self.station_m, int | float)
                                           and math.isfinite(self.station_m)
                                           and self.station_m >= 0), "mu-profile",
                f"station must be a finite arc length >= 0 m, got {self.station_m!r}")
        if self.kind == "step":
            require(self.length_m == 0.0, "mu-profile", "a step has no length")
        else:
            require(isinstance(self.length_m, int | float) and math.isfinite(self.length_m)
                    and self.length_m > 0, "mu-profile",
                    f"a {self.kind} needs a length > 0 m, got {self.length_m!r}")

    def spec(self) -> str:
        """The `--mu-profile` string that gives this profile (`parse_mu_profile`)."""
        at = "mid" if self.station_m is None else f"{self.station_m:g}"
        length = f"+{self.length_m:g}" if self.kind != "step" else ""
        return f"{self.kind}:{self.mu:g}@{at}{length}"

    def mu_at(self, s: float, mu_start: float, station: float) -> float:
        """Road mu [-] at arc length `s` [m], the change beginning at `station` [m]."""
        if s < station:
            return mu_start
        if self.kind == "step":
            return self.mu
        if self.kind == "patch":
            return self.mu if s < station + self.length_m else mu_start
        share = min((s - station) / self.length_m, 1.0)
        return mu_start + share * (self.mu - mu_start)


def parse_mu_profile(spec: str) -> FrictionProfile | None:
    """`constant` (None), `step:MU[@S]`, `patch:MU[@S]+LEN` or `ramp:MU[@S]+LEN`; S is the
    station [m] or `mid` (the default), LEN the length [m]; e.g. `step:0.3`,
    `patch:0.3@120+40`."""
    require(isinstance(spec, str), "mu-profile", f"must be a string, got {spec!r}")
    text = spec.strip()
    if text == "constant":
        return None
    kind, sep, rest = text.partition(":")
    if not sep or kind not in PROFILE_KINDS:
        raise InvalidInputError(f"mu-profile: {spec!r} is not constant, step:MU[@S], "
                                f"patch:MU[@S]+LEN or ramp:MU[@S]+LEN")
    rest, _, length = rest.partition("+")
    mu, _, station = rest.partition("@")
    try:
        values = (float(mu), None if station in ("", "mid") else float(station),
                  float(length) if length else 0.0)
    except ValueError:
        raise InvalidInputError(f"mu-profile: {spec!r} has a number that does not parse") \
            from None
    return FrictionProfile(kind, *values)  # in PROFILE_KINDS (above)


def check_knowledge(knowledge: str) -> MuKnowledge:
    """Validate a `MuKnowledge` name."""
    require(knowledge in MU_KNOWLEDGE, "mu-knowledge",
            f"must be one of {', '.join(MU_KNOWLEDGE)}, got {knowledge!r}")
    return cast(MuKnowledge, knowledge)  # one of MU_KNOWLEDGE (required above)


@dataclass(frozen=True)
class EstimatorSettings:
    """The estimator's prior and noise model; fixed before any run (docs/method.md)."""

    mu_lo: float = 0.05  # [-] grid of the posterior, lo..hi in steps of `mu_step`
    mu_hi: float = MU_MAX
    mu_step: float = 0.01
    hazard: float = 0.005  # [1/step] prior probability that mu changes in a step (once per
    # 10 s of driving at 20 Hz); the new value is then uniform on the grid
    prior_sigma: float = 0.02  # [-] belief in the starting mu
    force_sigma: float = 0.05  # [-] model error of an axle force, share of the static load

    def __post_init__(self) -> None:
        for name in ("mu_lo", "mu_hi", "mu_step", "prior_sigma", "force_sigma"):
            check_positive(getattr(self, name), name)
        require(self.mu_lo < self.mu_hi, "mu_hi", "must exceed mu_lo")
        require(0.0 < self.hazard < 1.0, "hazard", f"must lie in (0, 1), got {self.hazard!r}")


class MuEstimator:
    """Posterior over mu on a grid (a point-mass filter), updated once per control step.

    Measured axle forces from the rigid-body balance of a single-track car with the plant's
    mass, yaw inertia and axle distances: F_f cos(delta) = (l_r m a_y + I_z r') / L,
    F_r = (l_f m a_y - I_z r') / L, r' by the difference of two reported yaw rates. Predicted
    forces at each grid mu: Magic Formula axle forces at the slip angles from (v_y, r, delta,
    v_x), peak mu F_z (static loads), slope the plant's cornering stiffness (`control.nmpc`'s
    model). In the tire's linear range every mu explains the forces and the posterior keeps
    its belief; near the peak the low-mu hypotheses that cannot produce the force (or the
    high-mu ones that would have produced more) lose.
    """

    def __init__(self, params: VehicleParams, mu_start: float, Ts: float,
                 settings: EstimatorSettings = EstimatorSettings()) -> None:
        from tubempc.control.nmpc import axle_lateral_force  # the controllers load with it

        check_mu(mu_start, "mu_start")
        self._axle_force = axle_lateral_force
        self.params, self.Ts, self.settings = params, check_positive(Ts, "Ts"), settings
        s = settings
        self.grid = np.arange(s.mu_lo, s.mu_hi + 0.5 * s.mu_step, s.mu_step)
        L = params.l_f + params.l_r
        self._Fz = (params.m * GRAVITY * params.l_r / L, params.m * GRAVITY * params.l_f / L)
        logp = -0.5 * ((self.grid - mu_start) / s.prior_sigma) ** 2
        self._p = np.exp(logp - logp.max())
        self._p /= self._p.sum()
        self._r_prev: float | None = None

    def update(self, v_x: float, v_y: float, r: float, delta: float, a_y: float
               ) -> tuple[float, float]:
        """Fold in one report (SI units); returns (posterior median, posterior std) [-]."""
        p, s, q = self.params, self.settings, self.grid
        r_dot = 0.0 if self._r_prev is None else (r - self._r_prev) / self.Ts
        self._r_prev = r
        prior = (1.0 - s.hazard) * self._p + s.hazard / len(q)
        L = p.l_f + p.l_r
        measured = ((p.l_r * p.m * a_y + p.I_z * r_dot) / L,  # F_f cos(delta), F_r [N]
                    (p.l_f * p.m * a_y - p.I_z * r_dot) / L)
        alpha = (math.atan((v_y + p.l_f * r) / v_x) - delta, math.atan((v_y - p.l_r * r) / v_x))
        cos_d = math.cos(delta)
        loglik = np.zeros_like(q)
        for F, a, K, Fz, scale in zip(measured, alpha, (-p.C_f, -p.C_r), self._Fz,
                                      (cos_d, 1.0), strict=True):
            predicted = scale * self._axle_force(np, a, K, q * Fz, p.mf_C_y, p.mf_E_y)
            loglik -= 0.5 * ((F - predicted) / (s.force_sigma * Fz)) ** 2
        if not np.isfinite(loglik).all():
            raise InvalidInputError(f"mu estimator: non-finite measurement (v_x={v_x!r}, "
                                    f"v_y={v_y!r}, r={r!r}, delta={delta!r}, a_y={a_y!r})")
        post = prior * np.exp(loglik - loglik.max())
        self._p = post / post.sum()
        return self.estimate()

    def estimate(self) -> tuple[float, float]:
        """Posterior median and standard deviation [-]."""
        q, p = self.grid, self._p
        median = float(q[min(int(np.searchsorted(np.cumsum(p), 0.5)), len(q) - 1)])
        mean = float(p @ q)
        return median, float(math.sqrt(max(float(p @ (q - mean) ** 2), 0.0)))


def change_delay(t: np.ndarray, mu_true: np.ndarray, mu_known: np.ndarray, mu_new: float
                 ) -> float:
    """Time [s] from the first step on the new mu until the known mu is first within
    CONVERGED_MU of it (NaN: the road never reaches it, or the controller never learns it)."""
    on_new = np.flatnonzero(np.abs(mu_true - mu_new) < 1e-9)
    if not on_new.size:
        return math.nan
    k0 = on_new[0]
    found = np.flatnonzero(np.abs(mu_known[k0:] - mu_new) <= CONVERGED_MU)
    return float(t[k0 + found[0]] - t[k0]) if found.size else math.nan
