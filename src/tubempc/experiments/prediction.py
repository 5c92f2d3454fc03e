"""How well each controller's plan predicts what the plant then does: the open-loop error of
the plan made at step k against the measured states k + i, per horizon step i and state, over
the steps of each evaluation run (`sim.metrics.prediction_error`). `results.json` key
`prediction_error`, a report section and `fig-prediction.png`; only controllers that plan with a
model appear (the geometric peers and the preview LQR have no plan)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from tubempc.sim.closed_loop import SimResult
from tubempc.sim.metrics import PREDICTED_STATES, prediction_error, prediction_metrics

FIGURE = "fig-prediction.png"


def prediction_doc(results: Mapping[str, Mapping[str, SimResult]]) -> dict[str, object]:
    """scenario -> controller -> the `pred_rmse_*` metrics and `curve`: state -> RMSE per
    horizon step i = 1..N_p (units of the state; null where no step had a plan)."""
    doc: dict[str, object] = {}
    for sid, by in results.items():
        entry = {}
        for name, result in by.items():
            curve = prediction_error(result.log[["e_y", "e_phi", "v_y", "r"]].to_numpy(),
                                     result.plans)
            metrics = prediction_metrics(curve)
            if metrics is not None:
                entry[name] = {**metrics.record(), "curve": {
                    state: [None if not np.isfinite(v) else float(v) for v in curve[:, j]]
                    for j, (state, _) in enumerate(PREDICTED_STATES)}}
        doc[sid] = entry
    return doc


def prediction_markdown(doc: Mapping[str, Mapping[str, Mapping[str, Any]]]) -> list[str]:
    """The report's section: e_y's prediction RMSE at i = 1, N/2 and N per controller and
    scenario, N the longest horizon among them ("-" beyond a shorter one's)."""
    lines = ["## Prediction: what each plan expects against what the plant then did", "",
             "RMSE of e_y [cm] of the plan made at step k for step k + i against the measured "
             "e_y there, over the steps of each run (`pred_rmse_*` in the metrics; every state's "
             f"curve in results.json `prediction_error`; figure `{FIGURE}`).", ""]
    for sid, by in doc.items():
        if not by:
            continue
        n = max(len(entry["curve"]["e_y"]) for entry in by.values())
        half = max(n // 2, 1)
        lines += [f"### `{sid}`", "", f"| controller | i = 1 | i = {half} | i = {n} |",
                  "|---|---:|---:|---:|"]
        for name, entry in by.items():
            e_y = entry["curve"]["e_y"]
            cells = ["-" if i > len(e_y) or e_y[i - 1] is None else f"{100 * e_y[i - 1]:.2f}"
                     for i in (1, half, n)]
            lines.append(f"| `{name}` | " + " | ".join(cells) + " |")
        lines.append("")
    return lines


def prediction_figure(doc: Mapping[str, Mapping[str, Mapping[str, Any]]]) -> Figure:
    """e_y's prediction RMSE against the horizon step, a line per controller, a panel per
    scenario."""
    sids = [sid for sid, by in doc.items() if by]
    fig = Figure(figsize=(4.0 * max(len(sids), 1), 3.4), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, max(len(sids), 1), squeeze=False)[0])
    for ax, sid in zip(axes, sids, strict=False):
        for name, entry in doc[sid].items():
            e_y = np.array([np.nan if v is None else v
                            for v in entry["curve"]["e_y"]])
            ax.plot(np.arange(1, len(e_y) + 1), 100 * e_y, marker=".", label=name)
        ax.set(title=sid, xlabel="horizon step i", ylabel="RMSE e_y [cm]")
        ax.grid(alpha=0.3)
    if sids:
        axes[0].legend(fontsize="small")
    return fig
