"""Plant data over an operating envelope, and the one-step mismatch of the nominal model (Eq. 6).

An episode is one closed-loop run of the nonlinear plant with the Std MPC (or, for data
aggregation, another registered controller) plus a random piecewise-constant steering
excitation, on a tuning-style path (lane change, steady circle or S-bend) at a speed, friction
and share of the friction limit drawn from the envelope; a share of the episodes drive a road
whose friction changes on the way (a step, a patch or a ramp, `sim.friction`), the controller
told the true mu. The episodes of a seed are drawn up front, so the data do not depend on the
number of workers.
"""

from __future__ import annotations

import concurrent.futures
import hashlib
import json
import logging
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, cast

import numpy as np
from tqdm import tqdm

from tubempc.control import make_controller
from tubempc.control.bound import DisturbanceBound, bound_from_samples, utilisation
from tubempc.control.interface import Command, Controller, Observation, Preparable
from tubempc.errors import InvalidInputError, require
from tubempc.processes import worker_pool
from tubempc.sim.closed_loop import simulate
from tubempc.sim.friction import PROFILE_KINDS, FrictionProfile, ProfileKind
from tubempc.sim.plants import DEFAULT_PLANT, Plant, make_plant, plant_identity
from tubempc.sim.scenarios import (
    DROP_SCENARIOS,
    EVALUATION_SCENARIOS,
    MATCHED_SCENARIOS,
    OFF_CENTRE_SCENARIOS,
    SEVERITY_RANGE,
    PathKind,
    Scenario,
    get_scenario,
    max_lateral_acceleration,
)
from tubempc.vehicle.nominal import N_X, NominalSettings
from tubempc.vehicle.params import MU_MAX, VehicleParams
from tubempc.vehicle.speed_grid import SPEED_GRID, grid_speed

PATH_KINDS = ("dlc", "circle", "s-curve")
EXCLUSION_SPEED_KMH = 3.0  # a task this close to an evaluation speed ...
EXCLUSION_MU = 0.05  # ... and friction is redrawn, whatever its path: no episode drives an
# evaluation condition (the paper's two, matched or not, or the two off-centre ones)

log = logging.getLogger(__name__)


def _check_range(value: tuple[float, float], name: str, lo: float, hi: float) -> None:
    require(len(value) == 2 and all(math.isfinite(v) for v in value)
            and lo < value[0] <= value[1] <= hi, name,
            f"must be (low, high) with {lo} < low <= high <= {hi}, got {value!r}")


@dataclass(frozen=True)
class Envelope:
    """The operating envelope episodes are drawn from (uniformly in each range)."""

    speed_kmh: tuple[float, float] = (30.0, 120.0)  # [km/h] reference speed (cars drive slowly too)
    mu: tuple[float, float] = (0.2, 1.0)  # [-] road friction
    # [-] peak v^2 kappa / measured steady limit: up to 1.4, beyond what the car can hold, so
    # that the data and W_phys reach the states the controllers visit at the limit
    severity: tuple[float, float] = (0.4, 1.4)
    kinds: tuple[str, ...] = PATH_KINDS
    excitation_share: float = 0.2  # [-] largest excitation, as a share of the limit a_y
    excitation_hold_s: tuple[float, float] = (0.2, 1.0)  # [s] duration of one excitation level
    profile_share: float = 0.25  # [-] share of episodes on a road whose mu changes (a step,
    # patch or ramp to a mu drawn from `mu`, at 30-70 % of the path, over 1-2 s of driving)

    def __post_init__(self) -> None:
        _check_range(self.speed_kmh, "speed_kmh", 0.0, 300.0)
        _check_range(self.mu, "mu", 0.0, MU_MAX)
        lo, hi = SEVERITY_RANGE
        _check_range(self.severity, "severity", 0.0, hi)
        require(self.severity[0] >= lo, "severity", f"must start at >= {lo}")
        _check_range(self.excitation_hold_s, "excitation_hold_s", 0.0, 10.0)
        require(len(self.kinds) > 0 and set(self.kinds) <= set(PATH_KINDS), "kinds",
                f"must be a non-empty subset of {PATH_KINDS}, got {self.kinds!r}")
        require(math.isfinite(self.excitation_share) and 0 <= self.excitation_share <= 1,
                "excitation_share", f"must lie in [0, 1], got {self.excitation_share!r}")
        require(math.isfinite(self.profile_share) and 0 <= self.profile_share <= 1,
                "profile_share", f"must lie in [0, 1], got {self.profile_share!r}")

    def as_dict(self) -> dict[str, object]:
        """JSON-friendly provenance."""
        return {"speed_kmh": list(self.speed_kmh), "mu": list(self.mu),
                "severity": list(self.severity), "kinds": list(self.kinds),
                "excitation_share": self.excitation_share,
                "excitation_hold_s": list(self.excitation_hold_s),
                "profile_share": self.profile_share}


