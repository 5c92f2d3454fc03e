"""`tubempc reproduce --ablation`: which ingredient beyond the paper earns what (docs/method.md).

Ingredients of the Tube-DNN-MPC, each alone on top of the paper's controller: the consistent
residual (`iterations`), the learned linearisation (`linearise`), data aggregation (`dagger`:
rounds of collection with the Tube-DNN-MPC in the loop, retrained on the union), the rigid-body
preview kinematics (`rigid-body`: data, model and W_err of that nominal model), the steady-state
feedforward (`feedforward`), the filter coefficient (`alpha`, W_err re-estimated), the tube of
the operating point (`operating-point`: W_phys / W_err boxes by utilisation bin;
`operating-point-friction`: by utilisation bin and friction band), the propagated nominal
state (`propagated`; not with `iterations` or `linearise`), the tube cut to fit (`fit`) and the
global box calibrated jointly over the four components (`joint`). Every
choice is made on the tuning scenarios with rules fixed in this file before any result was seen:
the alpha ingredient takes the alpha with the best tuning score, and the best combination grows
greedily from the paper's controller. The table is then run on the two evaluation scenarios and
the two off-centre ones, all on the reproduction's plant (`Inputs.plant`). Every artefact is a
cached stage (`stages.Stage`) in the reproduction's stage folder, run by the ablation's own
`stages.StageRunner` the first time a variant needs it: those of fixed name are declared in
`ablation_stages`, the closed loops and the re-estimated W_err per variant in `sim_stage` and
`relabel_stage`. `run_ablation` returns the table, its notes and that run (`AblationResult`);
`ablation_markdown` is its section of report.md.
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from tubempc.control.bound import save_bound
from tubempc.control.interface import Controller
from tubempc.control.tube_mpc import FIT_SHARE
from tubempc.experiments.config import ReproduceConfig
from tubempc.experiments.stages import Stage, StageRun, StageRunner, file_hash
from tubempc.experiments.tables import COMPONENTS, PAPER_REDUCTION_PCT, cell
from tubempc.learning.config import TrainingConfig
from tubempc.sim.plants import DEFAULT_PLANT
from tubempc.sim.scenarios import (
    EVALUATION_SCENARIOS,
    MATCHED_SCENARIOS,
    OFF_CENTRE_SCENARIOS,
    get_scenario,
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
               "operating-point", "operating-point-friction", "propagated", "fit", "joint")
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
    joint: bool = False  # the global box calibrated jointly over the four components
    # (`joint_box`, the Tube-DNN-MPC's default since round 6); without it per component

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
                                 ("propagated", self.propagated), ("fit", self.fit),
                                 ("joint", self.joint)) if on]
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
                "fit": lambda: replace(self, fit=True),
                "joint": lambda: replace(self, joint=True)}[ingredient]()


DEFAULT_TUBE_DNN = Variant("tube-dnn", feedforward=True, fit=True, joint=True)  # the package's
# `tube-dnn` (its tube cut to fit: issue 30's rule; the feedforward: round 3 of the design rule;
# the joint box: round 6)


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

        def values(key: str) -> np.ndarray:
            return np.array([r[key] for r in m], dtype=np.float64)

        return Score(float(values("rmse_e_y_m").mean()), float(values("rmse_e_y_cg_m").mean()),
                     float(np.median(values("step_time_p99_ms"))))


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


@dataclass(frozen=True)
class Inputs:
    """What the ablation starts from: the reproduction's artefacts and settings; the context
    of the ablation's stages (`stages.StageContext`), with the runner of this ablation run and
    the artefacts it has so far by stage name."""

    stages: Path
    code: str
    config: ReproduceConfig
    dataset_path: Path  # the main collection
    model_path: Path  # the main (paper) model
    w_phys_path: Path
    plant: PlantSpec = PlantSpec()  # the plant of every closed loop and collection
    force: bool = False  # redo every stage
    runner: StageRunner = field(default_factory=lambda: StageRunner(announce=False),
                                compare=False)  # runs each stage once in this run
    artefacts: dict[str, Path] = field(default_factory=dict, compare=False)
    relabelled: dict[tuple[bool, bool, float], Path] = field(default_factory=dict,
                                                             compare=False)  # its memo

    @property
    def folder(self) -> Path:
        return self.stages


def _nominal(rigid_body: bool) -> NominalSettings:
    return NominalSettings(preview_kinematics="rigid-body") if rigid_body else NominalSettings()


def _retrain_config(inputs: Inputs) -> TrainingConfig:
    a = inputs.config.ablation
    return replace(inputs.config.train, epochs=a.retrain_epochs, patience=a.patience)


def _tag(rigid_body: bool) -> str:
    return "rb" if rigid_body else "paper"


def ablation_stages(config: ReproduceConfig) -> list[Stage[Inputs]]:
    """The ablation's stages of fixed name, each run when a variant first needs it
    (`_artefact`): the rigid-body collection, W_phys and model, the DAgger rounds of both
    models (collection with the previous round's model in the loop, then retraining on the
    union), and the DAgger measurement. The closed loops (`sim_stage`) and the W_err
    re-estimated per alpha (`relabel_stage`) are declared per variant."""
    rounds = range(1, config.ablation.dagger_rounds + 1)
    return [
        Stage("ablation-collect-rb", ".npz", _collect_rb_key, _collect_rb, kind="collect"),
        Stage("ablation-bound-rb", ".json", _bound_rb_key, _bound_rb, kind="bound"),
        _train_stage("ablation-train-rb", lambda i: base_data(i, True), True),
        *(s for rb in (False, True) for r in rounds for s in _dagger_round(rb, r)),
        Stage("ablation-dagger-measure", ".npz", _measure_key, _measure, kind="collect"),
        Stage("ablation-dagger-errors", ".json", _errors_key, _errors, kind="dagger-errors"),
    ]


def _artefact(inputs: Inputs, name: str) -> Path:
    """The artefact of the ablation's stage `name` (`ablation_stages`), run the first time it
    is asked for."""
    if name not in inputs.artefacts:
        (stage,) = (s for s in ablation_stages(inputs.config) if s.name == name)
        inputs.runner.run(stage, inputs)
    return inputs.artefacts[name]


def _collect_rb_key(i: Inputs) -> tuple[object, ...]:
    d = i.config.data
    return ("ablation-collect-rb", d.episodes, d.seed, i.code)


def _collect_rb(i: Inputs, tmp: str) -> None:
    from tubempc.training.dataset import collect_dataset, save_dataset

    d = i.config.data
    save_dataset(collect_dataset(n_episodes=d.episodes, seed=d.seed, workers=d.workers,
                                 nominal=_nominal(True), progress=False, plant=i.plant), tmp)


def _bound_rb_key(i: Inputs) -> tuple[object, ...]:
    d = i.config.data
    return ("ablation-bound-rb", d.w_phys_episodes, d.w_phys_seed, i.code)


def _bound_rb(i: Inputs, tmp: str) -> None:
    from tubempc.training.collect import Envelope, measure_w_phys

    d = i.config.data
    save_bound(measure_w_phys(Envelope(), d.w_phys_episodes, d.w_phys_seed, d.workers,
                              nominal=_nominal(True), progress=False, plant=i.plant), tmp)


def _train_stage(name: str, data: Callable[[Inputs], Path], rigid_body: bool
                 ) -> Stage[Inputs]:
    """A model retrained (`_retrain_config`) on the collection `data` gives."""
    def key(i: Inputs) -> tuple[object, ...]:
        ctrl = i.config.controllers
        return (name, asdict(_retrain_config(i)), ctrl.alpha, ctrl.statistic,
                file_hash(data(i)), i.code)

    def train(i: Inputs, tmp: str) -> None:
        from tubempc.learning.model_file import save_model
        from tubempc.training.dataset import load_dataset
        from tubempc.training.pipeline import train_model

        nominal, ctrl = _nominal(rigid_body), i.config.controllers
        ds = load_dataset(data(i), nominal, VehicleParams())
        model, _ = train_model(ds, _retrain_config(i), nominal, alpha=ctrl.alpha,
                               statistic=ctrl.statistic, progress=False)
        save_model(tmp, model)

    return Stage(name, ".safetensors", key, train, kind="train")


def _dagger_round(rigid_body: bool, r: int) -> tuple[Stage[Inputs], Stage[Inputs]]:
    """DAgger round `r` of a model variant: its collection, then its model."""
    collection = f"ablation-dagger-{_tag(rigid_body)}-{r}"

    def data(i: Inputs) -> Path:
        return _artefact(i, collection)

    return (_dagger_stage(rigid_body, r),
            _train_stage(f"ablation-train-dagger-{_tag(rigid_body)}-{r}", data, rigid_body))


def _dagger_stage(rigid_body: bool, r: int) -> Stage[Inputs]:
    """DAgger round `r` of a model variant: the previous round's collection (round 1: the
    variant's base collection) aggregated with episodes run with the previous round's model in
    the loop (round r draws its episodes from the data seed + r)."""
    name, tag = f"ablation-dagger-{_tag(rigid_body)}-{r}", _tag(rigid_body)

    def data(i: Inputs) -> Path:
        return (base_data(i, rigid_body) if r == 1
                else _artefact(i, f"ablation-dagger-{tag}-{r - 1}"))

    def model(i: Inputs) -> Path:
        return (_base_model(i, rigid_body) if r == 1
                else _artefact(i, f"ablation-train-dagger-{tag}-{r - 1}"))

    def key(i: Inputs) -> tuple[object, ...]:
        a, d = i.config.ablation, i.config.data
        return (name, a.dagger_episodes, d.seed + r, asdict(i.config.controllers),
                file_hash(data(i)), file_hash(model(i)), i.code)

    def collect(i: Inputs, tmp: str) -> None:
        from tubempc.training.dataset import aggregate, load_dataset, save_dataset

        a, d, nominal = i.config.ablation, i.config.data, _nominal(rigid_body)
        ds = load_dataset(data(i), nominal, VehicleParams())
        save_dataset(aggregate(ds, model(i), a.dagger_episodes, d.seed + r, d.workers,
                               nominal=nominal, options=_tube_options(i), progress=False,
                               plant=i.plant), tmp)

    return Stage(name, ".npz", key, collect, kind="collect")


def base_data(inputs: Inputs, rigid_body: bool) -> Path:
    """The collection a model variant starts from: the main one, or the same episodes with
    the rigid-body Std MPC in the loop (its nominal model defines the residual targets)."""
    return _artefact(inputs, "ablation-collect-rb") if rigid_body else inputs.dataset_path


def _base_model(inputs: Inputs, rigid_body: bool) -> Path:
    return _artefact(inputs, "ablation-train-rb") if rigid_body else inputs.model_path


def model_and_data(inputs: Inputs, rigid_body: bool, dagger: bool) -> tuple[Path, Path]:
    """(model file, its training data) of a model variant; DAgger rounds chain on the model
    of the previous round (`_dagger_stage`)."""
    rounds = inputs.config.ablation.dagger_rounds
    if not dagger or rounds == 0:
        return _base_model(inputs, rigid_body), base_data(inputs, rigid_body)
    tag = _tag(rigid_body)
    return (_artefact(inputs, f"ablation-train-dagger-{tag}-{rounds}"),
            _artefact(inputs, f"ablation-dagger-{tag}-{rounds}"))


def _tube_options(inputs: Inputs) -> dict[str, object]:
    ctrl = inputs.config.controllers
    return {"statistic": ctrl.statistic, "lqr": ctrl.lqr}


def relabelled_model(inputs: Inputs, rigid_body: bool, dagger: bool, alpha: float) -> Path:
    """The model variant's file with W_err re-estimated for `alpha` (same weights)."""
    model_path, _ = model_and_data(inputs, rigid_body, dagger)
    if math.isclose(alpha, inputs.config.controllers.alpha):
        return model_path
    memo = (rigid_body, dagger, alpha)
    if memo not in inputs.relabelled:
        inputs.relabelled[memo] = inputs.runner.run(relabel_stage(rigid_body, dagger, alpha),
                                                    inputs)
    return inputs.relabelled[memo]


