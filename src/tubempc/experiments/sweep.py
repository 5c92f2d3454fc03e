"""`tubempc sweep`: closed loops over controllers x plants x conditions x seeds, on a local
process pool or on Ray, into a store that survives being killed.

A grid file (TOML) lists controllers (registered names, presets or module:factory, optionally
with options and a label), plants (optionally with vehicle-parameter overrides), base scenarios
and, optionally, speeds, frictions and severities that override them, and seeds; the cases are
their cartesian product plus any explicit `[[case]]` tables. A string option may contain
"{seed}" (e.g. one trained model per seed); otherwise the loop is deterministic and seeds
replicate. Each case is one closed loop whose key (`case_id`) hashes everything that defines
it: its fields, the content of the files its options name, and the code fingerprint.

The store is DIR/cases.jsonl: one JSON line per finished case, appended and fsynced by the
one process that writes it, so a kill at any moment loses at most the cases in flight and a
half-written last line (which the next run drops). A rerun skips the finished cases. Tables
(`results.parquet`, `results.csv`), `summary.md` and `figures/*.png` are written from the store
at the end, and again by `tubempc sweep --report DIR`.
"""

from __future__ import annotations

import concurrent.futures
import hashlib
import itertools
import json
import logging
import math
import os
import sys
import tempfile
import warnings
from collections import OrderedDict
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any, BinaryIO, cast

import numpy as np
import pandas as pd
from matplotlib.figure import Figure
from tqdm import tqdm

from tubempc.control import ConstraintSet, LQRWeights, MPCWeights, make_controller
from tubempc.errors import InvalidInputError, require
from tubempc.experiments.artifacts import png_writer, read_toml, write_all_atomic
from tubempc.experiments.calibrate import controller_options as car_options
from tubempc.experiments.stages import code_fingerprint
from tubempc.processes import configured_threads, kept_pool, thread_environment
from tubempc.sim.closed_loop import simulate
from tubempc.sim.friction import MuKnowledge, check_knowledge, parse_mu_profile
from tubempc.sim.plants import make_plant
from tubempc.sim.scenarios import SEVERITY_RANGE, get_scenario
from tubempc.vehicle.calibration import TABLE1, resolve_car
from tubempc.vehicle.nominal import NominalSettings
from tubempc.vehicle.params import VehicleParams

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

    from tubempc.control.interface import Controller
    from tubempc.sim.scenarios import Scenario

log = logging.getLogger(__name__)

STORE = "cases.jsonl"
GRID_IDS = "grid.json"  # the case ids of the last grid run in a folder: what outputs show
FILE_OPTIONS = ("model_file", "w_phys_file")  # options naming a file: keyed by its content
# Options that are frozen dataclasses: a grid gives them as tables of their fields
# (e.g. `lqr = {Q = [1, 1, 0.01, 0.01], R = 10}`), built when the case runs.
STRUCTURED_OPTIONS: dict[str, type[DataclassInstance]] = {
    "lqr": LQRWeights, "weights": MPCWeights, "nominal": NominalSettings,
    "constraints": ConstraintSet, "params": VehicleParams}
TIMING_KEYS = ("step_time_mean_ms", "step_time_p50_ms", "step_time_p99_ms")
GRID_KEYS = {"controllers", "plants", "scenarios", "speed_kmh", "mu", "severity", "seeds",
             "duration_s", "case", "mu_profile", "mu_knowledge", "vehicle"}
CONTROLLER_CACHE = 16  # controllers kept per worker (their QPs and tubes are reused)
MIN_DURATION = 1.0  # [s] shortest closed loop a case may ask for
MAX_RANGE_POINTS = 10_000  # values a {start, stop, step} range may expand to
MAX_CASES = 20_000  # cases a grid may hold (the product of its axes), unless unbounded


@dataclass(frozen=True)
class Case:
    """One closed loop of a sweep (picklable); None fields take the scenario's value."""

    controller: str  # label (the registered name unless the grid gives one)
    controller_name: str
    controller_options: str  # JSON object, "{seed}" already filled in
    plant: str  # label
    plant_name: str
    plant_params: str  # JSON object of VehicleParams overrides
    scenario: str
    speed_kmh: float | None
    mu: float | None
    severity: float | None
    seed: int
    duration_s: float | None  # None: the scenario's
    mu_profile: str | None = None  # `--mu-profile` spec; None: the scenario's profile
    mu_knowledge: MuKnowledge = "oracle"  # what the controller is told of mu (`sim.friction`)
    vehicle: str = TABLE1  # the car the controller predicts with: table1 or a calibration file

    def key(self, code: str) -> str:
        """case_id: SHA-256 of the fields, the content of the files its options name and of
        the packaged defaults (W_phys, model), and the code."""
        options = json.loads(self.controller_options)
        files = {k: _file_sha(options[k]) for k in FILE_OPTIONS if k in options}
        if self.vehicle != TABLE1:
            files["vehicle"] = _file_sha(self.vehicle)
        doc = json.dumps([asdict(self), files, _packaged_data(), code], sort_keys=True)
        return hashlib.sha256(doc.encode()).hexdigest()[:20]