@dataclass(frozen=True)
class EpisodeSpec:
    """One episode: the task and the seed of its excitation."""

    index: int
    scenario: Scenario
    excitation_rad: float  # [rad] amplitude of this episode's steering excitation
    seed: int


def near_evaluation(speed_kmh: float, mu: float) -> bool:
    """Whether a task at this speed and friction, of any path kind, lies within
    EXCLUSION_SPEED_KMH and EXCLUSION_MU of an evaluation condition (redrawn): of a
    scenario's mu or, for a friction scenario, of the mu it changes to."""
    for sid in (*EVALUATION_SCENARIOS, *MATCHED_SCENARIOS, *OFF_CENTRE_SCENARIOS,
                *DROP_SCENARIOS):
        ev = get_scenario(sid)
        mus = (ev.mu,) if ev.friction is None else (ev.mu, ev.friction.mu)
        if abs(speed_kmh - ev.speed_kmh) < EXCLUSION_SPEED_KMH and any(
                abs(mu - m) < EXCLUSION_MU for m in mus):
            return True
    return False


def steady_lateral_gain(v_x: float, params: VehicleParams) -> float:
    """a_y / delta [m/s^2 per rad] of the linear single-track model in steady cornering,
    v^2 / (L + K_us v^2) with the understeer gradient K_us = m (l_r/|C_f| - l_f/|C_r|) / L."""
    L = params.wheelbase
    K_us = params.m * (params.l_r / -params.C_f - params.l_f / -params.C_r) / L
    return v_x**2 / (L + K_us * v_x**2)


def sample_episodes(envelope: Envelope, n_episodes: int, seed: int,
                    params: VehicleParams = VehicleParams()) -> tuple[EpisodeSpec, ...]:
    """`n_episodes` tasks drawn from `envelope` with `np.random.default_rng(seed)`; tasks near
    an evaluation scenario's speed and mu are redrawn. The excitation amplitude is a share of
    the limit lateral acceleration turned into steering by the steady gain. The friction
    profiles come from a second stream (`default_rng([seed, 2])`), so that the tasks of
    `profile_share` 0 are those of earlier versions; a profile whose new mu lies near an
    evaluation condition is redrawn."""
    require(isinstance(n_episodes, int) and n_episodes >= 1, "episodes",
            f"must be a positive integer, got {n_episodes!r}")
    rng, rng_profile = np.random.default_rng(seed), np.random.default_rng([seed, 2])
    specs: list[EpisodeSpec] = []
    while len(specs) < n_episodes:
        kind = str(envelope.kinds[rng.integers(len(envelope.kinds))])
        speed = float(rng.uniform(*envelope.speed_kmh))
        mu = float(rng.uniform(*envelope.mu))
        fraction = float(rng.uniform(*envelope.severity))
        share = float(rng.uniform(0.0, envelope.excitation_share))
        episode_seed = int(rng.integers(2**62))
        if near_evaluation(speed, mu):
            continue
        i = len(specs)
        task = Scenario(f"collect-{i:04d}", cast(PathKind, kind), round(speed, 3), round(mu, 4),
                        round(fraction, 4), True, "drawn from the collection envelope")
        if rng_profile.uniform() < envelope.profile_share:
            task = task.with_friction(_draw_profile(rng_profile, envelope, task))
        amplitude = (share * max_lateral_acceleration(task.mu_design)
                     / steady_lateral_gain(task.v_x, params))
        specs.append(EpisodeSpec(i, task, amplitude, episode_seed))
    return tuple(specs)


