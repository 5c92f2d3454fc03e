"""Calibration (docs/method.md, "Calibration"): `tubempc identify`'s fit report and figure, the
rule that chooses the nominal model's structural options for a car on the plant's tuning
scenarios, and the cached calibration stage of `reproduce`.
"""

from __future__ import annotations

import inspect
import json
import logging
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from tubempc.control import make_controller
from tubempc.errors import InvalidInputError, require
from tubempc.experiments.artifacts import write_all_atomic
from tubempc.experiments.stages import file_hash, stage_key
from tubempc.registry import load_factory
from tubempc.sim.closed_loop import simulate
from tubempc.sim.identify import Identification, identify
from tubempc.sim.plants import DEFAULT_PLANT, make_plant
from tubempc.sim.scenarios import get_scenario, scenarios
from tubempc.vehicle.calibration import (
    TABLE1,
    Car,
    StructuralChoices,
    car_from_dict,
    car_to_toml,
    resolve_car,
)
from tubempc.vehicle.nominal import PREVIEW_KINEMATICS, NominalSettings, PreviewKinematics
from tubempc.vehicle.params import VehicleParams

log = logging.getLogger(__name__)

CALIBRATION_SEED = 0  # seed of the reproduction's identification manoeuvres
CALIBRATION_FIGURE = "calibration.png"  # the fit figure beside report.md
AUTO = "auto"  # `vehicle = "auto"`: table1 on the built-in plant, the calibrated car elsewhere
TIE_SHARE = 0.05  # candidates within 5 % of the best worst case are tied; a tie keeps "paper"
JUDGE = "std"  # the controller whose closed loops judge the structural options
FIT_ROWS = ("m", "l_f", "l_r", "I_z", "C_f", "C_r", "steer_tau", "delta_max", "delta_rate_max")


def controller_options(car: Car, nominal: NominalSettings = NominalSettings()
                       ) -> dict[str, object]:
    """The options that make a controller predict with `car` (none for Table I with the
    paper's kinematics: every controller's default, and a user's factory need not take
    them)."""
    if car.is_table1 and nominal == NominalSettings():
        return {}
    return {"params": car.params, "nominal": car.nominal(nominal)}


def options_for(name: str, car: Car) -> dict[str, object]:
    """`controller_options(car)` for the controller `name`; a user's `module:factory` that
    takes neither `params` nor `nominal` (nor **options) gets none, with a warning: it
    predicts with its own car."""
    options = controller_options(car)
    if options and ":" in name:
        signature = inspect.signature(load_factory(name, "controller"))
        kinds = {p.kind for p in signature.parameters.values()}
        if (inspect.Parameter.VAR_KEYWORD not in kinds
                and not set(options) <= set(signature.parameters)):
            log.warning("%s takes no params and nominal: it predicts with its own car, not "
                        "%s", name, car.label())
            return {}
    return options


def fit_markdown(ident: Identification) -> str:
    """The fit as Markdown: parameters, standard errors, the plant's own values, R^2, the
    steady yaw-rate gain and the limits."""
    truth = dict(ident.truth)
    lines = [f"Identified on `{ident.plant}` (seed {ident.seed}"
             + (", " + ", ".join(f"{k}={v:g}" for k, v in ident.plant_params)
                if ident.plant_params else "") + ")", "",
             "| parameter | identified | std. error | source | plant's own | error |",
             "|---|---:|---:|---|---:|---:|"]
    for name in FIT_ROWS:
        e = ident.estimate(name)
        own = truth.get(name, math.nan)
        err = f"{100 * (e.value / own - 1):+.2f} %" if own else ""
        se = f"{e.se:.3g}" if math.isfinite(e.se) else "-"
        lines.append(f"| {name} | {e.value:.6g} | {se} | {e.source} | {own:.6g} | {err} |")
    g_p, g_m = ident.steady_gain_plant, ident.steady_gain_model
    lines += ["", f"R^2 of the linear-range responses (output error): yaw rate {ident.r2_r:.4f}, "
              f"lateral velocity {ident.r2_v_y:.4f}",
              f"Steady yaw-rate gain at 80 km/h, mu 0.85: plant {g_p:.3f} 1/s, identified model "
              f"{g_m:.3f} 1/s ({100 * (g_m / g_p - 1):+.2f} %)",
              "Steady lateral limit (80 km/h ramp steer): "
              + ", ".join(f"mu {m:g}: {a:.3f} m/s^2 ({a / (m * 9.81):.3f} mu g)"
                          for m, a in ident.limits)]
    return "\n".join(lines)


