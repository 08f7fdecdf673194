"""agcnn: Attentional-GCNN pedestrian trajectory prediction (Li et al., ICRA 2021)."""

__version__ = "0.1.0"

from .predictor import Prediction, Predictor

__all__ = ["Prediction", "Predictor", "__version__"]
