"""Metrics of an episode, keyed as CONTRACT.md: errors over the whole maneuver, step times,
and counts of violations, clipping, slack, fallbacks and infeasible QPs.

Typed: `StepRecord` is one control step of the loop, `EpisodeMetrics` (with its parts
`FrictionMetrics`, `PredictionMetrics`, `TubeMetrics`) an episode's metrics; `record()` gives
the flat CONTRACT JSON object and `EpisodeMetrics.from_record` reads one back."""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd

from tubempc.control.interface import Fallback
from tubempc.control.qp import QPStatus
from tubempc.vehicle.params import GRAVITY

if TYPE_CHECKING:
    from collections.abc import Sequence

    from tubempc.control import ConstraintSet
    from tubempc.control.tube import Tube
    from tubempc.sim.scenarios import Scenario

SLACK_TOL = 1e-6  # a step counts as using slack above this normalised violation


@dataclass(frozen=True)
class StepRecord:
    """One control step of the closed loop (a row of `SimResult.log`, columns in this order):
    the plant's state when the controller was asked, what it commanded and how."""

    t: float  # [s] since the start
    X: float  # [m] CG position, global frame
    Y: float  # [m]
    psi: float  # [rad] heading
    s_cg: float  # [m] station of the CG's projection on the path
    e_y: float  # [m] lateral error at the preview point (the paper's e_y)
    e_phi: float  # [rad] heading error at the preview point
    v_y: float  # [m/s] lateral speed
    r: float  # [rad/s] yaw rate
    e_y_cg: float  # [m] lateral error of the CG
    e_phi_cg: float  # [rad] heading error at the CG
    rho: float  # [1/m] path curvature at the preview point
    delta_cmd: float  # [rad] steering command sent
    delta: float  # [rad] road-wheel angle the plant reported (lags the commands)
    v_x: float  # [m/s] longitudinal speed
    mu: float  # [-] road friction under the car
    mu_known: float  # [-] friction as the controller was told it
    mu_sigma: float  # [-] standard deviation of `mu_known` (0: exact or assumed so)
    a_y: float  # [m/s^2] lateral acceleration the plant reported
    longitudinal_input: float  # [-] the plant's speed loop output in the step
    qp_status: int  # `control.qp.QPStatus`
    iterations: int  # solver iterations
    n_active: int  # active general constraint rows at the solution
    slack: float  # [-] largest normalised state-constraint slack
    fallback: int  # `control.interface.Fallback`
    tightening_floored: bool  # a tightened input bound was held at its floor
    propagated: bool  # the plan started from the propagated nominal state
    actuator_limited: bool  # the plant's actuator limited the applied steering
    step_time_ms: float  # [ms] the controller's whole step
    solve_time_ms: float  # [ms] the solver call alone


LOG_COLUMNS = tuple(f.name for f in fields(StepRecord))


def log_frame(steps: Sequence[StepRecord]) -> pd.DataFrame:
    """The steps as a table, one row per step, columns LOG_COLUMNS."""
    return pd.DataFrame({c: [getattr(st, c) for st in steps] for c in LOG_COLUMNS},
                        columns=list(LOG_COLUMNS))


def steps_of(log: pd.DataFrame) -> tuple[StepRecord, ...]:
    """The steps of a table with columns LOG_COLUMNS (`log_frame`'s inverse)."""
    columns = [log[c].tolist() for c in LOG_COLUMNS]
    return tuple(StepRecord(*row) for row in zip(*columns, strict=True))


@dataclass(frozen=True)
class FrictionMetrics:
    """The road's profile, what the controller knew, and how far and how long it was wrong."""

    mu_profile: str  # "constant" or the profile's spec (`sim.friction`)
    mu_design: float  # [-] the mu the path is sized to (the profile's lowest)
    mu_end: float  # [-] the road's mu after the profile's change
    mu_knowledge: str  # oracle, stale or estimated
    mu_known_rmse: float  # [-] RMSE of the known mu against the true one
    mu_known_max_error: float  # [-]
    mu_delay_s: float  # [s] until the known mu found the new one (NaN: no change or never)

    def record(self) -> dict[str, Any]:
        """The CONTRACT keys (the field names)."""
        return {f.name: getattr(self, f.name) for f in fields(self)}


