"""Networks: predictors (models of the robot) and controllers."""
from .base import Controller, Predictor
from .elman import ModifiedElman
from .mlp import MLPController

__all__ = ["Controller", "Predictor", "ModifiedElman", "MLPController"]