def relabel_stage(rigid_body: bool, dagger: bool, alpha: float) -> Stage[Inputs]:
    """The model variant's W_err re-estimated for `alpha` on its training data."""
    def key(i: Inputs) -> tuple[object, ...]:
        model_path, data_path = model_and_data(i, rigid_body, dagger)
        return ("ablation-alpha", alpha, file_hash(model_path), file_hash(data_path),
                i.config.controllers.statistic, i.code)

    def relabel(i: Inputs, tmp: str) -> None:
        from tubempc.learning.model_file import load_model, save_model
        from tubempc.training.dataset import load_dataset
        from tubempc.training.pipeline import assess_model

        nominal, params = _nominal(rigid_body), VehicleParams()
        model_path, data_path = model_and_data(i, rigid_body, dagger)
        model, _ = assess_model(load_model(model_path, nominal, params),
                                load_dataset(data_path, nominal, params), nominal, params,
                                alpha=alpha, statistic=i.config.controllers.statistic)
        save_model(tmp, model)

    return Stage("ablation-alpha", ".safetensors", key, relabel, kind="relabel")


def w_phys_file(inputs: Inputs, rigid_body: bool) -> Path:
    """W_phys of the nominal model: the main one, or measured again under the rigid-body
    kinematics (same episodes and seed)."""
    return _artefact(inputs, "ablation-bound-rb") if rigid_body else inputs.w_phys_path


