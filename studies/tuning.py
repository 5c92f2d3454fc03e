"""Design sweeps on the tuning scenarios only (never the evaluation ones).

`python -m studies.tuning preview` prints the preview-time sweep of docs/method.md,
`python -m studies.tuning tube` the sweep that chose the tube's statistic and LQR,
`python -m studies.tuning peers [PEER ...]` the peers' gain grids and their choice
(every peer, or those named),
`python -m studies.tuning features DATA.npz OUTDIR [PAPER_MODEL]` trains the
`mismatch` feature set (and the paper's, unless its model is given) and applies the rule of
docs/method.md ("Features that explain the mismatch"),
`python -m studies.tuning joint DATA.npz OUTDIR PAPER_MODEL MISMATCH_MODEL` the joint
choice of feature set, alpha and feedforward by the rule of the same section,
`python -m studies.tuning datasize DATA.npz [EPOCHS]` the effect of the number of
training episodes on the residual's held-out error and on W_err,
`python -m studies.tuning friction` the tube controllers' margin on an estimated mu
(docs/method.md, "Friction that changes under the car"),
`python -m studies.tuning nominal` the tube controllers' nominal state, re-initialised
or propagated (docs/method.md, "The tube and the Tube-MPC"),
`python -m studies.tuning operating-point W_PHYS MODEL` the global box against the
boxes by utilisation and by utilisation and friction, and the rule's choice for `tube-dnn`
(same section).
"""

from __future__ import annotations

import itertools
import math
import sys
from collections.abc import Callable, Sequence
from dataclasses import replace
from typing import Any, TypeVar

import numpy as np

from tubempc.control import make_controller
from tubempc.control.bound import STATISTICS
from tubempc.control.tube import LQRWeights
from tubempc.processes import process_pool
from tubempc.sim.closed_loop import simulate
from tubempc.sim.scenarios import get_scenario, scenarios
from tubempc.vehicle.nominal import NominalSettings

PREVIEW_TIMES = (0.1, 0.15, 0.2, 0.25, 0.3, 0.5, 0.8)
LQR_R = (1.0, 10.0, 100.0, 1e3, 1e4)  # candidate LQR input weights (Q = LQRWeights().Q)
SLACK_FREE_SHARE = 0.95  # the tube must plan within its tightened set this often


T = TypeVar("T")


def _part(part: T | None) -> T:
    """A part of the metrics these runs have (the loop's friction, a tube controller's
    tube)."""
    if part is None:
        raise ValueError("metrics: a part these runs have is missing")
    return part


def preview_time_sweep(t_pres: Sequence[float] = PREVIEW_TIMES) -> list[dict[str, float]]:
    """Std MPC over all tuning scenarios per t_pre [s]: mean RMSE (preview, CG), worst CG max."""
    rows = []
    for t_pre in t_pres:
        m = [simulate(make_controller("std", nominal=NominalSettings(t_pre=t_pre)), sc).metrics
             for sc in scenarios(tuning=True, friction=False)]
        rows.append({"t_pre": t_pre,
                     "rmse_e_y_m": float(np.mean([r.rmse_e_y_m for r in m])),
                     "rmse_e_y_cg_m": float(np.mean([r.rmse_e_y_cg_m for r in m])),
                     "worst_max_e_y_cg_m": float(np.max([r.max_e_y_cg_m for r in m]))})
    return rows


def _tube_row(R: float, statistic: str) -> dict[str, float | str]:
    m = [simulate(make_controller("tube", lqr=LQRWeights(R=R), statistic=statistic), sc).metrics
         for sc in scenarios(tuning=True, friction=False)]
    mean = {k: float(np.mean([r.record()[k] for r in m]))
            for k in ("rmse_e_y_m", "rmse_e_y_cg_m", "feasibility_rate", "tube_containment",
                      "corridor_tightening_iN_frac", "yaw_rate_tightening_iN_frac",
                      "steering_tightening_iN_frac", "rate_tightening_iN_frac",
                      "floored_steps", "violation_steps")}
    return {"R": R, "statistic": statistic, **mean}


