"""Planar shapes with exact signed distances and closed-form gradients (checked against autograd in tests)."""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np
import torch

from .._checks import check_points, check_positive, check_vector
from .base import SDF

_EPS = 1e-12
# sqrt(x^2 + y^2 + _TINY) instead of hypot: cheaper compiled on a CPU, and finite gradients at
# the origin; it adds 1e-15 m there, far below _EPS (and below float32's resolution elsewhere).
_TINY = 1e-30


def _consts(owner, ref: torch.Tensor, values: tuple) -> tuple:
    """``values`` as 0-dim tensors like ``ref``, cached on ``owner`` (ops with Python scalars are slower on CPU)."""
    cache = owner.__dict__.setdefault("_const_cache", {})
    key = (ref.device, ref.dtype)
    if key not in cache:
        cache[key] = tuple(torch.tensor(v, dtype=ref.dtype, device=ref.device) for v in values)
    return cache[key]


class Box2D(SDF):
    """Axis-aligned rectangle centred at the origin. ``size``: full side lengths (sx, sy), m."""

    dim = 2
    convex = True

    def __init__(self, size: Sequence[float]):
        self.size = check_vector("size", size, 2, positive=True)
        self.half = tuple(s / 2 for s in self.size)

    def _q(self, points):
        h = points.new_tensor(self.half)
        return points.abs() - h

    def _distance(self, points):
        q = self._q(points)
        outside = q.clamp_min(0).norm(dim=-1)
        inside = q.amax(dim=-1).clamp_max(0)
        return outside + inside

    def distance_and_gradient(self, points):
        check_points("points", points, 2)
        q = self._q(points)
        qo = q.clamp_min(0)
        no = qo.norm(dim=-1, keepdim=True)
        qmax, imax = q.max(dim=-1, keepdim=True)
        d = (no + qmax.clamp_max(0)).squeeze(-1)
        sign = torch.where(points >= 0, 1.0, -1.0).to(points.dtype)
        g_out = qo / no.clamp_min(_EPS)
        g_in = torch.zeros_like(points).scatter_(-1, imax, 1.0)
        g = torch.where(qmax > 0, g_out, g_in) * sign
        return d, g

    def distance_and_gradient_xy(self, x, y):
        hx, hy, zero, one, eps, tiny = _consts(self, x, (self.half[0], self.half[1], 0.0, 1.0, _EPS, _TINY))
        qx, qy = x.abs() - hx, y.abs() - hy
        ox, oy = qx.clamp_min(zero), qy.clamp_min(zero)
        no = (ox * ox + oy * oy + tiny).sqrt()  # see _TINY
        d = no + torch.maximum(qx, qy).clamp_max(zero)
        inv = no.clamp_min(eps).reciprocal()
        outside = no > eps  # within 1e-12 m of a face both rules give its normal
        xface = torch.where(qx >= qy, one, zero)  # inside: the nearer face's axis
        gx = torch.where(outside, ox * inv, xface)
        gy = torch.where(outside, oy * inv, one - xface)
        return d, torch.copysign(gx, x), torch.copysign(gy, y)

    def bounds(self):
        return (-self.half[0], -self.half[1]), self.half

    def boundary_points(self, n):
        hx, hy = self.half
        return Polygon([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]]).boundary_points(n)


class Circle(SDF):
    """Disk of ``radius`` (m) centred at the origin."""

    dim = 2
    convex = True

    def __init__(self, radius: float):
        self.radius = check_positive("radius", radius)

    def _distance(self, points):
        return points.norm(dim=-1) - self.radius

    def distance_and_gradient(self, points):
        check_points("points", points, 2)
        r = points.norm(dim=-1, keepdim=True)
        # At the centre every direction is a subgradient; +x keeps the result a unit vector.
        g = torch.where(r > _EPS, points / r.clamp_min(_EPS), torch.tensor([1.0, 0.0]).to(points))
        return r.squeeze(-1) - self.radius, g

    def distance_and_gradient_xy(self, x, y):
        rad, eps, one, tiny = _consts(self, x, (self.radius, _EPS, 1.0, _TINY))
        r = (x * x + y * y + tiny).sqrt()  # see _TINY
        inv = r.clamp_min(eps).reciprocal()
        return r - rad, torch.where(r > eps, x * inv, one), y * inv

    def bounds(self):
        return (-self.radius, -self.radius), (self.radius, self.radius)

    def boundary_points(self, n):
        t = torch.arange(n, dtype=torch.float64) * (2 * math.pi / n)
        return self.radius * torch.stack((t.cos(), t.sin()), -1)