def _draw_profile(rng: np.random.Generator, envelope: Envelope, task: Scenario
                  ) -> FrictionProfile:
    """A change of friction for `task`: kind, new mu (not near an evaluation condition),
    station at 30-70 % of the path, length of a patch or ramp 1-2 s of driving."""
    kind = str(PROFILE_KINDS[rng.integers(len(PROFILE_KINDS))])
    while True:
        mu_new = round(float(rng.uniform(*envelope.mu)), 4)
        if not near_evaluation(task.speed_kmh, mu_new):
            break
    length = round(float(rng.uniform(1.0, 2.0)) * task.v_x, 2) if kind != "step" else 0.0
    change = FrictionProfile(cast(ProfileKind, kind), mu_new, None, length)
    station = round(float(rng.uniform(0.3, 0.7)) * task.with_friction(change).path().length, 2)
    return FrictionProfile(cast(ProfileKind, kind), mu_new, station, length)


class ExcitedController:
    """A controller plus a piecewise-constant random steering offset (persistent excitation,
    so that the steering in the data is not a function of the state)."""

    def __init__(self, inner: Controller, amplitude: float, hold_s: tuple[float, float],
                 seed: int) -> None:
        self.inner, self.amplitude, self.hold_s, self.seed = inner, amplitude, hold_s, seed
        self.name, self.horizon = inner.name, inner.horizon
        self.sample_time, self.preview_time = inner.sample_time, inner.preview_time
        self.reset()

    def prepare(self, v_lo: float, v_hi: float) -> None:
        """The inner controller's `prepare`, if it has one."""
        if isinstance(self.inner, Preparable):
            self.inner.prepare(v_lo, v_hi)

    def reset(self) -> None:
        """Restart the inner controller and the excitation sequence."""
        self.inner.reset()
        self._rng = np.random.default_rng(self.seed)
        self._level, self._left = 0.0, 0.0

    def step(self, obs: Observation) -> Command:
        """The inner command plus the current excitation level."""
        if self._left <= 0.0:
            self._level = float(self._rng.uniform(-self.amplitude, self.amplitude))
            self._left = float(self._rng.uniform(*self.hold_s))
        self._left -= self.sample_time
        cmd = self.inner.step(obs)
        return Command(cmd.steering + self._level, cmd.diagnostics)


@dataclass(frozen=True, eq=False)
class EpisodeData:
    """The 20-Hz record of one episode; arrays (T,) or (T, 4)."""

    spec: EpisodeSpec
    x: np.ndarray  # (T, 4) measured tracking state [e_y, e_phi, v_y, r]
    mu: np.ndarray  # (T,) [-] road friction under the car at the step's start
    u: np.ndarray  # (T,) [rad] commanded steering applied over the step
    delta: np.ndarray  # (T,) [rad] actual steering angle at the step's start
    v_x: np.ndarray  # (T,) [m/s]
    rho: np.ndarray  # (T,) [1/m] curvature at the preview point
    plan_x: np.ndarray  # (T, N_p+1, 4) the controller's nominal prediction at each step
    plan_u: np.ndarray  # (T, N_c) [rad] its planned inputs (without the excitation)
    lost_control: bool  # the car left the task; the record ends where it did


@dataclass(frozen=True)
class PlantSpec:
    """Which plant the episodes run on: a registry name (or module:factory) and its vehicle
    parameters (None: the plant's default); picklable, so it travels to the workers."""

    name: str = DEFAULT_PLANT
    params: VehicleParams | None = None

    def make(self) -> Plant:
        """A new plant."""
        return make_plant(self.name, self.params)


