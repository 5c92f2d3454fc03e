"""From a dataset to a model file: train (Table II), estimate W_err on validation data, measure
on test data, and label the model with what it was trained for."""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np

from tubempc.control.bound import (
    W_ERR_KEY,
    W_ERR_ROLLOUT_KEY,
    DisturbanceBound,
    bound_from_samples,
    bound_to_doc,
    utilisation,
)
from tubempc.control.lifting import MPCWeights
from tubempc.control.tube_mpc import DEFAULT_STATISTIC
from tubempc.learning.config import TrainingConfig
from tubempc.learning.features import Feature
from tubempc.learning.inference import ResidualModel
from tubempc.learning.lowpass import DEFAULT_ALPHA
from tubempc.learning.model_file import load_model
from tubempc.training.collect import Envelope, PlantSpec
from tubempc.training.dataset import Dataset, collect_dataset
from tubempc.training.w_err import (
    coverage,
    estimate_w_err,
    least_squares_fit,
    least_squares_predict,
    open_loop_error,
    residual_error_operating_point,
    residual_errors,
    rollout_errors,
)
from tubempc.vehicle.nominal import NominalSettings
from tubempc.vehicle.params import VehicleParams

LEARNED_PLAN = "tube-dnn-ltv"  # the controller of `dagger_learned_plan`'s episodes

if TYPE_CHECKING:  # torch only when training
    from tubempc.training.checkpoint import Checkpointing


@dataclass(frozen=True, eq=False)
class TrainingReport:
    """What `train_model` measured, for the CLI and the reproduction report."""

    rmse: dict[str, dict[str, list[float]]]  # split -> predictor -> RMSE per component of w
    open_loop_rmse: dict[str, list[float]]  # "nominal" / "network": N_p-step error per state
    coverage_test: list[list[float]]  # (N_p, 4) share of test errors inside W_err
    w_err: DisturbanceBound
    samples: dict[str, int]  # rows per split


def _rmse(e: np.ndarray) -> list[float]:
    return np.sqrt(np.mean(np.square(e), axis=0)).tolist()


def train_model(ds: Dataset, config: TrainingConfig = TrainingConfig(),
                nominal: NominalSettings = NominalSettings(),
                params: VehicleParams = VehicleParams(), *, alpha: float = DEFAULT_ALPHA,
                statistic: str = DEFAULT_STATISTIC, N_p: int = MPCWeights().N_p,
                progress: bool = True, checkpoint: Checkpointing | None = None
                ) -> tuple[ResidualModel, TrainingReport]:
    """Train on the training episodes, keep the best-validation epoch, then `assess_model`;
    with `checkpoint`, resumably (`train_residual_model`; the caller removes it once the model
    is written)."""
    from tubempc.training.network import train_residual_model

    rows = {s: ds.rows(s) for s in ("train", "val")}
    xi = ds.features(config.features)
    trained = train_residual_model(xi[rows["train"]], ds.w[rows["train"]],
                                   xi[rows["val"]], ds.w[rows["val"]], config, progress,
                                   checkpoint)
    labelled = trained.residual_model(nominal, params, ds.content_hash,
                                      plant=str(ds.meta["plant"]["name"]))
    return assess_model(labelled, ds, nominal, params, alpha=alpha, statistic=statistic,
                        N_p=N_p)