@dataclass(frozen=True)
class PredictionMetrics:
    """RMSE of the plan's open-loop prediction at horizon step 1 and N_p against what the
    plant then did (`prediction_error`)."""

    e_y_i1_m: float  # [m]
    e_y_iN_m: float  # [m]
    e_phi_i1_rad: float  # [rad]
    e_phi_iN_rad: float  # [rad]
    v_y_i1_mps: float  # [m/s]
    v_y_iN_mps: float  # [m/s]
    r_i1_radps: float  # [rad/s]
    r_iN_radps: float  # [rad/s]

    def record(self) -> dict[str, Any]:
        """`pred_rmse_<state>_i1_<unit>` and `..._iN_<unit>`."""
        return {f"pred_rmse_{f.name}": getattr(self, f.name) for f in fields(self)}


@dataclass(frozen=True)
class TubeMetrics:
    """A tube controller's tube: containment (`tube_containment`), the share of each bound
    the global box's tube takes at the first and last horizon step at the reference speed,
    and the share each step's tube took, averaged over the steps (`applied_tightening`)."""

    held_steps: int  # steps at which a bound's tightening was held (`control.tube.cut_to_fit`)
    corridor: tuple[float, ...]  # [-] applied share of the corridor, i = 1..N_p
    yaw_rate: tuple[float, ...]  # [-] ... of the yaw-rate bound, i = 1..N_p
    steering: tuple[float, ...]  # [-] ... of delta_max, j = 0..N_c-1
    rate: tuple[float, ...]  # [-] ... of the increment bound, j = 0..N_c-1
    containment: float  # [-] share of planned steps whose errors stay in X~_i for every i
    containment_i1: float  # [-] ... at i = 1
    containment_iN: float  # [-] ... at i = N_p
    corridor_i1_frac: float  # [-] global box's margin over the corridor at i = 1
    corridor_iN_frac: float  # [-] ... at i = N_p
    yaw_rate_i1_frac: float  # [-] ... over the yaw-rate bound
    yaw_rate_iN_frac: float  # [-]
    steering_i1_frac: float  # [-] ... over delta_max, j = 1
    steering_iN_frac: float  # [-] ... j = N_c - 1
    rate_i1_frac: float  # [-] ... over the increment bound
    rate_iN_frac: float  # [-]

    def record(self) -> dict[str, Any]:
        """`tube_held_steps`, `tightening_<bound>_i{i}_frac` / `_j{j}_frac`,
        `tube_containment*` and `<bound>_tightening_i1_frac` / `_iN_frac`."""
        out: dict[str, Any] = {"tube_held_steps": self.held_steps}
        for bound, first, index in (("corridor", 1, "i"), ("yaw_rate", 1, "i"),
                                    ("steering", 0, "j"), ("rate", 0, "j")):
            out.update({f"tightening_{bound}_{index}{n + first}_frac": v
                        for n, v in enumerate(getattr(self, bound))})
        out.update(tube_containment=self.containment, tube_containment_i1=self.containment_i1,
                   tube_containment_iN=self.containment_iN)
        for bound in ("corridor", "yaw_rate", "steering", "rate"):
            for end in ("i1", "iN"):
                out[f"{bound}_tightening_{end}_frac"] = getattr(self, f"{bound}_{end}_frac")
        return out

    @classmethod
    def from_record(cls, record: Mapping[str, Any]) -> TubeMetrics | None:
        """The tube metrics in a flat record; None if it has none."""
        if "tube_containment" not in record:
            return None
        per_step: dict[str, list[tuple[int, float]]] = {}
        for key, value in record.items():
            m = _PER_STEP.fullmatch(key)
            if m:
                per_step.setdefault(m[1], []).append((int(m[2]), float(value)))
        def shares(bound: str) -> tuple[float, ...]:
            return tuple(v for _, v in sorted(per_step.get(bound, [])))

        def end(bound: str, step: str) -> float:
            return float(record[f"{bound}_tightening_{step}_frac"])

        return cls(int(record["tube_held_steps"]), shares("corridor"), shares("yaw_rate"),
                   shares("steering"), shares("rate"), float(record["tube_containment"]),
                   float(record["tube_containment_i1"]), float(record["tube_containment_iN"]),
                   end("corridor", "i1"), end("corridor", "iN"), end("yaw_rate", "i1"),
                   end("yaw_rate", "iN"), end("steering", "i1"), end("steering", "iN"),
                   end("rate", "i1"), end("rate", "iN"))


_PER_STEP = re.compile(r"tightening_(corridor|yaw_rate|steering|rate)_[ij](\d+)_frac")


