"""Ground-truth SDFs of triangle meshes, and a cached grid SDF for the fastest queries.

MeshSDF uses libigl: exact distance to the triangles; the sign from pseudonormals on watertight
meshes (exact) and from the fast generalised winding number on open ones, where it stays right
away from the holes. Measured on this project's
2-core machine: about 3.7 M points/s for a 1.5 k-face box, against tens of thousands for
trimesh's signed_distance (which also needs rtree and signs inside positive).
"""
from __future__ import annotations

import hashlib
import warnings
from pathlib import Path

import numpy as np
import torch

from .._checks import check_points, check_positive
from .base import SDF
from .shapes2d import Polygon


# Larger than any object a tabletop pusher or an xArm6 manipulates: the file is likely not in metres.
MAX_PLAUSIBLE_EXTENT = 5.0


def load_mesh(mesh, repair: bool = True):
    """A trimesh mesh from a path or a mesh, checked: empty, degenerate or unreadable meshes are
    refused; a mesh that is not watertight is repaired (merged vertices, filled holes, fixed
    winding) with a warning that says what was done, and kept if still open (winding-number signs)."""
    import trimesh

    src = str(mesh) if not isinstance(mesh, trimesh.Trimesh) else "<mesh>"
    if not isinstance(mesh, trimesh.Trimesh):
        p = Path(mesh)
        if not p.is_file():
            raise ValueError(f"mesh file {p} does not exist")
        try:
            mesh = trimesh.load(p, force="mesh")
        except Exception as e:  # trimesh raises many kinds
            raise ValueError(f"mesh file {p} could not be read: {e}") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ValueError(f"mesh {src} is empty: it has no triangles")
    mesh = mesh.copy()
    extents = np.ptp(mesh.vertices, axis=0)
    if float(mesh.area) <= 1e-12 or float(extents.min()) <= 1e-9:
        raise ValueError(f"mesh {src} is degenerate: area {float(mesh.area):.3g} m^2, extents {extents.tolist()} m")
    if float(extents.max()) > MAX_PLAUSIBLE_EXTENT:
        # CAD exports are often in millimetres; a 10 cm part read as 100 m plans and simulates nonsense
        warnings.warn(f"mesh {src} is {float(extents.max()):.4g} m across; torchcontact works in metres: if the file is in "
                      f"millimetres, scale it by 0.001 first (trimesh: mesh.apply_scale(0.001))", stacklevel=2)
    if not mesh.is_watertight and repair:
        done = []
        n0 = len(mesh.vertices)
        mesh.merge_vertices()
        if len(mesh.vertices) != n0:
            done.append(f"merged {n0 - len(mesh.vertices)} duplicate vertices")
        if not mesh.is_watertight and trimesh.repair.fill_holes(mesh):
            done.append("filled holes")
        trimesh.repair.fix_normals(mesh)
        done.append("made face winding consistent")
        state = "now watertight" if mesh.is_watertight else "still open: signs come from the winding number"
        warnings.warn(f"mesh {src} was not watertight; {', '.join(done)}; {state}", stacklevel=2)
    return mesh


def mesh_hash(mesh) -> str:
    """SHA-256 of the vertex and face arrays (what a checkpoint records about its source mesh)."""
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(mesh.vertices, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(mesh.faces, dtype=np.int64).tobytes())
    return h.hexdigest()


class _MeshDistance(torch.autograd.Function):
    @staticmethod
    def forward(ctx, points, sdf):
        d, g = sdf._query(points.detach())
        ctx.save_for_backward(g)
        return d

    @staticmethod
    def backward(ctx, grad):
        (g,) = ctx.saved_tensors
        return grad[..., None] * g, None


