"""Figures like the paper's Figs. 2-3; functions return figures and never call `show()`."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from matplotlib.figure import Figure

from tubempc.sim.closed_loop import SimResult


def tracking_figure(results: Sequence[SimResult], title: str = "") -> Figure:
    """Path and reference, e_y, e_phi, steering, yaw rate and lateral acceleration over time,
    one line per result (controllers overlaid on the same scenario)."""
    tubes = [r for r in results if r.tube_half_width is not None]
    fig = Figure(figsize=(11, 12 if tubes else 9), layout="constrained")
    ax = fig.subplots(4 if tubes else 3, 2)
    path = results[0].scenario.path()
    s = np.linspace(0.0, path.length, 2000)
    ref = path.position(s)
    ax[0, 0].plot(ref[:, 0], ref[:, 1], "k--", lw=1.0, label="reference")
    colour = {id(res): f"C{n}" for n, res in enumerate(results)}  # one colour per controller
    for res in results:
        log, c = res.log, colour[id(res)]
        t = log["t"]
        ax[0, 0].plot(log["X"], log["Y"], c, label=res.controller)
        ax[0, 1].plot(t, 100 * log["e_y"], c, label=f"{res.controller} preview")
        ax[0, 1].plot(t, 100 * log["e_y_cg"], c, ls=":", label=f"{res.controller} CG")
        ax[1, 0].plot(t, 100 * log["e_phi"], c, label=res.controller)
        ax[1, 1].plot(t, np.degrees(log["delta"]), c, label=res.controller)
        ax[2, 0].plot(t, log["r"], c, label=res.controller)
        ax[2, 1].plot(t, log["a_y"], c, label=res.controller)
    labels = [("X [m]", "Y [m]", "path"), ("t [s]", "e_y [cm]", "lateral error"),
              ("t [s]", "e_phi [1e-2 rad]", "heading error at the preview point"),
              ("t [s]", "delta_f [deg]", "road-wheel steering angle"),
              ("t [s]", "r [rad/s]", "yaw rate"), ("t [s]", "a_y [m/s^2]", "lateral acceleration")]
    for res in tubes:  # the reachable sets X~_i over the horizon (median over the episode)
        assert res.tube_half_width is not None  # `tubes` holds those with one
        i = np.arange(res.tube_half_width.shape[1])
        half = np.median(res.tube_half_width, axis=0)
        ax[3, 0].plot(i, 100 * half[:, 0], colour[id(res)], marker="o", label=res.controller)
        ax[3, 1].plot(i, half[:, 3], colour[id(res)], marker="o", label=res.controller)
    if tubes:
        labels += [("horizon step i", "half width [cm]", "tube X~_i: e_y"),
                   ("horizon step i", "half width [rad/s]", "tube X~_i: yaw rate")]
    for a, (xl, yl, name) in zip(ax.flat, labels, strict=True):
        a.set_xlabel(xl)
        a.set_ylabel(yl)
        a.set_title(name, fontsize=10)
        a.grid(True, alpha=0.3)
        a.legend(fontsize=7)
    sc = results[0].scenario
    fig.suptitle(title or f"{sc.id}: {sc.speed_kmh:.0f} km/h, mu = {sc.mu}")
    return fig


def tube_figure(result: SimResult, corridor: float, every_s: float = 1.0) -> Figure:
    """The tube of a tube controller: measured e_y and r, and every `every_s` seconds the
    nominal prediction over the horizon with its reachable set X~_i (shaded) and the
    tightened e_y bound +-(corridor - margin_i) [corridor in m] it was planned against."""
    if result.tube_half_width is None:
        raise ValueError(f"{result.controller} has no tube")
    log, plans, half = result.log, result.plans, result.tube_half_width
    t = log["t"].to_numpy()
    Ts = float(t[1] - t[0])
    fig = Figure(figsize=(11, 6), layout="constrained")
    ax = fig.subplots(2, 1, sharex=True)
    for a, col, state, scale, unit in ((ax[0], "e_y", 0, 100.0, "e_y [cm]"),
                                       (ax[1], "r", 3, 1.0, "r [rad/s]")):
        a.plot(t, scale * log[col], "k", lw=1.2, label="measured")
        step = max(1, int(round(every_s / Ts)))
        for n, k in enumerate(range(0, len(t), step)):
            tk = t[k] + Ts * np.arange(plans.shape[1])
            pred, width = scale * plans[k, :, state], scale * half[k, :, state]
            a.plot(tk, pred, "C0", lw=1.0, label="nominal prediction" if n == 0 else None)
            a.fill_between(tk, pred - width, pred + width, color="C0", alpha=0.25,
                           label="prediction + X~_i" if n == 0 else None)
            if state == 0:
                tight = scale * corridor - width
                a.plot(tk, tight, "C3--", lw=0.8,
                       label="tightened corridor" if n == 0 else None)
                a.plot(tk, -tight, "C3--", lw=0.8)
        a.set_ylabel(unit)
        a.grid(True, alpha=0.3)
        a.legend(fontsize=7, loc="upper right")
    ax[1].set_xlabel("t [s]")
    sc = result.scenario
    fig.suptitle(f"tube of {result.controller} on {sc.id}: {sc.speed_kmh:.0f} km/h, mu = {sc.mu}")
    return fig


TIGHTENED = (("corridor", "i", "corridor |e_y|"), ("yaw_rate", "i", "yaw-rate bound"),
             ("steering", "j", "steering range"), ("rate", "j", "steering-rate limit"))


def tightening_share(metrics: dict, bound: str, index: str) -> np.ndarray:
    """The share of `bound` the tube took per horizon step, averaged over a run's steps, from
    its metrics (`sim.metrics.applied_tightening`; empty for a run without them)."""
    first = 1 if index == "i" else 0
    values: list[float] = []
    while f"tightening_{bound}_{index}{first + len(values)}_frac" in metrics:
        values.append(metrics[f"tightening_{bound}_{index}{first + len(values)}_frac"])
    return np.array(values, dtype=float)


def tightening_share_figure(scenarios: dict[str, dict[str, dict]],
                            controllers: Sequence[str] = ("tube", "tube-dnn")) -> Figure:
    """The tube's share of each bound per horizon step (corridor and yaw rate at i = 1..N_p,
    steering and its rate at j = 0..N_c-1), one line per controller and scenario, from the
    metrics of `scenarios` (scenario -> controller -> metrics, as in results.json); a share
    above 1 is an exhausted bound."""
    fig = Figure(figsize=(11, 7), layout="constrained")
    ax = fig.subplots(2, 2)
    styles = ("-", "--", ":", "-.")
    for a, (bound, index, title) in zip(ax.flat, TIGHTENED, strict=True):
        for n, (sid, by) in enumerate(scenarios.items()):
            for m, c in enumerate(controllers):
                share = tightening_share(by.get(c, {}), bound, index)
                if share.size:
                    first = 1 if index == "i" else 0
                    a.plot(np.arange(first, first + share.size), share, f"C{n}",
                           ls=styles[m % len(styles)], marker="o", ms=3, label=f"{c} {sid}")
        a.axhline(1.0, color="k", lw=0.8)
        a.set_xlabel(f"horizon step {index}")
        a.set_ylabel("share of the bound [-]")
        a.set_title(title, fontsize=10)
        a.grid(True, alpha=0.3)
    ax[0, 0].legend(fontsize=6, ncol=2)
    fig.suptitle("the tube's share of each bound per horizon step (mean over the run's steps)")
    return fig
