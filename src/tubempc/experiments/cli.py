"""Command line: parses arguments, calls the library, maps errors to exit codes (0, 1, 2).

Nothing numerical is imported before the arguments are parsed: the thread count (`--threads`)
is set first (`tubempc.processes`), and `--help`, `--version` answer at once."""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import signal
import sys
import threading
import traceback
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, NoReturn

from tubempc._version import __version__
from tubempc.errors import InvalidInputError
from tubempc.processes import DEFAULT_THREADS, set_threads
from tubempc.training.checkpoint import EVERY_EPOCHS, EVERY_SECONDS

if TYPE_CHECKING:
    from tubempc.training.collect import PlantSpec
    from tubempc.training.pipeline import TrainingReport
    from tubempc.vehicle.calibration import Car
    from tubempc.vehicle.params import VehicleParams

METRIC_ROWS = (("rmse_e_y_m", "RMSE e_y [cm]", 100), ("max_e_y_m", "max |e_y| [cm]", 100),
               ("rmse_e_y_cg_m", "RMSE e_y CG [cm]", 100),
               ("max_e_y_cg_m", "max |e_y| CG [cm]", 100),
               ("rmse_e_phi_rad", "RMSE e_phi [1e-2 rad]", 100),
               ("step_time_mean_ms", "step time mean [ms]", 1),
               ("step_time_p50_ms", "step time p50 [ms]", 1),
               ("step_time_p99_ms", "step time p99 [ms]", 1))
COUNT_ROWS = ("violation_steps", "clipped_steps", "slack_steps", "fallback_steps",
              "infeasible_steps", "steps", "diverged")

DEFAULT_PLANT = "two-track"  # `sim.plants.DEFAULT_PLANT`, named here so --help imports nothing
# The bounds on work, checked before any is done; --unbounded goes past them.
MAX_EPISODES = 100_000  # collect, bound: about an hour per worker on our plant
USER_FLAGS = {"controller": "--controller", "plant": "--plant", "features": "--features"}

log = logging.getLogger("tubempc")


class _Parser(argparse.ArgumentParser):
    """argparse that reports usage errors as one line and exit code 2."""

    def error(self, message: str) -> NoReturn:
        raise InvalidInputError(message)


def _cmd_scenarios(args: argparse.Namespace) -> int:
    from tubempc.sim.scenarios import scenarios

    for s in scenarios():
        print(s.describe())
    return 0


def _cmd_plants(args: argparse.Namespace) -> int:
    from tubempc.sim.plants import plant_names, plant_summary

    for name in plant_names():
        print(f"{name:<16} {plant_summary(name)}")
    return 0


def _cmd_controllers(args: argparse.Namespace) -> int:
    from tubempc.control import controller_names, controller_summary

    for name in controller_names():
        print(f"{name:<24} {controller_summary(name)}")
    return 0


def _plant_params(pairs: Sequence[str] | None) -> VehicleParams | None:
    """`--plant-param KEY=VALUE` pairs as the plant's vehicle parameters (None: none given)."""
    from tubempc.vehicle.params import VehicleParams

    if not pairs:
        return None
    overrides: dict[str, float] = {}
    for pair in pairs:
        key, sep, text = pair.partition("=")
        if not sep or not key:
            raise InvalidInputError(f"--plant-param: {pair!r} is not KEY=VALUE")
        try:
            overrides[key] = float(text)
        except ValueError:
            raise InvalidInputError(f"--plant-param {key}: not a number: {text!r}") from None
    try:
        return VehicleParams().with_overrides(overrides)
    except InvalidInputError as exc:  # "m: must be positive" -> "--plant-param m: ..."
        raise InvalidInputError(f"--plant-param {exc}") from None


def _car(args: argparse.Namespace) -> Car:
    """The car `--vehicle` names (table1 or a calibration file), refused as `--vehicle`."""
    from tubempc.vehicle.calibration import resolve_car

    try:
        return resolve_car(args.vehicle)
    except InvalidInputError as exc:
        raise InvalidInputError(f"--vehicle: {exc}") from None


