"""Solid primitives for the arm and cube tasks, centred at the origin, axis along z where one exists."""
from __future__ import annotations

from typing import Sequence

import torch

from .._checks import check_positive, check_vector
from .base import SDF


class Box(SDF):
    """Axis-aligned box with full side lengths ``size`` = (sx, sy, sz), m."""

    dim = 3

    def __init__(self, size: Sequence[float]):
        self.size = check_vector("size", size, 3, positive=True)
        self.half = tuple(s / 2 for s in self.size)

    def _distance(self, points):
        q = points.abs() - points.new_tensor(self.half)
        return q.clamp_min(0).norm(dim=-1) + q.amax(dim=-1).clamp_max(0)

    def bounds(self):
        return tuple(-h for h in self.half), self.half


class Sphere(SDF):
    """Ball of ``radius``, m."""

    dim = 3

    def __init__(self, radius: float):
        self.radius = check_positive("radius", radius)

    def _distance(self, points):
        return points.norm(dim=-1) - self.radius

    def bounds(self):
        r = self.radius
        return (-r, -r, -r), (r, r, r)


class Cylinder(SDF):
    """Solid cylinder of ``radius`` and full ``height`` along z, m."""

    dim = 3

    def __init__(self, radius: float, height: float):
        self.radius = check_positive("radius", radius)
        self.height = check_positive("height", height)

    def _distance(self, points):
        dr = points[..., :2].norm(dim=-1) - self.radius
        dz = points[..., 2].abs() - self.height / 2
        q = torch.stack((dr, dz), dim=-1)
        return q.clamp_min(0).norm(dim=-1) + q.amax(dim=-1).clamp_max(0)

    def bounds(self):
        r, h = self.radius, self.height / 2
        return (-r, -r, -h), (r, r, h)


def capsule_distance(points: torch.Tensor, a: torch.Tensor, b: torch.Tensor, radius) -> torch.Tensor:
    """Distance to capsules with segment ends ``a``, ``b`` and ``radius``.

    ``points: (..., 3), a/b: (..., 3) m, radius: float or (...) m -> (...) m``; leading dims broadcast,
    so batched link capsules of an arm can be scored against many points at once.
    """
    ab = b - a
    ap = points - a
    t = ((ap * ab).sum(-1) / (ab * ab).sum(-1).clamp_min(1e-18)).clamp(0, 1)
    return (ap - ab * t[..., None]).norm(dim=-1) - radius


class Capsule(SDF):
    """Capsule: points within ``radius`` of the z-axis segment of ``length`` (between the cap centres), m."""

    dim = 3

    def __init__(self, radius: float, length: float):
        self.radius = check_positive("radius", radius)
        self.length = check_positive("length", length, allow_zero=True)

    def _distance(self, points):
        h = self.length / 2
        a = points.new_tensor([0.0, 0.0, -h])
        b = points.new_tensor([0.0, 0.0, h])
        return capsule_distance(points, a, b, self.radius)

    def bounds(self):
        r, h = self.radius, self.length / 2 + self.radius
        return (-r, -r, -h), (r, r, h)
