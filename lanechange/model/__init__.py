"""The transformer predictor (paper Sec. III-A): encoders, interaction, K joint futures with
scores, initial ego controls and lane decisions; its losses and validation metrics."""

from lanechange.model.config import CONFIGS, PredictorConfig, get_config
from lanechange.model.losses import ade_fde, decision_loss, displacement_errors, prediction_loss, score_loss
from lanechange.model.predictor import MostLikely, Predictor, PredictorOutput

__all__ = [
    "CONFIGS",
    "MostLikely",
    "Predictor",
    "PredictorConfig",
    "PredictorOutput",
    "ade_fde",
    "decision_loss",
    "displacement_errors",
    "get_config",
    "prediction_loss",
    "score_loss",
]