class MeshSDF(SDF):
    """Signed distance to a triangle mesh (3D), from a path or a ``trimesh.Trimesh``; m.

    The gradient is the exact one of the distance, (p - closest) / |p - closest| times the sign
    (the face normal on the surface); autograd sees it through a custom function.
    """

    dim = 3

    def __init__(self, mesh, repair: bool = True):
        import igl  # noqa: F401  (fail early if libigl is missing)

        self.mesh = load_mesh(mesh, repair)
        self.V = np.ascontiguousarray(self.mesh.vertices, dtype=np.float64)
        self.F = np.ascontiguousarray(self.mesh.faces, dtype=np.int64)
        self.hash = mesh_hash(self.mesh)
        self.watertight = bool(self.mesh.is_watertight)
        self.convex = bool(self.mesh.is_watertight and self.mesh.is_convex)

    def _query(self, points: torch.Tensor):
        import igl

        flat = points.reshape(-1, 3).detach().cpu().double().numpy()
        # watertight: pseudonormal signs (exact); open: the fast winding number (robust, approximate
        # within about a triangle's size of the surface)
        sign = (igl.SIGNED_DISTANCE_TYPE_PSEUDONORMAL if self.watertight
                else igl.SIGNED_DISTANCE_TYPE_FAST_WINDING_NUMBER)
        S, I, C, _ = igl.signed_distance(flat, self.V, self.F, sign)
        diff = flat - C
        n = np.linalg.norm(diff, axis=1, keepdims=True)
        fn = self.mesh.face_normals[I]
        # off the surface the gradient points from the closest point (inside: towards it); on it, the face normal
        g = np.where(n > 1e-12, diff / np.maximum(n, 1e-300) * np.where(S < 0, -1.0, 1.0)[:, None], fn)
        shape = points.shape[:-1]
        d = torch.from_numpy(S).to(points).reshape(shape)
        return d, torch.from_numpy(g).to(points).reshape(shape + (3,))

    def _distance(self, points):
        if points.requires_grad:
            return _MeshDistance.apply(points, self)
        return self._query(points)[0]

    def distance_and_gradient(self, points):
        check_points("points", points, 3)
        if points.requires_grad and torch.is_grad_enabled():
            return self.autograd_distance_and_gradient(points)
        return self._query(points)

    def bounds(self):
        lo, hi = self.mesh.bounds
        return tuple(lo.tolist()), tuple(hi.tolist())

    def footprint(self, z: float | None = None) -> Polygon:
        """The mesh's cross-section at height ``z`` (default: 1 mm above its lowest point, the table
        contact) as a planar :class:`Polygon` in the mesh's x-y frame. The largest region is kept."""
        lo, hi = self.mesh.bounds
        z = float(lo[2] + min(1e-3, 0.25 * (hi[2] - lo[2]))) if z is None else float(z)
        section = self.mesh.section(plane_origin=[0, 0, z], plane_normal=[0, 0, 1])
        if section is None:
            raise ValueError(f"the mesh has no cross-section at z = {z} m (its z range is {lo[2]}..{hi[2]})")
        planar, T = section.to_2D() if hasattr(section, "to_2D") else section.to_planar()
        loops = [np.asarray(d) for d in planar.discrete if len(d) >= 4]
        if not loops:
            raise ValueError(f"the cross-section at z = {z} m is not a closed outline")
        shoelace = lambda p: 0.5 * np.sum(p[:, 0] * np.roll(p[:, 1], -1) - np.roll(p[:, 0], -1) * p[:, 1])  # noqa: E731
        xy = max(loops, key=lambda p: abs(shoelace(p)))
        if np.allclose(xy[0], xy[-1]):
            xy = xy[:-1]
        # back to the mesh's x-y frame (to_2D may translate and rotate)
        xyz = np.column_stack((xy, np.zeros(len(xy)), np.ones(len(xy)))) @ np.asarray(T).T
        xy = xyz[:, :2]
        area = 0.5 * np.sum(xy[:, 0] * np.roll(xy[:, 1], -1) - np.roll(xy[:, 0], -1) * xy[:, 1])
        if area < 0:
            xy = xy[::-1]
        return Polygon(_simplify(xy))