def identification_figure(ident: Identification) -> Figure:
    """Measured against predicted yaw rate and lateral velocity on each linear-range record,
    and the ramp steers' lateral acceleration against steering."""
    n = len(ident.linear)
    fig = Figure(figsize=(11, 2.6 * (n + 1)), layout="constrained")
    ax = fig.subplots(n + 1, 2, squeeze=False)
    for i, (rec, (v_y, r)) in enumerate(zip(ident.linear, ident.predicted, strict=True)):
        t = np.arange(len(rec.r)) * rec.dt
        for j, (meas, pred, label) in enumerate(((rec.r, r, "r [rad/s]"),
                                                 (rec.v_y, v_y, "v_y [m/s]"))):
            ax[i, j].plot(t, meas, "k", lw=1.2, label="plant")
            ax[i, j].plot(t, pred, "C1--", lw=1.0, label="identified model")
            ax[i, j].set(xlabel="t [s]", ylabel=label, title=f"{rec.name} km/h")
            ax[i, j].legend(loc="upper right", fontsize=7)
    for rec in ident.ramps:
        ax[n, 0].plot(np.degrees(rec.delta), rec.a_y, label=rec.name)
    ax[n, 0].set(xlabel="delta [deg]", ylabel="a_y [m/s^2]", title="ramp steers")
    ax[n, 0].legend(fontsize=7)
    ax[n, 1].axis("off")
    fig.suptitle(f"Identification on {ident.plant}: R^2 yaw rate {ident.r2_r:.4f}, lateral "
                 f"velocity {ident.r2_v_y:.4f}")
    return fig


def identify_car(plant: str, plant_params: VehicleParams | None, overrides: Mapping[str, float],
                 seed: int, name: str) -> tuple[Car, Identification, StructureChoice]:
    """Identify the plant's car, then choose its structural options by the rule
    (`choose_structure`); the car carries the choice."""
    ident = identify(make_plant(plant, plant_params), seed=seed,
                     plant_params=tuple(overrides.items()))
    car = ident.car(name)
    choice = choose_structure(car, plant, plant_params)
    return car.with_choices(choice.choices), ident, choice


@dataclass(frozen=True)
class StructureChoice:
    """The rule's verdict: the choice and every candidate's per-scenario record."""

    choices: StructuralChoices
    candidates: dict[str, dict[str, object]]  # candidate -> {scenarios, failures, score_m}
    reason: str


