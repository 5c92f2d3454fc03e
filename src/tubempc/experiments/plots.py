"""Figures like the paper's Figs. 2-3; functions return figures and never call `show()`."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from matplotlib.figure import Figure

from tubempc.sim.closed_loop import SimResult


def tracking_figure(results: Sequence[SimResult], title: str = "") -> Figure:
    """Path and reference, e_y, e_phi, steering, yaw rate and lateral acceleration over time,
    one line per result (controllers overlaid on the same scenario)."""
    fig = Figure(figsize=(11, 9), layout="constrained")
    ax = fig.subplots(3, 2)
    path = results[0].scenario.path()
    s = np.linspace(0.0, path.length, 2000)
    ref = path.position(s)
    ax[0, 0].plot(ref[:, 0], ref[:, 1], "k--", lw=1.0, label="reference")
    for res in results:
        log = res.log
        t = log["t"]
        ax[0, 0].plot(log["X"], log["Y"], label=res.controller)
        ax[0, 1].plot(t, 100 * log["e_y"], label=f"{res.controller} preview")
        ax[0, 1].plot(t, 100 * log["e_y_cg"], ls=":", label=f"{res.controller} CG")
        ax[1, 0].plot(t, 100 * log["e_phi"], label=res.controller)
        ax[1, 1].plot(t, np.degrees(log["delta"]), label=res.controller)
        ax[2, 0].plot(t, log["r"], label=res.controller)
        ax[2, 1].plot(t, log["a_y"], label=res.controller)
    labels = [("X [m]", "Y [m]", "path"), ("t [s]", "e_y [cm]", "lateral error"),
              ("t [s]", "e_phi [1e-2 rad]", "heading error at the preview point"),
              ("t [s]", "delta_f [deg]", "road-wheel steering angle"),
              ("t [s]", "r [rad/s]", "yaw rate"), ("t [s]", "a_y [m/s^2]", "lateral acceleration")]
    for a, (xl, yl, name) in zip(ax.flat, labels, strict=True):
        a.set_xlabel(xl)
        a.set_ylabel(yl)
        a.set_title(name, fontsize=10)
        a.grid(True, alpha=0.3)
        a.legend(fontsize=7)
    sc = results[0].scenario
    fig.suptitle(title or f"{sc.id}: {sc.speed_kmh:.0f} km/h, mu = {sc.mu}")
    return fig