def _simplify(xy: np.ndarray, tol: float = 1e-7) -> np.ndarray:
    """Drop collinear and repeated vertices of a closed outline."""
    keep = []
    n = len(xy)
    for i in range(n):
        a, b, c = xy[i - 1], xy[i], xy[(i + 1) % n]
        if np.linalg.norm(b - a) < tol:
            continue
        cross = (b[0] - a[0]) * (c[1] - b[1]) - (b[1] - a[1]) * (c[0] - b[0])
        if abs(cross) > tol * tol:
            keep.append(b)
    return np.asarray(keep)


def _cell_polynomials(values: torch.Tensor) -> torch.Tensor:
    """Per-cell coefficients of the bilinear / trilinear interpolant in the cell's local coordinates.

    ``values: (r0+1, ..., r_{d-1}+1)`` grid samples -> ``(r0 * ... * r_{d-1}, 2^d)``, so a query reads
    one row instead of 2^d corners. 2D order: 1, fx, fy, fx fy; 3D: 1, fx, fy, fz, fx fy, fx fz, fy fz,
    fx fy fz.
    """
    if values.dim() == 2:
        v00, v10, v01, v11 = values[:-1, :-1], values[1:, :-1], values[:-1, 1:], values[1:, 1:]
        c = (v00, v10 - v00, v01 - v00, v11 - v10 - v01 + v00)
    else:
        v = {(i, j, k): values[i:values.shape[0] - 1 + i, j:values.shape[1] - 1 + j, k:values.shape[2] - 1 + k]
             for i in (0, 1) for j in (0, 1) for k in (0, 1)}
        c = (v[0, 0, 0], v[1, 0, 0] - v[0, 0, 0], v[0, 1, 0] - v[0, 0, 0], v[0, 0, 1] - v[0, 0, 0],
             v[1, 1, 0] - v[1, 0, 0] - v[0, 1, 0] + v[0, 0, 0],
             v[1, 0, 1] - v[1, 0, 0] - v[0, 0, 1] + v[0, 0, 0],
             v[0, 1, 1] - v[0, 1, 0] - v[0, 0, 1] + v[0, 0, 0],
             v[1, 1, 1] - v[1, 1, 0] - v[1, 0, 1] - v[0, 1, 1] + v[1, 0, 0] + v[0, 1, 0] + v[0, 0, 1] - v[0, 0, 0])
    return torch.stack(c, dim=-1).reshape(-1, len(c))


