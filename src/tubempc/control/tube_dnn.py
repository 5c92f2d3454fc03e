"""The Tube-DNN-MPC (Sec. III-IV, last column of Tables III-IV): the Tube-MPC with the learned
residual sequence in the prediction (Eq. 10, the affine term B_w W_f of Eq. 15-19b) and the tube
sized by the network's remaining error W_err instead of W_phys.

Per step: features along the previous plan shifted to now (`learning.residual.horizon_features`),
one batched float32 forward of the network for the whole horizon, the filter of Eq. 9 across
control steps (`filter_horizon`), all three in one compiled call
(`residual_sequence_kernel`), then the tightened QP with W_f fixed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from tubempc.control.interface import Command, Observation
from tubempc.control.tube import TubeMPC, TubeMPCConfig
from tubempc.errors import require
from tubempc.learning.features import N_FEATURES
from tubempc.learning.inference import ResidualModel
from tubempc.learning.lowpass import DEFAULT_ALPHA, check_alpha
from tubempc.learning.model_file import check_compatible, load_model
from tubempc.learning.pipeline import w_err_of
from tubempc.learning.residual import residual_sequence_kernel
from tubempc.vehicle.nominal import NominalSettings
from tubempc.vehicle.params import VehicleParams

DEFAULT_MODEL = "residual_model.safetensors"  # in the package data
_NO_PLAN_X = np.zeros((0, 4))  # the kernel's "no plan" and "filter at rest"
_NO_PLAN_U = np.zeros(0)
_AT_REST = np.zeros((0, 4))


@dataclass(frozen=True, kw_only=True)
class TubeDNNConfig(TubeMPCConfig):
    """`TubeMPCConfig` with the residual model; `bound` is the model's W_err."""

    model: ResidualModel
    alpha: float  # [-] Eq. (9); must be the one W_err was estimated with

    def __post_init__(self) -> None:
        super().__post_init__()
        check_alpha(self.alpha)
        check_compatible(self.model.info, self.nominal, self.params)
        trained_alpha = self.bound.provenance.get("alpha")
        require(trained_alpha is None or math.isclose(float(trained_alpha), self.alpha), "alpha",
                f"the model's W_err was estimated with alpha = {trained_alpha}; "
                f"retrain ('tubempc train') for alpha = {self.alpha}")


class TubeDNNMPC(TubeMPC):
    """Tube-DNN-MPC: hybrid prediction with W_f, tube from W_err (Sec. IV)."""

    name = "tube-dnn"

    def __init__(self, config: TubeDNNConfig) -> None:
        super().__init__(config)
        self.config: TubeDNNConfig = config
        self._w_f: np.ndarray | None = None
        self._xi32 = np.empty((config.weights.N_p, N_FEATURES), dtype=np.float32)
        self._layers = config.model.kernel_layers

    def reset(self) -> None:
        """Forget the plan and put the filter at rest."""
        super().reset()
        self._w_f = None

    def residual_sequence(self, obs: Observation) -> np.ndarray:
        """W_f(k) (N_p, 4): the filtered network residual along the shifted previous plan."""
        plan = self._plan
        self._w_f = residual_sequence_kernel(  # = the plain composition (tested); a non-finite
            np.asarray(obs.x, dtype=np.float64),  # state is refused by the QP's checks
            _NO_PLAN_X if plan is None else plan.x_pred, _NO_PLAN_U if plan is None else plan.u,
            self._plan_age + 1, float(obs.u_prev), float(obs.v_x), float(obs.mu),
            _AT_REST if self._w_f is None else self._w_f, self.config.alpha, *self._layers,
            self._xi32)
        return self._w_f

    def step(self, obs: Observation) -> Command:
        """One Tube-DNN-MPC step."""
        return self.solve_tube(obs, self.residual_sequence(obs))


def default_model_path() -> Path:
    """The model shipped in the package data (made by the full pipeline)."""
    return Path(str(resources.files("tubempc") / "data" / DEFAULT_MODEL))


def make_tube_dnn(model_file: str | Path | None = None, alpha: float | None = None,
                  **options: object) -> TubeDNNMPC:
    """Factory for the registry: the model from `model_file` (default: the packaged one);
    `alpha` defaults to the one its W_err was estimated with; other options are
    `TubeMPCConfig` fields."""
    path = default_model_path() if model_file is None else Path(model_file)
    # The settings the model must match (unknown option names are refused by from_options).
    nominal = options.get("nominal", NominalSettings())
    params = options.get("params", VehicleParams())
    model = load_model(path, nominal, params)  # type: ignore[arg-type]
    bound = w_err_of(model, f"model file {str(path)!r}")
    if alpha is None:
        alpha = float(bound.provenance.get("alpha", DEFAULT_ALPHA))  # type: ignore[arg-type]
    return TubeDNNMPC(TubeDNNConfig.from_options(model=model, bound=bound, alpha=alpha,
                                                 **options))