@dataclass(frozen=True)
class EpisodeMetrics:
    """An episode's metrics (CONTRACT.md); errors over the steps it ran. `record()` is the
    flat JSON object of `simulate --json` and `results.json`."""

    controller: str
    scenario: str  # scenario id
    plant: str  # plant name (`sim.plants`)
    speed_kmh: float  # [km/h] reference speed
    mu: float  # [-] the scenario's friction at the start
    severity: float  # [-] share of the steady limit the path asks for (NaN: not set)
    diverged: bool  # the run stopped early ...
    diverged_reason: str  # ... and why ("" when it ran to the end)
    rmse_e_y_m: float  # [m] lateral error at the preview point (the paper's e_y)
    max_e_y_m: float  # [m]
    rmse_e_y_cg_m: float  # [m] lateral error of the CG
    max_e_y_cg_m: float  # [m]
    rmse_e_phi_rad: float  # [rad] heading error at the preview point
    max_e_phi_rad: float  # [rad]
    step_time_mean_ms: float  # [ms] the controller's step
    step_time_p50_ms: float  # [ms]
    step_time_p99_ms: float  # [ms]
    violation_steps: int  # actual state outside the untightened constraint set
    clipped_steps: int  # applied steering limited by the actuator
    slack_steps: int  # the plan used slack (above SLACK_TOL)
    fallback_steps: int  # the command did not come from the step's own solution
    infeasible_steps: int  # the QP was not solved
    feasibility_rate: float  # [-] share of steps solved without slack
    max_slack: float  # [-] largest normalised slack
    floored_steps: int  # a tightened input bound was held at its floor
    propagated_steps: int  # planned from the propagated nominal state
    steps: int  # control steps run
    steering_rate_rms_rad_s: float  # [rad/s] RMS of the commanded steering rate
    max_abs_a_y_m_s2: float  # [m/s^2]
    peak_a_y_over_mu_g: float  # [-] peak |a_y| over the road's mu g
    corridor_m: float  # [m] the corridor violations are counted against
    friction: FrictionMetrics | None = None  # (every closed loop has them)
    prediction: PredictionMetrics | None = None  # a controller that plans with a model
    tube: TubeMetrics | None = None  # a tube controller

    def record(self) -> dict[str, Any]:
        """The flat CONTRACT object: the fields, then those of the parts present."""
        out = {f.name: getattr(self, f.name) for f in fields(self)
               if f.name not in _PARTS}
        for part in (self.friction, self.prediction, self.tube):
            if part is not None:
                out.update(part.record())
        return out

    @classmethod
    def from_record(cls, record: Mapping[str, Any]) -> EpisodeMetrics:
        """Metrics read back from a flat record (`record()`, a file)."""
        names = [f.name for f in fields(cls) if f.name not in _PARTS]
        missing = [n for n in names if n not in record]
        if missing:
            raise ValueError(f"metrics record: no {missing[0]!r}")
        friction = (FrictionMetrics(**{f.name: record[f.name] for f in fields(FrictionMetrics)})
                    if "mu_profile" in record else None)
        prediction = (PredictionMetrics(**{f.name: float(record[f"pred_rmse_{f.name}"])
                                           for f in fields(PredictionMetrics)})
                      if "pred_rmse_e_y_i1_m" in record else None)
        return cls(**{n: record[n] for n in names}, friction=friction, prediction=prediction,
                   tube=TubeMetrics.from_record(record))


_PARTS = frozenset(("friction", "prediction", "tube"))


def _rmse(a: pd.Series) -> float:
    return float(np.sqrt(np.mean(np.square(a.to_numpy()))))