def tube_sweep(R_values: Sequence[float] = LQR_R, statistics: Sequence[str] = STATISTICS,
               workers: int = 2) -> list[dict[str, float | str]]:
    """Tube-MPC over all tuning scenarios per (LQR R, statistic): means of the metrics."""
    grid = [(R, s) for s in statistics for R in R_values]
    with process_pool(workers) as pool:
        return list(pool.map(_tube_row, *zip(*grid, strict=True)))


def choose_tube(rows: Sequence[dict[str, float | str]]) -> dict[str, float | str] | None:
    """The rule fixed before the sweep: the most conservative statistic (order of STATISTICS)
    for which some R keeps the plan within the tightened set at >= SLACK_FREE_SHARE of the
    tuning steps; among those R, the lowest mean CG lateral RMSE."""
    for statistic in STATISTICS:
        ok = [r for r in rows if r["statistic"] == statistic
              and float(r["feasibility_rate"]) >= SLACK_FREE_SHARE]
        if ok:
            return min(ok, key=lambda r: float(r["rmse_e_y_cg_m"]))
    return None


def _print_preview() -> None:
    print("| t_pre [s] | RMSE e_y preview [cm] | RMSE e_y CG [cm] | worst max e_y CG [cm] |")
    print("|---|---|---|---|")
    for r in preview_time_sweep():
        print(f"| {r['t_pre']} | {100 * r['rmse_e_y_m']:.1f} | {100 * r['rmse_e_y_cg_m']:.1f} "
              f"| {100 * r['worst_max_e_y_cg_m']:.1f} |")


def _print_tube() -> None:
    rows = tube_sweep()
    print("| statistic | LQR R | RMSE e_y [cm] | RMSE e_y CG [cm] | slack-free | containment "
          "| corridor @N | yaw rate @N | steering @N | rate @N | floored | violations |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['statistic']} | {r['R']:g} | {100 * float(r['rmse_e_y_m']):.1f} "
              f"| {100 * float(r['rmse_e_y_cg_m']):.1f} | {float(r['feasibility_rate']):.2f} "
              f"| {float(r['tube_containment']):.2f} "
              f"| {float(r['corridor_tightening_iN_frac']):.2f} "
              f"| {float(r['yaw_rate_tightening_iN_frac']):.2f} "
              f"| {float(r['steering_tightening_iN_frac']):.2f} "
              f"| {float(r['rate_tightening_iN_frac']):.2f} | {float(r['floored_steps']):.0f} "
              f"| {float(r['violation_steps']):.1f} |")
    best = choose_tube(rows)
    print("chosen:", "none meets the rule" if best is None
          else f"statistic {best['statistic']}, R {best['R']:g}")


# The peers' gain grids of docs/method.md ("Peers"), in the order that breaks ties.
PEER_GRIDS: dict[str, list[dict[str, object]]] = {
    "pure-pursuit": [{"k_v": k, "L_min": L} for k, L in itertools.product(
        (0.3, 0.5, 0.75, 1.0, 1.5), (3.0, 6.0, 10.0))],
    "stanley": [{"k": k, "k_yaw": y, "feedforward": f} for k, y, f in itertools.product(
        (0.5, 1.0, 2.0, 4.0, 8.0, 16.0), (0.0, 0.05, 0.15), (True, False))],
    "preview-lqr": [{"r_scale": r} for r in (1.0, 0.3, 0.1, 0.03, 0.01, 0.003, 0.001)],
    "nmpc": [{"r_scale": r} for r in (1.0, 0.1, 0.01)],
    "acados-nmpc": [{"r_scale": r} for r in (1.0, 0.1, 0.01)],  # nmpc's grid: the same problem
}