class Ellipse(SDF):
    """Axis-aligned ellipse with semi-axes ``radii`` = (a, b), m.

    The closest boundary point comes from a fixed number of iterations of the curvature-circle
    scheme (Chou 2019); the distance is |p - closest| with the sign from the implicit function.
    Error bound (tested): with the default ``iterations=6`` and an aspect ratio up to 10, the
    distance is within 1e-6 * max(a, b) of the exact distance (float64); 4 iterations suffice
    (1e-8) up to an aspect ratio of 3.
    """

    dim = 2
    convex = True

    def __init__(self, radii: Sequence[float], iterations: int = 6):
        self.radii = check_vector("radii", radii, 2, positive=True)
        if int(iterations) < 1:
            raise ValueError(f"iterations must be >= 1, got {iterations!r}")
        self.iterations = int(iterations)

    def closest_point(self, points: torch.Tensor) -> torch.Tensor:
        """Closest boundary point. ``points: (..., 2) m -> (..., 2) m``."""
        a, b = self.radii
        px, py = points[..., 0].abs(), points[..., 1].abs()
        tx = torch.full_like(px, math.sqrt(0.5))
        ty = torch.full_like(py, math.sqrt(0.5))
        for _ in range(self.iterations):
            x, y = a * tx, b * ty
            ex = (a * a - b * b) * tx**3 / a
            ey = (b * b - a * a) * ty**3 / b
            rx, ry = x - ex, y - ey
            qx, qy = px - ex, py - ey
            r = torch.hypot(rx, ry)
            q = torch.hypot(qx, qy).clamp_min(_EPS)
            tx = ((qx * r / q + ex) / a).clamp(0, 1)
            ty = ((qy * r / q + ey) / b).clamp(0, 1)
            t = torch.hypot(tx, ty).clamp_min(_EPS)
            tx, ty = tx / t, ty / t
        cx = torch.copysign(a * tx, points[..., 0])
        cy = torch.copysign(b * ty, points[..., 1])
        return torch.stack((cx, cy), dim=-1)

    def _sign(self, points):
        a, b = self.radii
        f = (points[..., 0] / a) ** 2 + (points[..., 1] / b) ** 2 - 1
        return torch.where(f < 0, -1.0, 1.0).to(points.dtype)

    def _distance(self, points):
        # The closest point is detached: by the envelope theorem the gradient of |p - c(p)| is
        # the unit vector (p - c)/|p - c|, so autograd gives the exact gradient without
        # differentiating through the iterations.
        c = self.closest_point(points.detach())
        return self._sign(points) * (points - c).norm(dim=-1)

    def distance_and_gradient(self, points):
        check_points("points", points, 2)
        a, b = self.radii
        c = self.closest_point(points)
        d = self._sign(points) * (points - c).norm(dim=-1)
        # The outward normal of the ellipse at c is the gradient of phi at p (p - c is parallel to it).
        n = torch.stack((c[..., 0] / (a * a), c[..., 1] / (b * b)), dim=-1)
        return d, n / n.norm(dim=-1, keepdim=True).clamp_min(_EPS)

    def bounds(self):
        a, b = self.radii
        return (-a, -b), (a, b)

    def boundary_points(self, n):
        t = torch.arange(n, dtype=torch.float64) * (2 * math.pi / n)
        return torch.stack((self.radii[0] * t.cos(), self.radii[1] * t.sin()), -1)


def _segments_intersect(p1, p2, q1, q2) -> bool:
    def orient(a, b, c):
        return (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])

    d1, d2 = orient(q1, q2, p1), orient(q1, q2, p2)
    d3, d4 = orient(p1, p2, q1), orient(p1, p2, q2)
    return (d1 * d2 < 0) and (d3 * d4 < 0)


