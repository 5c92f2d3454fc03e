"""Learning, the torch-free runtime of Sec. III: features, NumPy inference, the model file,
the LPF and the horizon sequence (Eq. 9-10). It imports nothing above `vehicle/`; collection,
training (torch) and W_err estimation live in `tubempc.training`.
"""

from tubempc.learning.config import TrainingConfig, TrainingHistory
from tubempc.learning.features import (
    FEATURE_NAMES,
    N_FEATURES,
    N_RESIDUAL,
    RESIDUAL_NAMES,
    Feature,
)
from tubempc.learning.inference import ModelInfo, ResidualModel
from tubempc.learning.lowpass import DEFAULT_ALPHA, check_alpha, lowpass_sequence, lowpass_step
from tubempc.learning.model_file import FORMAT_VERSION, load_model, save_model
from tubempc.learning.standardiser import Standardiser, fit_standardiser

__all__ = [
    "DEFAULT_ALPHA", "FEATURE_NAMES", "FORMAT_VERSION", "Feature", "ModelInfo", "N_FEATURES",
    "N_RESIDUAL", "RESIDUAL_NAMES", "ResidualModel", "Standardiser", "TrainingConfig",
    "TrainingHistory", "check_alpha", "fit_standardiser", "load_model", "lowpass_sequence",
    "lowpass_step", "save_model",
]