def _packaged_data() -> dict[str, str]:
    """SHA-256 of the package's data files (the defaults a controller without a file option
    loads)."""
    root = Path(str(resources.files("tubempc") / "data"))
    return {p.name: _file_sha(str(p)) for p in sorted(root.iterdir()) if p.is_file()}


def _file_sha(path: str) -> str:
    try:
        return hashlib.sha256(Path(path).read_bytes()).hexdigest()
    except OSError as exc:
        raise InvalidInputError(f"grid: cannot read {path!r} ({exc.strerror})") from None


# --- the grid file ---------------------------------------------------------------------------

def _entries(value: object, name: str) -> list[dict[str, Any]]:
    """A list of strings or tables {name, label?, options?/params?} as tables."""
    require(isinstance(value, list) and len(value) > 0, name,
            f"must be a non-empty list, got {value!r}")
    assert isinstance(value, list)  # required just above
    out = []
    for v in value:
        entry = {"name": v} if isinstance(v, str) else v
        require(isinstance(entry, dict) and isinstance(entry.get("name"), str), name,
                f"entries must be names or tables with a 'name', got {v!r}")
        out.append(dict(entry))
    return out


def _numbers(value: object, name: str, integer: bool = False) -> list[Any]:
    """A list of numbers, or a range table {start, stop, step} (stop included)."""
    if isinstance(value, dict):
        require(set(value) == {"start", "stop", "step"}, name,
                "a range needs exactly start, stop and step")
        start, stop, step = (value[k] for k in ("start", "stop", "step"))
        require(all(isinstance(v, int | float) and not isinstance(v, bool)
                    for v in (start, stop, step)) and step > 0 and stop >= start, name,
                f"range must be numbers with step > 0 and stop >= start, got {value!r}")
        points = (stop - start) / step + 1
        require(math.isfinite(points) and points <= MAX_RANGE_POINTS, name,
                f"a range of at most {MAX_RANGE_POINTS} values, got {value!r}")
        n = int(round((stop - start) / step)) + 1
        value = [round(start + i * step, 10) for i in range(n)]
    require(isinstance(value, list) and len(value) > 0, name,
            f"must be a non-empty list or a range table, got {value!r}")
    assert isinstance(value, list)  # required just above
    kind = int if integer else int | float
    for v in value:
        require(isinstance(v, kind) and not isinstance(v, bool), name,
                f"must hold {'integers' if integer else 'numbers'}, got {v!r}")
    return list(value)


def cases_from_grid(doc: Mapping[str, Any], source: str = "grid", unbounded: bool = False
                    ) -> list[Case]:
    """The cases of a parsed grid document; every key and value is checked by name, and the
    number of cases (the product of the axes) by `MAX_CASES` before any is built, unless
    `unbounded`."""
    unknown = sorted(set(doc) - GRID_KEYS)
    if unknown:
        raise InvalidInputError(f"{source}: unknown key {unknown[0]!r}; known: "
                                f"{', '.join(sorted(GRID_KEYS))}")
    try:
        return _cases(doc, unbounded)
    except InvalidInputError as exc:
        raise InvalidInputError(f"{source}: {exc}") from None


