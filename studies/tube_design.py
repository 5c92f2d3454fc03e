"""The choice of the tube design by the rule of docs/method.md ("A tube that follows the plan and
fits"), from the store of the sweep of `examples/grids/tube-design.toml` (tuning conditions
only).

`python -m studies.tube_design DIR [ROUND]` prints, per tube controller and
candidate of round ROUND (1, the default, 2: `examples/grids/tube-design-2.toml`, 3, the
learned plan: `examples/grids/learned-plan.toml`, 4, the horizon:
`examples/grids/horizon.toml`, 5, the kinematics with the horizon:
`examples/grids/kinematics.toml`, 6, the jointly calibrated global box:
`examples/grids/joint.toml`, or 7, a first step that does not fit:
`examples/grids/cap-first.toml`), the
failed cases (diverged or with a violation step), the worst case of max(RMSE preview, RMSE CG)
over the conditions where no candidate fails, and what is reported beside it (feasibility,
containment at i = 1, floored and held steps), then the candidate the rule chooses.
"""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from tubempc.errors import InvalidInputError

ROUNDS: dict[int, dict[str, tuple[str, ...]]] = {  # per round and tube controller the
    # candidates, simplest first (the rule's tie order)
    1: {"tube": ("tube+uncut", "tube+fit", "tube+plan-fit", "tube+plan-friction-fit"),
        "tube-dnn": ("tube-dnn+uncut", "tube-dnn+fit", "tube-dnn+plan-fit",
                     "tube-dnn+plan-friction-fit")},
    2: {"tube": ("tube+uncut", "tube+fit-bound", "tube+plan-fit-bound"),  # round 1's first
        "tube-dnn": ("tube-dnn+fit", "tube-dnn+fit-bound", "tube-dnn+plan-fit-bound")},
    3: {"tube-dnn": ("tube-dnn", "tube-dnn+feedforward", "tube-dnn-ltv",  # the learned plan
                     "tube-dnn-ltv+feedforward", "tube-dnn-ltv+feedforward+cg")},
    4: {"std": ("std", "std+N20"), "tube": ("tube", "tube+N20")},  # the horizon
    5: {"std": ("std", "std+rigid", "std+rigid+N20"),  # the kinematics with the horizon
        "tube": ("tube", "tube+rigid", "tube+rigid+N20")},
    6: {"tube": ("tube+joint", "tube"),  # the jointly calibrated global box, first: the
        "tube-dnn": ("tube-dnn+joint", "tube-dnn")},  # issue's specification (the grid's
    # labels; `tube` and `tube-dnn` there are the componentwise boxes, the defaults before)
    7: {"tube": ("tube+joint+cap-first", "tube", "tube+cap-first"),  # a first step that does
        "tube-dnn": ("tube-dnn", "tube-dnn+cap-first")},  # not fit, held at the share
}
TIE_M = 0.001  # [m] a candidate this close to a simpler one on the worst case goes to the simpler
CONDITION = ("scenario", "speed_kmh", "mu", "severity")


@dataclass(frozen=True)
class Ranked:
    """One candidate on the grid: the rule's two keys and what is reported beside them."""

    label: str
    cases: int
    failed: int  # cases that diverged or had a violation step
    worst_m: float  # [m] worst max(RMSE preview, RMSE CG) over the conditions no candidate fails
    mean_m: float  # [m] mean of the same over those conditions
    feasibility_mean: float  # [-] mean feasibility_rate over all cases
    feasibility_min: float  # [-]
    containment_i1_mean: float  # [-]
    containment_i1_min: float  # [-]
    floored_steps: int  # summed over the cases
    held_steps: int  # steps holding a bound (`tube_held_steps`), summed


def load_store(folder: str | Path) -> pd.DataFrame:
    """The finished cases of a sweep folder (DIR/cases.jsonl; a half-written last line is
    dropped), one row per case."""
    path = Path(folder) / "cases.jsonl"
    if not path.is_file():
        raise InvalidInputError(f"{path}: no sweep store there")
    rows = []
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return pd.DataFrame(rows)


