"""Severity curves: every controller's errors against the share of the limit the path asks for.

For each condition (a registered lane change: speed and mu) and each severity, one closed loop
per controller on the reproduction's plant, run by the sweep engine (`experiments/sweep.py`,
local backend; each case is independent and deterministic, so the curves do not depend on the
number of workers). A run that diverges is kept (its errors are over the steps it ran) and
flagged.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import asdict
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from tubempc.sim.scenarios import EVALUATION_SCENARIOS, OFF_CENTRE_SCENARIOS, get_scenario
from tubempc.training.collect import PlantSpec
from tubempc.vehicle.params import VehicleParams

CURVE_CONDITIONS = (*EVALUATION_SCENARIOS, *OFF_CENTRE_SCENARIOS)
CURVE_SEVERITIES = tuple(round(0.5 + 0.05 * i, 2) for i in range(19))  # 0.5, 0.55, .., 1.4
CURVE_KEYS = ("severity", "rmse_e_y_m", "max_e_y_m", "rmse_e_y_cg_m", "max_e_y_cg_m",
              "rmse_e_phi_rad", "violation_steps", "diverged", "diverged_reason",
              "peak_a_y_over_mu_g", "slack_steps", "fallback_steps")


def severity_curves(controllers: Mapping[str, Mapping[str, object]], plant: PlantSpec,
                    conditions: Sequence[str] = CURVE_CONDITIONS,
                    severities: Sequence[float] = CURVE_SEVERITIES, workers: int = 1
                    ) -> dict[str, dict[str, list[dict[str, object]]]]:
    """{condition: {controller: [point per severity, ascending]}} for `controllers` (name ->
    factory options) on `plant`, run by the sweep engine's local backend on `workers`
    processes (no store: the reproduction caches the curves as one stage)."""
    from tubempc.experiments.sweep import Case, encode_options, run_local

    params = "{}" if plant.params is None else json.dumps(  # overrides relative to Table I
        {k: v for k, v in asdict(plant.params).items() if getattr(VehicleParams(), k) != v},
        sort_keys=True)
    todo = [(Case(name, name, encode_options(opts), plant.name, plant.name, params, cond, None,
                  None, float(s), 0, None), f"{cond}|{name}|{i}")
            for cond in conditions for name, opts in controllers.items()
            for i, s in enumerate(severities)]
    rows = {row["case_id"]: row for row in run_local(todo, workers)}
    out: dict[str, dict[str, list[dict[str, object]]]] = {}
    for case, cid in todo:
        point = {k: rows[cid][k] for k in CURVE_KEYS}
        out.setdefault(case.scenario, {}).setdefault(case.controller, []).append(point)
    return out


def first_failure(points: Sequence[Mapping[str, Any]]) -> float | None:
    """The lowest severity at which a run violated a hard constraint or diverged (None: none
    did in the range)."""
    for p in points:
        if p["diverged"] or int(p["violation_steps"]) > 0:
            return float(p["severity"])
    return None


def severity_figure(curves: Mapping[str, Mapping[str, Sequence[Mapping[str, Any]]]]
                    ) -> Figure:
    """Fig. 4: RMSE e_y at the preview point (solid) and the CG (dotted) against severity, one
    panel per condition, a line per controller; a cross marks a diverged run."""
    n = len(curves)
    cols = 2 if n > 1 else 1
    rows = -(-n // cols)
    fig = Figure(figsize=(6 * cols, 4 * rows), layout="constrained")
    axes = np.atleast_1d(fig.subplots(rows, cols)).ravel()
    for ax, (cond, by) in zip(axes, curves.items(), strict=False):
        sc = get_scenario(cond)
        for k, (name, points) in enumerate(by.items()):
            s = np.array([p["severity"] for p in points], dtype=float)
            for key, ls in (("rmse_e_y_m", "-"), ("rmse_e_y_cg_m", ":")):
                ax.plot(s, [100 * float(p[key]) for p in points], color=f"C{k}", ls=ls,
                        label=f"{name} ({'preview' if ls == '-' else 'CG'})")
            div = [i for i, p in enumerate(points) if p["diverged"]]
            ax.plot(s[div], [100 * float(points[i]["rmse_e_y_m"]) for i in div], "x",
                    color=f"C{k}", ms=8)
        ax.set(title=f"{sc.speed_kmh:.0f} km/h, mu = {sc.mu}", xlabel="severity (peak v^2 "
               "kappa / steady limit)", ylabel="RMSE e_y [cm]", yscale="log")
        ax.axvline(1.0, color="grey", lw=0.8)
        ax.grid(True, alpha=0.3)
    axes[0].legend(fontsize=7)
    for ax in axes[n:]:
        ax.set_visible(False)
    fig.suptitle("Fig. 4: error against severity (x: the run diverged)")
    return fig