def _cases(doc: Mapping[str, Any], unbounded: bool) -> list[Case]:
    controllers, vehicles = {}, {}
    default_vehicle = doc.get("vehicle", TABLE1)  # a controller entry's `vehicle` overrides it
    for e in _entries(doc.get("controllers"), "controllers"):
        extra = sorted(set(e) - {"name", "label", "options", "vehicle"})
        require(not extra, "controllers", f"unknown key {extra[0]!r}" if extra else "")
        require(isinstance(e.get("options", {}), dict), "controllers", "options must be a table")
        label = str(e.get("label", e["name"]))
        require(label not in controllers, "controllers", f"{label!r} twice: give the entries "
                "different labels")
        controllers[label] = (e["name"], e.get("options", {}))
        vehicles[label] = e.get("vehicle", default_vehicle)
        require(isinstance(vehicles[label], str), "vehicle",
                f"must be table1 or a calibration file, got {vehicles[label]!r}")
        resolve_car(vehicles[label])  # a bad file is refused now, by name
    plants = {}
    for e in _entries(doc.get("plants", ["two-track"]), "plants"):
        extra = sorted(set(e) - {"name", "label", "params"})
        require(not extra, "plants", f"unknown key {extra[0]!r}" if extra else "")
        params = e.get("params", {})
        require(isinstance(params, dict), "plants", "params must be a table")
        VehicleParams().with_overrides(params)  # refuse a bad name or value now
        label = str(e.get("label", e["name"]))
        require(label not in plants, "plants", f"{label!r} twice: give the entries different "
                "labels")
        plants[label] = (e["name"], params)
    scenarios = doc.get("scenarios")
    require(isinstance(scenarios, list) and len(scenarios) > 0
            and all(isinstance(s, str) for s in scenarios), "scenarios",
            f"must be a non-empty list of scenario ids, got {scenarios!r}")
    assert isinstance(scenarios, list)  # required just above
    for sid in scenarios:
        get_scenario(sid)
    axes = {k: _numbers(doc[k], k) if k in doc else [None]
            for k in ("speed_kmh", "mu", "severity")}
    seeds = _numbers(doc.get("seeds", [0]), "seeds", integer=True)
    profiles = _strings(doc.get("mu_profile", [None]), "mu_profile")
    knowledge = _strings(doc.get("mu_knowledge", ["oracle"]), "mu_knowledge")
    duration = doc.get("duration_s")
    require(duration is None or (isinstance(duration, int | float)
                                 and not isinstance(duration, bool) and duration >= MIN_DURATION),
            "duration_s", f"must be a number >= {MIN_DURATION} s, got {duration!r}")
    count = math.prod(map(len, (controllers, plants, scenarios, *axes.values(), seeds,
                                profiles, knowledge)))
    require(unbounded or count <= MAX_CASES, "grid",
            f"{count} cases exceed the bound of {MAX_CASES}; split the grid or pass "
            "--unbounded to go past it")
    combos = [dict(controller=c, plant=p, scenario=s, speed_kmh=v, mu=m, severity=f, seed=n,
                   mu_profile=fp, mu_knowledge=kn)
              for c, p, s, v, m, f, n, fp, kn in itertools.product(
                  controllers, plants, scenarios, axes["speed_kmh"], axes["mu"],
                  axes["severity"], seeds, profiles, knowledge)]
    require(isinstance(doc.get("case", []), list), "case",
            f"must be an array of tables ([[case]]), got {doc.get('case')!r}")
    for extra in doc.get("case", []):
        require(isinstance(extra, dict), "case", f"must be tables, got {extra!r}")
        known = {"controller", "plant", "scenario", "speed_kmh", "mu", "severity", "seed",
                 "mu_profile", "mu_knowledge"}
        bad = sorted(set(extra) - known)
        require(not bad, "case", f"unknown key {bad[0]!r}" if bad else "")
        require("controller" in extra and "scenario" in extra, "case",
                f"needs a controller and a scenario, got {extra!r}")
        require(isinstance(extra.get("seed", 0), int) and not isinstance(extra.get("seed"), bool),
                "case", f"seed must be an integer, got {extra.get('seed')!r}")
        for axis in ("speed_kmh", "mu", "severity"):
            v = extra.get(axis)
            require(v is None or (isinstance(v, int | float) and not isinstance(v, bool)),
                    "case", f"{axis} must be a number, got {v!r}")
        for axis in ("mu_profile", "mu_knowledge"):
            require(extra.get(axis) is None or isinstance(extra[axis], str), "case",
                    f"{axis} must be a string, got {extra.get(axis)!r}")
        combos.append({"plant": next(iter(plants)), "speed_kmh": None, "mu": None,
                       "severity": None, "seed": seeds[0], "mu_profile": None,
                       "mu_knowledge": "oracle", **extra})
    out = []
    for c in combos:
        require(c["controller"] in controllers, "case", f"unknown controller {c['controller']!r}")
        require(c["plant"] in plants, "case", f"unknown plant {c['plant']!r}")
        name, options = controllers[c["controller"]]
        filled = {k: v.replace("{seed}", str(c["seed"])) if isinstance(v, str) else v
                  for k, v in options.items()}
        require(all(isinstance(v, dict) for k, v in filled.items() if k in STRUCTURED_OPTIONS),
                "controllers", f"{', '.join(STRUCTURED_OPTIONS)} must be tables of fields")
        plant_name, params = plants[c["plant"]]
        case = Case(c["controller"], name, encode_options(filled), c["plant"],
                    plant_name, json.dumps(params, sort_keys=True), c["scenario"],
                    c["speed_kmh"], c["mu"], c["severity"], int(c["seed"]),
                    None if duration is None else float(duration), c["mu_profile"],
                    check_knowledge(c["mu_knowledge"]), vehicles[c["controller"]])
        task(case)  # the scenario overrides are valid
        out.append(case)
    require(len({asdict(c).__repr__() for c in out}) == len(out), "grid",
            "lists a case twice")
    return out


