"""`tubempc reproduce`: collect -> W_phys -> train -> simulate the three controllers on the
evaluation scenarios -> report, each stage cached by a content hash of its inputs.

The stages are declared (`reproduction_stages`: name, the inputs that key it, how it computes
its artefact) and run in order by `stages.run_stages` against the cache: a stage's artefact
lives in DIR/stages/ under a name that carries its key (configuration, code fingerprint,
upstream artefacts); it is written atomically, and a small JSON beside it records how long it
took. A second run reuses every artefact whose key is unchanged; `force` redoes them; an
interrupted run leaves only complete artefacts and the next run resumes.
"""

from __future__ import annotations

import json
import logging
import resource
import shutil
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd

from tubempc.control.bound import load_bound, save_bound
from tubempc.control.interface import base_controller
from tubempc.errors import InvalidInputError
from tubempc.experiments.artifacts import json_writer, png_writer, remove_stale, write_all_atomic
from tubempc.experiments.calibrate import (
    CALIBRATION_FIGURE,
    CalibrationResult,
    calibration_figure,
    calibration_key,
    calibration_result,
    compute_calibration,
    controller_options,
    options_for,
)
from tubempc.experiments.config import ReproduceConfig, config_to_toml
from tubempc.experiments.friction import friction_study, network_under_wrong_mu
from tubempc.experiments.plots import tightening_share_figure
from tubempc.experiments.prediction import FIGURE as PREDICTION_FIGURE
from tubempc.experiments.prediction import prediction_doc, prediction_figure
from tubempc.experiments.report import (
    CONTROLLERS,
    PAPER,
    TUBE_FIGURE,
    figure_for,
    paper_condition,
    report_markdown,
)
from tubempc.experiments.severity import severity_curves, severity_figure
from tubempc.experiments.stages import (
    Stage,
    StageRun,
    code_fingerprint,
    file_hash,
    run_stages,
    stage_key,
    versions,
)
from tubempc.sim.closed_loop import SimResult, simulate
from tubempc.sim.metrics import EpisodeMetrics
from tubempc.sim.scenarios import get_scenario
from tubempc.vehicle.calibration import Car, car_to_toml
from tubempc.vehicle.nominal import NominalSettings
from tubempc.vehicle.params import VehicleParams

if TYPE_CHECKING:
    from tubempc.learning.inference import ResidualModel
    from tubempc.training.checkpoint import Checkpointing
    from tubempc.training.collect import PlantSpec
    from tubempc.training.dataset import Dataset

FILE_CONTROLLERS = ("tube", "tube-dnn", "tube-dnn-ltv")  # plan with this run's W file / model
# (and their presets)
log = logging.getLogger(__name__)

FIGURES = {"dlc-80-0.85": "fig2.png", "dlc-100-0.3": "fig3.png"}


def _save_result(result: SimResult, tmp: str) -> None:
    arrays = {f"log.{c}": result.log[c].to_numpy() for c in result.log.columns}
    extra = {} if result.tube_half_width is None else {"tube_half_width": result.tube_half_width}
    with open(tmp, "wb") as fh:
        np.savez_compressed(fh, plans=result.plans, input_plans=result.input_plans,
                            metrics=np.array(json.dumps(result.metrics.record())),
                            **arrays, **extra)  # type: ignore[arg-type]  # stubs: allow_pickle


def _load_result(path: Path, controller: str, scenario: str) -> SimResult:
    with np.load(path, allow_pickle=False) as f:
        log_ = pd.DataFrame({k[4:]: f[k] for k in f.files if k.startswith("log.")})
        half = f["tube_half_width"] if "tube_half_width" in f.files else None
        return SimResult(get_scenario(scenario), controller, log_,
                         EpisodeMetrics.from_record(json.loads(str(f["metrics"]))), f["plans"],
                         f["input_plans"], half)