def _peer_row(peer: str, options: dict[str, object]) -> dict[str, Any]:
    m = [simulate(make_controller(peer, **options), sc).metrics
         for sc in scenarios(tuning=True, friction=False)]
    worse = [max(float(r.rmse_e_y_m), float(r.rmse_e_y_cg_m)) for r in m]
    return {"peer": peer, "options": options,
            "diverged": sum(bool(r.diverged) for r in m),
            "mean_worse_rmse_m": float(np.mean(worse)),
            "rmse_e_y_m": float(np.mean([r.rmse_e_y_m for r in m])),
            "rmse_e_y_cg_m": float(np.mean([r.rmse_e_y_cg_m for r in m])),
            "violation_steps": int(sum(int(r.violation_steps) for r in m))}


def peer_sweep(peers: Sequence[str] = tuple(PEER_GRIDS), workers: int = 2
               ) -> list[dict[str, Any]]:
    """Every peer's grid point over all tuning scenarios (means of the metrics)."""
    grid = [(peer, options) for peer in peers for options in PEER_GRIDS[peer]]
    with process_pool(workers) as pool:
        return list(pool.map(_peer_row, *zip(*grid, strict=True)))


def choose_peer(rows: Sequence[dict[str, Any]], peer: str) -> dict[str, Any]:
    """The rule fixed before the sweep: fewest diverged tuning scenarios, then the lowest mean
    of max(RMSE e_y preview, RMSE e_y CG); ties to the earlier grid point (min is stable)."""
    return min((r for r in rows if r["peer"] == peer),
               key=lambda r: (int(r["diverged"]), float(r["mean_worse_rmse_m"])))


def _print_peers(peers: Sequence[str]) -> None:
    rows = peer_sweep(tuple(peers) or tuple(PEER_GRIDS))
    print("| peer | options | diverged | mean max(preview, CG) [cm] | RMSE e_y [cm] "
          "| RMSE e_y CG [cm] | violation steps |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['peer']} | {r['options']} | {r['diverged']} "
              f"| {100 * float(r['mean_worse_rmse_m']):.2f} "
              f"| {100 * float(r['rmse_e_y_m']):.2f} "
              f"| {100 * float(r['rmse_e_y_cg_m']):.2f} | {r['violation_steps']} |")
    for peer in dict.fromkeys(str(r["peer"]) for r in rows):
        print(f"chosen for {peer}: {choose_peer(rows, peer)['options']}")


MU_MARGIN_SIGMAS = (0.0, 1.0, 2.0)  # candidate k of `mu_margin_sigmas`, in tie-break order


def _margin_row(controller: str, k: float) -> dict[str, Any]:
    m = [simulate(make_controller(controller, mu_margin_sigmas=k), sc,
                  mu_knowledge="estimated").metrics
         for sc in scenarios(tuning=True, friction=True)]
    worse = [max(float(r.rmse_e_y_m), float(r.rmse_e_y_cg_m)) for r in m]
    return {"controller": controller, "k": k, "diverged": sum(bool(r.diverged) for r in m),
            "mean_worse_rmse_m": float(np.mean(worse)),
            "violation_steps": int(sum(int(r.violation_steps) for r in m)),
            "mu_known_rmse": float(np.mean([_part(r.friction).mu_known_rmse for r in m]))}


def margin_sweep(controllers: Sequence[str] = ("tube", "tube-dnn"),
                 ks: Sequence[float] = MU_MARGIN_SIGMAS) -> list[dict[str, Any]]:
    """Each tube controller with each k on the friction tuning twins, mu estimated."""
    return [_margin_row(c, k) for c in controllers for k in ks]


def choose_margin(rows: Sequence[dict[str, Any]], controller: str) -> dict[str, Any]:
    """The rule fixed before the sweep: fewest diverged runs, then the lowest mean of
    max(RMSE e_y preview, RMSE e_y CG); ties to the smaller k (min is stable)."""
    return min((r for r in rows if r["controller"] == controller),
               key=lambda r: (int(r["diverged"]), float(r["mean_worse_rmse_m"])))


