"""The study of where plans take slack (`studies.slack_sites`): its geometric count of the
steps whose plan leaves a bound is the loop's own `slack_steps` (from the QP's slack)."""

import pytest
from studies.slack_sites import sites

from tubempc.sim.scenarios import get_scenario


@pytest.mark.parametrize("controller", ["tube", "tube-dnn"])
def test_plans_that_leave_a_bound_are_the_slack_steps(controller):
    """A tuning lane change at 108 km/h on mu 0.25, severity 0.9 (the tube controllers need
    slack there, on the yaw-rate bound): the two counts agree exactly, and the split by bound
    and by first step is consistent."""
    task = get_scenario("tune-dlc-90-0.6").with_overrides(speed_kmh=108, mu=0.25, severity=0.9)
    r = sites(controller, task, duration=6.0)
    assert r.slack_steps > 0 and r.leaving == r.slack_steps
    assert max(r.leaving_corridor, r.leaving_yaw) <= r.leaving <= (r.leaving_corridor
                                                                   + r.leaving_yaw)
    assert r.yaw_r0_beyond <= r.leaving_yaw and r.yaw_first_at_i1 <= r.leaving_yaw
