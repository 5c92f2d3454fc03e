"""Where the plans take slack: which state bound, at which horizon step, from which state.

`python -m studies.slack_sites [SCENARIO ...]` (from the repository root; default: the six
evaluation scenarios) runs the Std MPC, the Tube-MPC and the Tube-DNN-MPC at their defaults on
the two-track plant and prints one markdown table. Nothing is chosen from it.

Per step the study records the bounds the step's QP was given (`bounds(obs, point)`, taken
before the step, as the step computes them) and the plan it returned (`Diagnostics.x_pred`). A
step *leaves a bound* where the plan's |e_y| or |r| at some x_i, i = 1..N_p, exceeds that step's
bound by more than `metrics.SLACK_TOL` in the QP's own normalisation (the corridor, 0.1 rad/s):
the geometric count of the slack the QP reports, so the study's total equals the loop's
`slack_steps` (tested). Columns: the steps; the steps that leave a bound, then those that leave
the corridor and the yaw-rate bound; of the yaw-rate ones, those whose first step over is i = 1,
and those where the measured |r_0| already exceeds the step's bound at i = 1 (no plan can meet
it: one step of rate-limited steering moves r by little).
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from tubempc.control import Command, Observation, make_controller
from tubempc.control.mpc import CONSTRAINED_STATES, YAW_RATE_SCALE
from tubempc.sim.closed_loop import simulate
from tubempc.sim.metrics import SLACK_TOL
from tubempc.sim.scenarios import Scenario, get_scenario

CONTROLLERS = ("std", "tube", "tube-dnn")
EVALUATION = ("dlc-80-0.85", "dlc-100-0.3", "paper-80-0.85", "paper-100-0.3", "dlc-65-1.0",
              "dlc-115-0.2")
_E_Y, _R = (int(s) for s in CONSTRAINED_STATES)


@dataclass(frozen=True)
class SlackSites:
    """One closed loop's steps by the bound their plan leaves."""

    controller: str
    scenario: str
    steps: int
    slack_steps: int  # the loop's own metric
    leaving: int  # steps whose plan leaves some bound (the geometric count)
    leaving_corridor: int
    leaving_yaw: int
    yaw_first_at_i1: int  # of `leaving_yaw`: the first step over is i = 1
    yaw_r0_beyond: int  # of `leaving_yaw`: the measured |r_0| exceeds the bound at i = 1


class _Recorder:
    """The controller, recording each step's bounds and plan (everything else delegated)."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner  # a CondensedMPC (`bounds`, `point_at`, `point_for` if a tube)
        self.rows: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # x_0, y_hi, x_pred

    def __getattr__(self, name: str) -> object:
        return getattr(self.inner, name)

    def reset(self) -> None:
        self.rows.clear()
        self.inner.reset()

    def step(self, obs: Observation) -> Command:
        c = self.inner
        point = c.point_for(obs) if hasattr(c, "point_for") else c.point_at(obs.v_x)
        y_hi = np.array(c.bounds(obs, point).y_hi)
        cmd: Command = c.step(obs)
        self.rows.append((np.array(obs.x), y_hi, np.array(cmd.diagnostics.x_pred)))
        return cmd


def sites(controller: str, scenario: Scenario, duration: float | None = None) -> SlackSites:
    """Run `controller` (its defaults) on `scenario` (for `duration` [s], None: the whole
    scenario) and classify its steps."""
    rec = _Recorder(make_controller(controller))
    metrics = simulate(rec, scenario, duration=duration).metrics  # type: ignore[arg-type]
    scale = np.array((rec.inner.config.constraints.corridor, YAW_RATE_SCALE))
    leaving = corridor = yaw = first_i1 = r0_beyond = 0
    for x0, y_hi, x_pred in rec.rows:
        if not np.isfinite(x_pred).all():
            continue  # no plan of its own (a fallback step)
        excess = (np.abs(x_pred[1:, [_E_Y, _R]]) - y_hi) / scale  # (N_p, 2), normalised
        over = excess > SLACK_TOL
        leaving += bool(over.any())
        corridor += bool(over[:, 0].any())
        if over[:, 1].any():
            yaw += 1
            first_i1 += bool(over[0, 1])
            r0_beyond += bool(abs(x0[_R]) > y_hi[0, 1])
    return SlackSites(controller, scenario.id, metrics.steps, metrics.slack_steps, leaving,
                      corridor, yaw, first_i1, r0_beyond)


def markdown(rows: Sequence[SlackSites]) -> list[str]:
    """The table of docs/method.md."""
    out = ["| scenario | controller | steps | slack steps | leave a bound | the corridor | "
           "the yaw-rate bound | of them first at i = 1 | of them with |r_0| beyond it |",
           "|---|---|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        out.append(f"| `{r.scenario}` | `{r.controller}` | {r.steps} | {r.slack_steps} | "
                   f"{r.leaving} | {r.leaving_corridor} | {r.leaving_yaw} | "
                   f"{r.yaw_first_at_i1} | {r.yaw_r0_beyond} |")
    return out


def main(argv: Sequence[str]) -> int:
    """Print the table for the scenarios `argv` (default: the evaluation scenarios)."""
    rows = [sites(c, get_scenario(s)) for s in (argv or EVALUATION) for c in CONTROLLERS]
    sys.stdout.write("\n".join(markdown(rows)) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