def _print_friction() -> None:
    rows = margin_sweep()
    print("| controller | k | diverged | mean max(preview, CG) [cm] | violation steps "
          "| mu error RMSE |")
    print("|---|---:|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['controller']} | {r['k']:g} | {r['diverged']} "
              f"| {100 * float(r['mean_worse_rmse_m']):.2f} "
              f"| {r['violation_steps']} | {float(r['mu_known_rmse']):.3f} |")
    for c in ("tube", "tube-dnn"):
        print(f"chosen for {c}: k = {choose_margin(rows, c)['k']:g}")


BOXES = {"global": {"operating_point": False},
         "by utilisation": {"operating_point": True, "friction_bands": False},
         "by utilisation and friction": {"operating_point": True, "friction_bands": True}}
LOW_FRICTION = 0.5  # [-] the rule's low-friction tuning scenarios lie below this mu
TIE_M = 0.001  # [m] a score this close to a simpler candidate's goes to the simpler


def _box_row(controller: str, box: str, files: dict[str, str]) -> dict[str, Any]:
    rows = [(sc.mu, simulate(make_controller(controller, **BOXES[box], **files), sc).metrics)
            for sc in scenarios(tuning=True, friction=False)]
    worse = [(mu, max(float(m.rmse_e_y_m), float(m.rmse_e_y_cg_m))) for mu, m in rows]
    return {"controller": controller, "box": box,
            "score_m": float(np.mean([np.mean([w for mu, w in worse if mu < LOW_FRICTION]),
                                      np.mean([w for mu, w in worse if mu >= LOW_FRICTION])])),
            "mean_worse_m": float(np.mean([w for _, w in worse])),
            "diverged": sum(bool(m.diverged) for _, m in rows),
            "violation_steps": int(sum(int(m.violation_steps) for _, m in rows)),
            "rmse_e_y_m": float(np.mean([m.rmse_e_y_m for _, m in rows])),
            "rmse_e_y_cg_m": float(np.mean([m.rmse_e_y_cg_m for _, m in rows])),
            "slack_share": float(np.mean([m.slack_steps / m.steps for _, m in rows])),
            "containment_i1": float(np.mean([_part(m.tube).containment_i1 for _, m in rows]))}


def choose_box(rows: Sequence[dict[str, Any]]) -> str:
    """The rule of docs/method.md ("Boxes by utilisation and friction"), `rows` in the order
    of `BOXES` (global first): eligible if no divergence and no more violation steps than the
    global box; the lowest score, a score within TIE_M of a simpler candidate's to the
    simpler."""
    ref = int(rows[0]["violation_steps"])
    eligible = [r for r in rows if int(r["diverged"]) == 0
                and int(r["violation_steps"]) <= ref]
    if not eligible:
        return str(rows[0]["box"])
    best = min(float(r["score_m"]) for r in eligible)
    return str(next(r["box"] for r in eligible if float(r["score_m"]) <= best + TIE_M))


def _print_operating_point(argv: Sequence[str]) -> None:
    files = {"tube": {"w_phys_file": argv[0]}, "tube-dnn": {"model_file": argv[1]}}
    grid = [(c, box) for c in ("tube", "tube-dnn") for box in BOXES]
    with process_pool(2) as pool:
        rows = list(pool.map(_box_row, *zip(*grid, strict=True),
                             [files[c] for c, _ in grid]))
    print("| controller | box | RMSE e_y [cm] | RMSE e_y CG [cm] | mean worse [cm] "
          "| score [cm] | diverged | violation steps | slack steps | containment at i = 1 |")
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['controller']} | {r['box']} | {100 * r['rmse_e_y_m']:.2f} "
              f"| {100 * r['rmse_e_y_cg_m']:.2f} | {100 * r['mean_worse_m']:.2f} "
              f"| {100 * r['score_m']:.2f} | {r['diverged']} | {r['violation_steps']} "
              f"| {r['slack_share']:.0%} | {r['containment_i1']:.2f} |")
    print(f"rule for tube-dnn: {choose_box([r for r in rows if r['controller'] == 'tube-dnn'])}")


