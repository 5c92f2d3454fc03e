"""Control: the controllers behind one interface, their configurations, and their registry.

The public names are what a user's script needs: the interface (`Controller`, `Observation`,
`Command`, `Diagnostics`, `Fallback`, `QPStatus`), the controllers and their configurations, and
the registry `CONTROLLERS` (`tubempc.registry.Registry`) under the names the package calls its
methods by: `register_controller`, `make_controller`, `controller_names`,
`controller_summary`, plus `register_preset` (a registered controller with options fixed). The
QP, its lifting and its solver adapter are internals: import them from their modules
(`control.condensed`, `control.lifting`, `control.qp`).
"""

from tubempc.control.acados_nmpc import AcadosNMPC, make_acados_nmpc
from tubempc.control.geometric import PurePursuit, Stanley, make_pure_pursuit, make_stanley
from tubempc.control.interface import (
    CONTROLLERS,
    Command,
    Controller,
    Diagnostics,
    Fallback,
    Observation,
    controller_names,
    controller_summary,
    make_controller,
    register_controller,
    register_preset,
)
from tubempc.control.lifting import TABLE_I, MPCWeights
from tubempc.control.mpc import ConstraintSet, MPCConfig
from tubempc.control.nmpc import NMPC, make_nmpc
from tubempc.control.preview_lqr import PreviewLQR, make_preview_lqr
from tubempc.control.qp import QPStatus
from tubempc.control.std_mpc import StdMPC, make_std_mpc
from tubempc.control.tube import LQRWeights, Tube
from tubempc.control.tube_dnn import (
    TubeDNNConfig,
    TubeDNNMPC,
    make_tube_dnn,
    make_tube_dnn_ltv,
    make_tube_dnn_paper,
)
from tubempc.control.tube_mpc import TubeMPC, TubeMPCConfig, make_tube_mpc
from tubempc.vehicle.nominal import NominalSettings

register_controller("std", make_std_mpc, "Std MPC: the nominal condensed QP (Table III-IV, "
                    "first column)")
register_controller("tube", make_tube_mpc, "Tube-MPC: tightened by the tube of W_phys "
                    "(--w-phys; packaged: the two-track plant's)")
register_controller("tube-dnn", make_tube_dnn, "Tube-DNN-MPC: learned residual in the "
                    "prediction, tube of W_err (--model; packaged: the two-track plant's)")
register_controller("tube-dnn-paper", make_tube_dnn_paper, "the paper's Tube-DNN-MPC, pinned "
                    "(refuses the options beyond the paper)")
register_preset("std-paper", "std", "the paper's Std MPC: Table I's 10-step horizon, Eq. 2a "
                "as printed (the default before round 5; it sets the paper's difficulty)",
                weights=TABLE_I, nominal=NominalSettings(preview_kinematics="paper"))
# The ablation's options-only variants (docs/method.md, "Beyond the paper") as presets.
register_preset("std+feedforward", "std", "Std MPC with steady-state feedforward",
                feedforward=True)
register_preset("tube+feedforward", "tube", "Tube-MPC with steady-state feedforward",
                feedforward=True)
register_preset("tube-dnn+feedforward", "tube-dnn", "Tube-DNN-MPC with steady-state "
                "feedforward", feedforward=True)
register_preset("tube-dnn+iterations", "tube-dnn", "Tube-DNN-MPC re-evaluating the network "
                "along the new plan (consistent residual)", iterations=3)
register_controller("tube-dnn-ltv", make_tube_dnn_ltv, "Tube-DNN-MPC planning with its "
                    "learned model: rolled out, linearised, one LTV QP (beyond the paper)")
register_preset("tube-dnn-ltv+feedforward", "tube-dnn-ltv", "learned plan with steady-state "
                "feedforward", feedforward=True)
register_preset("tube-dnn-ltv+feedforward+cg", "tube-dnn-ltv", "learned plan with steady-state "
                "feedforward, the CG's lateral error weighed too", feedforward=True,
                cg_weight=50.0)
# Peers: the controllers a user would pick instead (docs/method.md, "Peers").
register_controller("pure-pursuit", make_pure_pursuit, "peer: pure pursuit, look-ahead "
                    "scheduled on speed, understeer compensation (Coulter 1992)")
register_controller("stanley", make_stanley, "peer: Stanley front-axle law with yaw-rate "
                    "damping and steady-state feedforward (Thrun et al. 2006)")
register_controller("preview-lqr", make_preview_lqr, "peer: gain-scheduled LQR with "
                    "curvature preview, unconstrained (Tomizuka 1976)")
register_controller("nmpc", make_nmpc, "peer: nonlinear MPC, Magic Formula single-track "
                    "model with actuator, IPOPT (extra 'nmpc')")
register_controller("acados-nmpc", make_acados_nmpc, "peer: the nmpc problem by acados' "
                    "real-time iteration, HPIPM, generated code cached (extra 'acados')")

