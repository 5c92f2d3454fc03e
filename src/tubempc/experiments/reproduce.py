"""`tubempc reproduce`: collect -> W_phys -> train -> simulate the three controllers on the
evaluation scenarios -> report, each stage cached by a content hash of its inputs.

A stage's artefact lives in DIR/stages/ under a name that carries its key (configuration, code
fingerprint, upstream artefacts); it is written atomically, and a small JSON beside it records
how long it took. A second run reuses every artefact whose key is unchanged; `force` redoes
them; an interrupted run leaves only complete artefacts and the next run resumes.
"""

from __future__ import annotations

import json
import logging
import resource
import shutil
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from tubempc.control.bound import load_bound, save_bound
from tubempc.control.interface import base_controller
from tubempc.errors import InvalidInputError
from tubempc.experiments.artifacts import json_writer, png_writer, remove_stale, write_all_atomic
from tubempc.experiments.calibrate import (
    CALIBRATION_FIGURE,
    calibration_stage,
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
    cached_stage,
    code_fingerprint,
    file_hash,
    stage_key,
    versions,
)
from tubempc.sim.closed_loop import SimResult, simulate
from tubempc.sim.scenarios import get_scenario
from tubempc.vehicle.calibration import Car, car_to_toml

FILE_CONTROLLERS = ("tube", "tube-dnn", "tube-dnn-ltv")  # plan with this run's W file / model
# (and their presets)
log = logging.getLogger(__name__)

FIGURES = {"dlc-80-0.85": "fig2.png", "dlc-100-0.3": "fig3.png"}


def _save_result(result: SimResult, tmp: str) -> None:
    arrays = {f"log.{c}": result.log[c].to_numpy() for c in result.log.columns}
    extra = {} if result.tube_half_width is None else {"tube_half_width": result.tube_half_width}
    with open(tmp, "wb") as fh:
        np.savez_compressed(fh, plans=result.plans, input_plans=result.input_plans,
                            metrics=np.array(json.dumps(result.metrics)),
                            **arrays, **extra)  # type: ignore[arg-type]  # stubs: allow_pickle


def _load_result(path: Path, controller: str, scenario: str) -> SimResult:
    with np.load(path, allow_pickle=False) as f:
        log_ = pd.DataFrame({k[4:]: f[k] for k in f.files if k.startswith("log.")})
        half = f["tube_half_width"] if "tube_half_width" in f.files else None
        return SimResult(get_scenario(scenario), controller, log_,
                         json.loads(str(f["metrics"])), f["plans"], f["input_plans"], half)


