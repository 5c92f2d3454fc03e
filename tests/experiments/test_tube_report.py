"""The tube section of the report and its figure, on metrics written by hand."""

import numpy as np

from tubempc.experiments.plots import tightening_share, tightening_share_figure
from tubempc.experiments.report import tube_markdown


def _metrics(scale):
    m = {"feasibility_rate": 0.995, "tube_containment_i1": 0.9, "tube_containment_iN": 0.4,
         "tube_containment": 0.3, "floored_steps": 0, "tube_held_steps": 12}
    for i in range(1, 4):
        m[f"tightening_corridor_i{i}_frac"] = scale * i
        m[f"tightening_yaw_rate_i{i}_frac"] = 2 * scale * i
    for j in range(3):
        m[f"tightening_steering_j{j}_frac"] = 0.01 * j
        m[f"tightening_rate_j{j}_frac"] = 0.1 * j
    return m


def test_shares_are_read_per_step_and_tabled_at_the_first_and_last_step():
    """Exact: the per-step keys come back in order; the table shows i = 1 / N_p for the
    states and j = 1 / N_c - 1 for the inputs; a run without the keys shows '-'."""
    m = _metrics(0.1)
    np.testing.assert_allclose(tightening_share(m, "corridor", "i"), [0.1, 0.2, 0.3])
    np.testing.assert_allclose(tightening_share(m, "rate", "j"), [0.0, 0.1, 0.2])
    doc = {"scenarios": {"tune-a": {"tube": m, "tube-dnn": {"feasibility_rate": 1.0}}}}
    lines = tube_markdown(doc)
    row = next(line for line in lines if "Tube-MPC" in line)
    assert "0.995" in row and "0.90 / 0.40 / 0.30" in row and "| 12 |" in row
    assert "0.10 / 0.30" in row and "0.20 / 0.60" in row and "0.10 / 0.20" in row
    dnn = next(line for line in lines if "Tube-DNN-MPC" in line)
    assert dnn.endswith("| - | - | - | - |")
    fig = tightening_share_figure(doc["scenarios"])
    assert len(fig.axes) == 4 and len(fig.axes[0].lines) == 2  # one run and the line at 1


def test_the_design_rule_ranks_failures_then_the_worst_common_case():
    """By hand: B fails once, A and C never; on the conditions nobody fails A's worst is 0.30
    m and C's 0.2995 m, within the 1 mm tie of the simpler A, so A is chosen; with C at 0.2 m
    C is."""
    import pandas as pd
    from studies.tube_design import choose, rank

    def row(label, cond, worse, failed=False):
        return {"controller": label, "scenario": "s", "speed_kmh": 40.0, "mu": 0.25,
                "severity": cond, "rmse_e_y_m": worse, "rmse_e_y_cg_m": worse / 2,
                "diverged": False, "violation_steps": int(failed), "feasibility_rate": 1.0,
                "tube_containment_i1": 0.9, "floored_steps": 0}

    for c_worse, expected in ((0.2995, "A"), (0.2, "C")):
        table = pd.DataFrame([row("A", 0.5, 0.3), row("B", 0.5, 0.1), row("C", 0.5, c_worse),
                              row("A", 0.9, 0.6), row("B", 0.9, 0.9, True), row("C", 0.9, 0.5)])
        ranked = rank(table, ("A", "B", "C"))
        assert [r.failed for r in ranked] == [0, 1, 0]
        assert ranked[0].worst_m == 0.3  # only severity 0.5 counts: B failed at 0.9
        assert choose(ranked).label == expected
