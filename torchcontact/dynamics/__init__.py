"""Quasi-static planar pushing: limit surface, force-controlled object models, pusher forward model,
and the xArm6's tip as the pusher."""
from .arm_pushing import ArmPushing
from .limit_surface import LimitSurface
from .object_models import face_model_step, sdf_normal_model_step
from .pushing import PlanarPushing, Pusher

__all__ = ["ArmPushing", "LimitSurface", "face_model_step", "sdf_normal_model_step", "PlanarPushing", "Pusher"]