def assess_model(model: ResidualModel, ds: Dataset, nominal: NominalSettings = NominalSettings(),
                 params: VehicleParams = VehicleParams(), *, alpha: float = DEFAULT_ALPHA,
                 statistic: str = DEFAULT_STATISTIC, N_p: int = MPCWeights().N_p
                 ) -> tuple[ResidualModel, TrainingReport]:
    """Estimate W_err per horizon step from the validation episodes of `ds` with the closed
    loop's filtering (alpha), measure the test episodes, and return the model labelled with
    them: its `w_err` is W_err at `statistic`, every statistic is in its provenance under
    `W_ERR_KEY`. Re-labelling a trained model for another alpha is this call alone."""
    rows = {s: ds.rows(s) for s in ("train", "val", "test")}
    errors_val = residual_errors(model, ds, rows["val"], alpha, N_p, params)
    w_err = estimate_w_err(errors_val, nominal, params, {
        "what": "statistics of |w_{k+i} - W_f(k)[i]| per horizon step i on validation "
                "episodes, features along the recorded plans, filtered as in the loop",
        "alpha": alpha, "data_hash": ds.content_hash}, model.info.plant,
        residual_error_operating_point(ds, rows["val"], N_p))
    errors_test = residual_errors(model, ds, rows["test"], alpha, N_p, params)
    w_err_rollout = (rollout_bound(model, ds, rows["val"], nominal, params, N_p,
                                   "validation episodes")
                     if model.info.config.features == "paper" else None)  # the learned plan's
    xi = ds.features(model.info.config.features)
    beta = least_squares_fit(xi[rows["train"]], ds.w[rows["train"]])
    rmse = {split: {"zero": _rmse(ds.w[m]),
                    "least_squares": _rmse(ds.w[m] - least_squares_predict(beta, xi[m])),
                    "network": _rmse(ds.w[m] - model.predict(xi[m]))}
            for split, m in rows.items() if split != "train"}
    open_loop = {"nominal": _rmse(open_loop_error(None, ds, rows["test"], nominal, params, N_p)),
                 "network": _rmse(open_loop_error(model, ds, rows["test"], nominal, params,
                                                  N_p))}
    cov = coverage(errors_test, w_err.w_bar[statistic]).tolist()
    report = TrainingReport(rmse, open_loop, cov, w_err,
                            {s: int(m.sum()) for s, m in rows.items()})
    provenance = {"dataset": {k: ds.meta[k] for k in ("seed", "episodes", "envelope", "plant")},
                  "statistic": statistic, "alpha": alpha, "rmse": rmse,
                  "open_loop_rmse": open_loop, "coverage_test": cov,
                  "samples": report.samples, W_ERR_KEY: bound_to_doc(w_err)}
    if w_err_rollout is not None:  # replaced by `dagger_learned_plan` when it runs
        provenance[W_ERR_ROLLOUT_KEY] = bound_to_doc(w_err_rollout)
    info = model.info
    labelled = ResidualModel(model.layers, model.xi_scaler, model.w_scaler,
                             replace(info, w_err=w_err.w_bar[statistic].copy(),
                                     provenance=provenance))
    return labelled, report


def rollout_bound(model: ResidualModel, ds: Dataset, rows: np.ndarray,
                  nominal: NominalSettings, params: VehicleParams, N_p: int,
                  episodes: str) -> DisturbanceBound:
    """The W_err of the learned plan: every statistic, jointly over the components, of the
    increments of the rolled-out model's error (`rollout_errors`) on the `rows` of `ds`
    (`episodes` says which, for the provenance), also by the operating point of the step
    (utilisation |v_x r| / (mu g) and mu, as the offset's W_err: `operating_point`,
    `follow_plan`)."""
    _, increments, steps = rollout_errors(model, ds, rows, nominal, params, N_p)
    xi = ds.xi[steps]
    return bound_from_samples(
        "W_err", increments, nominal, params,
        {"what": "statistics, jointly over the components, of the increments e_{i+1} - A_d e_i "
                 "of the error of the nominal model plus the network rolled out under the "
                 f"applied inputs (the learned plan's model), per horizon step i, on {episodes}",
         "alpha": 0.0, "data_hash": ds.content_hash}, model.info.plant,
        utilisation(xi[:, Feature.V_X], xi[:, Feature.R], xi[:, Feature.MU]), xi[:, Feature.MU],
        joint=True)


def with_learned_plan_bound(model: ResidualModel, bound: DisturbanceBound) -> ResidualModel:
    """`model` with `bound` as its learned plan's W_err (`W_ERR_ROLLOUT_KEY`)."""
    provenance = {**model.info.provenance, W_ERR_ROLLOUT_KEY: bound_to_doc(bound)}
    return ResidualModel(model.layers, model.xi_scaler, model.w_scaler,
                         replace(model.info, provenance=provenance))


def dagger_learned_plan(model_file: str | os.PathLike[str], n_episodes: int, seed: int,
                        workers: int = 1, *, nominal: NominalSettings = NominalSettings(),
                        params: VehicleParams = VehicleParams(),
                        options: Mapping[str, object] | None = None, progress: bool = True,
                        plant: PlantSpec = PlantSpec()) -> ResidualModel:
    """One data-aggregation round for the learned plan's W_err: `n_episodes` episodes of the
    collection envelope drawn from `seed` (another than the training data's), with the
    learned plan of `model_file` (`tube-dnn-ltv`, its `options`) plus excitation in the loop;
    the model relabelled with the rollout bound measured on all of them. What the tube then
    bounds is the error of the model along the states its own plan visits."""
    model = load_model(model_file, nominal, params)
    ds = collect_dataset(Envelope(), n_episodes, seed, workers, nominal=nominal, params=params,
                         controller=LEARNED_PLAN,
                         options={**(options or {}), "model_file": str(model_file)},
                         progress=progress, plant=plant)
    bound = rollout_bound(model, ds, np.ones(len(ds.episode), dtype=bool), nominal, params,
                          MPCWeights().N_p, f"{n_episodes} episodes (seed {seed}) with the "
                          "learned plan in the loop (a DAgger round)")
    return with_learned_plan_bound(model, bound)