class GridSDF(SDF):
    """Any SDF sampled on a regular grid, evaluated by bilinear (2D) or trilinear (3D) interpolation.

    ``resolution`` cells per axis (int or tuple) over ``bounds`` (default: the SDF's bounds padded by
    ``padding`` m). Outside the grid the value is the interpolant at the nearest grid point plus the
    distance to the grid box, which keeps the sign and never underestimates by more than the grid
    error. The gradient is the exact gradient of the interpolant (autograd, or the closed form in
    ``distance_and_gradient``; the tests check both).
    """

    def __init__(self, sdf: SDF, resolution=128, bounds=None, padding: float = 0.02, chunk: int = 1 << 18):
        self.dim = sdf.dim
        res = (int(resolution),) * self.dim if np.isscalar(resolution) else tuple(int(r) for r in resolution)
        if len(res) != self.dim or min(res) < 2:
            raise ValueError(f"resolution must be an int >= 2 or {self.dim} of them, got {resolution!r}")
        check_positive("padding", padding, allow_zero=True)
        if bounds is None:
            lo, hi = sdf.bounds()
            lo = [v - padding for v in lo]
            hi = [v + padding for v in hi]
        else:
            lo, hi = bounds
        self.lo = torch.tensor(lo, dtype=torch.float64)
        self.hi = torch.tensor(hi, dtype=torch.float64)
        self.res = res
        axes = [torch.linspace(float(a), float(b), r + 1, dtype=torch.float64) for a, b, r in zip(lo, hi, res)]
        pts = torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(-1, self.dim)
        vals = torch.cat([sdf(pts[i:i + chunk]).detach() for i in range(0, len(pts), chunk)])
        self.values = vals.reshape(tuple(r + 1 for r in res))
        self.cell = (self.hi - self.lo) / torch.tensor(res, dtype=torch.float64)
        self.coef = _cell_polynomials(self.values)
        self.convex = sdf.convex
        self._cache: dict = {}

    def _t(self, ref):
        key = (ref.device, ref.dtype)
        if key not in self._cache:
            strides = torch.tensor([int(np.prod(self.res[a + 1:])) for a in range(self.dim)], device=ref.device)
            # coefficient-major (2^dim, cells): a query's gather gives one contiguous row per coefficient
            self._cache[key] = (self.coef.T.contiguous().to(ref), self.lo.to(ref), self.hi.to(ref),
                                (1.0 / self.cell).to(ref), (torch.tensor(self.res, device=ref.device) - 1).to(ref),
                                strides)
        return self._cache[key]

    def _eval(self, cols, grad: bool):
        """``cols``: dim coordinate tensors ``(...)`` -> value, [gradient components]."""
        coef, lo, hi, inv_cell, last, strides = self._t(cols[0])
        f, flat, excess = [], 0, []
        for a, x in enumerate(cols):
            q = x.clamp(lo[a], hi[a])
            excess.append(x - q)
            u = (q - lo[a]) * inv_cell[a]
            i = u.floor().clamp_max(last[a])
            f.append(u - i)
            flat = flat + i.long() * strides[a]
        # one gather of the cell's polynomial coefficients: 2^dim contiguous rows (...)
        c = coef.index_select(1, flat.reshape(-1)).reshape((coef.shape[0],) + flat.shape)
        s2 = sum(e * e for e in excess)
        outside = torch.where(s2 > 0, torch.sqrt(s2.clamp_min(1e-30)), 0.0)  # autograd-safe at 0
        if self.dim == 2:
            fx, fy = f
            b_y = c[1] + c[3] * fy  # d(phi)/d(fx)
            value = c[0] + c[2] * fy + fx * b_y + outside
            if not grad:
                return (value,)
            partial = (b_y, c[2] + c[3] * fx)
        else:
            fx, fy, fz = f
            # phi = c0 + c1 fx + c2 fy + c3 fz + c4 fx fy + c5 fx fz + c6 fy fz + c7 fx fy fz
            px = c[1] + c[4] * fy + c[5] * fz + c[7] * fy * fz
            value = c[0] + c[2] * fy + c[3] * fz + c[6] * fy * fz + fx * px + outside
            if not grad:
                return (value,)
            partial = (px, c[2] + c[4] * fx + c[6] * fz + c[7] * fx * fz,
                       c[3] + c[5] * fx + c[6] * fy + c[7] * fx * fy)
        # outside the box the value is interp(clamp(p)) + |p - clamp(p)|: clamped axes lose the
        # interpolant's slope and gain the distance's
        inv = 1.0 / outside.clamp_min(1e-12)
        grads = tuple(torch.where(e != 0, e * inv, g * inv_cell[a]) for a, (g, e) in enumerate(zip(partial, excess)))
        return (value, *grads)

    def _distance(self, points):
        return self._eval(points.unbind(-1), grad=False)[0]

    def distance_and_gradient(self, points):
        check_points("points", points, self.dim)
        value, *grads = self._eval(points.unbind(-1), grad=True)
        return value, torch.stack(grads, dim=-1)

    def distance_and_gradient_xy(self, x, y):
        if self.dim != 2:
            raise ValueError(f"distance_and_gradient_xy needs a 2D SDF, this GridSDF is {self.dim}D")
        return self.value_and_gradient_columns((x, y))

    def value_and_gradient_columns(self, cols):
        return self._eval(tuple(cols), grad=True)

    def bounds(self):
        return tuple(self.lo.tolist()), tuple(self.hi.tolist())
