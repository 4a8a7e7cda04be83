"""Planners: batched MPPI and its cost terms."""
from .costs import Obstacle, PushingCostConfig, PushingObjective
from .mppi import MPPI, MPPIConfig, MPPIResult, StepModel
from .splines import ControlSpline

__all__ = ["MPPI", "MPPIConfig", "MPPIResult", "StepModel", "ControlSpline", "PushingObjective",
           "PushingCostConfig", "Obstacle"]
