"""Quasi-static planar pushing: limit surface, force-controlled object models, pusher forward model."""
from .limit_surface import LimitSurface
from .object_models import face_model_step, sdf_normal_model_step
from .pushing import PlanarPushing, Pusher

__all__ = ["LimitSurface", "face_model_step", "sdf_normal_model_step", "PlanarPushing", "Pusher"]