@dataclass(kw_only=True)
class ReproduceContext:
    """What the reproduction's stages read: the configuration, the plant, the code
    fingerprint, the calibrated car, `force` and `progress`, and the artefacts of the stages
    run so far by stage name (`artefacts`, filled by the runner); what several stages derive
    from those artefacts is computed once here."""

    folder: Path  # OUT/stages
    config: ReproduceConfig
    plant: PlantSpec
    code: str  # `code_fingerprint()` of what the stages run
    force: bool = False
    progress: bool = True
    ablation: bool = False  # the ablation study follows (it runs with the paper's car only)
    artefacts: dict[str, Path] = field(default_factory=dict)

    @property
    def calibration_figure(self) -> Path:
        return calibration_figure(self.folder, self.plant.name, self.code)

    @cached_property
    def calibrated(self) -> tuple[CalibrationResult, Path | None]:
        """The calibration stage's car and record, and its fit figure (None: gone)."""
        return calibration_result(self.artefacts["calibrate"], self.plant.name,
                                  self.config.vehicle, self.calibration_figure)

    @property
    def calibration(self) -> CalibrationResult:
        return self.calibrated[0]

    @property
    def car(self) -> Car:
        return self.calibration.car

    @property
    def nominal(self) -> NominalSettings:
        return self.car.nominal()

    @property
    def params(self) -> VehicleParams:
        return self.car.params

    @property
    def car_key(self) -> tuple[object, ...]:
        """The car every stage after the calibration predicts with: joins each of their keys."""
        return self.params.fingerprint(), self.nominal.preview_kinematics

    @cached_property
    def dataset(self) -> Dataset:
        from tubempc.training.dataset import load_dataset

        return load_dataset(self.artefacts["collect"], self.nominal, self.params)

    @cached_property
    def checkpoint(self) -> Checkpointing:
        """Where an interrupted training resumes from (to the same model); removed once the
        model is saved."""
        from tubempc.training.checkpoint import Checkpointing

        return Checkpointing(self.folder / f"train-{stage_key(*_train_key(self))[:16]}.checkpoint")

    @cached_property
    def model(self) -> ResidualModel:
        from tubempc.learning.model_file import load_model

        return load_model(self.artefacts["learned-plan"], self.nominal, self.params)

    @cached_property
    def controllers(self) -> tuple[str, ...]:
        """The paper's three, the peers and the extra ones."""
        ctrl = self.config.controllers
        return (*CONTROLLERS, *ctrl.peers, *ctrl.extra)

    @cached_property
    def upstream(self) -> dict[str, tuple[str, ...]]:
        """Per controller, the hashes of the files of this run it plans with."""
        w_phys, model = (file_hash(self.artefacts[s]) for s in ("bound", "learned-plan"))
        upstream: dict[str, tuple[str, ...]] = {"std": (), "tube": (w_phys,),
                                                "tube-dnn": (model,), "tube-dnn-ltv": (model,)}
        upstream.update({c: upstream[base_controller(c)] for c in self.controllers
                         if base_controller(c) in upstream})
        return upstream

    @cached_property
    def options(self) -> dict[str, dict[str, object]]:
        """Per controller, its options: the peers and the extra ones with their own defaults;
        every one predicts with the car, and a tube controller (or a preset of one, `extra`'s
        `tube+uncut`) plans with this run's W file or model, not the packaged one."""
        ctrl = self.config.controllers
        model = self.artefacts["learned-plan"]
        own: dict[str, dict[str, object]] = {
            "tube": {"w_phys_file": self.artefacts["bound"], "statistic": ctrl.statistic,
                     "lqr": ctrl.lqr},
            "tube-dnn": {"model_file": model, "statistic": ctrl.statistic, "lqr": ctrl.lqr,
                         "alpha": ctrl.alpha},
            "tube-dnn-ltv": {"model_file": model, "statistic": ctrl.statistic,
                             "lqr": ctrl.lqr}}  # alpha: its W_err's (no filter)
        return {c: {**options_for(c, self.car), **own.get(base_controller(c), {})}
                for c in self.controllers}