def _print_nominal() -> None:
    print("| controller | nominal state | RMSE e_y [cm] | RMSE e_y CG [cm] | mean worse [cm] "
          "| diverged | steps propagated | containment at i = 1 |")
    print("|---|---|---:|---:|---:|---:|---:|---:|")
    for c, state in itertools.product(("tube", "tube-dnn"), ("measured", "propagated")):
        m = [simulate(make_controller(c, nominal_state=state), sc).metrics
             for sc in scenarios(tuning=True, friction=False)]

        def mean(f: Callable[[dict[str, Any]], float], m: list = m) -> float:
            return float(np.mean([f(r) for r in m]))

        worse = mean(lambda r: max(r["rmse_e_y_m"], r["rmse_e_y_cg_m"]))
        print(f"| {c} | {state} | {100 * mean(lambda r: r['rmse_e_y_m']):.2f} "
              f"| {100 * mean(lambda r: r['rmse_e_y_cg_m']):.2f} | {100 * worse:.2f} "
              f"| {sum(bool(r.diverged) for r in m)} "
              f"| {100 * mean(lambda r: r['propagated_steps'] / r['steps']):.0f} % "
              f"| {mean(lambda r: r['tube_containment_i1']):.2f} |")


def _dnn_means(model_file: str, scenario_ids: Sequence[str], controller: str = "tube-dnn",
               **options: object) -> dict[str, Any]:
    opts = {} if controller.startswith("std") else {"model_file": model_file}
    m = [simulate(make_controller(controller, **opts, **options), get_scenario(s)).metrics
         for s in scenario_ids]
    return {"rmse_e_y_m": float(np.mean([r.rmse_e_y_m for r in m])),
            "rmse_e_y_cg_m": float(np.mean([r.rmse_e_y_cg_m for r in m])),
            "diverged": sum(bool(r.diverged) for r in m),
            "violation_steps": int(sum(int(r.violation_steps) for r in m)),
            "per_scenario": {s: {"rmse_e_y_m": r.rmse_e_y_m, "rmse_e_y_cg_m":
                                 r.rmse_e_y_cg_m, "violation_steps": r.violation_steps,
                                 "diverged": r.diverged}
                             for s, r in zip(scenario_ids, m, strict=True)}}