def reproduce(out: Path, config: ReproduceConfig, *, force: bool = False,
              progress: bool = True, ablation: bool = False) -> dict[str, Any]:
    """Run (or reuse) every stage and write report.md, fig2.png, fig3.png, results.json and
    config.toml into `out` (with `ablation`, the ablation study too); returns the results
    document."""
    from tubempc.control import make_controller
    from tubempc.control.bound import w_err_of
    from tubempc.learning.model_file import load_model, save_model
    from tubempc.training.checkpoint import Checkpointing
    from tubempc.training.collect import PlantSpec, plant_record
    from tubempc.training.dataset import (
        collect_dataset,
        envelope_exceedance,
        feature_box,
        load_dataset,
        save_dataset,
    )
    from tubempc.training.pipeline import dagger_learned_plan, train_model

    plant = PlantSpec(config.plant)
    peers_and_extra = (*config.controllers.peers, *config.controllers.extra)
    _check_extra_controllers(peers_and_extra, plant_record(plant)["name"], None)  # before all
    stages = out / "stages"
    code = code_fingerprint()
    seconds: dict[str, float] = {}
    cached: list[str] = []
    data_cfg, ctrl_cfg = config.data, config.controllers

    def note(name: str, s: float, was_cached: bool) -> None:
        seconds[name] = seconds.get(name, 0.0) + s
        if was_cached:
            cached.append(name)
        if was_cached:  # its seconds are the original run's, not now's
            log.info("stage %s: up to date (reused; it took %.1f s when computed)", name, s)
        else:
            log.info("stage %s: done (%.1f s)", name, s)

    log.info("stage 0/6: calibrate on %s (identify, choose the structure)", plant.name)
    calibration, figure = calibration_stage(stages, plant.name, config.vehicle, code, force,
                                            note)
    if ablation and not calibration.car.is_table1:
        raise InvalidInputError(f"--ablation: runs with the paper's car only (vehicle = "
                                f"\"table1\"), not {calibration.car.label()}")
    car = calibration.car
    nominal, params = car.nominal(), car.params
    car_key = (params.fingerprint(), nominal.preview_kinematics)  # joins every later key
    if controller_options(car):  # ... and with the car they will predict with
        _check_extra_controllers(peers_and_extra, plant_record(plant)["name"], car)
    log.info("stage 1/6: collect %d episodes on %s", data_cfg.episodes, plant.name)
    data_path, s, c = cached_stage(stages, "collect",
                                   stage_key("collect", data_cfg.episodes, data_cfg.seed,
                                             plant.name, code, *car_key), ".npz",
                             lambda tmp: save_dataset(collect_dataset(
                                 n_episodes=data_cfg.episodes, seed=data_cfg.seed,
                                 workers=data_cfg.workers, nominal=nominal, params=params,
                                 progress=progress, plant=plant), tmp), force)
    note("collect", s, c)
    log.info("stage 2/6: W_phys from %d episodes", data_cfg.w_phys_episodes)
    from tubempc.training.collect import Envelope, measure_w_phys
    w_phys_path, s, c = cached_stage(stages, "bound", stage_key("bound", data_cfg.w_phys_episodes,
                                                     data_cfg.w_phys_seed, plant.name, code,
                                                     *car_key),
                               ".json",
                               lambda tmp: save_bound(measure_w_phys(
                                   Envelope(), data_cfg.w_phys_episodes, data_cfg.w_phys_seed,
                                   data_cfg.workers, nominal=nominal, params=params,
                                   progress=progress, plant=plant), tmp),
                               force)
    note("bound", s, c)
    dataset = load_dataset(data_path, nominal, params)
    log.info("stage 3/6: train (%d epochs)", config.train.epochs)

    train_key = stage_key("train", asdict(config.train), ctrl_cfg.alpha, ctrl_cfg.statistic,
                          dataset.content_hash, code, *car_key)
    # an interrupted training resumes from here (to the same model); removed once it is saved
    checkpoint = Checkpointing(stages / f"train-{train_key[:16]}.checkpoint")

    def train(tmp: str) -> None:
        model, _ = train_model(dataset, config.train, nominal, params, alpha=ctrl_cfg.alpha,
                               statistic=ctrl_cfg.statistic, progress=progress,
                               checkpoint=checkpoint)
        save_model(tmp, model)

    trained_path, s, c = cached_stage(stages, "train", train_key, ".safetensors", train, force)
    checkpoint.remove()
    note("train", s, c)
    log.info("stage 3/6: the learned plan's W_err (%d episodes with it in the loop)",
             data_cfg.learned_plan_episodes)
    model_path, s, c = cached_stage(
        stages, "learned-plan", stage_key("learned-plan", file_hash(trained_path),
                                          data_cfg.learned_plan_episodes,
                                          data_cfg.learned_plan_seed, plant.name, code,
                                          *car_key), ".safetensors",
        lambda tmp: save_model(tmp, dagger_learned_plan(
            trained_path, data_cfg.learned_plan_episodes, data_cfg.learned_plan_seed,
            data_cfg.workers, nominal=nominal, params=params, progress=progress,
            plant=plant)), force)
    note("learned-plan", s, c)
    model = load_model(model_path, nominal, params)
    box = feature_box(dataset)
    w_phys = load_bound(w_phys_path)
    upstream = {"std": (), "tube": (file_hash(w_phys_path),),
                "tube-dnn": (file_hash(model_path),), "tube-dnn-ltv": (file_hash(model_path),)}
    # a preset of a tube controller (`extra`'s `tube+uncut`) plans with this run's W file or
    # model, as its base does, not the packaged one
    own: dict[str, dict[str, object]] = {
        "tube": {"w_phys_file": w_phys_path, "statistic": ctrl_cfg.statistic,
                 "lqr": ctrl_cfg.lqr},
        "tube-dnn": {"model_file": model_path, "statistic": ctrl_cfg.statistic,
                     "lqr": ctrl_cfg.lqr, "alpha": ctrl_cfg.alpha},
        "tube-dnn-ltv": {"model_file": model_path, "statistic": ctrl_cfg.statistic,
                         "lqr": ctrl_cfg.lqr}}  # alpha: its W_err's (no filter)
    # the peers and the extra ones with their own defaults; every one predicts with the car
    controllers = (*CONTROLLERS, *ctrl_cfg.peers, *ctrl_cfg.extra)
    options = {c: {**options_for(c, car), **own.get(base_controller(c), {})}
               for c in controllers}
    upstream.update({c: upstream[base_controller(c)] for c in controllers
                     if base_controller(c) in upstream})
    results: dict[str, dict[str, SimResult]] = {}
    for n, (scenario, ctrl) in enumerate((s_, c_) for s_ in config.scenarios
                                         for c_ in controllers):
        log.info("stage 4/6: simulate %s on %s (%d/%d)", ctrl, scenario, n + 1,
                 len(config.scenarios) * len(controllers))

        def run(tmp: str, ctrl: str = ctrl, scenario: str = scenario) -> None:
            _save_result(simulate(make_controller(ctrl, **options.get(ctrl, {})),
                                  get_scenario(scenario), plant=plant.make()), tmp)

        path, s, c = cached_stage(stages, f"simulate-{ctrl.replace(':', '.')}-{scenario}",
                            stage_key("simulate", ctrl, scenario, asdict(ctrl_cfg),
                                 upstream.get(ctrl, ()), plant.name, code, *car_key),
                            ".npz", run, force)
        note("simulate", s, c)
        results.setdefault(scenario, {})[ctrl] = _load_result(path, ctrl, scenario)

    log.info("stage 5/6: severity curves (%d conditions x %d severities x %d controllers)",
             len(config.severity.conditions), len(config.severity.severities), len(controllers))
    curve_controllers = {c: options.get(c, {}) for c in controllers}

    def curves(tmp: str) -> None:
        doc = severity_curves(curve_controllers, plant, config.severity.conditions,
                              config.severity.severities, data_cfg.workers)
        Path(tmp).write_text(json.dumps(doc))

    curves_path, s, c = cached_stage(stages, "severity",
                                     stage_key("severity", asdict(config.severity),
                                               asdict(ctrl_cfg), upstream, plant.name, code,
                                               *car_key),
                                     ".json", curves, force)
    note("severity", s, c)
    curve_doc = json.loads(curves_path.read_text())
    log.info("stage 6/6: friction (%d scenarios x %d controllers x %d knowledge)",
             len(config.friction.scenarios), len(controllers), len(config.friction.knowledge))

    def friction(tmp: str) -> None:
        chosen = {c: o for c, o in curve_controllers.items()
                  if not config.friction.controllers or c in config.friction.controllers}
        doc = {"closed_loop": friction_study(chosen, plant, config.friction, data_cfg.workers),
               "network": network_under_wrong_mu(model, dataset),
               "scenarios": {sid: get_scenario(sid).describe()
                             for sid in config.friction.scenarios}}
        Path(tmp).write_text(json.dumps(doc))

    friction_path, s, c = cached_stage(stages, "friction",
                                       stage_key("friction", asdict(config.friction),
                                                 asdict(ctrl_cfg), upstream, plant.name, code,
                                                 *car_key),
                                       ".json", friction, force)
    note("friction", s, c)
    log.info("report")

    w_err = w_err_of(model, str(model_path))
    doc: dict[str, Any] = {
        "scenarios": {sc: {c: r.metrics for c, r in by.items()} for sc, by in results.items()},
        "paper": {sc: PAPER[paper_condition(sc)] for sc in config.scenarios
                  if paper_condition(sc) in PAPER},
        "reduction_vs_tube_pct": {
            sc: 100.0 * (1.0 - by["tube-dnn"].metrics["rmse_e_y_m"]
                         / by["tube"].metrics["rmse_e_y_m"]) for sc, by in results.items()},
        "w_phys": w_phys.w_bar[ctrl_cfg.statistic][0].tolist(),
        "w_err": w_err.w_bar[ctrl_cfg.statistic].tolist(),
        "statistic": ctrl_cfg.statistic,
        "plant": plant_record(plant),
        "calibration": calibration.record,
        "severity_curves": curve_doc,
        "peers": peers_summary(results, curve_doc, ctrl_cfg.peers),
        "prediction_error": prediction_doc(results),
        "friction": json.loads(friction_path.read_text()),
        "envelope": dataset.meta["envelope"],
        "envelope_exceedance": {sc: {c: envelope_exceedance(r.log, box) for c, r in by.items()}
                                for sc, by in results.items()},
        "hashes": {"code": code, "dataset": dataset.content_hash,
                   "w_phys": upstream["tube"][0], "model": upstream["tube-dnn"][0]},
        "versions": versions(),
        "stage_seconds": seconds,
        "cached_stages": sorted(set(cached)),
        "peak_rss_mb": max(resource.getrusage(who).ru_maxrss for who in
                           (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)) / 1024,
        "training": model.info.provenance,
    }
    if ablation:
        from tubempc.experiments.ablation import Inputs, run_ablation

        log.info("stage 7/7: ablation")
        # ablation.py defines its artefacts, so its code joins theirs in their keys, and so
        # does the plant they all run on
        ablation_code = stage_key(code_fingerprint("tubempc.experiments.ablation"), plant.name)
        doc.update(run_ablation(Inputs(stages, ablation_code, config, data_path, model_path,
                                       w_phys_path, plant, force)))
        notes = doc["ablation_notes"]
        for stage, s in notes["stage_seconds"].items():
            seconds[f"ablation-{stage}"] = s
        doc["cached_stages"] = [*doc["cached_stages"], *notes["cached_stages"]]
    files: dict[Path, Callable[[str], object]] = {
        out / "results.json": json_writer({k: v for k, v in doc.items() if k != "training"}),
        out / "report.md": _text_writer(report_markdown(doc, config)),
        out / "config.toml": _text_writer(config_to_toml(config)),
    }
    if not car.is_table1:  # the car every stage used: `simulate --vehicle OUT/car.toml ...`
        files[out / "car.toml"] = _text_writer(car_to_toml(
            car, f"calibrated by tubempc reproduce on {plant.name}"))
    for sc, by in results.items():
        fig = figure_for([by[c] for c in CONTROLLERS], sc)
        name = FIGURES.get(sc, f"fig-{sc}.png")
        files[out / name] = png_writer(fig, dpi=120)
    fig4 = severity_figure(curve_doc)
    files[out / "fig4.png"] = png_writer(fig4, dpi=120)
    fig_pred = prediction_figure(doc["prediction_error"])
    files[out / PREDICTION_FIGURE] = png_writer(fig_pred, dpi=120)
    fig_tube = tightening_share_figure(doc["scenarios"])
    files[out / TUBE_FIGURE] = png_writer(fig_tube, dpi=120)
    if figure is not None:
        files[out / CALIBRATION_FIGURE] = lambda tmp: shutil.copyfile(figure, tmp)
    write_all_atomic(files)
    remove_stale(out, "fig*.png", files)  # an earlier configuration's figures
    return doc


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
            "scenarios": {sc: {c: {k: by[c].metrics.get(k) for k in PEER_KEYS}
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
