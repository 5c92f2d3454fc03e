"""A third-party plant written from the `Plant` docstring alone: the linear single-track model
with a first-order steering actuator, at a constant speed (tests import it as module:factory)."""

from __future__ import annotations

import math

import numpy as np

from tubempc.sim.plants import PlantReport
from tubempc.vehicle import VehicleParams


class LinearSingleTrack:
    name = "linear-single-track"

    def __init__(self, params: VehicleParams | None = None) -> None:
        self.params = VehicleParams() if params is None else params
        self.s = np.zeros(6)  # X, Y, psi, v_y, r, delta

    def _report(self, a_y: float = 0.0) -> PlantReport:
        X, Y, psi, v_y, r, delta = self.s
        return PlantReport(X, Y, psi, self.v_x, v_y, r, delta, a_y)

    def reset(self, X: float, Y: float, psi: float, v_x: float) -> PlantReport:
        self.s, self.v_x = np.array([X, Y, psi, 0.0, 0.0, 0.0]), v_x
        return self._report()

    def _rhs(self, s: np.ndarray, delta_cmd: float) -> tuple[np.ndarray, float]:
        p, v = self.params, self.v_x
        _, _, psi, v_y, r, delta = s
        F_f = p.C_f * ((v_y + p.l_f * r) / v - delta)  # linear tires, the paper's sign
        F_r = p.C_r * (v_y - p.l_r * r) / v
        a_y = (F_f + F_r) / p.m
        return np.array([v * math.cos(psi) - v_y * math.sin(psi),
                         v * math.sin(psi) + v_y * math.cos(psi), r, a_y - r * v,
                         (p.l_f * F_f - p.l_r * F_r) / p.I_z,
                         (delta_cmd - delta) / p.steer_tau]), a_y

    def step(self, delta_cmd: float, dt: float, *, mu: float, v_target: float) -> PlantReport:
        n = 50
        for _ in range(n):  # explicit Euler at dt / 50
            ds, a_y = self._rhs(self.s, delta_cmd)
            self.s = self.s + dt / n * ds
        return self._report(a_y)


def make_linear_plant(params: VehicleParams | None = None) -> LinearSingleTrack:
    return LinearSingleTrack(params)