def choose_structure(car: Car, plant: str, plant_params: VehicleParams | None = None,
                     nominal: NominalSettings = NominalSettings()) -> StructureChoice:
    """docs/method.md's rule: per preview kinematics, the Std MPC with `car` on every tuning
    scenario; fewest failures (divergence, violation), then lowest worst case of max(preview
    RMSE, CG RMSE); within TIE_SHARE of the best keeps "paper"."""
    tuning = [sc.id for sc in scenarios(tuning=True, friction=False)]
    candidates: dict[str, dict[str, object]] = {}
    rank: dict[PreviewKinematics, tuple[int, float]] = {}  # (failures, worst case [m])
    for kin in PREVIEW_KINEMATICS:
        trial = car.with_choices(StructuralChoices(kin))
        rows: dict[str, dict[str, object]] = {}
        failures, worst = 0, 0.0
        for sid in tuning:
            m = simulate(make_controller(JUDGE, **controller_options(trial, nominal)),
                         get_scenario(sid), plant=make_plant(plant, plant_params)).metrics
            violations = int(m.violation_steps)
            failed = bool(m.diverged) or violations > 0
            rmse, rmse_cg = float(m.rmse_e_y_m), float(m.rmse_e_y_cg_m)
            failures += failed
            worst = max(worst, rmse, rmse_cg) if math.isfinite(rmse + rmse_cg) else math.inf
            rows[sid] = {"rmse_e_y_m": rmse, "rmse_e_y_cg_m": rmse_cg,
                         "violation_steps": violations, "diverged": bool(m.diverged),
                         "failed": failed}
        rank[kin] = (failures, worst)
        candidates[kin] = {"scenarios": rows, "failures": failures,
                           "score_m": worst if math.isfinite(worst) else None}
        log.info("calibration: %s kinematics: %d failures, worst RMSE %.2f cm", kin, failures,
                 100 * worst)
    best = min(PREVIEW_KINEMATICS, key=lambda k: rank[k])
    paper: PreviewKinematics = "paper"
    tied = rank[paper][0] == rank[best][0] and rank[paper][1] <= (1.0 + TIE_SHARE) * rank[best][1]
    chosen = paper if tied else best
    other = next(k for k in PREVIEW_KINEMATICS if k != chosen)
    (f, s), (fo, so) = rank[chosen], rank[other]
    reason = (f"{chosen}: {f} failures, worst-case RMSE {100 * s:.2f} cm on the {len(tuning)} "
              f"tuning scenarios, against {other}: {fo} failures, {100 * so:.2f} cm"
              + (" (within 5 %: a tie keeps the paper's model)" if tied and best != paper
                 else ""))
    return StructureChoice(StructuralChoices(chosen), candidates, reason)


def calibration_document(car: Car, ident: Identification | None, choice: StructureChoice | None,
                         used: str, figure: str | None) -> dict[str, object]:
    """results.json `calibration`: the car used, the identified one against the plant's own
    parameters, the fit, the choice and why."""
    doc: dict[str, object] = {
        "used": used, "car": car.name, "params_fingerprint": car.params.fingerprint(),
        "preview_kinematics": car.choices.preview_kinematics,
        "vehicle": {k: float(getattr(car.params, k)) for k in FIT_ROWS}}
    if ident is not None:
        doc["identified"] = {k: {"value": e.value, "se": e.se if math.isfinite(e.se) else None,
                                 "source": e.source} for k, e in ident.estimates}
        doc["plant_true"] = dict(ident.truth)
        doc["fit"] = {"r2_r": ident.r2_r, "r2_v_y": ident.r2_v_y,
                      "steady_gain_plant_1ps": ident.steady_gain_plant,
                      "steady_gain_model_1ps": ident.steady_gain_model,
                      "limits": [{"mu": m, "a_y_max_mps2": a} for m, a in ident.limits]}
        doc["fit_markdown"] = fit_markdown(ident)
    if choice is not None:
        doc["choice"] = {"preview_kinematics": choice.choices.preview_kinematics,
                         "reason": choice.reason, "candidates": choice.candidates}
    if figure is not None:
        doc["figure"] = figure
    return doc


def calibrate(plant: str, seed: int = CALIBRATION_SEED) -> tuple[dict[str, object], Figure]:
    """The calibration stage's artefact: identify the plant's car, choose its structure; a
    JSON document holding the chosen car's calibration file text and the record, and the
    fit figure."""
    chosen, ident, choice = identify_car(plant, None, {}, seed, f"calibrated-{plant}")
    return ({"car_toml": car_to_toml(chosen, f"calibrated by tubempc reproduce on {plant}"),
             "record": calibration_document(chosen, ident, choice, "identified",
                                            CALIBRATION_FIGURE)},
            identification_figure(ident))


@dataclass(frozen=True)
class CalibrationResult:
    """What the calibration stage gives the later stages: the car, and results.json's
    `calibration` record."""

    car: Car
    record: dict[str, object]


def calibration_key(plant: str, code: str) -> tuple[object, ...]:
    """What keys the calibration stage on `plant` (its arguments of `stage_key`)."""
    return ("calibrate", plant, CALIBRATION_SEED, code, file_hash(Path(__file__)))


def calibration_figure(stages: Path, plant: str, code: str) -> Path:
    """Where the calibration stage keeps its fit figure, beside its artefact."""
    return stages / f"calibrate-{stage_key(*calibration_key(plant, code))[:16]}.png"