def rank(table: pd.DataFrame, candidates: Sequence[str]) -> list[Ranked]:
    """The rule's keys for each of `candidates` (labels of the store's `controller` column),
    over the conditions every candidate ran."""
    part = table[table["controller"].isin(candidates)].copy()
    part["worse_m"] = part[["rmse_e_y_m", "rmse_e_y_cg_m"]].max(axis=1)
    part["failed"] = part["diverged"].astype(bool) | (part["violation_steps"] > 0)
    keyed = part.set_index([*CONDITION, "controller"])
    ran = keyed.groupby(level=list(CONDITION)).size()
    complete = ran[ran == len(candidates)].index
    failed_any = keyed["failed"].groupby(level=list(CONDITION)).any()
    common = [c for c in complete if not failed_any[c]]
    out = []
    for label in candidates:
        rows = part[part["controller"] == label]
        worse = (keyed.xs(label, level="controller").loc[common, "worse_m"] if common
                 else pd.Series(dtype=float))
        if rows.empty:  # not run (yet): nothing to rank
            out.append(Ranked(label, 0, 0, math.nan, math.nan, math.nan, math.nan, math.nan,
                              math.nan, 0, 0))
            continue
        held = rows["tube_held_steps"] if "tube_held_steps" in rows else pd.Series([0])
        out.append(Ranked(label, len(rows), int(rows["failed"].sum()),
                          float(worse.max()) if len(worse) else math.nan,
                          float(worse.mean()) if len(worse) else math.nan,
                          float(rows["feasibility_rate"].mean()),
                          float(rows["feasibility_rate"].min()),
                          float(rows["tube_containment_i1"].mean()),
                          float(rows["tube_containment_i1"].min()),
                          int(rows["floored_steps"].sum()), int(held.fillna(0).sum())))
    return out


def choose(ranked: Sequence[Ranked]) -> Ranked:
    """The rule: fewest failed cases, then the lowest worst case; within TIE_M of a simpler
    candidate (earlier in `ranked`) with no more failures, the simpler."""
    best = min(ranked, key=lambda r: (r.failed, r.worst_m))
    for r in ranked:  # simplest first
        if r.failed <= best.failed and r.worst_m <= best.worst_m + TIE_M:
            return r
    return best


def markdown(ranked: Sequence[Ranked], chosen: Ranked) -> list[str]:
    """The table of docs/method.md for one controller."""
    lines = ["| candidate | cases | failed | worst [cm] | mean [cm] | feasibility mean / min "
             "| containment i = 1 mean / min | floored steps | held steps |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in ranked:
        name = f"**`{r.label}`**" if r is chosen else f"`{r.label}`"
        lines.append(f"| {name} | {r.cases} | {r.failed} | {100 * r.worst_m:.2f} "
                     f"| {100 * r.mean_m:.2f} | {r.feasibility_mean:.3f} / "
                     f"{r.feasibility_min:.3f} | {r.containment_i1_mean:.2f} / "
                     f"{r.containment_i1_min:.2f} | {r.floored_steps} | {r.held_steps} |")
    return lines


def main(argv: Sequence[str]) -> int:
    """Print the rule's tables and choices for the sweep folder argv[0] (round argv[1])."""
    rounds = "|".join(str(r) for r in ROUNDS)
    if len(argv) not in (1, 2) or (len(argv) == 2 and argv[1] not in rounds.split("|")):
        sys.stderr.write(f"usage: python -m studies.tube_design SWEEP_DIR "
                         f"[{rounds}]\n")
        return 2
    table = load_store(argv[0])
    for controller, candidates in ROUNDS[int(argv[1]) if len(argv) == 2 else 1].items():
        ranked = rank(table, candidates)
        chosen = choose(ranked)
        sys.stdout.write(f"\n{controller}: the rule chooses {chosen.label}\n\n")
        sys.stdout.write("\n".join(markdown(ranked, chosen)) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