def _strings(value: object, name: str) -> list[Any]:
    """A non-empty list of strings (None: the default a missing key stands for)."""
    require(isinstance(value, list) and len(value) > 0
            and all(v is None or isinstance(v, str) for v in value), name,
            f"must be a non-empty list of strings, got {value!r}")
    assert isinstance(value, list)  # required just above
    return list(value)


def load_grid(path: str | os.PathLike[str], unbounded: bool = False) -> list[Case]:
    """The cases of a grid file (`cases_from_grid`)."""
    source = f"grid {str(path)!r}"
    return cases_from_grid(read_toml(path, source), source, unbounded)


def task(case: Case) -> Scenario:
    """The scenario of a case, with its overrides."""
    lo, hi = SEVERITY_RANGE
    require(case.severity is None or lo <= case.severity <= hi, "severity",
            f"must lie in [{lo}, {hi}], got {case.severity}")
    scenario = get_scenario(case.scenario).with_overrides(speed_kmh=case.speed_kmh, mu=case.mu,
                                                          severity=case.severity)
    if case.mu_profile is not None:
        scenario = scenario.with_friction(parse_mu_profile(case.mu_profile))
    return scenario


# --- running one case ------------------------------------------------------------------------

def encode_options(options: Mapping[str, object]) -> str:
    """Controller options as the JSON a case carries: paths as strings, the
    `STRUCTURED_OPTIONS` dataclasses as tables of their fields."""
    def plain(key: str, value: object) -> object:
        if key in STRUCTURED_OPTIONS and isinstance(value, STRUCTURED_OPTIONS[key]):
            return asdict(value)
        return str(value) if isinstance(value, os.PathLike) else value
    return json.dumps({k: plain(k, v) for k, v in options.items()}, sort_keys=True)


def controller_options(case: Case) -> dict[str, object]:
    """The factory options of a case, tables of `STRUCTURED_OPTIONS` built into their
    dataclasses (a bad field is refused by name); the case's car first (its params and
    nominal settings; the case's own options win)."""
    options = {**car_options(resolve_car(case.vehicle)), **json.loads(case.controller_options)}
    for key, cls in STRUCTURED_OPTIONS.items():
        if isinstance(options.get(key), dict):
            try:
                options[key] = cls(**options[key])
            except TypeError as exc:
                raise InvalidInputError(f"{key}: {exc}") from None
    return options


_CONTROLLERS: OrderedDict[tuple[object, ...], Any] = OrderedDict()  # per worker process


def _controller_key(case: Case, options: Mapping[str, object]) -> tuple[object, ...]:
    shas = tuple(_file_sha(str(options[k])) for k in FILE_OPTIONS if k in options)
    return (case.controller_name, case.controller_options, case.vehicle,
            shas)  # a rewritten file: a new one


def _controller(case: Case, options: Mapping[str, object]) -> Controller:
    """A controller for the case, reused across a worker's cases with the same settings (its
    QPs, tubes and compiled kernels are built once; `simulate` resets its episode state)."""
    key = _controller_key(case, options)
    ctrl = _CONTROLLERS.pop(key, None)
    if ctrl is None:
        ctrl = make_controller(case.controller_name, **options)
    _CONTROLLERS[key] = ctrl
    while len(_CONTROLLERS) > CONTROLLER_CACHE:
        _CONTROLLERS.popitem(last=False)
    return ctrl


def run_case(case: Case, case_id: str, files: Mapping[str, str] | None = None
             ) -> dict[str, object]:
    """One closed loop: the case's fields and every metric, as one store row; a case whose
    loop raises is a row with its `error` (and no metrics), so the rest of the grid goes on.
    `files` maps a file option's value to a local copy (Ray workers on other machines)."""
    options = controller_options(case)
    for k in FILE_OPTIONS:
        if k in options and files and options[k] in files:
            options[k] = files[cast(str, options[k])]  # a key of `files`
    params = json.loads(case.plant_params)
    plant = make_plant(case.plant_name, VehicleParams().with_overrides(params) if params
                       else None)
    try:
        metrics = simulate(_controller(case, options), task(case), plant=plant,
                           duration=case.duration_s, mu_knowledge=case.mu_knowledge
                           ).metrics.record()
    except Exception as exc:  # a case that fails is a row that says why
        metrics = {"error": f"{type(exc).__name__}: {exc}"}
    # the metrics' speed, mu and severity are the resolved ones; the labels name the rest
    return {"case_id": case_id, **metrics, "controller": case.controller,
            "plant": case.plant, "controller_name": case.controller_name,
            "controller_options": case.controller_options, "plant_name": case.plant_name,
            "plant_params": case.plant_params, "seed": case.seed, "vehicle": case.vehicle,
            "duration_s": case.duration_s}


