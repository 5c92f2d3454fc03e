"""The Std MPC baseline (first column of Tables III-IV): the nominal condensed QP, no tube."""

from __future__ import annotations

from tubempc.control.interface import Command, Fallback, Observation
from tubempc.control.mpc import CondensedMPC, MPCConfig, check_observation


class StdMPC(CondensedMPC):
    """Nominal MPC: Eq. (14)-(19) with W = 0, no tightening, no feedback term."""

    name = "std"

    def step(self, obs: Observation) -> Command:
        """Solve the condensed QP at the measured state; hold the last command on failure."""
        check_observation(obs, self.horizon)
        point = self.point_at(obs.v_x)
        sol = point.qp.solve(obs.x, obs.u_prev, None, obs.rho, self.bounds(obs, point),
                             self.config.solver)
        return self.solve_or_fall_back(sol, obs, obs.u_prev, Fallback.HOLD)


def make_std_mpc(**options: object) -> StdMPC:
    """Factory for the registry: options are `MPCConfig` fields."""
    return StdMPC(MPCConfig.from_options(**options))