def _calibrated(c: ReproduceContext) -> None:
    """Once the car is known: refuse the ablation on another car, and build the peers and the
    extra controllers with the car they will predict with."""
    from tubempc.training.collect import plant_record

    if c.ablation and not c.car.is_table1:
        raise InvalidInputError(f"--ablation: runs with the paper's car only (vehicle = "
                                f"\"table1\"), not {c.car.label()}")
    if controller_options(c.car):
        ctrl = c.config.controllers
        _check_extra_controllers((*ctrl.peers, *ctrl.extra), plant_record(c.plant)["name"],
                                 c.car)


def _collect_key(c: ReproduceContext) -> tuple[object, ...]:
    d = c.config.data
    return ("collect", d.episodes, d.seed, c.plant.name, c.code, *c.car_key)


def _collect(c: ReproduceContext, tmp: str) -> None:
    from tubempc.training.dataset import collect_dataset, save_dataset

    d = c.config.data
    save_dataset(collect_dataset(n_episodes=d.episodes, seed=d.seed, workers=d.workers,
                                 nominal=c.nominal, params=c.params, progress=c.progress,
                                 plant=c.plant), tmp)


def _bound_key(c: ReproduceContext) -> tuple[object, ...]:
    d = c.config.data
    return ("bound", d.w_phys_episodes, d.w_phys_seed, c.plant.name, c.code, *c.car_key)


def _bound(c: ReproduceContext, tmp: str) -> None:
    from tubempc.training.collect import Envelope, measure_w_phys

    d = c.config.data
    save_bound(measure_w_phys(Envelope(), d.w_phys_episodes, d.w_phys_seed, d.workers,
                              nominal=c.nominal, params=c.params, progress=c.progress,
                              plant=c.plant), tmp)


def _train_key(c: ReproduceContext) -> tuple[object, ...]:
    ctrl = c.config.controllers
    return ("train", asdict(c.config.train), ctrl.alpha, ctrl.statistic, c.dataset.content_hash,
            c.code, *c.car_key)


def _train(c: ReproduceContext, tmp: str) -> None:
    from tubempc.learning.model_file import save_model
    from tubempc.training.pipeline import train_model

    ctrl = c.config.controllers
    model, _ = train_model(c.dataset, c.config.train, c.nominal, c.params, alpha=ctrl.alpha,
                           statistic=ctrl.statistic, progress=c.progress,
                           checkpoint=c.checkpoint)
    save_model(tmp, model)


def _learned_plan_key(c: ReproduceContext) -> tuple[object, ...]:
    d = c.config.data
    return ("learned-plan", file_hash(c.artefacts["train"]), d.learned_plan_episodes,
            d.learned_plan_seed, c.plant.name, c.code, *c.car_key)


def _learned_plan(c: ReproduceContext, tmp: str) -> None:
    from tubempc.learning.model_file import save_model
    from tubempc.training.pipeline import dagger_learned_plan

    d = c.config.data
    save_model(tmp, dagger_learned_plan(c.artefacts["train"], d.learned_plan_episodes,
                                        d.learned_plan_seed, d.workers, nominal=c.nominal,
                                        params=c.params, progress=c.progress, plant=c.plant))


def simulate_stage_name(controller: str, scenario: str) -> str:
    """The stage (and artefact) name of `controller`'s closed loop on `scenario`."""
    return f"simulate-{controller.replace(':', '.')}-{scenario}"


def _simulate_stage(controller: str, scenario: str, title: str) -> Stage[ReproduceContext]:
    """One controller's closed loop on one scenario."""
    def key(c: ReproduceContext) -> tuple[object, ...]:
        return ("simulate", controller, scenario, asdict(c.config.controllers),
                c.upstream.get(controller, ()), c.plant.name, c.code, *c.car_key)

    def run(c: ReproduceContext, tmp: str) -> None:
        from tubempc.control import make_controller

        _save_result(simulate(make_controller(controller, **c.options.get(controller, {})),
                              get_scenario(scenario), plant=c.plant.make()), tmp)

    return Stage(simulate_stage_name(controller, scenario), ".npz", key, run, kind="simulate",
                 title=title)