__all__ = [
    "CONTROLLERS", "NMPC", "PEERS", "AcadosNMPC", "Command", "ConstraintSet", "Controller",
    "Diagnostics", "Fallback", "LQRWeights", "MPCConfig", "MPCWeights", "Observation",
    "PreviewLQR", "PurePursuit", "QPStatus", "Stanley", "StdMPC", "Tube", "TubeDNNConfig",
    "TubeDNNMPC", "TubeMPC", "TubeMPCConfig", "controller_names", "controller_summary",
    "make_controller", "register_controller", "register_preset",
]

# the peers of the reproduce report
PEERS = ("pure-pursuit", "stanley", "preview-lqr", "nmpc", "acados-nmpc")
# The tube designs of issue 30 (docs/method.md, "A tube that follows the plan and fits"); the
# "+uncut" presets pin the designs before it (exhausted bounds met with slack or floored).
register_preset("tube+uncut", "tube", "Tube-MPC, global box, tightening not cut to fit",
                operating_point=False, follow_plan=False, fit_share=None)
register_preset("tube-dnn+uncut", "tube-dnn", "Tube-DNN-MPC, one box by utilisation for the "
                "horizon, tightening not cut to fit", operating_point=True, follow_plan=False,
                friction_bands=False, fit_share=None)
register_preset("tube+fit", "tube", "Tube-MPC, global box, tightening cut to fit half the room",
                fit_share=0.5,
                fit_path_room=True)
register_preset("tube+plan-fit", "tube", "Tube-MPC, box per horizon step from the plan's "
                "operating point, cut to fit", operating_point=True, follow_plan=True,
                fit_share=0.5,
                fit_path_room=True)
register_preset("tube+plan-friction-fit", "tube", "Tube-MPC, box per horizon step by "
                "utilisation and friction, cut to fit", operating_point=True, follow_plan=True,
                friction_bands=True, fit_share=0.5,
                fit_path_room=True)
register_preset("tube-dnn+fit", "tube-dnn", "Tube-DNN-MPC, global box, tightening cut to fit",
                operating_point=False, fit_share=0.5,
                fit_path_room=True)
register_preset("tube-dnn+plan-fit", "tube-dnn", "Tube-DNN-MPC, box per horizon step from the "
                "plan's operating point, cut to fit", operating_point=True, follow_plan=True,
                fit_share=0.5,
                fit_path_room=True)
register_preset("tube-dnn+plan-friction-fit", "tube-dnn", "Tube-DNN-MPC, box per horizon step "
                "by utilisation and friction, cut to fit", operating_point=True,
                follow_plan=True, friction_bands=True, fit_share=0.5,
                fit_path_room=True)
# Round 6 (docs/method.md, "Round 6, the jointly calibrated global box"): the global box
# calibrated jointly over the four components, `tube-dnn`'s default since; "+componentwise" the
# Tube-DNN-MPC's box before
register_preset("tube+joint", "tube", "Tube-MPC, the global box calibrated jointly over the "
                "four components", joint_box=True)
register_preset("tube-dnn+componentwise", "tube-dnn", "Tube-DNN-MPC, the global box of W_err "
                "calibrated per component (the default before round 6)", joint_box=False)
# Round 7 (docs/method.md, "Round 7, a first step that does not fit"): a bound whose first
# step already exceeds the share is held at the share, not left untightened
register_preset("tube+cap-first", "tube", "Tube-MPC, a bound whose first step does not fit "
                "held at the share of its room", fit_cap_first=True)
register_preset("tube+joint+cap-first", "tube", "Tube-MPC, the joint global box, a bound whose "
                "first step does not fit held at the share", joint_box=True, fit_cap_first=True)
register_preset("tube-dnn+cap-first", "tube-dnn", "Tube-DNN-MPC, a bound whose first step "
                "does not fit held at the share of its room", fit_cap_first=True)
register_preset("tube+fit-bound", "tube", "Tube-MPC, global box, cut to fit half of each whole "
                "bound", operating_point=False, fit_share=0.5, fit_path_room=False)
register_preset("tube+plan-fit-bound", "tube", "Tube-MPC, box per horizon step, cut to fit "
                "half of each whole bound", operating_point=True, follow_plan=True,
                fit_share=0.5, fit_path_room=False)
register_preset("tube-dnn+fit-bound", "tube-dnn", "Tube-DNN-MPC, global box, cut to fit half "
                "of each whole bound", operating_point=False, fit_share=0.5,
                fit_path_room=False)
register_preset("tube-dnn+plan-fit-bound", "tube-dnn", "Tube-DNN-MPC, box per horizon step, "
                "cut to fit half of each whole bound", operating_point=True, follow_plan=True,
                fit_share=0.5, fit_path_room=False)