def compute_calibration(plant: str, figure: Path, tmp: str) -> None:
    """The calibration stage's work: identify and choose on `plant`, the fit figure to
    `figure` and the stage's JSON to `tmp`."""
    doc, fig = calibrate(plant)
    write_all_atomic({figure: lambda t: fig.savefig(t, dpi=110, format="png")})
    save_stage(doc, tmp)


def calibration_result(path: Path, plant: str, vehicle: str, figure: Path
                       ) -> tuple[CalibrationResult, Path | None]:
    """From the calibration stage's artefact `path` on `plant`: the car `vehicle` names, and
    the fit figure (None if it is gone)."""
    stage_doc = json.loads(path.read_text(encoding="utf-8"))
    car, used = car_for_reproduction(vehicle, plant, stage_doc)
    identified = stage_doc["record"]
    record = {**identified, **calibration_document(car, None, None, used, None),
              "identified_car": {"params_fingerprint": identified["params_fingerprint"],
                                 "preview_kinematics": identified["preview_kinematics"]}}
    if not figure.exists():
        record.pop("figure", None)
    return CalibrationResult(car, record), figure if figure.exists() else None


def car_for_reproduction(vehicle: str, plant: str, stage_doc: Mapping[str, object] | None
                         ) -> tuple[Car, str]:
    """The car `reproduce` runs with, and how it was chosen: `auto` -> table1 on the built-in
    plant, the calibrated car elsewhere; `calibrated` -> the stage's; `table1` or a file."""
    if vehicle == AUTO:
        vehicle = TABLE1 if plant == DEFAULT_PLANT else "calibrated"
    if vehicle == "calibrated":
        require(stage_doc is not None, "vehicle", "the calibration stage has not run")
        assert stage_doc is not None  # required just above
        text = str(stage_doc["car_toml"])
        return car_from_dict(tomllib.loads(text), f"calibrated-{plant}"), "calibrated"
    return resolve_car(vehicle), vehicle


def save_stage(doc: Mapping[str, object], tmp: str) -> None:
    """Write the calibration stage's JSON artefact."""
    Path(tmp).write_text(json.dumps(doc), encoding="utf-8")


def calibration_markdown(doc: Mapping[str, object]) -> str:
    """The report's calibration section."""
    lines = ["## Calibration", "",
             f"Controllers predict with `{doc['car']}` ({doc['used']}; preview kinematics "
             f"`{doc['preview_kinematics']}`, vehicle fingerprint "
             f"{str(doc['params_fingerprint'])[:12]}). Rule and defaults: docs/method.md, "
             "\"Calibration\".", ""]
    if "fit_markdown" in doc:
        lines += [str(doc["fit_markdown"]), ""]
    if "figure" in doc:
        lines += [f"![identification]({doc['figure']})", ""]
    choice = doc.get("choice")
    if isinstance(choice, Mapping):
        lines += [f"Structural choice: {choice['reason']}.", "",
                  "| candidate | scenario | RMSE e_y [cm] | RMSE e_y CG [cm] | violations | "
                  "diverged |", "|---|---|---:|---:|---:|---|"]
        for kin, cand in choice["candidates"].items():
            for sid, r in cand["scenarios"].items():
                lines.append(f"| {kin} | {sid} | {100 * r['rmse_e_y_m']:.2f} | "
                             f"{100 * r['rmse_e_y_cg_m']:.2f} | {r['violation_steps']} | "
                             f"{r['diverged']} |")
        lines.append("")
    return "\n".join(lines)


def check_vehicle_spec(vehicle: object) -> str:
    """A config's `vehicle`: "auto", "calibrated", "table1" or a calibration file name."""
    if not isinstance(vehicle, str) or not vehicle:
        raise InvalidInputError(f"vehicle: must be \"auto\", \"calibrated\", \"table1\" or a "
                                f"calibration file, got {vehicle!r}")
    if vehicle not in (AUTO, "calibrated"):
        resolve_car(vehicle)  # a bad file fails now
    return vehicle

