"""Quasi-static planar sliding on a table: the ellipsoidal limit surface (Goyal; Lee & Cutkosky)."""
from __future__ import annotations

from dataclasses import dataclass

import torch

from .._checks import check_positive


@dataclass(frozen=True)
class LimitSurface:
    """Friction of an object sliding on the table.

    ``mass`` kg, ``friction`` object-table coefficient, ``radius`` m: the characteristic radius r of
    the contact patch (half-diagonal for a box), ``c``: the torque scale, so that
    f_max = mu m g and tau_max = f_max r c.
    """

    mass: float
    friction: float
    radius: float
    c: float = 0.4
    gravity: float = 9.81

    def __post_init__(self):
        for name in ("mass", "friction", "radius", "c", "gravity"):
            check_positive(name, getattr(self, name))

    @property
    def f_max(self) -> float:
        """Largest friction force, N."""
        return self.friction * self.mass * self.gravity

    @property
    def tau_max(self) -> float:
        """Largest friction torque, N m."""
        return self.f_max * self.radius * self.c

    @property
    def rho(self) -> float:
        """tau_max / f_max, m: the only ratio a quasi-static motion direction depends on."""
        return self.radius * self.c

    def twist(self, force: torch.Tensor, torque: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Body twist of the ellipsoidal limit surface, v = f / f_max^2, w = tau / tau_max^2.

        ``force: (..., 2) N, torque: (...) N m -> (velocity (..., 2), angular (...))``, in the
        body frame; the overall scale is the model's (ANCHORS §2), its direction is the physics.
        """
        return force / self.f_max**2, torque / self.tau_max**2