def _cmd_identify(args: argparse.Namespace) -> int:
    from tubempc.experiments.artifacts import check_output_file, write_all_atomic
    from tubempc.experiments.calibrate import fit_markdown, identification_figure, identify_car
    from tubempc.vehicle.calibration import car_to_toml

    out = check_output_file(args.out, "--out")
    params = _plant_params(args.plant_param)  # validated: every pair is KEY=number
    overrides = {k: float(v) for k, _, v in (p.partition("=") for p in args.plant_param or ())}
    car, ident, choice = identify_car(args.plant, params, overrides, args.seed, out.name)
    figure = out.with_name(out.stem + "-fit.png")
    fig = identification_figure(ident)
    text = f"{fit_markdown(ident)}\nStructural choice (docs/method.md, rule): {choice.reason}"
    write_all_atomic({out: lambda tmp: Path(tmp).write_text(car_to_toml(car, text)),
                      figure: lambda tmp: fig.savefig(tmp, dpi=110, format="png")})
    print(text)
    log.info("wrote %s and %s", out, figure)
    return 0


SCENARIO_FLAGS = {"speed_kmh": "--speed-kmh", "mu": "--mu", "severity": "--severity"}


def _flag_named(exc: InvalidInputError, flags: dict[str, str]) -> InvalidInputError:
    """`exc` with the field it names ("speed_kmh: ...") replaced by its flag."""
    name, sep, rest = str(exc).partition(": ")
    return InvalidInputError(f"{flags[name]}: {rest}") if sep and name in flags else exc


def _metrics_table(m: Mapping[str, Any]) -> str:
    road = (f"mu {m['mu']}" if m["mu_profile"] == "constant" else
            f"mu {m['mu']} then {m['mu_profile']}, path sized to mu {m['mu_design']}, "
            f"controller told {m['mu_knowledge']}")
    lines = [f"| {m['controller']} on {m['scenario']} ({m['speed_kmh']:.0f} km/h, {road}, "
             f"plant {m['plant']}) | value |", "|---|---:|"]
    lines += [f"| {label} | {float(m[key]) * scale:.2f} |" for key, label, scale in METRIC_ROWS]
    lines += [f"| {key} | {m[key]} |" for key in COUNT_ROWS]
    if m["diverged"]:
        lines.append(f"| diverged_reason | {m['diverged_reason']} |")
    return "\n".join(lines)


def _cmd_simulate(args: argparse.Namespace) -> int:
    from tubempc.control import make_controller
    from tubempc.experiments.artifacts import (
        check_output_dir,
        check_output_file,
        json_writer,
        png_writer,
        write_all_atomic,
    )
    from tubempc.experiments.plots import tracking_figure, tube_figure
    from tubempc.sim.closed_loop import simulate
    from tubempc.sim.envelope import outside_built_for
    from tubempc.sim.friction import parse_mu_profile
    from tubempc.sim.plants import make_plant
    from tubempc.sim.scenarios import get_scenario

    try:
        task = get_scenario(args.scenario).with_overrides(speed_kmh=args.speed_kmh, mu=args.mu,
                                                          severity=args.severity)
    except InvalidInputError as exc:  # name the flag, not the field it became
        raise _flag_named(exc, SCENARIO_FLAGS) from None
    if args.mu_profile is not None:
        try:
            task = task.with_friction(parse_mu_profile(args.mu_profile))
        except InvalidInputError as exc:
            raise _flag_named(exc, {"mu-profile": "--mu-profile"}) from None
    from tubempc.experiments.calibrate import controller_options

    # the car's params and nominal settings (none for table1); the factory refuses an option
    # it does not take, by name
    options: dict[str, object] = controller_options(_car(args))
    if args.model is not None:
        options["model_file"] = args.model
    if args.w_phys is not None:
        options["w_phys_file"] = args.w_phys
    plant = make_plant(args.plant, _plant_params(args.plant_param))
    try:
        controller = make_controller(args.controller, **options)
    except InvalidInputError as exc:  # name the flag, not the option it became
        for flag, option in (("--model", "model_file"), ("--w-phys", "w_phys_file")):
            if str(exc).startswith(f"{option}: unknown option"):
                raise InvalidInputError(f"{flag}: controller {args.controller!r} takes no "
                                        f"{option}") from None
        raise
    out = check_output_dir(args.out) if args.out is not None else None
    json_path = (check_output_file(args.json, "--json", (args.model, args.w_phys))
                 if args.json is not None else None)
    warning = outside_built_for(task)
    if warning is not None:
        log.warning(warning)
    result = simulate(controller, task, plant=plant, mu_knowledge=args.mu_knowledge)
    metrics = dict(result.metrics.record(), seed=args.seed)
    print(_metrics_table(metrics))
    files: dict[Path, Callable[[str], object]] = {}
    if out is not None:
        stem = f"{args.controller}-{task.id}"
        fig = tracking_figure([result])
        files[out / f"{stem}-log.csv"] = lambda tmp: result.log.to_csv(tmp, index=False)
        files[out / f"{stem}-metrics.json"] = json_writer(metrics)
        files[out / f"{stem}.png"] = png_writer(fig, dpi=110)
        if result.tube_half_width is not None:
            tube_fig = tube_figure(result, float(metrics["corridor_m"]))
            files[out / f"{stem}-tube.png"] = png_writer(tube_fig, dpi=110)
    if json_path is not None:
        files[json_path] = json_writer(metrics)
    write_all_atomic(files)
    if out is not None:
        log.info("wrote %d files in %s", len(files), out)
    return 0