def _severity_key(c: ReproduceContext) -> tuple[object, ...]:
    return ("severity", asdict(c.config.severity), asdict(c.config.controllers), c.upstream,
            c.plant.name, c.code, *c.car_key)


def _severity(c: ReproduceContext, tmp: str) -> None:
    sev = c.config.severity
    doc = severity_curves(_curve_controllers(c), c.plant, sev.conditions, sev.severities,
                          c.config.data.workers)
    Path(tmp).write_text(json.dumps(doc))


def _curve_controllers(c: ReproduceContext) -> dict[str, dict[str, object]]:
    return {name: c.options.get(name, {}) for name in c.controllers}


def _friction_key(c: ReproduceContext) -> tuple[object, ...]:
    return ("friction", asdict(c.config.friction), asdict(c.config.controllers), c.upstream,
            c.plant.name, c.code, *c.car_key)


def _friction(c: ReproduceContext, tmp: str) -> None:
    fr = c.config.friction
    chosen = {name: o for name, o in _curve_controllers(c).items()
              if not fr.controllers or name in fr.controllers}
    doc = {"closed_loop": friction_study(chosen, c.plant, fr, c.config.data.workers),
           "network": network_under_wrong_mu(c.model, c.dataset),
           "scenarios": {sid: get_scenario(sid).describe() for sid in fr.scenarios}}
    Path(tmp).write_text(json.dumps(doc))


def reproduction_stages(config: ReproduceConfig, plant: str) -> list[Stage[ReproduceContext]]:
    """The reproduction's stages, in order: calibrate (identify the plant's car, choose the
    structure), collect, W_phys, train, the learned plan, one closed loop per scenario and
    controller, the severity curves and the friction study (each keyed by exactly its
    inputs)."""
    d, ctrl = config.data, config.controllers
    controllers = (*CONTROLLERS, *ctrl.peers, *ctrl.extra)
    runs = [(scenario, c) for scenario in config.scenarios for c in controllers]
    return [
        Stage("calibrate", ".json", lambda c: calibration_key(c.plant.name, c.code),
              lambda c, tmp: compute_calibration(c.plant.name, c.calibration_figure, tmp),
              title=f"stage 0/6: calibrate on {plant} (identify, choose the structure)",
              after=_calibrated),
        Stage("collect", ".npz", _collect_key, _collect,
              title=f"stage 1/6: collect {d.episodes} episodes on {plant}"),
        Stage("bound", ".json", _bound_key, _bound,
              title=f"stage 2/6: W_phys from {d.w_phys_episodes} episodes"),
        Stage("train", ".safetensors", _train_key, _train,
              title=f"stage 3/6: train ({config.train.epochs} epochs)",
              after=lambda c: c.checkpoint.remove()),
        Stage("learned-plan", ".safetensors", _learned_plan_key, _learned_plan,
              title=f"stage 3/6: the learned plan's W_err ({d.learned_plan_episodes} episodes "
                    "with it in the loop)"),
        *(_simulate_stage(c, scenario, f"stage 4/6: simulate {c} on {scenario} "
                                       f"({n + 1}/{len(runs)})")
          for n, (scenario, c) in enumerate(runs)),
        Stage("severity", ".json", _severity_key, _severity,
              title=f"stage 5/6: severity curves ({len(config.severity.conditions)} conditions"
                    f" x {len(config.severity.severities)} severities x {len(controllers)} "
                    "controllers)"),
        Stage("friction", ".json", _friction_key, _friction,
              title=f"stage 6/6: friction ({len(config.friction.scenarios)} scenarios x "
                    f"{len(controllers)} controllers x {len(config.friction.knowledge)} "
                    "knowledge)"),
    ]


