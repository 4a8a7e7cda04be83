"""Signed distance functions: phi > 0 outside, = 0 on the surface, < 0 inside (m)."""
from .base import SDF, Transformed, Union
from .shapes2d import Box2D, Circle, Ellipse, Polygon, Tee, tee_vertices
from .shapes3d import Box, Capsule, Cylinder, Sphere, capsule_distance
from .mesh import GridSDF, MeshSDF, load_mesh
from .neural import NeuralSDF
from .compiled import CompiledSDF
from .native import NativeSDF

__all__ = [
    "SDF", "Transformed", "Union", "Box2D", "Circle", "Ellipse", "Polygon", "Tee", "tee_vertices",
    "Box", "Sphere", "Cylinder", "Capsule", "capsule_distance", "MeshSDF", "GridSDF", "load_mesh", "NeuralSDF",
    "CompiledSDF", "NativeSDF",
]
