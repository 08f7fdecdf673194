"""agcnn: Attentional-GCNN pedestrian trajectory prediction (Li et al., ICRA 2021)."""

__version__ = "0.1.0"

from .predictor import (
    GapWarning,
    InputError,
    NonFiniteForecastError,
    Prediction,
    Predictor,
    RoundedInputError,
    TrackJumpWarning,
)

__all__ = ["GapWarning", "InputError", "NonFiniteForecastError", "Prediction", "Predictor", "RoundedInputError",
           "TrackJumpWarning", "__version__"]
