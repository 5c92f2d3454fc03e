"""The friction study of `reproduce`: every controller on the drop scenarios, told the true mu,
the mu at the start, or an online estimate (`sim.friction`), and what the network predicts
when the mu it is told is wrong.

The closed loops run on the sweep engine (`experiments/sweep.py`, local backend, no store), as
the severity curves do; the reproduction caches the whole study as one stage.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from tubempc.errors import require
from tubempc.learning.features import Feature
from tubempc.learning.inference import ResidualModel
from tubempc.sim.friction import MU_KNOWLEDGE, MuKnowledge
from tubempc.sim.scenarios import DROP_SCENARIOS, get_scenario
from tubempc.training.collect import PlantSpec
from tubempc.training.dataset import Dataset
from tubempc.vehicle.params import VehicleParams

FRICTION_KEYS = ("rmse_e_y_m", "max_e_y_m", "rmse_e_y_cg_m", "max_e_y_cg_m", "violation_steps",
                 "diverged", "diverged_reason", "mu_known_rmse", "mu_delay_s",
                 "peak_a_y_over_mu_g", "fallback_steps")


@dataclass(frozen=True)
class FrictionConfig:
    """Scenarios with a friction profile, what the controllers are told of mu, and which
    controllers (empty: every controller of the reproduction)."""

    scenarios: tuple[str, ...] = DROP_SCENARIOS
    knowledge: tuple[MuKnowledge, ...] = MU_KNOWLEDGE
    controllers: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        for name, allowed in (("scenarios", None), ("knowledge", MU_KNOWLEDGE),
                              ("controllers", None)):
            value = getattr(self, name)
            require(isinstance(value, tuple | list) and (len(value) >= 1 or name == "controllers")
                    and all(isinstance(v, str) for v in value), name,
                    f"must be a {'' if name == 'controllers' else 'non-empty '}list of names, "
                    f"got {value!r}")
            object.__setattr__(self, name, tuple(value))
            if allowed is not None:
                bad = [v for v in value if v not in allowed]
                require(not bad, name, f"unknown {bad[0]!r}; known: {', '.join(allowed)}"
                        if bad else "")
        for sid in self.scenarios:
            require(get_scenario(sid).friction is not None, "scenarios",
                    f"{sid!r} has no friction profile")


def friction_study(controllers: Mapping[str, Mapping[str, object]], plant: PlantSpec,
                   config: FrictionConfig = FrictionConfig(), workers: int = 1
                   ) -> dict[str, dict[str, dict[str, dict[str, object]]]]:
    """{scenario: {controller: {knowledge: FRICTION_KEYS}}} for `controllers` (name -> factory
    options) on `plant`."""
    from tubempc.experiments.sweep import Case, encode_options, run_local

    params = "{}" if plant.params is None else json.dumps(  # overrides relative to Table I
        {k: v for k, v in asdict(plant.params).items() if getattr(VehicleParams(), k) != v},
        sort_keys=True)
    todo = [(Case(name, name, encode_options(opts), plant.name, plant.name, params, sid, None,
                  None, None, 0, None, None, knows), f"{sid}|{name}|{knows}")
            for sid in config.scenarios for name, opts in controllers.items()
            for knows in config.knowledge]
    rows = {row["case_id"]: row for row in run_local(todo, workers)}
    out: dict[str, dict[str, dict[str, dict[str, object]]]] = {}
    for case, cid in todo:
        row = rows[cid]
        point = ({k: row.get(k) for k in FRICTION_KEYS} if "error" not in row
                 else {"error": row["error"]})
        out.setdefault(case.scenario, {}).setdefault(case.controller, {})[
            case.mu_knowledge] = point
    return out


def network_under_wrong_mu(model: ResidualModel, ds: Dataset) -> dict[str, object]:
    """On the test episodes whose road changed mu, the rows after the change: RMSE per
    component of w of the network told the true mu, told the episode's starting mu (stale),
    and of no residual at all (the nominal model alone)."""
    rows = ds.rows("test")
    xi = ds.features(model.info.config.features)[rows]
    w, episode = ds.w[rows], ds.episode[rows]
    first = {int(e): xi[np.flatnonzero(episode == e)[0], Feature.MU] for e in np.unique(episode)}
    start = np.array([first[int(e)] for e in episode])
    changed = np.abs(xi[:, Feature.MU] - start) > 1e-9
    if not changed.any():
        return {"rows": 0}
    stale = xi[changed].copy()
    stale[:, Feature.MU] = start[changed]

    def rmse(e: np.ndarray) -> list[float]:
        return np.sqrt(np.mean(np.square(e), axis=0)).tolist()

    return {"rows": int(changed.sum()),
            "episodes": int(len(np.unique(episode[changed]))),
            "rmse_true_mu": rmse(w[changed] - model.predict(xi[changed])),
            "rmse_stale_mu": rmse(w[changed] - model.predict(stale)),
            "rmse_no_residual": rmse(w[changed])}


def friction_markdown(doc: Mapping[str, Any]) -> list[str]:
    """The report's section: per drop scenario, every controller under each knowledge, the
    estimator's error and delay; then the network told a wrong mu."""
    study = doc["friction"]["closed_loop"]
    lines = ["## Friction that changes under the car", "",
             "mu drops from 0.85 to 0.3 in the middle of the maneuver (the geometry is scaled to "
             "0.3, so the task stays drivable); each controller is told the true mu (oracle), "
             "the mu at the start (stale) or the online estimate (estimated, `sim.friction`). "
             "RMSE e_y at the preview point / at the CG in cm, then violation steps (counted at "
             "the true mu; d: the run diverged); for the estimate, its delay: the time from the "
             "drop until it is within 0.05 of 0.3 (never: it was not before the end).", ""]
    for sid, by in study.items():
        knowledge = list(next(iter(by.values())))
        lines += [f"### {sid}", "",
                  "| controller | " + " | ".join(knowledge) + " |",
                  "|---|" + "---:|" * len(knowledge)]
        for ctrl, points in by.items():
            lines.append(f"| {ctrl} | " + " | ".join(_cell(points[k], k) for k in knowledge)
                         + " |")
        estimated = [p for points in by.values() for k, p in points.items()
                     if k == "estimated" and "error" not in p]
        if estimated:
            delays = [p["mu_delay_s"] for p in estimated]
            found = [d for d in delays if d is not None and math.isfinite(d)]
            lines += ["", f"Estimator over the {len(estimated)} estimated runs: mu error RMSE "
                      f"{np.mean([p['mu_known_rmse'] for p in estimated]):.3f} (mean); delay "
                      + (f"median {np.median(found):.2f} s, range {min(found):.2f}-"
                         f"{max(found):.2f} s" if found else "-")
                      + (f"; never found in {len(delays) - len(found)} runs"
                         if len(found) < len(delays) else "")]
        lines.append("")
    wrong = doc["friction"].get("network")
    if wrong and wrong.get("rows"):
        names = ("e_y", "e_phi", "v_y", "r")
        lines += ["### The network told the wrong mu", "",
                  f"Test episodes whose road changed mu ({wrong['episodes']} episodes, "
                  f"{wrong['rows']} rows after the change): RMSE of the one-step residual w "
                  "left unexplained, per component.", "",
                  "| told | " + " | ".join(names) + " |", "|---|" + "---:|" * 4]
        for label, key in (("the true mu", "rmse_true_mu"),
                           ("the starting mu (stale)", "rmse_stale_mu"),
                           ("no residual (nominal model)", "rmse_no_residual")):
            lines.append(f"| {label} | " + " | ".join(f"{v:.2e}" for v in wrong[key]) + " |")
        lines.append("")
    return lines


def _cell(point: Mapping[str, Any], knowledge: str) -> str:
    if "error" in point:
        return "error"
    text = (f"{100 * point['rmse_e_y_m']:.2f}/"
            f"{100 * point['rmse_e_y_cg_m']:.2f}, {point['violation_steps']}"
            + (" d" if point["diverged"] else ""))
    if knowledge == "estimated":
        delay = point["mu_delay_s"]
        found = delay is not None and math.isfinite(delay)
        text += f"; found in {delay:.2f} s" if found else "; never found"
    return text

