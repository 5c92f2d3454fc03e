"""The tube's margins against a peer library: ampyc (ETH IDSC), whose Chisci-Rossiter-Zappa
constraint-tightening RMPC tightens X and U by the disturbance reachable sets
F_i = (+)_{j<i} A_K^j W of polytopes (vertex enumeration and linear programs), an
independent computation of what `control.tube` gets from zonotope supports (Eq. 12-13)."""

import numpy as np
import pytest

from tubempc.control.tube import LQRWeights, build_tube
from tubempc.vehicle.nominal import NominalSettings
from tubempc.vehicle.params import VehicleParams

ampyc_utils = pytest.importorskip("ampyc.utils")

N = 3  # ampyc's Minkowski sums enumerate vertices in 4-D: about 8 s for three steps
CONSTRAINED = [0, 3]  # e_y and r, the Tube-MPC's state constraints


def test_tightening_equals_ampycs_chisci_tube_on_the_lane_keeping_model():
    Polytope, compute_drs, LQR = ampyc_utils.Polytope, ampyc_utils.compute_drs, ampyc_utils.LQR
    model = NominalSettings().model(20.0, VehicleParams())
    A, B = model.A_d, model.B_d
    w = np.array([0.01, 0.002, 0.02, 0.01])  # [m, rad, m/s, rad/s] per step
    weights = LQRWeights()
    tube = build_tube(A, B, np.tile(w, (N, 1)), weights, N, CONSTRAINED)

    K, _ = LQR(A, B, np.diag(weights.Q), np.array([[weights.R]]))
    np.testing.assert_allclose(tube.K, K, rtol=1e-9, atol=0)  # both u = K x
    box = np.vstack([np.eye(4), -np.eye(4)])
    F = compute_drs(A + B @ K, Polytope(A=box, b=np.hstack([w, w])), N)
    # X = {|e_y| <= 0.5, |r| <= 0.4}, U = {|u| <= 0.1}; margins are b(X) - b(X - F_i)
    rows = np.eye(4)[CONSTRAINED]
    X = Polytope(A=np.vstack([rows, -rows]), b=np.array([0.5, 0.4, 0.5, 0.4]))
    U = Polytope(A=np.array([[1.0], [-1.0]]), b=np.array([0.1, 0.1]))
    for i in range(1, N + 1):
        tightened = X - F[i]  # Pontryagin difference
        ours = np.r_[tube.state_margin[i - 1], tube.state_margin[i - 1]]
        np.testing.assert_allclose(X.b.ravel() - tightened.b.ravel(), ours, rtol=0,
                                   atol=1e-8)  # ampyc's LP supports (scipy linprog)
    for i in range(1, N):
        inputs = U - K @ F[i]
        np.testing.assert_allclose(U.b.ravel() - inputs.b.ravel(), tube.input_margin[i],
                                   rtol=0, atol=1e-8)