def episode_metrics(log: pd.DataFrame, *, controller: str, scenario: str, speed_kmh: float,
                    mu: float, corridor: float, yaw_rate_factor: float, plant: str = "two-track",
                    severity: float = float("nan"), diverged: str = "") -> EpisodeMetrics:
    """The CONTRACT metrics of a log (columns LOG_COLUMNS), without the parts.

    A violation is a step whose actual state leaves the untightened constraint set
    |e_y| <= corridor, |r| <= yaw_rate_factor mu g / v_x at the road's mu of the step (the log's
    `mu`; `mu` is the scenario's at the start). `diverged` is why the run stopped early (""
    when it ran to the end); the errors are over the steps it ran.
    """
    road_mu = log["mu"]
    yaw_bound = yaw_rate_factor * road_mu * GRAVITY / log["v_x"]
    violation = (log["e_y"].abs() > corridor) | (log["r"].abs() > yaw_bound)
    step_ms = log["step_time_ms"].to_numpy()
    dt = float(log["t"].iloc[1] - log["t"].iloc[0]) if len(log) > 1 else float("nan")
    rate = np.diff(log["delta_cmd"].to_numpy()) / dt
    return EpisodeMetrics(
        controller=controller,
        scenario=scenario,
        plant=plant,
        speed_kmh=float(speed_kmh),
        mu=float(mu),
        severity=float(severity),
        diverged=bool(diverged),
        diverged_reason=diverged,
        rmse_e_y_m=_rmse(log["e_y"]),
        max_e_y_m=float(log["e_y"].abs().max()),
        rmse_e_y_cg_m=_rmse(log["e_y_cg"]),
        max_e_y_cg_m=float(log["e_y_cg"].abs().max()),
        rmse_e_phi_rad=_rmse(log["e_phi"]),
        max_e_phi_rad=float(log["e_phi"].abs().max()),
        step_time_mean_ms=float(np.mean(step_ms)),
        step_time_p50_ms=float(np.percentile(step_ms, 50)),
        step_time_p99_ms=float(np.percentile(step_ms, 99)),
        violation_steps=int(violation.sum()),
        clipped_steps=int(log["actuator_limited"].sum()),
        slack_steps=int((log["slack"] > SLACK_TOL).sum()),
        fallback_steps=int((log["fallback"] != Fallback.NONE).sum()),
        infeasible_steps=int((log["qp_status"] != QPStatus.SOLVED).sum()),
        feasibility_rate=float(((log["qp_status"] == QPStatus.SOLVED)
                                & (log["slack"] <= SLACK_TOL)).mean()),
        max_slack=float(log["slack"].max()),
        floored_steps=int(log["tightening_floored"].sum()),
        propagated_steps=int(log["propagated"].sum()),
        steps=len(log),
        steering_rate_rms_rad_s=float(np.sqrt(np.mean(rate**2))) if rate.size else 0.0,
        max_abs_a_y_m_s2=float(log["a_y"].abs().max()),
        peak_a_y_over_mu_g=float((log["a_y"].abs() / (road_mu * GRAVITY)).max()),
        corridor_m=float(corridor),
    )


def compute_metrics(log: pd.DataFrame, controller: str, scenario: Scenario, plant: str,
                    constraints: ConstraintSet, diverged: str) -> EpisodeMetrics:
    """`episode_metrics` of a run of `controller` on `scenario` and `plant`, violations counted
    against the evaluation's `constraints`."""
    return episode_metrics(log, controller=controller, scenario=scenario.id,
                           speed_kmh=scenario.speed_kmh, mu=scenario.mu,
                           corridor=constraints.corridor,
                           yaw_rate_factor=constraints.yaw_rate_factor, plant=plant,
                           severity=scenario.severity, diverged=diverged)


def tube_containment(x: np.ndarray, plans: np.ndarray, tubes: Sequence[Tube],
                     planned: np.ndarray) -> tuple[float, np.ndarray]:
    """Whether the realised error x_{k+i} - x_bar_{k+i|k} lies in the predicted X~_i.

    x (T, 4) measured states, plans (T, N_p+1, 4) the nominal predictions, tubes (T,) the tube
    used at each step, planned (T,) bool: the step solved its own QP (x_bar_k = x_k; fallback
    steps are skipped). Returns the share of planned steps whose errors lie inside at every
    checkable i = 1..N_p, and the share per i (N_p,). Exact membership (`Zonotope.contains`,
    scaled by 1 + 1e-9) after a quick reject outside the interval hull.
    """
    T, N = len(x), plans.shape[1] - 1
    inside_all = np.ones(T, dtype=bool)
    counted = np.zeros(T, dtype=bool)
    hits, totals = np.zeros(N), np.zeros(N)
    for k in np.flatnonzero(planned):
        for i in range(1, min(N, T - 1 - k) + 1):
            e = x[k + i] - plans[k, i]
            if not np.isfinite(e).all():
                continue
            if (np.abs(e) > tubes[int(k)].half_width[i] + 1e-12).any():  # outside the interval hull
                ok = False
            else:
                ok = bool(tubes[int(k)].sets[i].contains(e[None])[0])
            counted[k] = True
            inside_all[k] &= ok
            hits[i - 1] += ok
            totals[i - 1] += 1
    share = float(inside_all[counted].mean()) if counted.any() else float("nan")
    with np.errstate(invalid="ignore"):
        return share, hits / totals