# --- the store -------------------------------------------------------------------------------

def read_store(out: Path, repair: bool = False) -> list[dict[str, object]]:
    """The finished rows, up to a half-written last line (killed mid-write), which `repair`
    cuts from the file so that appending goes on from a clean end (only the sweep that is
    about to append repairs; a reader never changes the file)."""
    path = out / STORE
    if not path.exists():
        return []
    data = path.read_bytes()
    rows, good = [], 0
    for line in data.splitlines(keepends=True):
        if not line.endswith(b"\n"):
            break
        try:
            rows.append(json.loads(line))
        except ValueError:
            break
        good += len(line)
    if good < len(data) and repair:
        log.warning("%s: dropped a half-written last line", path)
        with open(path, "r+b") as fh:
            fh.truncate(good)
    return rows


def _append(fh: BinaryIO, row: Mapping[str, object]) -> None:
    fh.write((json.dumps(row, allow_nan=True) + "\n").encode())
    fh.flush()
    os.fsync(fh.fileno())


# --- backends --------------------------------------------------------------------------------

def run_local(todo: Sequence[tuple[Case, str]], workers: int) -> Iterator[dict[str, object]]:
    """Rows of the cases (with their ids) as they finish, on a fork pool of `workers`: the one
    an earlier sweep of this process kept, its workers warm (controllers, tubes, kernels),
    else a new one forked once this process is warm (`warm_up`)."""
    if workers == 1:
        for case, cid in todo:
            yield run_case(case, cid)
        return
    cases = [case for case, _ in todo]
    with kept_pool(workers, _inherited(), lambda: warm_up(cases)) as pool:  # Ctrl-C, SIGTERM,
        futures = [pool.submit(run_case, case, cid) for case, cid in todo]  # a failed case:
        for f in concurrent.futures.as_completed(futures):  # the workers stopped at once
            yield f.result()


def _inherited() -> tuple[object, ...]:
    """What a pool worker took from this process at its fork and a case depends on, beyond
    the case's fields and files (`Case.key`): a kept pool (`kept_pool`) serves a later sweep
    only while all of it is unchanged (the registries' entries, the working directory, the
    import path, the variables the package reads: HOME, XDG_CACHE_HOME, ACADOS_*; not the whole
    environment, which libraries write to as they load). A module attribute replaced after
    the fork is not seen."""
    from tubempc.control.interface import CONTROLLERS
    from tubempc.sim.plants import PLANTS
    from tubempc.sim.scenarios import SCENARIOS

    registries = tuple(tuple((name, r.entry(name)) for name in r)
                       for r in (CONTROLLERS, PLANTS, SCENARIOS))
    read = sorted((k, v) for k, v in os.environ.items()
                  if k in ("HOME", "XDG_CACHE_HOME") or k.startswith("ACADOS"))
    return (registries, os.getcwd(), tuple(sys.path), tuple(read))


WARM_STEPS = 3  # control steps of each warm-up loop
_WARMED: dict[tuple[object, ...], int] = {}  # warm-up loop -> id of the controller it warmed


def warm_up(cases: Sequence[Case]) -> None:
    """Make this process warm before it forks a pool: each distinct controller of `cases`
    built into its cache (`_controller`) and a few steps of one closed loop run per
    controller, plant, reference speed and friction knowledge, at the workers' thread count.
    Every forked worker then inherits what its first cases would otherwise pay for again in
    each worker of each sweep (issue 33: 2-3 s of a 12-case sweep): numba's kernels loaded
    from their cache, the QPs and tubes of the speed band, the nominal models, lazy imports.
    A later sweep from this process finds it done, as Ray's long-lived workers do. Metrics are
    unaffected: `simulate` resets the controller's episode state, as between a worker's
    cases, and the per-speed data are what the case would build (same thread count); a loop
    that fails here is left to its case, whose row says why."""
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=configured_threads()), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the metrics of a 3-step loop
        for case in cases:
            try:
                options = controller_options(case)
                ctrl = _controller(case, options)
                scenario = task(case)
                key = (_controller_key(case, options), case.plant_name, case.plant_params,
                       scenario.v_x, case.mu_knowledge)
                if _WARMED.get(key) == id(ctrl):
                    continue
                _WARMED[key] = id(ctrl)
                params = json.loads(case.plant_params)
                plant = make_plant(case.plant_name, VehicleParams().with_overrides(params)
                                   if params else None)
                simulate(ctrl, scenario, plant=plant,
                         duration=WARM_STEPS * float(ctrl.sample_time),
                         mu_knowledge=case.mu_knowledge)
            except Exception as exc:  # the case itself will fail and say why
                log.debug("warm-up of %s on %s: %s", case.controller, case.scenario, exc)