def _cmd_bound(args: argparse.Namespace) -> int:
    from tubempc.control.bound import save_bound
    from tubempc.experiments.artifacts import check_output_file, write_all_atomic
    from tubempc.training.collect import Envelope, measure_w_phys

    out = check_output_file(args.out, "--out", force=args.force)
    _check_episodes(args)
    car = _car(args)
    bound = measure_w_phys(Envelope(), args.episodes, args.seed, args.workers,
                           nominal=car.nominal(), params=car.params,
                           plant=_plant_spec(args.plant))
    write_all_atomic({out: lambda tmp: save_bound(bound, tmp)})
    lines = [f"W_phys on {bound.plant}: {bound.samples} steps, {args.episodes} episodes, "
             f"seed {args.seed}",
             "| statistic | e_y [m] | e_phi [rad] | v_y [m/s] | r [rad/s] |",
             "|---|---|---|---|---|"]
    lines += [f"| {k} | " + " | ".join(f"{x:.4g}" for x in v[0]) + " |"
              for k, v in bound.w_bar.items()]
    print("\n".join(lines))
    log.info("wrote %s", out)
    return 0


def _cmd_collect(args: argparse.Namespace) -> int:
    from tubempc.experiments.artifacts import check_output_file, write_all_atomic
    from tubempc.training.collect import Envelope, discard_journal
    from tubempc.training.dataset import collect_dataset, save_dataset

    out = check_output_file(args.out, "--out", force=args.force)
    _check_episodes(args)
    if args.force:  # redo: episodes kept by an interrupted run are not reused
        discard_journal(out.with_name(out.name + ".partial"))
    car = _car(args)
    ds = collect_dataset(Envelope(), args.episodes, args.seed, args.workers,
                         nominal=car.nominal(), params=car.params,
                         plant=_plant_spec(args.plant),
                         journal=out.with_name(out.name + ".partial"))
    write_all_atomic({out: lambda tmp: save_dataset(ds, tmp)})
    discard_journal(out.with_name(out.name + ".partial"))
    splits = ds.meta["splits"]
    print(f"{len(ds.xi)} steps from {args.episodes} episodes (seed {args.seed}); episodes "
          f"train/val/test {'/'.join(str(len(v)) for v in splits.values())}; "
          f"lost control {ds.meta['lost_control_episodes']}; hash {ds.content_hash[:12]}")
    log.info("wrote %s", out)
    return 0