def controller_for(inputs: Inputs, v: Variant) -> Controller:
    """A fresh controller of variant `v` (the paper's by its own name)."""
    from tubempc.control import make_controller

    nominal = _nominal(v.rigid_body)
    if v.controller == "std":
        return make_controller("std", nominal=nominal, feedforward=v.feedforward)
    options = {**_tube_options(inputs), "nominal": nominal, "feedforward": v.feedforward,
               "operating_point": v.operating_point, "friction_bands": v.friction_bands,
               "nominal_state": "propagated" if v.propagated else "measured",
               "fit_share": FIT_SHARE if v.fit else None, "fit_path_room": False,
               "joint_box": v.joint}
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
    return {sid: json.loads(inputs.runner.run(sim_stage(v, sid), inputs).read_text())
            for sid in scenario_ids}


def sim_stage(v: Variant, sid: str) -> Stage[Inputs]:
    """Variant `v`'s closed loop on scenario `sid`: its metrics, named by the variant."""
    name = f"ablation-sim-{v.name}-{sid}"

    def key(i: Inputs) -> tuple[object, ...]:
        alpha = i.config.controllers.alpha if v.alpha is None else v.alpha
        files = [] if v.controller == "std" else [
            file_hash(w_phys_file(i, v.rigid_body)) if v.controller == "tube" else
            file_hash(relabelled_model(i, v.rigid_body, v.dagger, alpha))]
        return (name, asdict(v), asdict(i.config.controllers), files, i.code)

    def run(i: Inputs, tmp: str) -> None:
        from tubempc.sim.closed_loop import simulate

        result = simulate(controller_for(i, v), get_scenario(sid), plant=i.plant.make())
        Path(tmp).write_text(json.dumps(dict(result.metrics.record(), variant=v.name)))

    return Stage(name, ".json", key, run, kind="simulate")


