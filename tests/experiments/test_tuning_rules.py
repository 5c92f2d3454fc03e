"""The pre-registered choice rules of `studies.tuning`, on hand-made rows."""

from studies.tuning import BOXES, choose_box


def _rows(*cells):
    return [{"box": box, "score_m": s, "diverged": d, "violation_steps": v}
            for box, (s, d, v) in zip(BOXES, cells, strict=True)]


def test_the_box_rule_takes_the_lowest_eligible_score():
    assert choose_box(_rows((0.14, 0, 0), (0.10, 0, 0), (0.09, 0, 0))) == \
        "by utilisation and friction"
    # the deciding run of docs/method.md: one violation step more than the global box
    # makes the better score ineligible
    assert choose_box(_rows((0.1393, 0, 0), (0.1037, 0, 0), (0.0997, 0, 1))) == "by utilisation"
    assert choose_box(_rows((0.14, 0, 5), (0.10, 1, 0), (0.12, 0, 5))) == \
        "by utilisation and friction"  # a divergence excludes; as many violations do not


def test_the_box_rule_breaks_near_ties_to_the_simpler_and_falls_back_to_global():
    assert choose_box(_rows((0.1005, 0, 0), (0.1000, 0, 0), (0.0999, 0, 0))) == "global"
    assert choose_box(_rows((0.20, 0, 0), (0.1009, 0, 0), (0.1000, 0, 0))) == "by utilisation"
    assert choose_box(_rows((0.20, 0, 0), (0.1011, 0, 0), (0.1000, 0, 0))) == \
        "by utilisation and friction"
    assert choose_box(_rows((0.20, 2, 9), (0.10, 1, 0), (0.10, 0, 10))) == "global"