class Polygon(SDF):
    """Simple polygon (convex or not), vertices ``(V, 2)`` counter-clockwise in the body frame, m.

    The magnitude is the exact distance to the nearest edge; the sign comes from the winding number.
    """

    dim = 2

    def __init__(self, vertices):
        v = np.asarray(torch.as_tensor(vertices, dtype=torch.float64).detach().cpu(), dtype=np.float64)
        if v.ndim != 2 or v.shape[1] != 2:
            raise ValueError(f"vertices must have shape (V, 2), got {v.shape}")
        if v.shape[0] < 3:
            raise ValueError(f"vertices must hold at least 3 points, got {v.shape[0]}")
        if not np.isfinite(v).all():
            raise ValueError("vertices must be finite, got NaN or inf entries")
        nxt = np.roll(v, -1, axis=0)
        edge_len = np.linalg.norm(nxt - v, axis=1)
        if (edge_len <= 1e-12).any():
            i = int(np.argmax(edge_len <= 1e-12))
            raise ValueError(f"vertices {i} and {(i + 1) % len(v)} coincide: the polygon is degenerate")
        n = len(v)
        for i in range(n):
            for j in range(i + 1, n):
                if j == i + 1 or (i == 0 and j == n - 1):
                    continue
                if _segments_intersect(v[i], nxt[i], v[j], nxt[j]):
                    raise ValueError(f"vertices are self-intersecting: edge {i} crosses edge {j}")
        area = 0.5 * float(np.sum(v[:, 0] * nxt[:, 1] - nxt[:, 0] * v[:, 1]))
        scale = float(np.ptp(v, axis=0).max())
        if abs(area) <= 1e-12 * max(scale, 1e-12) ** 2:
            raise ValueError(f"vertices enclose zero area ({area:.3g} m^2): the polygon is degenerate")
        if area < 0:
            raise ValueError(
                f"vertices must be counter-clockwise, got a clockwise list (signed area {area:.4g} m^2); reverse them"
            )
        self.vertices = torch.from_numpy(v)
        self.area = area
        turn = (nxt - v)[:, 0] * (np.roll(nxt, -1, 0) - nxt)[:, 1] - (nxt - v)[:, 1] * (np.roll(nxt, -1, 0) - nxt)[:, 0]
        self.convex = bool((turn >= -1e-15).all())
        self._cache: dict = {}

    def _tensors(self, ref: torch.Tensor):
        key = (ref.device, ref.dtype)
        if key not in self._cache:
            v = self.vertices.to(device=ref.device, dtype=ref.dtype)
            vn = torch.roll(v, -1, 0)
            e = vn - v
            self._cache[key] = (v, e, (e * e).sum(-1), vn[:, 1])
        return self._cache[key]

    def _closest(self, points):
        v, e, ee, wy = self._tensors(points)
        w = points[..., None, :] - v  # (..., V, 2)
        t = ((w * e).sum(-1) / ee).clamp(0, 1)
        b = w - e * t[..., None]
        dist2 = (b * b).sum(-1)
        # Winding number: +1 for upward crossings with p left of the edge, -1 for downward ones.
        py = points[..., None, 1]
        # the edge's end is the next vertex itself, not v + e: a vertex on the ray must count once
        vy = v[:, 1]
        cross = e[:, 0] * w[..., 1] - e[:, 1] * w[..., 0]
        up = (vy <= py) & (wy > py) & (cross > 0)
        down = (vy > py) & (wy <= py) & (cross < 0)
        winding = up.sum(-1) - down.sum(-1)
        sign = torch.where(winding != 0, -1.0, 1.0).to(points.dtype)
        return dist2, b, sign

    def _distance(self, points):
        dist2, _, sign = self._closest(points)
        return sign * dist2.amin(dim=-1).clamp_min(0).sqrt()

    def distance_and_gradient(self, points):
        check_points("points", points, 2)
        dist2, b, sign = self._closest(points)
        d2, idx = dist2.min(dim=-1, keepdim=True)
        d = d2.sqrt()
        bmin = torch.take_along_dim(b, idx[..., None], dim=-2).squeeze(-2)
        g = sign[..., None] * bmin / d.clamp_min(_EPS)
        # On the boundary itself (where the winding sign is arbitrary) use the edge's outward normal.
        _, e, _, _ = self._tensors(points)
        en = torch.stack((e[:, 1], -e[:, 0]), -1)
        en = en / en.norm(dim=-1, keepdim=True)
        g = torch.where(d > 1e-12, g, en[idx.squeeze(-1)])
        return sign * d.squeeze(-1), g

    def bounds(self):
        return tuple(self.vertices.min(0).values.tolist()), tuple(self.vertices.max(0).values.tolist())

    def boundary_points(self, n):
        v = self.vertices
        e = torch.roll(v, -1, 0) - v
        length = e.norm(dim=-1)
        counts = torch.clamp((length / length.sum() * n).round().long(), min=1)
        pts = [v[i] + e[i] * (torch.arange(int(c), dtype=torch.float64) / int(c))[:, None] for i, c in enumerate(counts)]
        return torch.cat(pts)


def tee_vertices(bar=(0.12, 0.03), stem=(0.03, 0.09), origin: str = "com") -> np.ndarray:
    """Vertices of a T (bar on top, stem below, +y up), counter-clockwise, m.

    ``origin='com'``: the area centroid (the object's centre of mass for uniform density), which
    the quasi-static model needs; ``'stem_bottom'``: the middle of the stem's bottom edge.
    """
    bw, bh = check_vector("bar", bar, 2, positive=True)
    sw, sh = check_vector("stem", stem, 2, positive=True)
    if sw >= bw:
        raise ValueError(f"stem width ({sw}) must be smaller than bar width ({bw})")
    v = np.array(
        [[-sw / 2, 0], [sw / 2, 0], [sw / 2, sh], [bw / 2, sh], [bw / 2, sh + bh], [-bw / 2, sh + bh],
         [-bw / 2, sh], [-sw / 2, sh]],
        dtype=np.float64,
    )
    if origin == "com":
        a_bar, a_stem = bw * bh, sw * sh
        cy = (a_bar * (sh + bh / 2) + a_stem * sh / 2) / (a_bar + a_stem)
        v[:, 1] -= cy
    elif origin != "stem_bottom":
        raise ValueError(f"origin must be 'com' or 'stem_bottom', got {origin!r}")
    return v


class Tee(Polygon):
    """The Push-T block: a 120 x 30 bar on a 30 x 90 stem at 1 px = 1 mm by default, origin at its centroid.

    ``scale`` multiplies both (e.g. ``scale=2`` doubles every side).
    """

    def __init__(self, bar=(0.12, 0.03), stem=(0.03, 0.09), scale: float = 1.0, origin: str = "com"):
        s = check_positive("scale", scale)
        bar = tuple(s * x for x in check_vector("bar", bar, 2, positive=True))
        stem = tuple(s * x for x in check_vector("stem", stem, 2, positive=True))
        self.bar, self.stem = bar, stem
        super().__init__(tee_vertices(bar, stem, origin))