def dagger_errors(inputs: Inputs) -> dict[str, object]:
    """One-step residual RMSE per component on the states the controllers visit: the paper
    model on the first round's data (its own states), and the paper model and the final
    DAgger model on a fresh collection with the final DAgger model in the loop."""
    return json.loads(_artefact(inputs, "ablation-dagger-errors").read_text())


def _measure_seed(i: Inputs) -> int:
    return i.config.data.seed + i.config.ablation.dagger_rounds + 1


def _measure_key(i: Inputs) -> tuple[object, ...]:
    final, _ = model_and_data(i, False, True)
    return ("ablation-dagger-measure", i.config.ablation.dagger_episodes, _measure_seed(i),
            asdict(i.config.controllers), file_hash(final), i.code)


def _measure(i: Inputs, tmp: str) -> None:
    """A fresh collection with the final DAgger model in the loop."""
    from tubempc.training.dataset import collect_dataset, save_dataset

    final, _ = model_and_data(i, False, True)
    save_dataset(collect_dataset(
        n_episodes=i.config.ablation.dagger_episodes, seed=_measure_seed(i),
        workers=i.config.data.workers, controller="tube-dnn",
        options={**_tube_options(i), "model_file": str(final)}, progress=False,
        plant=i.plant), tmp)


def _errors_inputs(i: Inputs) -> tuple[Path, Path, Path]:
    """(fresh collection, final DAgger model, round 1's collection) of `dagger_errors`."""
    final, _ = model_and_data(i, False, True)
    return (_artefact(i, "ablation-dagger-measure"), final,
            _artefact(i, "ablation-dagger-paper-1"))


