"""The paper's difficulty, matched on the baseline alone.

`python -m studies.difficulty` re-derives the registered severities; `--write` writes them to
src/tubempc/data/matched_severities.json, which `tubempc.sim.scenarios` reads.

The paper's lane-change geometry is unknown; its Std MPC error is known. For each of its two
conditions this finds, by bisection on the severity (the paper's Std MPC, `std-paper`: Table
I's horizon and Eq. 2a as printed, the two-track
plant), where our Std MPC's preview-point RMSE e_y equals the paper's: the severities of
`paper-80-0.85` and `paper-100-0.3`.
"""

from __future__ import annotations

import argparse
import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from tubempc.control import make_controller
from tubempc.experiments.artifacts import json_writer, write_all_atomic
from tubempc.sim.closed_loop import simulate
from tubempc.sim.scenarios import SEVERITY_RANGE, get_scenario

log = logging.getLogger(__name__)

# Table III-IV: the paper's Std MPC RMSE e_y [m] on its two conditions, and the scenario ids.
PAPER_STD_RMSE = {"dlc-80-0.85": ("paper-80-0.85", 0.0970),
                  "dlc-100-0.3": ("paper-100-0.3", 0.3315)}
TOLERANCE = 1e-3  # [-] severity bracket width at which the bisection stops
SEVERITIES_FILE = Path(__file__).resolve().parents[1] / "src/tubempc/data/matched_severities.json"


@dataclass(frozen=True)
class Match:
    """The severity whose Std MPC RMSE e_y is closest to the target, and that RMSE."""

    scenario: str
    target_m: float
    severity: float
    rmse_e_y_m: float
    reached: bool  # False: no severity in SEVERITY_RANGE reaches the target (closest used)


def std_rmse(scenario: str, severity: float) -> float:
    """Preview-point RMSE e_y [m] of the paper's Std MPC on `scenario` at `severity`."""
    task = get_scenario(scenario).with_overrides(severity=severity)
    return float(simulate(make_controller("std-paper"), task).metrics.rmse_e_y_m)


def match_severity(scenario: str, target_m: float) -> Match:
    """Bisection on [SEVERITY_RANGE] for std_rmse(scenario, s) = target_m (the error grows
    with the severity at the bracket's ends; a bracket that does not straddle the target
    returns its closer end, `reached` False)."""
    lo, hi = SEVERITY_RANGE
    f_lo, f_hi = std_rmse(scenario, lo) - target_m, std_rmse(scenario, hi) - target_m
    if f_lo > 0 or f_hi < 0:
        s = lo if abs(f_lo) < abs(f_hi) else hi
        return Match(scenario, target_m, s, target_m + min(f_lo, f_hi, key=abs), False)
    while hi - lo > TOLERANCE:
        mid = 0.5 * (lo + hi)
        f_mid = std_rmse(scenario, mid) - target_m
        log.info("%s: severity %.4f -> RMSE e_y %.4f m", scenario, mid, f_mid + target_m)
        if f_mid < 0:
            lo, f_lo = mid, f_mid
        else:
            hi, f_hi = mid, f_mid
    s, f = (lo, f_lo) if abs(f_lo) <= abs(f_hi) else (hi, f_hi)
    return Match(scenario, target_m, round(s, 4), target_m + f, True)


def main(argv: Sequence[str] | None = None) -> int:
    """Print the matched severity of each paper condition; with --write, write the data
    file."""
    parser = argparse.ArgumentParser(prog="python -m studies.difficulty")
    parser.add_argument("--write", action="store_true", help=f"write {SEVERITIES_FILE.name}")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    severities: dict[str, float] = {}
    for base, (sid, target) in PAPER_STD_RMSE.items():
        m = match_severity(base, target)
        severities[sid] = m.severity
        print(f"{sid}: severity {m.severity:.4f} gives Std MPC RMSE e_y "
              f"{100 * m.rmse_e_y_m:.2f} cm (paper {100 * target:.2f} cm)"
              + ("" if m.reached else " - not reached in the severity range; closest used"))
    if args.write:
        write_all_atomic({SEVERITIES_FILE: json_writer(
            {"source": "python -m studies.difficulty --write", "plant": "two-track",
             "severity": severities})})
        print(f"wrote {SEVERITIES_FILE}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