def tube_metrics(log: pd.DataFrame, plans: np.ndarray, tubes: Sequence[Tube], reference: Tube,
                 constraints: ConstraintSet, mu: float, v_x: float, delta_max: float,
                 du_max: float) -> TubeMetrics:
    """Containment (`tube_containment`) and the share of each bound the tube takes at the first
    and the last horizon step (states i = 1 and N_p; inputs and increments j = 1 and N_c - 1),
    at the reference speed `v_x` [m/s] and friction `mu`; delta_max, du_max [rad] untightened."""
    x = log[["e_y", "e_phi", "v_y", "r"]].to_numpy()
    share, per_step = tube_containment(x, plans, tubes,
                                       (log["fallback"] == Fallback.NONE).to_numpy())
    yaw = constraints.yaw_rate_bound(mu, v_x)
    m = reference.state_margin  # (N_p, 2): e_y and r at i = 1..N_p
    j1 = min(1, len(reference.input_margin) - 1)
    held, corridor, yaw_rate, steering, rate = applied_tightening(log, tubes, constraints,
                                                                  delta_max, du_max)
    return TubeMetrics(
        held, corridor, yaw_rate, steering, rate,
        containment=share,
        containment_i1=float(per_step[0]),
        containment_iN=float(per_step[-1]),
        corridor_i1_frac=float(m[0, 0] / constraints.corridor),
        corridor_iN_frac=float(m[-1, 0] / constraints.corridor),
        yaw_rate_i1_frac=float(m[0, 1] / yaw),
        yaw_rate_iN_frac=float(m[-1, 1] / yaw),
        steering_i1_frac=float(reference.input_margin[j1] / delta_max),
        steering_iN_frac=float(reference.input_margin[-1] / delta_max),
        rate_i1_frac=float(reference.rate_margin[j1] / du_max),
        rate_iN_frac=float(reference.rate_margin[-1] / du_max),
    )


PREDICTED_STATES = (("e_y", "m"), ("e_phi", "rad"), ("v_y", "mps"), ("r", "radps"))  # x


def prediction_error(x: np.ndarray, plans: np.ndarray) -> np.ndarray:
    """Open-loop error of each step's plan against what the plant then did: RMSE over the
    steps k of plans[k, i] - x[k + i], per horizon step i = 1..N_p (rows) and state (columns),
    (N_p, 4) in the units of x. `x` (T, 4) the measured tracking states, `plans`
    (T, N_p+1, 4) the predictions (NaN rows: a step without a plan, not counted); a row is
    NaN where no step has both."""
    T, n_1, _ = plans.shape
    out = np.full((n_1 - 1, x.shape[1]), np.nan)
    for i in range(1, min(n_1, T)):
        err = plans[:T - i, i] - x[i:]
        ok = np.isfinite(err).all(axis=1)
        if ok.any():
            out[i - 1] = np.sqrt(np.mean(err[ok] ** 2, axis=0))
    return out


def prediction_metrics(curve: np.ndarray) -> PredictionMetrics | None:
    """The first and last rows (N: the plan's horizon) of a `prediction_error` curve; None if
    no step planned (a controller without a model)."""
    if not np.isfinite(curve).any():
        return None
    values: dict[str, float] = {}
    for j, (name, unit) in enumerate(PREDICTED_STATES):
        values[f"{name}_i1_{unit}"] = float(curve[0, j])
        values[f"{name}_iN_{unit}"] = float(curve[-1, j])
    return PredictionMetrics(**values)


def applied_tightening(log: pd.DataFrame, tubes: Sequence[Tube], constraints: ConstraintSet,
                       delta_max: float, du_max: float
                       ) -> tuple[int, tuple[float, ...], tuple[float, ...], tuple[float, ...],
                                  tuple[float, ...]]:
    """The steps at which a bound's tightening was held (`control.tube.cut_to_fit`), and the
    share of each bound the tube of each step took, per horizon step and averaged over the
    steps: of the corridor and of the yaw-rate bound (states, i = 1..N_p; the yaw-rate bound at
    the step's known mu and speed), of the steering and increment bounds (inputs, j =
    0..N_c-1; delta_max, du_max [rad] untightened)."""
    yaw = (constraints.yaw_rate_factor * np.maximum(log["mu_known"].to_numpy(), 0.05)
           * GRAVITY / log["v_x"].to_numpy())  # (T,) [rad/s] at mu as `MPCConfig.bounded_mu`
    state = np.stack([t.state_margin for t in tubes])  # (T, N_p, 2): e_y, r
    corridor = (state[:, :, 0] / constraints.corridor).mean(axis=0)
    yaw_rate = (state[:, :, 1] / yaw[:, None]).mean(axis=0)
    steering = np.stack([t.input_margin for t in tubes]).mean(axis=0) / delta_max
    rate = np.stack([t.rate_margin for t in tubes]).mean(axis=0) / du_max
    limits = (state.shape[1],) * 2 + (steering.size,) * 2  # "none held" of e_y, r, u, du
    held = sum(any(h < n for h, n in zip(t.held_from, limits, strict=True))
               for t in tubes if t.held_from)
    return (int(held), _floats(corridor), _floats(yaw_rate), _floats(steering),
            _floats(rate))


def _floats(values: np.ndarray) -> tuple[float, ...]:
    return tuple(float(v) for v in values)