def _errors_key(i: Inputs) -> tuple[object, ...]:
    fresh, final, first_round = _errors_inputs(i)
    return ("ablation-dagger-errors", file_hash(fresh), file_hash(final),
            file_hash(i.model_path), file_hash(first_round), file_hash(i.dataset_path), i.code)


def _errors(i: Inputs, tmp: str) -> None:
    Path(tmp).write_text(json.dumps(_dagger_rmse(i, *_errors_inputs(i))))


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


@dataclass(frozen=True)
class AblationResult:
    """The ablation: its table (variant -> scenario -> metrics), the notes the report reads
    and what its stages did (seconds per kind of stage, the kinds reused)."""

    table: dict[str, dict[str, dict[str, object]]]
    notes: dict[str, Any]
    run: StageRun

    def record(self) -> dict[str, object]:
        """results.json's `ablation` and `ablation_notes`."""
        return {"ablation": self.table, "ablation_notes": self.notes}


def run_ablation(inputs: Inputs) -> AblationResult:
    """Choose on the tuning scenarios, then measure the table; the `ablation` entry of
    results.json, what the report needs (`notes`) and the run of its stages."""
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
    }
    run = inputs.runner.record()
    notes["stage_seconds"] = dict(run.seconds)
    notes["cached_stages"] = sorted(run.prefixed("ablation-").cached)
    notes["verdict"] = verdict(table, best.name, notes["tube_reference"])
    return AblationResult(table, notes, run)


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


# The ablation's section of report.md

ABLATION_COLUMNS = (  # key, label, scale
    ("rmse_e_y_m", "RMSE e_y", 100.0), ("max_e_y_m", "max e_y", 100.0),
    ("rmse_e_y_cg_m", "RMSE CG", 100.0), ("max_e_y_cg_m", "max CG", 100.0),
    ("rmse_e_phi_rad", "RMSE e_phi", 100.0), ("steering_rate_rms_rad_s", "rate RMS", 1.0),
    ("feasibility_rate", "feasible", 1.0), ("tube_containment", "contained", 1.0),
    ("step_time_p50_ms", "p50 [ms]", 1.0), ("step_time_p99_ms", "p99 [ms]", 1.0),
)


def default_note(doc: dict) -> str:
    """The report's sentence on whether the ablation's best variant beats the paper's."""
    if "ablation" not in doc:
        return " (run `reproduce --ablation` for the variants beyond the paper)"
    v = doc["ablation_notes"]["verdict"]
    best = doc["ablation_notes"]["best"]
    if v["becomes_default"]:
        return f"; the ablation's best variant `{best}` beats `tube-dnn-paper` across its table"
    return (f"; the ablation's best variant `{best}` does not beat `tube-dnn-paper` across "
            "its table")