def _cmd_train(args: argparse.Namespace) -> int:
    from tubempc.experiments.artifacts import check_output_file, write_all_atomic
    from tubempc.learning.config import TrainingConfig
    from tubempc.learning.model_file import save_model
    from tubempc.sim.plants import make_plant
    from tubempc.training.checkpoint import Checkpointing
    from tubempc.training.dataset import load_dataset
    from tubempc.training.pipeline import dagger_learned_plan, train_model

    if args.learned_plan_episodes > MAX_EPISODES:
        raise InvalidInputError(f"--learned-plan-episodes: {args.learned_plan_episodes} "
                                f"exceeds the bound of {MAX_EPISODES} episodes")
    out = check_output_file(args.out, "--out", (args.data,), force=args.force)
    car = _car(args)
    nominal, params = car.nominal(), car.params
    ds = load_dataset(args.data, nominal, params)
    recorded = ds.meta["plant"]["name"]
    if recorded != make_plant(args.plant).name:
        raise InvalidInputError(f"--data: {args.data!r} was collected on plant {recorded!r}, "
                                f"not {args.plant!r} (--plant)")
    config = TrainingConfig(epochs=args.epochs, seed=args.seed, patience=args.patience,
                            features=args.features)  # "features: ..." names --features
    checkpoint = Checkpointing(out.with_name(out.name + ".checkpoint"), args.checkpoint_every,
                               args.checkpoint_seconds)
    model, report = train_model(ds, config, nominal, params, checkpoint=checkpoint)
    write_all_atomic({out: lambda tmp: save_model(tmp, model)})
    checkpoint.remove()
    if args.learned_plan_episodes and config.features == "paper":
        seed = int(ds.meta["seed"]) + 1
        labelled = dagger_learned_plan(out, args.learned_plan_episodes, seed,
                                       nominal=nominal, params=params,
                                       plant=_plant_spec(args.plant))
        write_all_atomic({out: lambda tmp: save_model(tmp, labelled)})
    print(training_report_table(report))
    log.info("wrote %s", out)
    return 0


def _check_episodes(args: argparse.Namespace) -> None:
    """--episodes within `MAX_EPISODES` unless --unbounded (checked before any work)."""
    if args.episodes > MAX_EPISODES and not args.unbounded:
        raise InvalidInputError(f"--episodes: {args.episodes} exceeds the bound of "
                                f"{MAX_EPISODES} episodes (about an hour per worker); pass "
                                "--unbounded to go past it")


def training_report_table(report: TrainingReport) -> str:
    """Markdown tables of a `TrainingReport`: RMSE per component, open loop, W_err."""
    from tubempc.control.tube_mpc import DEFAULT_STATISTIC

    names = ("e_y [m]", "e_phi [rad]", "v_y [m/s]", "r [rad/s]")
    lines = [f"samples: {report.samples}", "",
             "| split | predictor | " + " | ".join(names) + " |", "|---|---|---|---|---|---|"]
    for split, preds in report.rmse.items():
        for name, values in preds.items():
            lines.append(f"| {split} | {name} | " + " | ".join(f"{v:.3g}" for v in values) + " |")
    lines += ["", "N_p-step open-loop RMSE on test data:"]
    lines += [f"- {name}: " + ", ".join(f"{v:.3g}" for v in values)
              for name, values in report.open_loop_rmse.items()]
    lines += ["", f"W_err ({DEFAULT_STATISTIC}) per horizon step and its test coverage:",
              "| i | " + " | ".join(names) + " | coverage |", "|---|---|---|---|---|---|"]
    w = report.w_err.w_bar[DEFAULT_STATISTIC]
    for i, (row, cov) in enumerate(zip(w, report.coverage_test, strict=True)):
        lines.append(f"| {i} | " + " | ".join(f"{v:.3g}" for v in row)
                     + f" | {min(cov):.2f}-{max(cov):.2f} |")
    return "\n".join(lines)