def _ray(todo: Sequence[tuple[Case, str]], workers: int, address: str | None
         ) -> Iterator[dict[str, object]]:
    try:
        import ray
    except ImportError:
        raise InvalidInputError("--backend ray: needs the optional extra 'ray' "
                                "(pip install 'tubempc[ray]')") from None
    started = not ray.is_initialized()
    if started:
        if address is None:
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False,
                     runtime_env={"env_vars": thread_environment()})
        else:
            ray.init(address=address, log_to_driver=False,
                     runtime_env={"env_vars": thread_environment()})
    try:
        # Each file an option names goes to the object store once, not with every case.
        paths = {json.loads(c.controller_options)[k] for c, _ in todo for k in FILE_OPTIONS
                 if k in json.loads(c.controller_options)}
        blobs = {p: (_file_sha(p), ray.put(Path(p).read_bytes())) for p in sorted(paths)}
        remote = ray.remote(_ray_case).options(num_cpus=1)
        pending = [remote.remote(case, cid, blobs) for case, cid in todo]
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            yield ray.get(done[0])
    finally:
        if started:
            ray.shutdown()


_MATERIALISED: dict[str, str] = {}  # per Ray worker: file content SHA-256 -> local copy


def _ray_case(case: Case, case_id: str, blobs: Mapping[str, Any]) -> dict[str, object]:
    """`run_case` on a Ray worker: the files its options name from the object store, written
    once per worker and content to a local temporary file."""
    import ray

    options = json.loads(case.controller_options)
    files = {}
    for path in (options[k] for k in FILE_OPTIONS if k in options):
        sha, ref = blobs[path]
        if sha not in _MATERIALISED:
            fd, local = tempfile.mkstemp(suffix=Path(path).suffix)
            with os.fdopen(fd, "wb") as fh:
                fh.write(ray.get(ref))
            _MATERIALISED[sha] = local
        files[path] = _MATERIALISED[sha]
    return run_case(case, case_id, files)


# --- the sweep -------------------------------------------------------------------------------

def preflight(cases: Sequence[Case]) -> None:
    """Build each distinct controller and plant of the grid once, before any work: a bad
    option, a missing file or a W file or model from another plant fails now, by name."""
    from tubempc.control.interface import MeasuredOn

    seen = set()
    for c in cases:
        key = (c.controller_name, c.controller_options, c.plant_name, c.plant_params, c.vehicle)
        if key in seen:
            continue
        seen.add(key)
        params = json.loads(c.plant_params)
        plant = make_plant(c.plant_name, VehicleParams().with_overrides(params) if params
                           else None)
        ctrl = make_controller(c.controller_name, **controller_options(c))
        if isinstance(ctrl, MeasuredOn):
            for source, measured in ctrl.measured_on().items():
                require(measured == plant.name, "grid", f"controller {c.controller!r} on "
                        f"plant {c.plant!r}: {source} was measured on {measured!r}")


@dataclass(frozen=True)
class SweepSummary:
    """What a sweep did."""

    cases: int  # in the grid
    skipped: int  # finished by an earlier run
    ran: int
    seconds: float


