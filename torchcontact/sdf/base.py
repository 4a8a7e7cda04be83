"""The one interface every signed distance function follows.

Sign convention: phi > 0 outside, = 0 on the surface, < 0 inside; distances in metres.
Every method takes points with any leading batch shape, dtype and device.
"""
from __future__ import annotations

from typing import Sequence

import torch

from .._checks import check_last_dim, check_points
from ..geometry import rotate2d, world_to_body2d, world_to_body3d


class SDF:
    """Base class. Subclasses set ``dim`` (2 or 3) and implement ``_distance``.

    A subclass may override ``distance_and_gradient`` with a closed form for speed; the tests
    check every such override against :meth:`autograd_distance_and_gradient` and finite differences.
    """

    dim: int = 2
    convex: bool = False  # known convex: planners may take shortcuts (one projection pass, say)

    # --- to implement -------------------------------------------------------------------------
    def _distance(self, points: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def bounds(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """Axis-aligned body-frame bounding box ``(lo, hi)`` of the shape, m."""
        raise NotImplementedError

    # --- the interface --------------------------------------------------------------------------
    def __call__(self, points: torch.Tensor) -> torch.Tensor:
        """Signed distance. ``points: (..., dim) m -> (...) m``."""
        check_points("points", points, self.dim)
        return self._distance(points)

    def distance_and_gradient(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``points: (..., dim) m -> (distance (...) m, gradient (..., dim))``."""
        check_points("points", points, self.dim)
        return self.autograd_distance_and_gradient(points)

    def parameters_require_grad(self) -> bool:
        """Whether the SDF has parameters that require grad (a neural SDF being fitted, say)."""
        return isinstance(self, torch.nn.Module) and any(p.requires_grad for p in self.parameters())

    def autograd_distance_and_gradient(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Distance and its gradient by autograd; differentiable again (to the points and to the SDF's
        parameters) if ``points`` or the parameters require grad."""
        if torch.is_grad_enabled() and (points.requires_grad or self.parameters_require_grad()):
            if not points.requires_grad:
                points = points.detach().requires_grad_(True)
            d = self._distance(points)
            (g,) = torch.autograd.grad(d.sum(), points, create_graph=True)
            return d, g
        with torch.enable_grad():
            p = points.detach().requires_grad_(True)
            d = self._distance(p)
            (g,) = torch.autograd.grad(d.sum(), p)
        return d.detach(), g

    def distance_and_gradient_xy(self, x: torch.Tensor, y: torch.Tensor):
        """Planar SDFs on separate coordinate tensors, for the rollout's hot loop.

        ``x, y: (...) m -> (distance (...) m, grad_x (...), grad_y (...))``.
        """
        d, g = self.distance_and_gradient(torch.stack((x, y), dim=-1))
        return d, g[..., 0], g[..., 1]

    def value_and_gradient_columns(self, cols):
        """The query on coordinate columns, for compiled code: ``dim`` tensors ``(...)`` m ->
        ``(distance (...) m, dphi/dx_0 (...), ...)``. Planar SDFs take their ``distance_and_gradient_xy``
        (the closed forms of ``Box2D``, ``Circle``, ``GridSDF``); others with a fields-first closed form override it."""
        if self.dim == 2:
            return self.distance_and_gradient_xy(*cols)
        d, g = self.distance_and_gradient(torch.stack(tuple(cols), dim=-1))
        return (d, *g.unbind(-1))

    def distance_and_normal(self, points: torch.Tensor, eps: float = 1e-12) -> tuple[torch.Tensor, torch.Tensor]:
        """Distance and unit outward normal grad(phi)/|grad(phi)|. ``(..., dim) -> ((...), (..., dim))``."""
        d, g = self.distance_and_gradient(points)
        return d, g / g.norm(dim=-1, keepdim=True).clamp_min(eps)

    # --- posed evaluation -----------------------------------------------------------------------
    def posed(self, points: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
        """SDF of the shape placed at ``pose``, evaluated at world points.

        2D: ``points: (..., 2) m, pose: (..., 3) (x, y, theta) -> (...) m``.
        3D: ``points: (..., 3) m, pose: (..., 4, 4) body-to-world -> (...) m``. Leading dims broadcast.
        """
        return self(self._to_body(points, pose))

    def posed_distance_and_normal(self, points: torch.Tensor, pose: torch.Tensor):
        """Posed distance and world-frame unit outward normal, shapes as in :meth:`posed`."""
        d, n = self.distance_and_normal(self._to_body(points, pose))
        if self.dim == 2:
            n = rotate2d(n, torch.cos(pose[..., 2]), torch.sin(pose[..., 2]))
        else:
            n = torch.einsum("...ij,...j->...i", pose[..., :3, :3], n)
        return d, n

    def _to_body(self, points: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
        check_points("points", points, self.dim)
        if self.dim == 2:
            check_last_dim("pose", pose, 3, " (x, y, theta)")
            return world_to_body2d(points, pose)
        if pose.shape[-2:] != (4, 4):
            raise ValueError(f"pose must have shape (..., 4, 4) for a 3D SDF, got {tuple(pose.shape)}")
        return world_to_body3d(points, pose)

    def boundary_points(self, n: int) -> torch.Tensor:
        """About ``n`` body-frame points on the surface, float64 ``(n', dim)`` (used for clearance costs).

        This default works for any SDF with :meth:`bounds` (a learned or a gridded one, say): the grid
        points of a fine lattice over the padded bounds that lie within a cell of the surface, projected
        onto it by Newton steps along the gradient, thinned to ``n`` by farthest-point sampling. So it
        covers concave outlines too (rays from the centre would see only the outermost surface), and the
        samples are spread evenly along the surface. Shapes with a closed form override it.
        """
        return sampled_boundary(self, n)

    def __or__(self, other: "SDF") -> "Union":
        return Union([self, other])


class Transformed(SDF):
    """A shape placed at a fixed body-frame offset: planar ``pose`` (x, y, theta), or a 4x4 for 3D."""

    def __init__(self, sdf: SDF, pose: Sequence[float] | torch.Tensor):
        self.sdf = sdf
        self.dim = sdf.dim
        self.convex = sdf.convex
        self.pose = torch.as_tensor(pose, dtype=torch.float64)
        want = (3,) if self.dim == 2 else (4, 4)
        if tuple(self.pose.shape) != want:
            raise ValueError(f"pose of a {self.dim}D Transformed must have shape {want}, got {tuple(self.pose.shape)}")

    def _local(self, points):
        return self._to_body(points, self.pose.to(points))

    def _distance(self, points):
        return self.sdf._distance(self._local(points))

    def distance_and_gradient(self, points):
        check_points("points", points, self.dim)
        d, g = self.sdf.distance_and_gradient(self._local(points))
        pose = self.pose.to(points)
        if self.dim == 2:
            return d, rotate2d(g, torch.cos(pose[2]), torch.sin(pose[2]))
        return d, g @ pose[:3, :3].T

    def bounds(self):
        lo, hi = self.sdf.bounds()
        corners = torch.cartesian_prod(*[torch.tensor([a, b], dtype=torch.float64) for a, b in zip(lo, hi)])
        if self.dim == 2:
            p = self.pose
            w = rotate2d(corners, torch.cos(p[2]), torch.sin(p[2])) + p[:2]
        else:
            w = corners @ self.pose[:3, :3].T + self.pose[:3, 3]
        return tuple(w.min(0).values.tolist()), tuple(w.max(0).values.tolist())

    def boundary_points(self, n):
        b = self.sdf.boundary_points(n)
        p = self.pose
        if self.dim == 2:
            return rotate2d(b, torch.cos(p[2]), torch.sin(p[2])) + p[:2]
        return b @ p[:3, :3].T + p[:3, 3]


class Union(SDF):
    """Union of shapes: min of the children.

    Exact outside; inside, where children overlap, |phi| can underestimate the distance to the
    union's boundary (phi keeps the right sign). Use a Polygon for an exact interior of planar unions.
    """

    def __init__(self, sdfs: Sequence[SDF]):
        sdfs = list(sdfs)
        if not sdfs:
            raise ValueError("Union needs at least one SDF, got an empty list")
        dims = {s.dim for s in sdfs}
        if len(dims) != 1:
            raise ValueError(f"Union children must share one dimension, got dims {sorted(dims)}")
        flat = []
        for s in sdfs:
            flat.extend(s.sdfs if isinstance(s, Union) else [s])
        self.sdfs = flat
        self.dim = dims.pop()

    def _distance(self, points):
        return torch.stack([s._distance(points) for s in self.sdfs], dim=-1).amin(dim=-1)

    def distance_and_gradient(self, points):
        check_points("points", points, self.dim)
        ds, gs = zip(*(s.distance_and_gradient(points) for s in self.sdfs))
        d = torch.stack(ds, dim=-1)
        g = torch.stack(gs, dim=-2)
        idx = d.argmin(dim=-1, keepdim=True)
        g = torch.take_along_dim(g, idx[..., None], dim=-2).squeeze(-2)
        return d.gather(-1, idx).squeeze(-1), g

    def bounds(self):
        los, his = zip(*(s.bounds() for s in self.sdfs))
        return tuple(map(min, zip(*los))), tuple(map(max, zip(*his)))

    def boundary_points(self, n):
        pts = torch.cat([s.boundary_points(max(4, n // len(self.sdfs))) for s in self.sdfs])
        keep = self(pts) > -1e-9  # drop samples buried inside another child
        return pts[keep]


def sampled_boundary(sdf: SDF, n: int, resolution: int | None = None, steps: int = 4) -> torch.Tensor:
    """``n`` surface points of ``sdf`` (body frame, float64 ``(n, dim)``) found numerically, as
    :meth:`SDF.boundary_points` describes. ``resolution``: lattice cells along the longest side of
    the bounds (default: ``max(128, 4 n)`` in 2D, 64 in 3D)."""
    if not (isinstance(n, int) and n >= 1):
        raise ValueError(f"n must be an integer >= 1, got {n!r}")
    lo, hi = (torch.tensor(b, dtype=torch.float64) for b in sdf.bounds())
    span = float((hi - lo).max())
    if not span > 0:
        raise ValueError(f"{type(sdf).__name__}.bounds() must enclose a shape, got {sdf.bounds()!r}")
    lo, hi = lo - 0.05 * span, hi + 0.05 * span
    res = resolution or (max(128, 4 * n) if sdf.dim == 2 else 64)
    h = span / res
    axes = [torch.arange(float(a), float(b) + h, h, dtype=torch.float64) for a, b in zip(lo, hi)]
    grid = torch.cartesian_prod(*axes)
    with torch.no_grad():
        d = sdf(grid).double()
    p = grid[d.abs() < h]
    for _ in range(steps):  # Newton onto phi = 0
        d, g = sdf.distance_and_gradient(p)
        d, g = d.double().detach(), g.double().detach()
        p = p - (d / (g * g).sum(-1).clamp_min(1e-12))[:, None] * g
    d = sdf(p).double().detach()
    p = p[d.abs() < 1e-3 * span]
    if len(p) == 0:
        raise ValueError(f"{type(sdf).__name__} has no zero level set inside its bounds {sdf.bounds()!r}")
    if len(p) <= n:
        return p
    # farthest-point sampling, from the point farthest along +x (a deterministic start); n selections
    # of one vectorised distance update each, at set-up time
    pick = torch.empty(n, dtype=torch.long)
    pick[0] = int(p[:, 0].argmax())
    gap = (p - p[pick[0]]).norm(dim=-1)
    for i in range(1, n):
        pick[i] = int(gap.argmax())
        gap = torch.minimum(gap, (p - p[pick[i]]).norm(dim=-1))
    return p[pick]