def _cmd_reproduce(args: argparse.Namespace) -> int:
    from tubempc.experiments.artifacts import check_output_dir
    from tubempc.experiments.config import ReproduceConfig, load_config, quick_config
    from tubempc.experiments.report import HEADLINE, reduction_text
    from tubempc.experiments.reproduce import reproduce

    if args.quick and args.config is not None:
        raise InvalidInputError("--quick: cannot be combined with --config (edit the file)")
    config = (load_config(args.config) if args.config is not None
              else quick_config() if args.quick else ReproduceConfig())
    if args.plant is not None:
        config = replace(config, plant=args.plant)
    if args.vehicle is not None:
        config = replace(config, vehicle=args.vehicle)
    out = check_output_dir(args.out)
    doc = reproduce(out, config, force=args.force, ablation=args.ablation)
    for sid, red in doc["reduction_vs_tube_pct"].items():
        print(f"{sid}: {HEADLINE}: {reduction_text(red)}")
    print(f"wrote {out / 'report.md'}, results.json, config.toml and the figures")
    return 0


def _plant_spec(name: str) -> PlantSpec:
    """The plant `--plant` names, checked now (a typo fails before any work)."""
    from tubempc.sim.plants import make_plant
    from tubempc.training.collect import PlantSpec

    make_plant(name)
    return PlantSpec(name)


def _cmd_sweep(args: argparse.Namespace) -> int:
    from tubempc.experiments.artifacts import check_output_dir
    from tubempc.experiments.sweep import load_grid, sweep, write_outputs

    if args.report is not None:
        if args.grid is not None or args.out is not None:
            raise InvalidInputError("--report: redraws an existing sweep; give it alone")
        out = Path(args.report)
        if not out.is_dir():
            raise InvalidInputError(f"--report: no sweep folder {args.report!r}")
        write_outputs(out)
        print(f"wrote {out / 'summary.md'}, results.parquet, results.csv and figures/")
        return 0
    if args.grid is None or args.out is None:
        raise InvalidInputError("--grid and --out are required (or --report DIR)")
    cases = load_grid(args.grid, args.unbounded)
    if args.vehicle is not None:  # every case predicts with this car (the grid's are replaced)
        _car(args)
        cases = [replace(c, vehicle=args.vehicle) for c in cases]
    out = check_output_dir(args.out)
    done = sweep(cases, out, backend=args.backend, workers=args.workers, address=args.address)
    rate = 60.0 * done.ran / done.seconds if done.ran else 0.0
    print(f"{done.cases} cases: {done.ran} run ({rate:.0f} per minute), {done.skipped} "
          f"already in the store; wrote {out / 'summary.md'}, results.parquet, results.csv "
          "and figures/")
    return 0