def run_episode(spec: EpisodeSpec, hold_s: tuple[float, float] = (0.2, 1.0),
                nominal: NominalSettings = NominalSettings(),
                params: VehicleParams = VehicleParams(), controller: str = "std",
                options: Mapping[str, object] | None = None,
                plant: PlantSpec = PlantSpec()) -> EpisodeData:
    """Simulate one episode on `plant` with `controller` (a registry name, its `options`; of
    `nominal`, `params`) plus excitation. The loop stops where the car leaves the task
    (`sim.closed_loop.LOSS_OF_CONTROL_E_Y`, `_E_PHI`) or the plant diverges; the record ends
    at the last step before."""
    inner = make_controller(controller, nominal=nominal, params=params, **(options or {}))
    excited = ExcitedController(inner, spec.excitation_rad, hold_s, spec.seed)
    result = simulate(excited, spec.scenario, plant=plant.make())
    log_, lost = result.log, bool(result.metrics.diverged)
    if lost:
        log.info("episode %d lost control at t = %.2f s (%s); record cut there", spec.index,
                 len(log_) * nominal.Ts, result.metrics.diverged_reason)
    return EpisodeData(spec, log_[["e_y", "e_phi", "v_y", "r"]].to_numpy(),
                       log_["mu"].to_numpy(), log_["delta_cmd"].to_numpy(),
                       log_["delta"].to_numpy(),
                       log_["v_x"].to_numpy(), log_["rho"].to_numpy(), result.plans,
                       result.input_plans, lost)


def run_episodes(specs: Sequence[EpisodeSpec], workers: int = 1, *,
                 hold_s: tuple[float, float] = (0.2, 1.0),
                 nominal: NominalSettings = NominalSettings(),
                 params: VehicleParams = VehicleParams(), controller: str = "std",
                 options: Mapping[str, object] | None = None, progress: bool = True,
                 plant: PlantSpec = PlantSpec(), journal: Path | None = None
                 ) -> list[EpisodeData]:
    """All episodes, in the order of `specs`, on `workers` processes (1: in this process;
    more than this machine's CPUs are capped to them, with a warning: the data are the same for
    any number), with `controller` and its `options` in the loop (`run_episode`). With a
    `journal` folder, each finished episode is kept there as it ends and a rerun of the same
    episodes (an interrupted one) takes those from it: the result is bit-identical."""
    require(isinstance(workers, int) and workers >= 1, "workers",
            f"must be a positive integer, got {workers!r}")
    cpus = os.cpu_count() or 1
    if workers > cpus:
        log.warning("workers = %d exceeds the %d CPUs of this machine: using %d", workers, cpus,
                    cpus)
        workers = cpus
    kept = (EpisodeJournal(journal, specs, (hold_s, nominal, params, controller,
                                            sorted((options or {}).items()), plant))
            if journal is not None else None)
    done: dict[int, EpisodeData] = kept.load() if kept is not None else {}
    todo = [spec for spec in specs if spec.index not in done]
    if done:
        log.info("resuming: %d of %d episodes kept in %s", len(done), len(specs), journal)

    def finished(data: EpisodeData) -> None:
        done[data.spec.index] = data
        if kept is not None:
            kept.add(data)
        bar.update()

    bar = tqdm(total=len(specs), initial=len(done), desc="episodes", unit="ep",
               disable=not progress)
    try:
        if workers == 1 or len(todo) <= 1:
            for spec in todo:
                finished(run_episode(spec, hold_s, nominal, params, controller, options, plant))
        else:
            with worker_pool(workers) as pool:  # Ctrl-C, SIGTERM: stopped at once
                futures = [pool.submit(run_episode, spec, hold_s, nominal, params, controller,
                                       options, plant) for spec in todo]
                for f in concurrent.futures.as_completed(futures):
                    finished(f.result())
    finally:
        bar.close()
    return [done[spec.index] for spec in specs]