def sweep(cases: Sequence[Case], out: Path, *, backend: str = "local", workers: int = 1,
          address: str | None = None, progress: bool = True) -> SweepSummary:
    """Run every case not yet in the store of `out`, appending as they finish; then write the
    tables, summary and figures."""
    import time

    require(backend in ("local", "ray"), "--backend", f"must be local or ray, got {backend!r}")
    require(isinstance(workers, int) and workers >= 1, "--workers",
            f"must be a positive integer, got {workers!r}")
    require(address is None or backend == "ray", "--address", "needs --backend ray")
    code = code_fingerprint()
    keyed = [(c, c.key(code)) for c in cases]
    preflight(cases)
    out.mkdir(parents=True, exist_ok=True)
    done = {r["case_id"] for r in read_store(out, repair=True)}
    ids = [k for _, k in keyed]
    write_all_atomic({out / GRID_IDS: lambda tmp: Path(tmp).write_text(json.dumps(ids))})
    todo = [(c, k) for c, k in keyed if k not in done]
    t0 = time.perf_counter()
    runner = run_local(todo, workers) if backend == "local" else _ray(todo, workers, address)
    with open(out / STORE, "ab") as fh, tqdm(total=len(todo), unit="case", desc="sweep",
                                             disable=not progress) as bar:
        for row in runner:
            _append(fh, row)
            bar.update()
    seconds = time.perf_counter() - t0
    write_outputs(out)
    return SweepSummary(len(keyed), len(keyed) - len(todo), len(todo), seconds)


# --- outputs ---------------------------------------------------------------------------------

def results_table(out: Path) -> pd.DataFrame:
    """The store as a tidy table, one row per case of the folder's last grid (cases of other
    grids or code versions stay in the store, out of the table)."""
    rows = read_store(out)
    require(len(rows) > 0, "--report", f"no finished cases in {str(out / STORE)!r}")
    df = pd.DataFrame(rows).drop_duplicates("case_id", keep="last")
    if (out / GRID_IDS).exists():
        df = df[df["case_id"].isin(set(json.loads((out / GRID_IDS).read_text())))]
    if "error" not in df:
        df["error"] = None
    for column, default in (("mu_profile", "constant"), ("mu_knowledge", "oracle")):
        df[column] = df[column].fillna(default) if column in df else default  # older stores
    return df.reset_index(drop=True)


def write_outputs(out: Path) -> None:
    """results.parquet, results.csv, summary.md and figures/*.png from the store; the
    summary counts failed cases, the figures show the others."""
    table = results_table(out)
    df = table[table["error"].isna()]
    figs = {"severity.png": severity_figure(df), "heatmap_rmse.png": heatmap_figure(df),
            "failures.png": failures_figure(df)}
    files: dict[Path, Callable[[str], object]] = {
        out / "results.parquet": lambda tmp: table.to_parquet(tmp, index=False),
        out / "results.csv": lambda tmp: table.to_csv(tmp, index=False),
        out / "summary.md": lambda tmp: Path(tmp).write_text(summary_markdown(table)),
    }
    (out / "figures").mkdir(exist_ok=True)
    for name, fig in figs.items():
        files[out / "figures" / name] = png_writer(fig, dpi=110)
    write_all_atomic(files)


CONDITION = ["plant", "scenario", "speed_kmh", "mu", "severity", "mu_profile", "mu_knowledge"]


def summary_markdown(table: pd.DataFrame) -> str:
    """Per controller and condition: mean and spread (sd) over seeds, divergences, violations;
    then the cases that failed, with why."""
    df, failed = table[table["error"].isna()], table[table["error"].notna()]
    g = df.groupby(["controller", *CONDITION], dropna=False)
    lines = ["# Sweep summary", "", f"{len(table)} cases ({len(failed)} failed); errors in cm, "
             "mean +- sd over seeds.", "",
             "| controller | plant | scenario | km/h | mu | severity | mu profile | knows | "
             "seeds | RMSE e_y | RMSE e_y CG | max e_y | diverged | violation steps | "
             "mu error RMSE / delay [s] |",
             "|---|---|---|---:|---:|---:|---|---|---:|---:|---:|---:|---:|---:|---:|"]
    for key, part in g:
        c, plant, sid, v, mu, sev, profile, knows = key

        def ms(col: str, part: pd.DataFrame = part) -> str:
            x = 100 * part[col].astype(float)
            return f"{x.mean():.2f} +- {x.std(ddof=0):.2f}"

        lines.append(f"| {c} | {plant} | {sid} | {v:.0f} | {mu:g} | {sev:.2f} | {profile} | "
                     f"{knows} | {len(part)} | "
                     f"{ms('rmse_e_y_m')} | {ms('rmse_e_y_cg_m')} | {ms('max_e_y_m')} | "
                     f"{int(part['diverged'].sum())} | {int(part['violation_steps'].sum())} | "
                     f"{_mu_error(part)} |")
    if len(failed):
        lines += ["", "## Failed cases", "", "| case_id | controller | plant | scenario | error |",
                  "|---|---|---|---|---|"]
        lines += [f"| {r.case_id} | {r.controller} | {r.plant} | {r.scenario} | {r.error} |"
                  for r in failed.itertuples()]
    return "\n".join(lines) + "\n"


