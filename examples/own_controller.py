"""Your own controller: a preview LQR written to the `Controller` protocol alone.

u = u_ss + K (x - x_ss): K the LQR gain of the nominal model at the measured speed, (x_ss, u_ss)
its equilibrium with e_y = 0 for the previewed curvature. From the repository root:
`tubempc simulate --controller examples.own_controller:make_preview_lqr --scenario dlc-80-0.85`.
"""

from __future__ import annotations

import numpy as np

from tubempc.control.interface import Command, NominalTimes, Observation
from tubempc.control.lqr import dlqr
from tubempc.sim.closed_loop import simulate
from tubempc.sim.scenarios import get_scenario
from tubempc.vehicle import VehicleParams
from tubempc.vehicle.nominal import NominalSettings


class PreviewLQR(NominalTimes):
    """A feedback law: no optimiser, so the default `Diagnostics` describe its steps;
    `NominalTimes` gives the protocol's `sample_time` and `preview_time` from `nominal`."""

    name = "preview-lqr-example"
    horizon = 1  # it reads the curvature at the preview point only

    def __init__(self, Q: tuple[float, ...] = (1.0, 1.0, 0.01, 0.01), R: float = 100.0,
                 params: VehicleParams = VehicleParams(),  # the car `--vehicle` names
                 nominal: NominalSettings = NominalSettings()) -> None:
        self.nominal, self.params = nominal, params
        self.Q, self.R, self._cache = np.diag(Q), np.array([[R]]), {}

    def reset(self) -> None:
        """Nothing to forget: the law has no memory."""

    def _design(self, v_x: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        key = round(v_x, 1)
        if key not in self._cache:
            m = self.nominal.model(key, self.params)
            K, _ = dlqr(m.A_d, m.B_d, self.Q, self.R)
            # [(A - I) B; e_y row] [x_ss; u_ss] = [-E rho; 0]: the equilibrium per unit rho
            M = np.vstack((np.hstack((m.A_d - np.eye(4), m.B_d)), np.eye(1, 5)))
            ss = np.linalg.solve(M, np.append(-m.E_d[:, 0], 0.0))
            self._cache[key] = (K[0], ss[:4], ss[4])
        return self._cache[key]

    def step(self, obs: Observation) -> Command:
        """Steer toward the equilibrium of the previewed curvature."""
        K, x_per_rho, u_per_rho = self._design(obs.v_x)
        rho = float(obs.rho[0])
        u = u_per_rho * rho + K @ (obs.x - x_per_rho * rho)
        return Command(float(np.clip(u, -self.params.delta_max, self.params.delta_max)))


def make_preview_lqr(**options: object) -> PreviewLQR:
    """The factory `--controller examples.own_controller:make_preview_lqr` calls."""
    return PreviewLQR(**options)  # type: ignore[arg-type]


if __name__ == "__main__":
    m = simulate(make_preview_lqr(), get_scenario("dlc-80-0.85")).metrics
    print(f"preview LQR: RMSE e_y {100 * m.rmse_e_y_m:.2f} cm, CG "
          f"{100 * m.rmse_e_y_cg_m:.2f} cm, diverged {m.diverged}")