class EpisodeJournal:
    """A folder of finished episodes (one .npz each, read without pickle) and a manifest with
    the hash of everything that defines them; episodes of another collection are refused."""

    def __init__(self, folder: Path, specs: Sequence[EpisodeSpec], settings: object) -> None:
        self.folder = folder
        self.specs = {spec.index: spec for spec in specs}
        self.key = hashlib.sha256(repr((tuple(specs), settings)).encode()).hexdigest()

    def load(self) -> dict[int, EpisodeData]:
        """The episodes kept so far by index (none if the folder is new)."""
        manifest = self.folder / "manifest.json"
        if not manifest.exists():
            self.folder.mkdir(parents=True, exist_ok=True)
            manifest.write_text(json.dumps({"key": self.key}), encoding="utf-8")
            return {}
        try:
            key = json.loads(manifest.read_text(encoding="utf-8"))["key"]
        except (OSError, ValueError, KeyError, TypeError):
            key = None
        if key != self.key:
            raise InvalidInputError(f"--out: {str(self.folder)!r} holds the episodes of another "
                                    "collection (other settings); remove it to start afresh")
        return dict(self._read(p) for p in sorted(self.folder.glob("episode-*.npz")))

    def add(self, data: EpisodeData) -> None:
        """Keep one finished episode (written atomically: a kill leaves no partial file)."""
        arrays = {f.name: getattr(data, f.name) for f in fields(EpisodeData)
                  if f.name not in ("spec", "lost_control")}
        target = self.folder / f"episode-{data.spec.index:07d}.npz"
        tmp = target.with_suffix(".part")
        with open(tmp, "wb") as fh:
            np.savez(fh, lost_control=np.bool_(data.lost_control), **arrays)
        os.replace(tmp, target)

    def _read(self, path: Path) -> tuple[int, EpisodeData]:
        index = int(path.stem.removeprefix("episode-"))
        try:
            with np.load(path, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
            lost = bool(arrays.pop("lost_control"))
            return index, EpisodeData(self.specs[index], lost_control=lost, **arrays)
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise InvalidInputError(f"--out: kept episode {str(path)!r} is unreadable "
                                    f"({type(exc).__name__}); remove it") from None


def discard_journal(folder: Path) -> None:
    """Delete an `EpisodeJournal` folder once the collection it served is saved."""
    if folder.is_dir():
        for p in folder.iterdir():
            p.unlink()
        folder.rmdir()


def one_step_mismatch(data: EpisodeData, nominal: NominalSettings, params: VehicleParams,
                      speed_grid: float = SPEED_GRID) -> np.ndarray:
    """w_k = x_{k+1} - A_d x_k - B_d u_k - E_d rho_k (Eq. 6), (T-1, 4), with the model at the
    measured speed v_x,k rounded to `speed_grid` [m/s] (the controllers' QP grid)."""
    n = len(data.x) - 1
    w = np.empty((max(n, 0), N_X))
    for k in range(n):
        m = nominal.model(grid_speed(float(data.v_x[k]), speed_grid), params)
        w[k] = (data.x[k + 1] - m.A_d @ data.x[k] - m.B_d[:, 0] * data.u[k]
                - m.E_d[:, 0] * data.rho[k])
    if not np.isfinite(w).all():
        raise InvalidInputError("episode data: non-finite mismatch (corrupt record)")
    return w


def measure_w_phys(envelope: Envelope = Envelope(), n_episodes: int = 64, seed: int = 0,
                   workers: int = 1, *, nominal: NominalSettings = NominalSettings(),
                   params: VehicleParams = VehicleParams(), progress: bool = True,
                   plant: PlantSpec = PlantSpec()) -> DisturbanceBound:
    """W_phys: every statistic of the raw one-step mismatch |w_k| (Eq. 6, no learning) over
    `n_episodes` episodes of `envelope` on `plant`, with its provenance and the boxes by the
    samples' utilisation |v_x r| / (mu g) at step k, and by it and mu
    (`control.bound.OperatingPointBins`)."""
    from tubempc._version import __version__

    specs = sample_episodes(envelope, n_episodes, seed, params)
    data = run_episodes(specs, workers, hold_s=envelope.excitation_hold_s, nominal=nominal,
                        params=params, progress=progress, plant=plant)
    w = np.vstack([one_step_mismatch(d, nominal, params) for d in data])
    u = np.concatenate([utilisation(d.v_x[:-1], d.x[:-1, 3], d.mu[:-1]) for d in data])
    mu = np.concatenate([d.mu[:-1] for d in data])
    provenance: dict[str, Any] = {
        "what": "componentwise statistics of |x_{k+1} - A_d x_k - B_d u_k - E_d rho_k| "
                "(u_k commanded), Std MPC plus steering excitation in the loop",
        "envelope": envelope.as_dict(), "episodes": n_episodes, "seed": seed,
        "lost_control_episodes": int(sum(d.lost_control for d in data)),
        "tubempc_version": __version__, "plant": plant_record(plant),
    }
    return bound_from_samples("W_phys", w, nominal, params, provenance,
                              provenance["plant"]["name"], u, mu)


def plant_record(plant: PlantSpec) -> dict[str, str]:
    """Provenance of the plant: name and the fingerprint of its vehicle parameters."""
    return plant_identity(plant.make())