def feature_set_comparison(data_file: str, out_dir: str, paper_model: str | None = None
                           ) -> dict[str, Any]:
    """Train the `mismatch` set (and the paper's unless `paper_model` is given) on `data_file`
    with the reproduction's settings, the tuning-scenario means of the Tube-DNN-MPC with each,
    the rule's decision, then (after it) the evaluation scenarios."""
    from pathlib import Path

    from tubempc.experiments.config import ReproduceConfig
    from tubempc.learning.model_file import load_model, save_model
    from tubempc.sim.scenarios import EVALUATION_SCENARIOS, MATCHED_SCENARIOS
    from tubempc.training.dataset import load_dataset
    from tubempc.training.pipeline import train_model
    from tubempc.vehicle.params import VehicleParams

    cfg = ReproduceConfig()
    nominal, params = NominalSettings(), VehicleParams()
    ds = load_dataset(data_file, nominal, params)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files = {"paper": paper_model}
    for features in ("paper", "mismatch"):
        if files.get(features) is None:
            model, _ = train_model(ds, replace(cfg.train, features=features), nominal, params,
                                   alpha=cfg.controllers.alpha,
                                   statistic=cfg.controllers.statistic)
            path = out / f"{features}.safetensors"
            save_model(path, model)
            files[features] = str(path)
    rows: dict[str, dict[str, Any]] = {}
    tuning = [s.id for s in scenarios(tuning=True, friction=False)]
    for features, model_file in files.items():
        assert model_file is not None  # every entry is set by the loop above
        model = load_model(model_file, nominal, params)
        h = model.info.history
        w = model.info.w_err
        rows[features] = {"best_epoch": h.best_epoch, "best_val_loss": min(h.val_loss),
                          "train_loss_at_best": h.train_loss[h.best_epoch],
                          "test_rmse": model.info.provenance["rmse"]["test"]["network"],
                          "w_err_i0": w[0].tolist(), "w_err_iN": w[-1].tolist(),
                          "tuning": _dnn_means(model_file, tuning)}
    p, q = rows["paper"]["tuning"], rows["mismatch"]["tuning"]
    adopt = (q["rmse_e_y_m"] < p["rmse_e_y_m"] and q["rmse_e_y_cg_m"] < p["rmse_e_y_cg_m"]
             and q["diverged"] <= p["diverged"])
    evaluation = (*EVALUATION_SCENARIOS, *MATCHED_SCENARIOS)
    for features, model_file in files.items():  # after the decision
        assert model_file is not None  # every entry is set by the first loop
        rows[features]["evaluation"] = _dnn_means(model_file, evaluation)
    return {"files": files, "rows": rows, "adopt_mismatch": adopt}


JOINT_GRID = [(f, a, ff) for f in ("paper", "mismatch") for a in (0.9, 0.5, 0.0)
              for ff in (False, True)]  # the grid of docs/method.md, in its order


def joint_choice(data_file: str, out_dir: str, paper_model: str, mismatch_model: str
                 ) -> dict[str, Any]:
    """The rule of docs/method.md ("Features, alpha and feedforward chosen jointly") on the
    tuning scenarios, then (after the choice) every candidate on the evaluation scenarios."""
    from pathlib import Path

    from tubempc.experiments.config import ReproduceConfig
    from tubempc.learning.model_file import load_model, save_model
    from tubempc.sim.scenarios import EVALUATION_SCENARIOS, MATCHED_SCENARIOS
    from tubempc.training.dataset import load_dataset
    from tubempc.training.pipeline import assess_model
    from tubempc.vehicle.params import VehicleParams

    cfg = ReproduceConfig()
    nominal, params = NominalSettings(), VehicleParams()
    ds = load_dataset(data_file, nominal, params)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    trained = {"paper": paper_model, "mismatch": mismatch_model}
    files: dict[tuple[str, float], str] = {}
    for features, alpha in {(f, a) for f, a, _ in JOINT_GRID}:
        model = load_model(trained[features], nominal, params)
        if not math.isclose(float(model.info.provenance.get("alpha", math.nan)), alpha):
            model, _ = assess_model(model, ds, nominal, params, alpha=alpha,
                                    statistic=cfg.controllers.statistic)
        path = out / f"{features}-alpha{alpha}.safetensors"
        save_model(path, model)
        files[(features, alpha)] = str(path)
    tuning = [s.id for s in scenarios(tuning=True, friction=False)]
    std = {ff: _dnn_means("", tuning, "std", feedforward=ff) for ff in (False, True)}
    rows = []
    for features, alpha, ff in JOINT_GRID:
        m = _dnn_means(files[(features, alpha)], tuning, feedforward=ff)
        ok = m["diverged"] == 0 and m["rmse_e_y_cg_m"] <= std[ff]["rmse_e_y_cg_m"]
        rows.append({"features": features, "alpha": alpha, "feedforward": ff,
                     "qualifies": ok, "tuning": m})
    qualified = [r for r in rows if r["qualifies"]]
    chosen = min(qualified, key=lambda r: r["tuning"]["rmse_e_y_m"]) if qualified else None
    evaluation = (*EVALUATION_SCENARIOS, *MATCHED_SCENARIOS)
    for r in rows:  # after the choice
        r["evaluation"] = _dnn_means(files[(str(r["features"]), float(r["alpha"]))],
                                     evaluation, feedforward=r["feedforward"])
    return {"std_tuning": std, "rows": rows,
            "chosen": None if chosen is None else {k: chosen[k] for k in
                                                   ("features", "alpha", "feedforward")}}