def ablation_markdown(doc: dict) -> list[str]:
    """The ablation's section of report.md (from results.json's `ablation` and
    `ablation_notes`): choices on the tuning scenarios, one table per condition."""
    table, notes = doc["ablation"], doc["ablation_notes"]
    tuning = notes["tuning_scores"]
    lines = ["## Ablation: what each ingredient beyond the paper earns", "",
             f"Choices on the tuning scenarios only ({', '.join(notes['tuning_scenarios'])}): "
             "mean RMSE e_y at the preview point and at the CG, median step p99. Rule fixed "
             "before any result: the lowest tuning RMSE e_y among variants whose CG RMSE is no "
             "worse than the Tube-MPC's with the same kinematics and whose p99 is under 2 ms; "
             "alpha takes the best of its candidates, then the combination grows greedily.", "",
             "| variant (tuning) | RMSE e_y [cm] | RMSE CG [cm] | p99 [ms] |",
             "|---|---:|---:|---:|"]
    lines += [f"| `{k}` | {100 * s['rmse_e_y_m']:.2f} | {100 * s['rmse_e_y_cg_m']:.2f} "
              f"| {s['step_p99_ms']:.2f} |" for k, s in tuning.items()]
    lines += ["", f"Chosen alpha: {notes['chosen_alpha']}. Greedy path: "
              + " -> ".join(f"`{p['variant']}`" for p in notes["greedy_path"])
              + f". Best: **`{notes['best']}`**.", ""]
    for sid in next(iter(table.values())):
        sc = get_scenario(sid)
        lines += [f"### `{sid}` ({sc.speed_kmh:.0f} km/h, mu {sc.mu}; cm, 1e-2 rad, rad/s)", "",
                  "| variant | " + " | ".join(c[1] for c in ABLATION_COLUMNS)
                  + " | vs Tube |", "|---|" + "---:|" * (len(ABLATION_COLUMNS) + 1)]
        for row, by in table.items():
            m = by[sid]
            ref = table[notes["tube_reference"][row]][sid]["rmse_e_y_m"]
            red = "-" if row.startswith("tube+") or row == "tube" else \
                f"{100 * (1 - m['rmse_e_y_m'] / ref):+.1f} %"
            cells = [cell(m.get(k), scale, None) for k, _, scale in ABLATION_COLUMNS]
            lines.append(f"| `{row}` | " + " | ".join(cells) + f" | {red} |")
        lines.append("")
    v = notes["verdict"]
    lines += ["The bar (best variant against the Tube-MPC with the same kinematics):", ""]
    for sid, r in v["bar"].items():
        lines.append(f"- `{sid}`: reduction {r['reduction_pct']:.1f} % (paper "
                     f"{r['paper_pct']:.1f} %), CG no worse: {'yes' if r['cg_not_worse'] else 'no'}"
                     f", step p99 {r['step_p99_ms']:.2f} ms")
    lines += [f"- bar met: **{'yes' if v['bar_met'] else 'no'}**; wins against "
              "`tube-dnn-paper` on every condition (RMSE e_y and CG, p99 < 2 ms): "
              + ", ".join(f"`{k}` {'yes' if w else 'no'}" for k, w in v["wins_vs_paper"].items())
              + f"; across the table: **{'yes' if v['becomes_default'] else 'no'}** "
              "(`becomes_default` in results.json; `tube-dnn`'s defaults come from the tuning "
              "rules of docs/method.md)", ""]
    de = notes["dagger_errors"]
    lines += ["Data aggregation: one-step residual RMSE on the states the controllers visit "
              f"({de['rows']['round1']} rows of round 1, {de['rows']['fresh']} fresh rows with "
              "the final DAgger model in the loop):", "",
              "| predictor, states | " + " | ".join(COMPONENTS) + " |", "|---|---|---|---|---|"]
    for key in ("zero_on_final_states", "paper_model_on_its_own_states",
                "paper_model_on_final_states", "dagger_model_on_its_own_states"):
        lines.append(f"| {key.replace('_', ' ')} | "
                     + " | ".join(f"{x:.3g}" for x in de[key]) + " |")
    jc = notes["jacobian_check"]
    if jc is None:  # it sets the two-track plant's hidden states: not run on another plant
        lines += ["", "Learned linearisation against the plant: not checked on this plant "
                  "(ablation.py: plant_jacobian_check steps the built-in two-track plant)."]
    else:
        lines += _jacobian_lines(jc)
    lines += ["", "Ablation stage seconds: " + ", ".join(
        f"{k} {s:.0f}" for k, s in notes["stage_seconds"].items()) + ".", ""]
    return lines


def _jacobian_lines(jc: dict) -> list[str]:
    """The ablation's check of the learned slopes against the plant's (`jacobian_check`)."""
    return ["", f"Learned linearisation against the plant ({jc['rows']} test rows; "
            "ablation.py: plant_jacobian_check): per input, the column norm of the median "
            "|J_net - J_plant| and of the median |J_plant| as a share of [A_d, B_d]'s:", "",
            "| | " + " | ".join(jc["inputs"]) + " |", "|---|" + "---:|" * len(jc["inputs"]),
            "| network's slope error | " + " | ".join(f"{x:.3f}" for x in
                                                    jc["gap_share_by_input"]) + " |",
            "| plant's correction to A_d, B_d | " + " | ".join(
                f"{x:.3f}" for x in jc["plant_share_by_input"]) + " |"]