def reproduce(out: Path, config: ReproduceConfig, *, force: bool = False,
              progress: bool = True, ablation: bool = False) -> dict[str, Any]:
    """Run (or reuse) every stage and write report.md, fig2.png, fig3.png, results.json and
    config.toml into `out` (with `ablation`, the ablation study too); returns the results
    document."""
    from tubempc.training.collect import PlantSpec, plant_record

    plant = PlantSpec(config.plant)
    peers_and_extra = (*config.controllers.peers, *config.controllers.extra)
    _check_extra_controllers(peers_and_extra, plant_record(plant)["name"], None)  # before all
    folder = out / "stages"
    code = code_fingerprint()
    ctx = ReproduceContext(folder=folder, config=config, plant=plant, code=code, force=force,
                           progress=progress, ablation=ablation)
    run = run_stages(reproduction_stages(config, plant.name), ctx)
    results: dict[str, dict[str, SimResult]] = {}
    for scenario in config.scenarios:
        for c in ctx.controllers:
            results.setdefault(scenario, {})[c] = _load_result(
                run.paths[simulate_stage_name(c, scenario)], c, scenario)
    log.info("report")
    doc = results_document(ctx, run, results)
    if ablation:
        from tubempc.experiments.ablation import Inputs, run_ablation

        log.info("stage 7/7: ablation")
        # ablation.py defines its artefacts, so its code joins theirs in their keys, and so
        # does the plant they all run on
        ablation_code = stage_key(code_fingerprint("tubempc.experiments.ablation"), plant.name)
        study = run_ablation(Inputs(folder, ablation_code, config, run.paths["collect"],
                                    run.paths["learned-plan"], run.paths["bound"], plant, force))
        doc.update(study.record())
        own = study.run.prefixed("ablation-")
        doc["stage_seconds"] = dict(run.merged(own).seconds)
        doc["cached_stages"] = [*doc["cached_stages"], *sorted(own.cached)]
    _write_outputs(out, ctx, doc, results, ctx.calibrated[1])
    return doc


def results_document(ctx: ReproduceContext, run: StageRun,
                     results: dict[str, dict[str, SimResult]]) -> dict[str, Any]:
    """results.json (and, under `training`, the model's provenance the report reads) of the
    reproduction's stages."""
    from tubempc.control.bound import w_err_of
    from tubempc.training.collect import plant_record
    from tubempc.training.dataset import envelope_exceedance, feature_box

    config, ctrl_cfg, model, dataset = ctx.config, ctx.config.controllers, ctx.model, ctx.dataset
    box = feature_box(dataset)
    w_phys = load_bound(run.paths["bound"])
    w_err = w_err_of(model, str(run.paths["learned-plan"]))
    curve_doc = json.loads(run.paths["severity"].read_text())
    return {
        "scenarios": {sc: {c: r.metrics.record() for c, r in by.items()}
                      for sc, by in results.items()},
        "paper": {sc: PAPER[paper_condition(sc)] for sc in config.scenarios
                  if paper_condition(sc) in PAPER},
        "reduction_vs_tube_pct": {
            sc: 100.0 * (1.0 - by["tube-dnn"].metrics.rmse_e_y_m
                         / by["tube"].metrics.rmse_e_y_m) for sc, by in results.items()},
        "w_phys": w_phys.w_bar[ctrl_cfg.statistic][0].tolist(),
        "w_err": w_err.w_bar[ctrl_cfg.statistic].tolist(),
        "statistic": ctrl_cfg.statistic,
        "plant": plant_record(ctx.plant),
        "calibration": ctx.calibration.record,
        "severity_curves": curve_doc,
        "peers": peers_summary(results, curve_doc, ctrl_cfg.peers),
        "prediction_error": prediction_doc(results),
        "friction": json.loads(run.paths["friction"].read_text()),
        "envelope": dataset.meta["envelope"],
        "envelope_exceedance": {sc: {c: envelope_exceedance(r.log, box).record()
                                     for c, r in by.items()} for sc, by in results.items()},
        "hashes": {"code": ctx.code, "dataset": dataset.content_hash,
                   "w_phys": ctx.upstream["tube"][0], "model": ctx.upstream["tube-dnn"][0]},
        "versions": versions(),
        "stage_seconds": dict(run.seconds),
        "cached_stages": sorted(run.cached),
        "peak_rss_mb": max(resource.getrusage(who).ru_maxrss for who in
                           (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)) / 1024,
        "training": model.info.provenance,
    }