def _print_joint(argv: Sequence[str]) -> None:
    import json

    doc = joint_choice(*argv[:4])
    print(json.dumps(doc, indent=1, default=str))


def _print_features(argv: Sequence[str]) -> None:
    import json

    doc = feature_set_comparison(argv[0], argv[1], argv[2] if len(argv) > 2 else None)
    print(json.dumps(doc, indent=1))


def dataset_size_sweep(data_file: str, epochs: int = 100,
                       shares: Sequence[float] = (0.125, 0.25, 0.5, 1.0)
                       ) -> list[dict[str, float]]:
    """Train on the first share of the training episodes (validation and test fixed): held-out
    one-step RMSE of e_y and v_y, best epoch, and W_err (q90) of e_y at i = 0 and N_p - 1."""
    from tubempc.learning.config import TrainingConfig
    from tubempc.training.dataset import load_dataset
    from tubempc.training.pipeline import train_model
    from tubempc.vehicle.params import VehicleParams

    ds = load_dataset(data_file, NominalSettings(), VehicleParams())
    meta: dict[str, Any] = ds.meta  # the data set's JSON metadata
    train_eps = list(meta["splits"]["train"])
    rows = []
    for share in shares:
        n = max(1, round(share * len(train_eps)))
        splits = dict(meta["splits"], train=train_eps[:n])
        sub = replace(ds, meta=dict(ds.meta, splits=splits))
        model, report = train_model(sub, TrainingConfig(epochs=epochs), progress=False)
        w = report.w_err.w_bar["q90"]
        rows.append({"episodes": n, "samples": report.samples["train"],
                     "best_epoch": model.info.history.best_epoch,
                     "test_rmse_e_y_m": report.rmse["test"]["network"][0],
                     "test_rmse_v_y_m_s": report.rmse["test"]["network"][2],
                     "w_err_e_y_i0_m": float(w[0, 0]), "w_err_e_y_iN_m": float(w[-1, 0])})
    return rows


def _print_datasize(argv: Sequence[str]) -> None:
    rows = dataset_size_sweep(argv[0], int(argv[1]) if len(argv) > 1 else 100)
    print("| training episodes | samples | best epoch | test RMSE e_y [mm] | test RMSE v_y [mm/s] "
          "| W_err e_y i=0 [cm] | W_err e_y i=N_p-1 [cm] |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['episodes']} | {r['samples']} | {r['best_epoch']} "
              f"| {1e3 * r['test_rmse_e_y_m']:.2f} | {1e3 * r['test_rmse_v_y_m_s']:.2f} "
              f"| {100 * r['w_err_e_y_i0_m']:.2f} | {100 * r['w_err_e_y_iN_m']:.2f} |")


def main(argv: Sequence[str] | None = None) -> None:
    """Print the sweep named on the command line (`preview`, `tube`, `datasize`)."""
    args = list(sys.argv[1:] if argv is None else argv) or ["preview"]
    if args[0] == "datasize":
        _print_datasize(args[1:])
        return
    if args[0] == "features":
        _print_features(args[1:])
        return
    if args[0] == "joint":
        _print_joint(args[1:])
        return
    if args[0] == "operating-point":
        _print_operating_point(args[1:])
        return
    if args[0] == "peers":
        _print_peers(args[1:])
        return
    {"preview": _print_preview, "tube": _print_tube,
     "friction": _print_friction, "nominal": _print_nominal}[args[0]]()


if __name__ == "__main__":
    main()