def _mu_error(part: pd.DataFrame) -> str:
    """Mean RMSE of the known mu and mean delay until it found a changed mu (- : none)."""
    if "mu_known_rmse" not in part:
        return "-"
    delay = part["mu_delay_s"].astype(float) if "mu_delay_s" in part else pd.Series(dtype=float)
    shown = f"{delay.mean():.2f}" if delay.notna().any() else "-"
    missed = int(delay.isna().sum()) if part["mu_profile"].iloc[0] != "constant" else 0
    return (f"{part['mu_known_rmse'].astype(float).mean():.3f} / {shown}"
            + (f" ({missed} never)" if missed else ""))


def _mean(df: pd.DataFrame, by: list[str], col: str) -> pd.Series:
    return df.groupby(by, dropna=False)[col].mean()


def severity_figure(df: pd.DataFrame) -> Figure:
    """RMSE e_y (preview, solid; CG, dotted) against severity, a panel per plant, scenario,
    speed and mu, a line per controller (means over seeds); crosses: a diverged run."""
    panels = list(df.groupby(["plant", "scenario", "speed_kmh", "mu"]).groups)
    cols = min(3, len(panels))
    rows = -(-len(panels) // cols)
    fig = Figure(figsize=(5 * cols, 3.8 * rows), layout="constrained")
    axes = np.atleast_1d(fig.subplots(rows, cols)).ravel()
    controllers = sorted(df["controller"].unique())
    for ax, (plant, sid, v, mu) in zip(axes, panels, strict=False):
        part = df[(df["plant"] == plant) & (df["scenario"] == sid) & (df["speed_kmh"] == v)
                  & (df["mu"] == mu)]
        for k, c in enumerate(controllers):
            pc = part[part["controller"] == c]
            if pc.empty:
                continue
            for col, ls in (("rmse_e_y_m", "-"), ("rmse_e_y_cg_m", ":")):
                m = _mean(pc, ["severity"], col)
                ax.plot(m.index, 100 * m.to_numpy(), color=f"C{k}", ls=ls, marker=".",
                        label=f"{c} ({'preview' if ls == '-' else 'CG'})")
            div = pc[pc["diverged"].astype(bool)]
            ax.plot(div["severity"], 100 * div["rmse_e_y_m"], "x", color=f"C{k}", ms=8)
        ax.set(title=f"{plant}, {sid}: {v:.0f} km/h, mu {mu:g}", xlabel="severity",
               ylabel="RMSE e_y [cm]")
        ax.grid(True, alpha=0.3)
    axes[0].legend(fontsize=7)
    for ax in axes[len(panels):]:
        ax.set_visible(False)
    return fig


def heatmap_figure(df: pd.DataFrame) -> Figure:
    """Mean RMSE e_y over speed x mu, one panel per controller (means over the rest)."""
    controllers = sorted(df["controller"].unique())
    fig = Figure(figsize=(4.5 * len(controllers), 3.8), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, len(controllers))).ravel()
    for ax, c in zip(axes, controllers, strict=True):
        m = _mean(df[df["controller"] == c], ["speed_kmh", "mu"], "rmse_e_y_m").unstack()
        im = ax.imshow(100 * m.to_numpy(dtype=float), origin="lower", aspect="auto",
                       cmap="viridis")
        ax.set_xticks(range(m.shape[1]), [f"{x:g}" for x in m.columns])
        ax.set_yticks(range(m.shape[0]), [f"{x:.0f}" for x in m.index])
        ax.set(title=c, xlabel="mu", ylabel="speed [km/h]")
        fig.colorbar(im, ax=ax, label="RMSE e_y [cm]")
    return fig


def failures_figure(df: pd.DataFrame) -> Figure:
    """Diverged runs and cases with a hard-constraint violation, per controller."""
    g = df.groupby("controller")
    diverged = g["diverged"].sum()
    violated = g["violation_steps"].apply(lambda s: int((s > 0).sum()))
    fig = Figure(figsize=(6, 3.5), layout="constrained")
    ax = fig.subplots()
    x = np.arange(len(diverged))
    ax.bar(x - 0.2, diverged.to_numpy(), 0.4, label="diverged")
    ax.bar(x + 0.2, violated.to_numpy(), 0.4, label="violated a hard constraint")
    ax.set_xticks(x, diverged.index, rotation=20)
    ax.set(ylabel="cases", title=f"failures over {len(df)} cases")
    ax.legend()
    return fig


def strip_timings(row: Mapping[str, object]) -> dict[str, object]:
    """A row without its wall-clock timings (what must agree between backends)."""
    return {k: v for k, v in row.items() if k not in TIMING_KEYS}
