"""`tubempc reproduce --ablation`: which ingredient beyond the paper earns what (docs/method.md).

Ingredients of the Tube-DNN-MPC, each alone on top of the paper's controller: the consistent
residual (`iterations`), the learned linearisation (`linearise`), data aggregation (`dagger`:
rounds of collection with the Tube-DNN-MPC in the loop, retrained on the union), the rigid-body
preview kinematics (`rigid-body`: data, model and W_err of that nominal model), the steady-state
feedforward (`feedforward`), the filter coefficient (`alpha`, W_err re-estimated), the tube of
the operating point (`operating-point`: W_phys / W_err boxes by utilisation bin;
`operating-point-friction`: by utilisation bin and friction band) and the propagated nominal
state (`propagated`; not with `iterations` or `linearise`). Every
choice is made on the tuning scenarios with rules fixed in this file before any result was seen:
the alpha ingredient takes the alpha with the best tuning score, and the best combination grows
greedily from the paper's controller. The table is then run on the two evaluation scenarios and
the two off-centre ones, all on the reproduction's plant (`Inputs.plant`). Every artefact is a
cached stage of `reproduce`.
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypedDict

import numpy as np

from tubempc.control.bound import save_bound
from tubempc.control.interface import Controller
from tubempc.control.tube_mpc import FIT_SHARE
from tubempc.experiments.config import ReproduceConfig
from tubempc.experiments.stages import cached_stage, file_hash, stage_key
from tubempc.learning.config import TrainingConfig
from tubempc.sim.plants import DEFAULT_PLANT
from tubempc.sim.scenarios import (
    EVALUATION_SCENARIOS,
    MATCHED_SCENARIOS,
    OFF_CENTRE_SCENARIOS,
    scenarios,
)
from tubempc.training.collect import PlantSpec
from tubempc.vehicle.nominal import NominalSettings
from tubempc.vehicle.params import VehicleParams
from tubempc.vehicle.speed_grid import SPEED_GRID, grid_speed

if TYPE_CHECKING:
    from tubempc.learning.inference import ResidualModel
    from tubempc.training.dataset import Dataset

log = logging.getLogger(__name__)

TABLE_SCENARIOS = (*EVALUATION_SCENARIOS, *MATCHED_SCENARIOS, *OFF_CENTRE_SCENARIOS)
INGREDIENTS = ("iterations", "linearise", "dagger", "rigid-body", "feedforward", "alpha",
               "operating-point", "operating-point-friction", "propagated", "fit")
STEP_P99_LIMIT_MS = 2.0  # the real-time bar
BASELINES = ("std", "tube")


@dataclass(frozen=True)
class Variant:
    """One row of the ablation: a controller and the ingredients it uses."""

    controller: str  # "std", "tube" or "tube-dnn"
    rigid_body: bool = False
    feedforward: bool = False
    dagger: bool = False
    iterations: int = 1
    linearise: bool = False
    alpha: float | None = None  # None: the reproduction's alpha
    operating_point: bool = False
    friction_bands: bool = False  # with operating_point: the boxes by utilisation and friction
    propagated: bool = False
    fit: bool = False  # the tube cut to fit half of each whole bound (both tube controllers'
    # default, `control.tube_mpc.FIT_SHARE`); without it the tube is uncut (the paper's)

    @property
    def compatible(self) -> bool:
        """Whether the controller takes these ingredients together (a propagated nominal
        state plans one QP from x_bar: not the iterated or linearised variants; the learned
        plan has no Eq. 9 filter, its W_err being the rollout's: no alpha)."""
        return not ((self.propagated and (self.iterations > 1 or self.linearise))
                    or (self.linearise and self.alpha not in (None, 0.0)))

    @property
    def name(self) -> str:
        """"tube-dnn-paper", or the controller followed by "+ingredient" per ingredient."""
        parts = [p for p, on in (("iterations", self.iterations > 1),
                                 ("linearise", self.linearise), ("dagger", self.dagger),
                                 ("rigid-body", self.rigid_body),
                                 ("feedforward", self.feedforward),
                                 ("operating-point", self.operating_point
                                  and not self.friction_bands),
                                 ("operating-point-friction", self.friction_bands),
                                 ("propagated", self.propagated), ("fit", self.fit)) if on]
        if self.alpha is not None:
            parts.append(f"alpha={self.alpha:g}")
        if not parts:
            return "tube-dnn-paper" if self.controller == "tube-dnn" else self.controller
        return "+".join([self.controller, *parts])

    def with_ingredient(self, ingredient: str, iterations: int, alpha: float) -> Variant:
        """This variant plus `ingredient` (one of `INGREDIENTS`)."""
        return {"iterations": lambda: replace(self, iterations=iterations),
                "linearise": lambda: replace(self, linearise=True),
                "dagger": lambda: replace(self, dagger=True),
                "rigid-body": lambda: replace(self, rigid_body=True),
                "feedforward": lambda: replace(self, feedforward=True),
                "alpha": lambda: replace(self, alpha=alpha),
                "operating-point": lambda: replace(self, operating_point=True,
                                                   friction_bands=False),
                "operating-point-friction": lambda: replace(self, operating_point=True,
                                                            friction_bands=True),
                "propagated": lambda: replace(self, propagated=True),
                "fit": lambda: replace(self, fit=True)}[ingredient]()


DEFAULT_TUBE_DNN = Variant("tube-dnn", feedforward=True, fit=True)  # the package's `tube-dnn`
# (its tube cut to fit: issue 30's rule; the feedforward: round 3 of the design rule)


@dataclass(frozen=True)
class Score:
    """A variant on the tuning scenarios: the means the choices use."""

    rmse_e_y_m: float  # mean over the scenarios of RMSE e_y at the preview point
    rmse_e_y_cg_m: float  # mean RMSE e_y at the CG
    step_p99_ms: float  # median over the runs of the step-time p99

    @staticmethod
    def of(metrics: Iterable[dict[str, object]]) -> Score:
        """The score of a variant's metrics on the tuning scenarios."""
        m = list(metrics)
        return Score(float(np.mean([r["rmse_e_y_m"] for r in m])),
                     float(np.mean([r["rmse_e_y_cg_m"] for r in m])),
                     float(np.median([r["step_time_p99_ms"] for r in m])))


def admissible(score: Score, tube_cg_m: float) -> bool:
    """The selection rule's side conditions: a CG error no worse than the Tube-MPC's with the
    same nominal model, and a step p99 under the real-time bar."""
    return score.rmse_e_y_cg_m <= tube_cg_m and score.step_p99_ms < STEP_P99_LIMIT_MS


def greedy_combination(start: Variant, ingredients: Iterable[str],
                       add: Callable[[Variant, str], Variant],
                       score: Callable[[Variant], Score],
                       tube_cg_m: Callable[[Variant], float]
                       ) -> tuple[Variant, list[dict[str, object]]]:
    """Forward selection: from `start`, add the ingredient whose variant has the lowest tuning
    RMSE e_y among the admissible ones, while that lowers the RMSE; (best, steps taken).
    Ingredients the current best does not take together with (`Variant.compatible`) are
    skipped."""
    best, best_score = start, score(start)
    left = list(ingredients)
    path: list[dict[str, object]] = [{"variant": start.name, **asdict(best_score)}]
    while left:
        tried = {i: v for i in left if (v := add(best, i)).compatible}
        scores = {i: score(v) for i, v in tried.items()}
        ok = [i for i in tried if admissible(scores[i], tube_cg_m(tried[i]))]
        if not ok:
            break
        pick = min(ok, key=lambda i: scores[i].rmse_e_y_m)
        if scores[pick].rmse_e_y_m >= best_score.rmse_e_y_m:
            break
        best, best_score = tried[pick], scores[pick]
        left.remove(pick)
        path.append({"variant": best.name, **asdict(best_score)})
    return best, path


class _RunCache(TypedDict, total=False):
    """`Inputs.cache`: what one ablation run remembers."""

    paths: dict[tuple[object, ...], Path]  # `_once`: a stage's artefact by its key
    models: dict[tuple[bool, bool], tuple[Path, Path]]  # `model_and_data` by its arguments
    rounds: dict[str, list[Path]]  # the DAgger rounds' collections per model tag
    seconds: dict[str, float]  # time spent per kind of stage
    cached: set[str]  # the stages reused from an earlier run


@dataclass(frozen=True)
class Inputs:
    """What the ablation starts from: the reproduction's artefacts and settings."""

    stages: Path
    code: str
    config: ReproduceConfig
    dataset_path: Path  # the main collection
    model_path: Path  # the main (paper) model
    w_phys_path: Path
    plant: PlantSpec = PlantSpec()  # the plant of every closed loop and collection
    force: bool = False  # redo every stage
    cache: _RunCache = field(default_factory=_RunCache, compare=False)  # memo of this run


def _nominal(rigid_body: bool) -> NominalSettings:
    return NominalSettings(preview_kinematics="rigid-body") if rigid_body else NominalSettings()


def _retrain_config(inputs: Inputs) -> TrainingConfig:
    a = inputs.config.ablation
    return replace(inputs.config.train, epochs=a.retrain_epochs, patience=a.patience)


def _train_stage(inputs: Inputs, name: str, data_path: Path, rigid_body: bool,
                 alpha: float) -> Path:
    from tubempc.learning.model_file import save_model
    from tubempc.training.dataset import load_dataset
    from tubempc.training.pipeline import train_model

    nominal, cfg = _nominal(rigid_body), _retrain_config(inputs)
    ctrl = inputs.config.controllers

    def train(tmp: str) -> None:
        ds = load_dataset(data_path, nominal, VehicleParams())
        model, _ = train_model(ds, cfg, nominal, alpha=alpha, statistic=ctrl.statistic,
                               progress=False)
        save_model(tmp, model)

    path, seconds, cached = cached_stage(inputs.stages, name, stage_key(name, asdict(cfg), alpha,
                                                        ctrl.statistic, file_hash(data_path),
                                                        inputs.code),
                              ".safetensors", train, inputs.force)
    _note(inputs, "train", seconds, cached)
    return path


def _once(inputs: Inputs, key: tuple[object, ...], compute: Callable[[], Path]) -> Path:
    """`compute()` the first time `key` is asked for in this run (so `force` redoes a stage
    once, not at every use)."""
    memo = inputs.cache.setdefault("paths", {})
    if key not in memo:
        memo[key] = compute()
    return memo[key]


def _note(inputs: Inputs, stage: str, seconds: float, cached: bool) -> None:
    spent = inputs.cache.setdefault("seconds", {})
    spent[stage] = spent.get(stage, 0.0) + seconds
    if cached:
        inputs.cache.setdefault("cached", set()).add(f"ablation-{stage}")


def base_data(inputs: Inputs, rigid_body: bool) -> Path:
    """The collection a model variant starts from: the main one, or the same episodes with
    the rigid-body Std MPC in the loop (its nominal model defines the residual targets)."""
    if not rigid_body:
        return inputs.dataset_path
    return _once(inputs, ("data-rb",), lambda: _collect_rb(inputs))


def _collect_rb(inputs: Inputs) -> Path:
    from tubempc.training.dataset import collect_dataset, save_dataset

    d = inputs.config.data
    path, seconds, cached = cached_stage(
        inputs.stages, "ablation-collect-rb", stage_key("ablation-collect-rb", d.episodes, d.seed,
                                                   inputs.code), ".npz",
        lambda tmp: save_dataset(collect_dataset(n_episodes=d.episodes, seed=d.seed,
                                                 workers=d.workers, nominal=_nominal(True),
                                                 progress=False, plant=inputs.plant), tmp),
        inputs.force)
    _note(inputs, "collect", seconds, cached)
    return path


def model_and_data(inputs: Inputs, rigid_body: bool, dagger: bool) -> tuple[Path, Path]:
    """(model file, its training data) of a model variant; DAgger rounds chain on the model
    of the previous round (round r draws its episodes from the data seed + r)."""
    from tubempc.training.dataset import aggregate, load_dataset, save_dataset

    memo = inputs.cache.setdefault("models", {})
    if (rigid_body, dagger) in memo:
        return memo[(rigid_body, dagger)]
    alpha = inputs.config.controllers.alpha
    data = base_data(inputs, rigid_body)
    if not dagger:
        model = (inputs.model_path if not rigid_body else
                 _train_stage(inputs, "ablation-train-rb", data, True, alpha))
    else:
        a, d = inputs.config.ablation, inputs.config.data
        model, _ = model_and_data(inputs, rigid_body, False)
        nominal = _nominal(rigid_body)
        tag = "rb" if rigid_body else "paper"
        for r in range(1, a.dagger_rounds + 1):
            def collect(tmp: str, data: Path = data, model: Path = model, r: int = r) -> None:
                ds = load_dataset(data, nominal, VehicleParams())
                save_dataset(aggregate(ds, model, a.dagger_episodes, d.seed + r, d.workers,
                                       nominal=nominal, options=_tube_options(inputs),
                                       progress=False, plant=inputs.plant), tmp)

            name = f"ablation-dagger-{tag}-{r}"
            data, seconds, cached = cached_stage(inputs.stages, name,
                                      stage_key(name, a.dagger_episodes, d.seed + r,
                                           asdict(inputs.config.controllers), file_hash(data),
                                           file_hash(model), inputs.code),
                                      ".npz", collect, inputs.force)
            _note(inputs, "collect", seconds, cached)
            model = _train_stage(inputs, f"ablation-train-dagger-{tag}-{r}", data, rigid_body,
                                 alpha)
            inputs.cache.setdefault("rounds", {}).setdefault(tag, []).append(data)
    memo[(rigid_body, dagger)] = (model, data)
    return model, data


def _tube_options(inputs: Inputs) -> dict[str, object]:
    ctrl = inputs.config.controllers
    return {"statistic": ctrl.statistic, "lqr": ctrl.lqr}


def relabelled_model(inputs: Inputs, rigid_body: bool, dagger: bool, alpha: float) -> Path:
    """The model variant's file with W_err re-estimated for `alpha` (same weights)."""
    model_path, data_path = model_and_data(inputs, rigid_body, dagger)
    if math.isclose(alpha, inputs.config.controllers.alpha):
        return model_path
    return _once(inputs, ("alpha", rigid_body, dagger, alpha),
                 lambda: _relabel(inputs, model_path, data_path, rigid_body, alpha))


def _relabel(inputs: Inputs, model_path: Path, data_path: Path, rigid_body: bool,
             alpha: float) -> Path:
    from tubempc.learning.model_file import load_model, save_model
    from tubempc.training.dataset import load_dataset
    from tubempc.training.pipeline import assess_model

    nominal, params = _nominal(rigid_body), VehicleParams()

    def relabel(tmp: str) -> None:
        model, _ = assess_model(load_model(model_path, nominal, params),
                                load_dataset(data_path, nominal, params), nominal, params,
                                alpha=alpha, statistic=inputs.config.controllers.statistic)
        save_model(tmp, model)

    path, seconds, cached = cached_stage(inputs.stages, "ablation-alpha",
                              stage_key("ablation-alpha", alpha, file_hash(model_path),
                                   file_hash(data_path), inputs.config.controllers.statistic,
                                   inputs.code), ".safetensors", relabel, inputs.force)
    _note(inputs, "relabel", seconds, cached)
    return path


def w_phys_file(inputs: Inputs, rigid_body: bool) -> Path:
    """W_phys of the nominal model: the main one, or measured again under the rigid-body
    kinematics (same episodes and seed)."""
    if not rigid_body:
        return inputs.w_phys_path
    return _once(inputs, ("w_phys-rb",), lambda: _w_phys_rb(inputs))


def _w_phys_rb(inputs: Inputs) -> Path:
    from tubempc.training.collect import Envelope, measure_w_phys

    d = inputs.config.data
    path, seconds, cached = cached_stage(
        inputs.stages, "ablation-bound-rb",
        stage_key("ablation-bound-rb", d.w_phys_episodes, d.w_phys_seed, inputs.code), ".json",
        lambda tmp: save_bound(measure_w_phys(Envelope(), d.w_phys_episodes, d.w_phys_seed,
                                              d.workers, nominal=_nominal(True),
                                              progress=False, plant=inputs.plant), tmp),
        inputs.force)
    _note(inputs, "bound", seconds, cached)
    return path


def controller_for(inputs: Inputs, v: Variant) -> Controller:
    """A fresh controller of variant `v` (the paper's by its own name)."""
    from tubempc.control import make_controller

    nominal = _nominal(v.rigid_body)
    if v.controller == "std":
        return make_controller("std", nominal=nominal, feedforward=v.feedforward)
    options = {**_tube_options(inputs), "nominal": nominal, "feedforward": v.feedforward,
               "operating_point": v.operating_point, "friction_bands": v.friction_bands,
               "nominal_state": "propagated" if v.propagated else "measured",
               "fit_share": FIT_SHARE if v.fit else None, "fit_path_room": False}
    if v.controller == "tube":
        return make_controller("tube", w_phys_file=w_phys_file(inputs, v.rigid_body), **options)
    alpha = inputs.config.controllers.alpha if v.alpha is None else v.alpha
    model = relabelled_model(inputs, v.rigid_body, v.dagger, alpha)
    if v.name == "tube-dnn-paper":
        return make_controller("tube-dnn-paper", model_file=model, alpha=alpha,
                               **_tube_options(inputs))
    if v.linearise:  # the learned plan: alpha 0, that of its W_err (the rollout's)
        return make_controller("tube-dnn-ltv", model_file=model, alpha=0.0,
                               iterations=v.iterations, **options)
    return make_controller("tube-dnn", model_file=model, alpha=alpha, iterations=v.iterations,
                           **options)


def metrics_of(inputs: Inputs, v: Variant, scenario_ids: Iterable[str]
               ) -> dict[str, dict[str, object]]:
    """Closed-loop metrics of `v` per scenario (one cached stage per variant and scenario; the
    runs are sequential in this process, so their step times are comparable)."""
    from tubempc.sim.closed_loop import simulate
    from tubempc.sim.scenarios import get_scenario

    out: dict[str, dict[str, object]] = {}
    for sid in scenario_ids:
        def run(tmp: str, sid: str = sid) -> None:
            result = simulate(controller_for(inputs, v), get_scenario(sid),
                              plant=inputs.plant.make())
            Path(tmp).write_text(json.dumps(dict(result.metrics, variant=v.name)))

        files = [] if v.controller == "std" else [
            file_hash(w_phys_file(inputs, v.rigid_body)) if v.controller == "tube" else
            file_hash(relabelled_model(inputs, v.rigid_body, v.dagger,
                                        inputs.config.controllers.alpha if v.alpha is None
                                        else v.alpha))]
        name = f"ablation-sim-{v.name}-{sid}"
        path, seconds, cached = cached_stage(inputs.stages, name,
                                       stage_key(name, asdict(v),
                                                 asdict(inputs.config.controllers), files,
                                                 inputs.code), ".json", run, inputs.force)
        _note(inputs, "simulate", seconds, cached)
        out[sid] = json.loads(path.read_text())
    return out


def dagger_errors(inputs: Inputs) -> dict[str, object]:
    """One-step residual RMSE per component on the states the controllers visit: the paper
    model on the first round's data (its own states), and the paper model and the final
    DAgger model on a fresh collection with the final DAgger model in the loop."""
    from tubempc.training.dataset import collect_dataset, save_dataset

    a, d = inputs.config.ablation, inputs.config.data
    final, _ = model_and_data(inputs, False, True)
    seed = d.seed + a.dagger_rounds + 1
    name = "ablation-dagger-measure"
    path, seconds, cached = cached_stage(
        inputs.stages, name, stage_key(name, a.dagger_episodes, seed,
                                  asdict(inputs.config.controllers), file_hash(final),
                                  inputs.code),
        ".npz", lambda tmp: save_dataset(collect_dataset(
            n_episodes=a.dagger_episodes, seed=seed, workers=d.workers, controller="tube-dnn",
            options={**_tube_options(inputs), "model_file": str(final)},
            progress=False, plant=inputs.plant), tmp), inputs.force)
    _note(inputs, "collect", seconds, cached)
    first_round = inputs.cache["rounds"]["paper"][0]
    name = "ablation-dagger-errors"
    key = stage_key(name, file_hash(path), file_hash(final), file_hash(inputs.model_path),
                    file_hash(first_round), file_hash(inputs.dataset_path), inputs.code)
    errors, seconds, cached = cached_stage(
        inputs.stages, name, key, ".json", lambda tmp: Path(tmp).write_text(json.dumps(
            _dagger_rmse(inputs, path, final, first_round))), inputs.force)
    _note(inputs, "dagger-errors", seconds, cached)
    return json.loads(errors.read_text())


def _dagger_rmse(inputs: Inputs, fresh_path: Path, final: Path, first_round: Path
                 ) -> dict[str, object]:
    """`dagger_errors`' figures from its collections and models."""
    from tubempc.learning.model_file import load_model
    from tubempc.training.dataset import load_dataset

    nominal, params = NominalSettings(), VehicleParams()
    paper = load_model(inputs.model_path, nominal, params)
    dagger = load_model(final, nominal, params)
    round1 = load_dataset(first_round, nominal, params)
    fresh = load_dataset(fresh_path, nominal, params)
    main = load_dataset(inputs.dataset_path, nominal, params)
    main_meta: dict[str, Any] = main.meta  # the data set's JSON metadata
    round1_rows = round1.episode >= int(main_meta["episodes"])

    def rmse(model: ResidualModel, ds: Dataset, rows: slice | np.ndarray = slice(None)
             ) -> list[float]:
        return np.sqrt(np.mean((ds.w[rows] - model.predict(ds.xi[rows])) ** 2, axis=0)).tolist()

    return {"paper_model_on_its_own_states": rmse(paper, round1, round1_rows),
            "paper_model_on_final_states": rmse(paper, fresh),
            "dagger_model_on_its_own_states": rmse(dagger, fresh),
            "zero_on_final_states": np.sqrt(np.mean(fresh.w ** 2, axis=0)).tolist(),
            "rows": {"round1": int(round1_rows.sum()), "fresh": len(fresh.w)}}


def run_ablation(inputs: Inputs) -> dict[str, object]:
    """Choose on the tuning scenarios, then measure the table; the `ablation` entry of
    results.json and what the report needs (`notes`)."""
    a = inputs.config.ablation
    tuning = [s.id for s in scenarios(tuning=True, friction=False)][:a.tuning_scenarios]
    scores: dict[str, Score] = {}

    def score(v: Variant) -> Score:
        if v.name not in scores:
            log.info("ablation: tuning %s", v.name)
            scores[v.name] = Score.of(metrics_of(inputs, v, tuning).values())
        return scores[v.name]

    def tube_cg(v: Variant) -> float:
        return score(Variant("tube", rigid_body=v.rigid_body)).rmse_e_y_cg_m

    paper = Variant("tube-dnn")
    alpha_rows = [paper.with_ingredient("alpha", a.iterations, x) for x in a.alphas]
    ok_alphas = [v for v in alpha_rows if admissible(score(v), tube_cg(v))]
    chosen_alpha = (min(ok_alphas, key=lambda v: score(v).rmse_e_y_m).alpha if ok_alphas
                    else a.alphas[0])
    assert chosen_alpha is not None  # the alpha rows set it

    def add(v: Variant, ingredient: str) -> Variant:
        return v.with_ingredient(ingredient, a.iterations, chosen_alpha)

    best, path = greedy_combination(paper, INGREDIENTS, add, score, tube_cg)
    alone = [add(paper, i) for i in INGREDIENTS if i != "alpha"]
    rows = [paper, *alone, *alpha_rows]
    for v in (best, DEFAULT_TUBE_DNN):
        if v not in rows:
            rows.append(v)
    rows += [Variant(c, **kw) for kw in ({}, {"rigid_body": True}, {"feedforward": True})
             for c in BASELINES]
    rows += [Variant("tube", fit=True), Variant("tube", operating_point=True),
             Variant("tube", operating_point=True, friction_bands=True),
             Variant("tube", propagated=True)]
    table = {}
    for v in rows:
        log.info("ablation: table %s", v.name)
        table[v.name] = metrics_of(inputs, v, TABLE_SCENARIOS[:a.table_scenarios])
    notes: dict[str, Any] = {
        "tuning_scenarios": tuning,
        "tuning_scores": {k: asdict(s) for k, s in scores.items()},
        "chosen_alpha": chosen_alpha, "greedy_path": path, "best": best.name,
        "rows": [v.name for v in rows],
        "tube_reference": {v.name: Variant("tube", rigid_body=v.rigid_body).name for v in rows},
        "dagger_errors": dagger_errors(inputs),
        "jacobian_check": (plant_jacobian_check(inputs.model_path, inputs.dataset_path)
                           if inputs.plant == PlantSpec(DEFAULT_PLANT) else None),
        "stage_seconds": dict(inputs.cache.get("seconds", {})),
        "cached_stages": sorted(inputs.cache.get("cached", set())),
    }
    notes["verdict"] = verdict(table, best.name, notes["tube_reference"])
    return {"ablation": table, "ablation_notes": notes}


def reduction_pct(table: dict[str, dict[str, dict[str, Any]]], row: str, tube: str,
                  sid: str) -> float:
    """Lateral-RMSE reduction of `row` against the Tube-MPC row `tube` on `sid` [%]."""
    return 100.0 * (1.0 - float(table[row][sid]["rmse_e_y_m"])
                    / float(table[tube][sid]["rmse_e_y_m"]))


def verdict(table: dict[str, dict[str, dict[str, Any]]], best: str,
            tube_reference: dict[str, str]) -> dict[str, object]:
    """The issue's bar for the best variant, and whether it wins across the table against the
    paper's controller (lower RMSE e_y at the preview point and at the CG on every condition,
    step p99 under the bar everywhere), which alone would make it the default."""
    from tubempc.experiments.report import PAPER_REDUCTION_PCT

    tube = tube_reference[best]
    b, p, t = table[best], table["tube-dnn-paper"], table[tube]
    bar = {sid: {"reduction_pct": reduction_pct(table, best, tube, sid),
                 "paper_pct": PAPER_REDUCTION_PCT[sid],
                 "cg_not_worse": b[sid]["rmse_e_y_cg_m"] <= t[sid]["rmse_e_y_cg_m"],
                 "step_p99_ms": b[sid]["step_time_p99_ms"]}
           for sid in EVALUATION_SCENARIOS}
    bar_met = all(r["reduction_pct"] >= r["paper_pct"] and r["cg_not_worse"]
                  and r["step_p99_ms"] < STEP_P99_LIMIT_MS for r in bar.values())
    wins = {sid: bool(b[sid]["rmse_e_y_m"] < p[sid]["rmse_e_y_m"]
                      and b[sid]["rmse_e_y_cg_m"] < p[sid]["rmse_e_y_cg_m"]
                      and b[sid]["step_time_p99_ms"] < STEP_P99_LIMIT_MS)
            for sid in b}
    return {"bar": bar, "bar_met": bar_met, "wins_vs_paper": wins,
            "becomes_default": best != "tube-dnn-paper" and all(wins.values())}


JACOBIAN_STEPS = (1e-3, 1e-4, 1e-3, 1e-4, 1e-4)  # central differences [m, rad, m/s, rad/s, rad]


def plant_residual_jacobian(xi: np.ndarray, nominal: NominalSettings = NominalSettings(),
                            params: VehicleParams = VehicleParams()) -> np.ndarray:
    """d w / d (x, u) (4, 5) of the plant's one-step residual map w(x, u) = x+ - A_d x - B_d u
    at the feature row `xi` (7,), by central differences (`JACOBIAN_STEPS`). The plant starts on
    a straight road from a pose with those tracking errors, its hidden states at their steady
    values for (x, u) (actual steering = command, no wheel slip, load transfer at
    a_y = v_x r), and coasts for one step."""
    from tubempc.learning.features import Feature
    from tubempc.reference.paths import path_from_curvature
    from tubempc.reference.preview import tracking_errors
    from tubempc.vehicle.nominal import N_X
    from tubempc.vehicle.plant import Plant, PlantState, initial_plant_state

    road = path_from_curvature(np.array([0.0, 4000.0]), np.zeros(2))
    plant, Ts, t_pre = Plant(params), nominal.Ts, nominal.t_pre
    v_x, mu = float(xi[Feature.V_X]), float(xi[Feature.MU])
    m = nominal.model(grid_speed(v_x, SPEED_GRID), params)

    def residual(z: np.ndarray) -> np.ndarray:
        e_y, e_phi, v_y, r, u = z
        s = initial_plant_state(100.0, e_y - t_pre * v_x * np.sin(e_phi), e_phi, v_x, params)
        s[PlantState.V_Y], s[PlantState.R], s[PlantState.DELTA] = v_y, r, u
        s[PlantState.A_Y_LT] = v_x * r
        new = plant.step(s, float(u), 0.0, mu, Ts).state
        err = tracking_errors(new[PlantState.X], new[PlantState.Y], new[PlantState.PSI],
                              new[PlantState.V_X], road, t_pre, 100.0)
        return (np.array([err.e_y, err.e_phi, new[PlantState.V_Y], new[PlantState.R]])
                - m.A_d @ z[:N_X] - m.B_d[:, 0] * u)

    z = np.asarray(xi, dtype=float)[[*range(N_X), Feature.DELTA_F]]
    J = np.empty((N_X, len(z)))
    for j, h in enumerate(JACOBIAN_STEPS):
        dz = np.zeros(len(z))
        dz[j] = h
        J[:, j] = (residual(z + dz) - residual(z - dz)) / (2 * h)
    return J


def plant_jacobian_check(model_path: Path, dataset_path: Path, n_samples: int = 200,
                         seed: int = 0) -> dict[str, object]:
    """The network's Jacobian d w_hat / d (x, u) against `plant_residual_jacobian` (the
    built-in two-track plant with Table I's parameters: it sets that plant's hidden states) at
    `n_samples` feature rows drawn from the test episodes: medians over the rows of
    |J_net - J_plant| (the learned slopes' error) and of |J_plant| (what planning with A_d,
    B_d alone misses), and per input both as a share of the column norm of [A_d, B_d]."""
    from tubempc.learning.features import Feature
    from tubempc.learning.model_file import load_model
    from tubempc.training.dataset import load_dataset
    from tubempc.vehicle.nominal import N_X

    nominal, params = NominalSettings(), VehicleParams()
    model = load_model(model_path, nominal, params)
    ds = load_dataset(dataset_path, nominal, params)
    test = np.flatnonzero(ds.rows("test"))
    rows = np.random.default_rng(seed).choice(test, size=min(n_samples, len(test)),
                                              replace=False)
    cols = [*range(N_X), int(Feature.DELTA_F)]
    gap, size, scale = [], [], []
    for i in rows:
        J_plant = plant_residual_jacobian(ds.xi[i], nominal, params)
        gap.append(np.abs(model.jacobian(ds.xi[i], cols) - J_plant))
        size.append(np.abs(J_plant))
        m = nominal.model(grid_speed(float(ds.xi[i, Feature.V_X]), SPEED_GRID), params)
        scale.append(np.linalg.norm(np.hstack([m.A_d, m.B_d]), axis=0))
    g, p = np.median(gap, axis=0), np.median(size, axis=0)
    ref = np.median(scale, axis=0)
    return {"rows": len(rows), "inputs": ["e_y", "e_phi", "v_y", "r", "delta_f"],
            "median_abs_gap": g.tolist(), "median_abs_plant": p.tolist(),
            "gap_share_by_input": (np.linalg.norm(g, axis=0) / ref).tolist(),
            "plant_share_by_input": (np.linalg.norm(p, axis=0) / ref).tolist()}