def _int_arg(name: str, minimum: int) -> Callable[[str], int]:
    """An integer >= `minimum`; argparse names the argument in front of the message."""
    def convert(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be >= {minimum}, got {value}")
        return value
    return convert


def _workers_arg(name: str) -> Callable[[str], int]:
    """A worker count between 1 and this machine's CPUs (more only oversubscribes them)."""
    def convert(text: str) -> int:
        value = _int_arg(name, 1)(text)
        cpus = os.cpu_count() or 1
        if value > cpus:
            raise argparse.ArgumentTypeError(f"{value} exceeds the {cpus} CPUs of this "
                                             "machine")
        return value
    return convert


def _float_arg(name: str) -> Callable[[str], float]:
    def convert(text: str) -> float:
        try:
            return float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    return convert


def build_parser() -> argparse.ArgumentParser:
    """The `tubempc` argument parser with its sub-commands."""
    parser = _Parser(prog="tubempc", description="Learning-augmented tube model predictive "
                     "control for road vehicles.")
    parser.add_argument("--version", action="version", version=f"tubempc {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true",
                        help="tracebacks of failures, debug log")
    parser.add_argument("--threads", type=_int_arg("--threads", 1), default=DEFAULT_THREADS,
                        metavar="N", help="BLAS/OpenMP/torch threads per process, workers "
                                          "included (docs/benchmarks.md)")
    sub = parser.add_subparsers(dest="command", parser_class=_Parser)
    sub.add_parser("scenarios", help="list the registered scenarios").set_defaults(
        func=_cmd_scenarios)
    sub.add_parser("plants", help="list the registered plants").set_defaults(func=_cmd_plants)
    sub.add_parser("controllers", help="list the registered controllers and presets"
                   ).set_defaults(func=_cmd_controllers)
    sim = sub.add_parser("simulate", help="run one controller on one scenario")
    sim.add_argument("--controller", required=True,
                     help="registered name (see 'tubempc controllers') or module:factory")
    sim.add_argument("--scenario", required=True, help="scenario id (see 'tubempc scenarios')")
    sim.add_argument("--speed-kmh", type=_float_arg("--speed-kmh"), default=None)
    sim.add_argument("--mu", type=_float_arg("--mu"), default=None)
    sim.add_argument("--severity", type=_float_arg("--severity"), default=None,
                     help="share of the measured steady limit the path asks for, 0.3-1.5 "
                          "(default: the scenario's)")
    sim.add_argument("--mu-profile", default=None, metavar="SPEC",
                     help="friction along the path: constant, step:MU[@S], patch:MU[@S]+LEN or "
                          "ramp:MU[@S]+LEN (S station in m or mid, LEN in m; default: the "
                          "scenario's)")
    sim.add_argument("--mu-knowledge", choices=("oracle", "stale", "estimated"),
                     default="oracle", help="what the controller is told of mu: the true one, "
                                            "the one at the start, or an online estimate")
    sim.add_argument("--model", default=None, help="model file (tube-dnn)")
    sim.add_argument("--w-phys", default=None, help="W_phys file (tube)")
    sim.add_argument("--seed", type=int, default=0, help="recorded; the loop is deterministic")
    sim.add_argument("--plant-param", action="append", metavar="KEY=VALUE",
                     help="override a vehicle parameter of the plant only (repeatable), e.g. "
                          "mass=1836: the controller's model keeps Table I")
    sim.add_argument("--out", default=None, help="folder for the log CSV, metrics JSON, figure")
    sim.add_argument("--json", default=None, help="write the metrics JSON here")
    sim.set_defaults(func=_cmd_simulate)
    bnd = sub.add_parser("bound", help="measure W_phys, the plant-model mismatch bound")
    bnd.add_argument("--out", required=True, help="the bound file to write (JSON)")
    bnd.add_argument("--seed", type=_int_arg("--seed", 0), default=0)
    bnd.add_argument("--workers", type=_workers_arg("--workers"), default=1)
    bnd.add_argument("--episodes", type=_int_arg("--episodes", 1), default=128)
    bnd.set_defaults(func=_cmd_bound)
    col = sub.add_parser("collect", help="collect plant data for the residual network")
    col.add_argument("--out", required=True, help="the dataset file to write (.npz)")
    col.add_argument("--episodes", type=_int_arg("--episodes", 3), default=500)
    col.add_argument("--seed", type=_int_arg("--seed", 0), default=0)
    col.add_argument("--workers", type=_workers_arg("--workers"), default=1)
    col.set_defaults(func=_cmd_collect)
    trn = sub.add_parser("train", help="train the residual network and estimate W_err")
    trn.add_argument("--data", required=True, help="dataset from 'tubempc collect'")
    trn.add_argument("--out", required=True, help="the model file to write (.safetensors)")
    trn.add_argument("--epochs", type=_int_arg("--epochs", 1), default=1000)
    trn.add_argument("--seed", type=_int_arg("--seed", 0), default=0)
    trn.add_argument("--patience", type=_int_arg("--patience", 0), default=0,
                     help="stop after this many epochs without a better validation loss "
                          "(0: never; default: %(default)s)")
    trn.add_argument("--features", default="paper", metavar="{paper,mismatch}",
                     help="network inputs: the paper's Eq. 7 (paper), or with the actual "
                          "steering angle and the previewed curvature (mismatch) "
                          "(default: %(default)s)")
    trn.add_argument("--checkpoint-every", type=_int_arg("--checkpoint-every", 1),
                     default=EVERY_EPOCHS, metavar="EPOCHS",
                     help="write OUT.checkpoint at least every this many epochs; a rerun "
                          "resumes from it to the same model (default: %(default)s)")
    trn.add_argument("--checkpoint-seconds", type=_int_arg("--checkpoint-seconds", 1),
                     default=int(EVERY_SECONDS), metavar="S",
                     help="... and at least every S seconds (default: %(default)s)")
    trn.add_argument("--learned-plan-episodes", type=_int_arg("--learned-plan-episodes", 0),
                     default=200, metavar="N",
                     help="episodes with the learned plan (tube-dnn-ltv) in the loop, from "
                          "the data's seed + 1, that its W_err is measured on (a DAgger "
                          "round; 0: the validation episodes alone) (default: %(default)s)")
    trn.set_defaults(func=_cmd_train)
    idf = sub.add_parser("identify", help="identify the plant's single-track car and write "
                         "a calibration file (car.toml)")
    idf.add_argument("--out", required=True, help="the calibration file to write (TOML); "
                     "the fit figure goes beside it (OUT-fit.png)")
    idf.add_argument("--seed", type=_int_arg("--seed", 0), default=0)
    idf.add_argument("--plant-param", action="append", metavar="KEY=VALUE",
                     help="override a vehicle parameter of the plant (repeatable)")
    idf.set_defaults(func=_cmd_identify)
    rep = sub.add_parser("reproduce", help="the paper's experiments end to end (cached)")
    rep.add_argument("--out", default="reproduction", help="output folder (default: %(default)s)")
    rep.add_argument("--quick", action="store_true", help="small data, few epochs (< 60 s)")
    rep.add_argument("--force", action="store_true", help="redo every stage")
    rep.add_argument("--config", default=None, help="TOML configuration (see config.toml)")
    rep.add_argument("--ablation", action="store_true", help="add the ablation study")
    rep.set_defaults(func=_cmd_reproduce)
    swp = sub.add_parser("sweep", help="closed loops over a grid of controllers, plants, "
                         "conditions and seeds")
    swp.add_argument("--grid", default=None, help="grid file (TOML; see examples/grids/)")
    swp.add_argument("--out", default=None, help="the sweep's folder (its store is resumed)")
    swp.add_argument("--backend", choices=("local", "ray"), default="local",
                     help="local process pool or Ray (default: %(default)s)")
    swp.add_argument("--workers", type=_workers_arg("--workers"),
                     default=min(2, os.cpu_count() or 1),
                     help="processes (local) or CPUs of a local Ray (default: %(default)s)")
    swp.add_argument("--address", default=None, help="Ray cluster address (default: start "
                     "Ray on this machine)")
    swp.add_argument("--report", default=None, metavar="DIR",
                     help="redraw the tables, summary and figures of a sweep folder")
    swp.set_defaults(func=_cmd_sweep)
    for command in (bnd, col, trn):
        command.add_argument("--force", action="store_true",
                             help="replace an existing --out (else refused)")
    for command in (bnd, col, swp):
        command.add_argument("--unbounded", action="store_true",
                             help="go past the bounds on work (episodes, grid cases)")
    for command in sub.choices.values():  # also before the command: tubempc -v --threads 2 ..
        command.add_argument("-v", "--verbose", action="store_true", default=argparse.SUPPRESS,
                             help="tracebacks of failures, debug log")
        command.add_argument("--threads", type=_int_arg("--threads", 1),
                             default=argparse.SUPPRESS, metavar="N",
                             help="BLAS/OpenMP/torch threads per process, workers included "
                                  f"(default: {DEFAULT_THREADS}; docs/benchmarks.md)")
    for command in (sim, bnd, col, trn, rep, swp):  # the car the controllers predict with
        command.add_argument("--vehicle", default=None, metavar="FILE",
                             help="calibration file from 'tubempc identify', or table1 (the "
                                  "paper's car) " + ("(default: the configuration's, auto)"
                                                     if command is rep else
                                                     "(default: the grid's, else table1)"
                                                     if command is swp
                                                     else "(default: table1)"))
    for command in (sim, bnd, col, trn, rep, idf):  # reproduce: the config's plant unless given
        command.add_argument("--plant", default=None if command is rep else DEFAULT_PLANT,
                             help="plant name (see 'tubempc plants') or module:factory "
                                  + ("(default: the configuration's, else two-track)"
                                     if command is rep else f"(default: {DEFAULT_PLANT})"))
    _show_defaults(parser)
    return parser


def cli_reference() -> str:
    """docs/cli.md: every command's `--help`, generated from the parser (tests/experiments/
    test_cli.py checks the file against it; regenerate with
    `python -c "from tubempc.experiments.cli import cli_reference as r; print(r(), end='')"
    > docs/cli.md`)."""
    parser = build_parser()
    commands = next(a for a in parser._actions  # argparse keeps them there
                    if isinstance(a, argparse._SubParsersAction))
    parts = ["# Command line reference", "",
             "Generated from the parser (`tubempc.experiments.cli.cli_reference`); a test keeps "
             "this file equal to it. Exit codes: 0 success, 2 bad input (one line on stderr "
             "naming it), 1 any other failure.", ""]
    for name, command in [("tubempc", parser), *commands.choices.items()]:
        command.formatter_class = lambda prog: argparse.HelpFormatter(prog, width=100)
        title = name if command is parser else f"tubempc {name}"
        parts += [f"## `{title}`", "", "```", command.format_help().rstrip(), "```", ""]
    return "\n".join(parts)


def _show_defaults(parser: argparse.ArgumentParser) -> None:
    """Every option of every sub-command says its default in --help (those whose help does not
    already), unless it has none (None, a flag's False)."""
    for action in parser._actions:  # argparse keeps them there
        if isinstance(action, argparse._SubParsersAction):
            for command in action.choices.values():
                _show_defaults(command)
        elif (action.option_strings and action.default is not None
              and action.default is not False and action.default != argparse.SUPPRESS
              and "default" not in (action.help or "")):
            action.help = f"{action.help or ''} (default: %(default)s)".strip()


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `tubempc` console script."""
    verbose = False
    try:
        with _sigterm_as_interrupt():
            args = build_parser().parse_args(argv)
            verbose = args.verbose
            logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO,
                                format="%(message)s")
            set_threads(args.threads)  # before the command imports a numerical library
            if args.command is None:
                raise InvalidInputError("missing command; see 'tubempc --help'")
            return args.func(args)
    except InvalidInputError as exc:
        if verbose and exc.__cause__ is not None:  # a user's module that failed to import
            traceback.print_exception(exc.__cause__)
        print(f"tubempc: error: {_one_line(_flag_named(exc, USER_FLAGS))}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("tubempc: interrupted", file=sys.stderr)
        return 1
    except Exception as exc:  # one line for the user, no traceback
        if _caused_by_interrupt(exc):  # e.g. numba's "CPUDispatcher(...) returned a result
            print("tubempc: interrupted", file=sys.stderr)  # with an exception set"
            return 1
        if verbose:
            traceback.print_exception(exc)
        print(f"tubempc: failed: {type(exc).__name__}: {_one_line(exc)}", file=sys.stderr)
        return 1


def _one_line(exc: BaseException) -> str:
    """The exception's message on one line (a quoted file's text may hold newlines)."""
    return " ".join(str(exc).split())


def _caused_by_interrupt(exc: BaseException) -> bool:
    """Whether a KeyboardInterrupt is in `exc`'s chain of causes (a compiled function that
    was running when Ctrl-C arrived raises SystemError from it)."""
    seen: set[int] = set()
    cause: BaseException | None = exc
    while cause is not None and id(cause) not in seen:
        if isinstance(cause, KeyboardInterrupt):
            return True
        seen.add(id(cause))
        cause = cause.__cause__ or cause.__context__
    return False


@contextlib.contextmanager
def _sigterm_as_interrupt() -> Iterator[None]:
    """SIGTERM unwinds like Ctrl-C while the command runs (temporary files are removed,
    worker processes stopped) instead of killing the process where it stands; the previous
    handler is restored after. Only the main thread can set handlers."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, _raise_interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _raise_interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt(f"signal {signum}")


if __name__ == "__main__":
    sys.exit(main())