def _write_outputs(out: Path, ctx: ReproduceContext, doc: dict[str, Any],
                   results: dict[str, dict[str, SimResult]], figure: Path | None) -> None:
    """report.md, results.json, config.toml, the figures (and car.toml for a calibrated car),
    all at once; an earlier configuration's figures are removed."""
    car, config = ctx.car, ctx.config
    files: dict[Path, Callable[[str], object]] = {
        out / "results.json": json_writer({k: v for k, v in doc.items() if k != "training"}),
        out / "report.md": _text_writer(report_markdown(doc, config)),
        out / "config.toml": _text_writer(config_to_toml(config)),
    }
    if not car.is_table1:  # the car every stage used: `simulate --vehicle OUT/car.toml ...`
        files[out / "car.toml"] = _text_writer(car_to_toml(
            car, f"calibrated by tubempc reproduce on {ctx.plant.name}"))
    for sc, by in results.items():
        fig = figure_for([by[c] for c in CONTROLLERS], sc)
        name = FIGURES.get(sc, f"fig-{sc}.png")
        files[out / name] = png_writer(fig, dpi=120)
    fig4 = severity_figure(doc["severity_curves"])
    files[out / "fig4.png"] = png_writer(fig4, dpi=120)
    fig_pred = prediction_figure(doc["prediction_error"])
    files[out / PREDICTION_FIGURE] = png_writer(fig_pred, dpi=120)
    fig_tube = tightening_share_figure(doc["scenarios"])
    files[out / TUBE_FIGURE] = png_writer(fig_tube, dpi=120)
    if figure is not None:
        files[out / CALIBRATION_FIGURE] = lambda tmp: shutil.copyfile(figure, tmp)
    write_all_atomic(files)
    remove_stale(out, "fig*.png", files)  # an earlier configuration's figures


PEER_KEYS = ("rmse_e_y_m", "max_e_y_m", "rmse_e_y_cg_m", "max_e_y_cg_m", "rmse_e_phi_rad",
             "violation_steps", "diverged", "fallback_steps", "step_time_p50_ms",
             "step_time_p99_ms")


def peers_summary(results: dict[str, dict[str, SimResult]], curves: dict[str, dict[str, list]],
                  peers: tuple[str, ...]) -> dict[str, object]:
    """results.json `peers`: the peers beside the paper's three, per scenario (PEER_KEYS), and
    per severity condition the lowest severity at which each fails (None: never)."""
    from tubempc.experiments.severity import first_failure

    shown = (*CONTROLLERS, *peers)
    return {"controllers": list(shown),
            "scenarios": {sc: {c: {k: getattr(by[c].metrics, k) for k in PEER_KEYS}
                               for c in shown if c in by} for sc, by in results.items()},
            "fails_at": {cond: {c: first_failure(points) for c, points in by.items()
                                if c in shown} for cond, by in curves.items()}}


def _check_extra_controllers(extra: tuple[str, ...], plant: str,
                             car: Car | None) -> None:
    """Build each peer and extra controller before any stage runs (`car` None), and again with
    the car once it is known: they run with their own defaults (a preset of a tube controller
    with this run's W file or model, anything else with the packaged ones), so one measured on
    another plant or car, a bad name or a missing extra (CasADi for `nmpc`) fails now, not
    after the training."""
    from tubempc.control import make_controller
    from tubempc.control.interface import MeasuredOn

    for name in extra:
        if base_controller(name) in FILE_CONTROLLERS:  # built on this run's files, later
            continue
        ctrl = make_controller(name, **({} if car is None else options_for(name, car)))
        if isinstance(ctrl, MeasuredOn):
            for source, measured in ctrl.measured_on().items():
                if measured != plant:
                    raise InvalidInputError(f"[controllers] {name!r}: {source} was "
                                            f"measured on {measured!r}, not {plant!r}")


def _text_writer(text: str) -> Callable[[str], None]:
    def write(tmp: str) -> None:
        Path(tmp).write_text(text, encoding="utf-8")
    return write
