"""Control: the condensed MPC QP, its solver adapter, and the controllers behind one interface."""

from tubempc.control.condensed import CondensedQP, MPCSolution, build_condensed_qp
from tubempc.control.constraint_rows import QPBounds
from tubempc.control.interface import (
    Command,
    Controller,
    Diagnostics,
    Fallback,
    Observation,
    controller_names,
    make_controller,
    register_controller,
)
from tubempc.control.lifting import Lifted, MPCWeights, lifted_matrices
from tubempc.control.mpc import ConstraintSet, MPCConfig
from tubempc.control.qp import QPResult, QPStatus, solve_qp
from tubempc.control.std_mpc import StdMPC, make_std_mpc
from tubempc.control.tube import LQRWeights, Tube, build_tube
from tubempc.control.tube_dnn import TubeDNNConfig, TubeDNNMPC, make_tube_dnn, make_tube_dnn_paper
from tubempc.control.tube_mpc import TubeMPC, TubeMPCConfig, make_tube_mpc

register_controller("std", make_std_mpc)
register_controller("tube", make_tube_mpc)
register_controller("tube-dnn", make_tube_dnn)
register_controller("tube-dnn-paper", make_tube_dnn_paper)

__all__ = [
    "Command", "CondensedQP", "ConstraintSet", "Controller", "Diagnostics", "Fallback",
    "LQRWeights", "Lifted", "MPCConfig", "MPCSolution", "MPCWeights", "Observation", "QPBounds",
    "QPResult", "QPStatus", "StdMPC", "Tube", "TubeDNNConfig", "TubeDNNMPC", "TubeMPC",
    "TubeMPCConfig", "build_condensed_qp", "build_tube", "controller_names", "lifted_matrices",
    "make_controller", "make_tube_dnn", "make_tube_mpc", "register_controller", "solve_qp",
]
