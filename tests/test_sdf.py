"""SDF values against independent closed forms or brute force, signs, normals and gradients."""
import math

import numpy as np
import pytest
import torch
from matplotlib.path import Path

from torchcontact.sdf import (SDF, Box, Box2D, Capsule, Circle, Cylinder, Ellipse, Polygon, Sphere, Tee, Transformed,
                              Union, capsule_distance)
from torchcontact.geometry import pose2d_to_se3

D64 = torch.float64


def brute_polygon(vertices: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Signed distance by explicit segment distances and matplotlib's point-in-polygon test."""
    v = vertices
    w = np.roll(v, -1, 0)
    d = np.full(len(pts), np.inf)
    for a, b in zip(v, w):
        ab = b - a
        t = np.clip(((pts - a) @ ab) / (ab @ ab), 0, 1)
        d = np.minimum(d, np.linalg.norm(pts - (a + t[:, None] * ab), axis=1))
    inside = Path(v).contains_points(pts)
    return np.where(inside, -d, d)


def brute_curve(boundary: np.ndarray, inside: np.ndarray, pts: np.ndarray) -> np.ndarray:
    d = np.sqrt(((pts[:, None, :] - boundary[None]) ** 2).sum(-1)).min(1)
    return np.where(inside, -d, d)


def random_points(n, scale, dim=2, dtype=D64):
    return (torch.rand(n, dim, dtype=dtype) * 2 - 1) * scale


STAR = [[math.cos(a) * (0.05 if i % 2 == 0 else 0.02), math.sin(a) * (0.05 if i % 2 == 0 else 0.02)]
        for i, a in enumerate(np.linspace(0, 2 * math.pi, 10, endpoint=False))]
L_SHAPE = [[0, 0], [0.1, 0], [0.1, 0.03], [0.03, 0.03], [0.03, 0.08], [0, 0.08]]

SHAPES_2D = {
    "box": Box2D([0.2, 0.1]),
    "circle": Circle(0.05),
    "ellipse": Ellipse([0.08, 0.03]),
    "tee": Tee(),
    "star": Polygon(STAR),
    "L": Polygon(L_SHAPE),
    "union": Union([Box2D([0.1, 0.02]), Transformed(Circle(0.03), [0.05, 0.0, 0.0])]),
}


def test_box2d_matches_polygon_brute_force():
    box = Box2D([0.2, 0.1])
    p = random_points(2000, 0.2)
    v = np.array([[-0.1, -0.05], [0.1, -0.05], [0.1, 0.05], [-0.1, 0.05]])
    np.testing.assert_allclose(box(p).numpy(), brute_polygon(v, p.numpy()), atol=1e-12)


def test_circle_closed_form():
    p = random_points(1000, 0.2)
    np.testing.assert_allclose(Circle(0.05)(p).numpy(), (p.norm(dim=-1) - 0.05).numpy(), atol=1e-14)


@pytest.mark.parametrize("radii", [(0.08, 0.03), (0.05, 0.05), (0.1, 0.01)])
def test_ellipse_error_bound(radii):
    a, b = radii
    e = Ellipse(radii)
    t = np.linspace(0, 2 * np.pi, 400000, endpoint=False)
    boundary = np.stack([a * np.cos(t), b * np.sin(t)], 1)
    p = random_points(300, 2 * max(a, b))
    inside = ((p[:, 0] / a) ** 2 + (p[:, 1] / b) ** 2 < 1).numpy()
    ref = brute_curve(boundary, inside, p.numpy())
    # dense sampling itself is accurate to ~ (2 pi a / N)^2 / (8 r_curv) << 1e-6
    assert np.abs(e(p).numpy() - ref).max() <= 1e-6 * max(a, b)


@pytest.mark.parametrize("name", ["tee", "star", "L"])
def test_polygon_matches_brute_force(name):
    poly = SHAPES_2D[name]
    p = random_points(3000, 0.15)
    np.testing.assert_allclose(poly(p).numpy(), brute_polygon(poly.vertices.numpy(), p.numpy()), atol=1e-12)


def test_tee_default_geometry():
    t = Tee()
    assert t.area == pytest.approx(0.12 * 0.03 + 0.03 * 0.09)
    # origin at the area centroid
    v = t.vertices.numpy()
    x, y = v[:, 0], v[:, 1]
    xn, yn = np.roll(x, -1), np.roll(y, -1)
    cross = x * yn - xn * y
    cy = ((y + yn) * cross).sum() / (6 * t.area)
    assert abs(cy) < 1e-12
    lo, hi = t.bounds()
    assert hi[1] - lo[1] == pytest.approx(0.12) and hi[0] - lo[0] == pytest.approx(0.12)


def test_union_is_exact_outside():
    u = SHAPES_2D["union"]
    p = random_points(4000, 0.15)
    poly_like = Union([Box2D([0.1, 0.02]), Transformed(Circle(0.03), [0.05, 0.0, 0.0])])
    d = poly_like(p)
    ref = torch.minimum(Box2D([0.1, 0.02])(p), Circle(0.03)(p - torch.tensor([0.05, 0.0], dtype=D64)))
    assert torch.allclose(u(p), ref)
    assert (d > 0).sum() > 100


@pytest.mark.parametrize("name", list(SHAPES_2D))
def test_sign_convention(name):
    sdf = SHAPES_2D[name]
    b = sdf.boundary_points(200)
    assert sdf(b).abs().max() < 1e-9  # on the surface
    verts = getattr(sdf, "vertices", None)
    if verts is not None:  # at a corner, 1 mm along one edge's normal can land on the next edge
        b = b[torch.cdist(b, verts).min(-1).values > 2e-3]
    # push boundary points along the normal: outside positive, inside negative
    _, n = sdf.distance_and_normal(b)
    d_out = sdf(b + 1e-3 * n)
    d_in = sdf(b - 1e-3 * n)
    assert (d_out > 0).float().mean() > 0.97 and (d_in < 0).float().mean() > 0.97
    lo, hi = sdf.bounds()
    far = torch.tensor([hi[0] + 1.0, hi[1] + 1.0], dtype=D64)
    assert sdf(far) > 0.9


@pytest.mark.parametrize("name", list(SHAPES_2D))
def test_closed_form_gradient_matches_autograd(name):
    sdf = SHAPES_2D[name]
    p = random_points(2000, 0.15)
    d1, g1 = sdf.distance_and_gradient(p)
    d2, g2 = sdf.autograd_distance_and_gradient(p)
    assert torch.allclose(d1, d2, atol=1e-12)
    tol = 1e-5 if name == "ellipse" else 1e-9
    assert (g1 - g2).norm(dim=-1).max() < tol
    x, y = p.unbind(-1)
    d3, gx, gy = sdf.distance_and_gradient_xy(x, y)
    assert torch.allclose(d3, d1) and torch.allclose(torch.stack((gx, gy), -1), g1, atol=1e-12)


@pytest.mark.parametrize("name", list(SHAPES_2D))
def test_normals_against_finite_differences_and_eikonal(name):
    sdf = SHAPES_2D[name]
    p = random_points(3000, 0.15)
    _, n = sdf.distance_and_normal(p)
    h = 1e-6
    e = torch.eye(2, dtype=D64)
    fd = torch.stack([(sdf(p + h * e[i]) - sdf(p - h * e[i])) / (2 * h) for i in range(2)], -1)
    # away from the medial axis (kinks) the FD gradient is a unit vector equal to the normal
    smooth = (fd.norm(dim=-1) - 1).abs() < 1e-4
    assert smooth.float().mean() > (0.9 if name == "union" else 0.97)  # |grad phi| = 1 almost everywhere
    assert (fd[smooth] - n[smooth]).norm(dim=-1).max() < 1e-4


def test_any_batch_shape_dtype():
    sdf = Tee()
    p = random_points(24, 0.1).reshape(2, 3, 4, 2)
    d = sdf(p)
    assert d.shape == (2, 3, 4)
    d32 = sdf(p.float())
    assert d32.dtype == torch.float32 and torch.allclose(d32.double(), d, atol=1e-6)
    _, n = sdf.distance_and_normal(p.float())
    assert n.shape == (2, 3, 4, 2) and n.dtype == torch.float32


def test_posed_2d_matches_manual_transform():
    sdf = Box2D([0.2, 0.1])
    pose = torch.tensor([[0.3, -0.2, 0.7], [0.0, 0.1, -2.0]], dtype=D64)  # (2, 3)
    pts = random_points(10, 0.5).reshape(10, 1, 2)  # broadcast against (2,)
    d = sdf.posed(pts, pose)
    assert d.shape == (10, 2)
    c, s = torch.cos(pose[:, 2]), torch.sin(pose[:, 2])
    rel = pts - pose[:, :2]
    body = torch.stack((c * rel[..., 0] + s * rel[..., 1], -s * rel[..., 0] + c * rel[..., 1]), -1)
    assert torch.allclose(d, sdf(body))
    d2, n = sdf.posed_distance_and_normal(pts, pose)
    h = 1e-6
    fdx = (sdf.posed(pts + torch.tensor([h, 0], dtype=D64), pose) - sdf.posed(pts - torch.tensor([h, 0], dtype=D64), pose)) / (2 * h)
    ok = (fdx.abs() <= 1.0 + 1e-6)
    assert torch.allclose(n[..., 0][ok], fdx[ok], atol=1e-5)


# ---------------------------------------------------------------------------------------------- 3D
def test_box3d_and_sphere_closed_forms():
    p = random_points(2000, 0.3, dim=3)
    box = Box([0.2, 0.1, 0.3])
    h = torch.tensor([0.1, 0.05, 0.15], dtype=D64)
    q = p.abs() - h
    inside = (q < 0).all(-1)
    # brute: inside distance = min over faces; outside = norm of positive part
    ref = torch.where(inside, q.max(-1).values, q.clamp_min(0).norm(dim=-1))
    assert torch.allclose(box(p), ref)
    assert torch.allclose(Sphere(0.1)(p), p.norm(dim=-1) - 0.1)


def test_cylinder_brute_force():
    cyl = Cylinder(0.05, 0.2)
    p = random_points(500, 0.2, dim=3)
    r = p[:, :2].norm(dim=-1)
    z = p[:, 2].abs()
    # 2D problem in (r, z): a rectangle [0, R] x [0, H/2] mirrored: the box SDF in (r, z)
    ref = Box2D([0.1, 0.2])(torch.stack((r, z), -1))
    assert torch.allclose(cyl(p), ref)


def test_capsule_closed_form_and_batched_segments():
    cap = Capsule(0.03, 0.2)
    p = random_points(1000, 0.3, dim=3)
    z = p[:, 2].clamp(-0.1, 0.1)
    ref = (p - torch.stack((torch.zeros_like(z), torch.zeros_like(z), z), -1)).norm(dim=-1) - 0.03
    assert torch.allclose(cap(p), ref)
    a = torch.randn(5, 1, 3, dtype=D64)
    b = torch.randn(5, 1, 3, dtype=D64)
    d = capsule_distance(p[None, :7], a, b, 0.02)
    assert d.shape == (5, 7)


def test_posed_3d_and_normals_unit():
    box = Box([0.2, 0.1, 0.3])
    T = pose2d_to_se3(torch.tensor([0.1, 0.2, 0.5], dtype=D64), z=0.3)
    p = random_points(100, 0.3, dim=3)
    d = box.posed(p, T)
    Rt = T[:3, :3].T
    assert torch.allclose(d, box((p - T[:3, 3]) @ Rt.T))
    for sdf in (box, Sphere(0.1), Cylinder(0.05, 0.2), Capsule(0.03, 0.2)):
        _, n = sdf.distance_and_normal(p)
        assert torch.allclose(n.norm(dim=-1), torch.ones(100, dtype=D64))


# ---------------------------------------------------------------------------------------- bad input
@pytest.mark.parametrize("make, match", [
    (lambda: Box2D([-0.1, 0.1]), "size"),
    (lambda: Box2D([0.1]), "size"),
    (lambda: Circle(0.0), "radius"),
    (lambda: Circle(float("nan")), "radius"),
    (lambda: Ellipse([0.1, -1]), "radii"),
    (lambda: Polygon([]), "shape"),
    (lambda: Polygon([[0, 0], [1, 0]]), "at least 3"),
    (lambda: Polygon([[0, 0], [0, 1], [1, 1], [1, 0]]), "counter-clockwise"),
    (lambda: Polygon([[0, 0], [1, 1], [1, 0], [0, 1]]), "self-intersecting"),
    (lambda: Polygon([[0, 0], [1, 0], [2, 0]]), "zero area"),
    (lambda: Polygon([[0, 0], [1, 0], [1, 0], [0, 1]]), "coincide"),
    (lambda: Sphere(-1), "radius"),
    (lambda: Cylinder(0.1, 0), "height"),
    (lambda: Tee(scale=-1), "scale"),
])
def test_bad_shapes_raise(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_bad_points_raise():
    with pytest.raises(ValueError, match=r"\(\.\.\., 2\)"):
        Box2D([0.1, 0.1])(torch.zeros(4, 3))
    with pytest.raises(TypeError, match="floating-point"):
        Box2D([0.1, 0.1])(torch.zeros(4, 2, dtype=torch.long))
    with pytest.raises(ValueError, match="pose"):
        Box2D([0.1, 0.1]).posed(torch.zeros(4, 2), torch.zeros(4, 2))


def test_base_class_is_abstract():
    with pytest.raises(NotImplementedError):
        SDF()(torch.zeros(1, 2))


def test_winding_sign_with_vertices_on_the_query_ray():
    # a star whose vertices lie exactly on y = 0: the half-open crossing rule must count them once
    t = np.linspace(0, 2 * np.pi, 10, endpoint=False)
    r = np.where(np.arange(10) % 2 == 0, 0.055, 0.025)
    v = np.column_stack((r * np.cos(t), r * np.sin(t))) - np.array([0.003, 1e-18])
    poly = Polygon(v)
    p = torch.tensor([[-0.1, -1e-18], [0.1, -1e-18], [0.0, -1e-18]], dtype=D64)
    d = poly(p)
    assert d[0] > 0 and d[1] > 0 and d[2] < 0


def test_body_world_round_trip():
    from torchcontact.geometry import body_to_world2d, world_to_body2d

    p = random_points(50, 0.3)
    pose = torch.tensor([0.2, -0.1, 2.5], dtype=D64)
    assert torch.allclose(body_to_world2d(world_to_body2d(p, pose), pose), p)
    assert torch.allclose(world_to_body2d(pose[:2], pose), torch.zeros(2, dtype=D64))


@pytest.mark.parametrize("sdf", [Box2D([0.1, 0.06]), Circle(0.05)], ids=["box", "circle"])
def test_coordinate_form_has_finite_gradients_everywhere(sdf):
    # inside the box both clamped offsets are 0, and the circle's centre is a kink: neither may
    # give NaN gradients to a rollout differentiated through them
    p = torch.cat((random_points(500, 0.15), torch.zeros(1, 2, dtype=D64))).requires_grad_(True)
    d, gx, gy = sdf.distance_and_gradient_xy(*p.unbind(-1))
    (g,) = torch.autograd.grad((d + gx + gy).sum(), p)
    assert torch.isfinite(g).all()
    assert torch.allclose(d.detach(), sdf(p.detach()), atol=1e-14)


def test_wrap_angle_range_and_exact_inside():
    from torchcontact.geometry import wrap_angle

    for dtype in (torch.float32, D64):
        th = torch.linspace(-20.0, 20.0, 40001, dtype=dtype)
        w = wrap_angle(th)
        assert (w >= -math.pi).all() and (w < math.pi).all()
        k = (th - w) / (2 * math.pi)  # a whole number of turns removed
        assert (k - k.round()).abs().max() < 1e-4
        inside = (th >= -math.pi) & (th < math.pi)
        assert torch.equal(w[inside], th[inside])  # no rounding noise on angles already wrapped


@pytest.mark.parametrize("shape", [Tee(), Polygon([[0, 0], [0.1, 0], [0.1, 0.03], [0.03, 0.03], [0.03, 0.1], [0, 0.1]]),
                                   Sphere(0.05)], ids=["tee", "l_bracket", "sphere"])
def test_sampled_boundary_covers_concave_outlines_evenly(shape):
    # the default boundary sampler (learned and gridded SDFs have no closed form): on the surface,
    # spread over all of it (the Tee's and the L's inner corners included), n points, deterministic
    from torchcontact.sdf.base import sampled_boundary

    b = sampled_boundary(shape, 64)
    assert b.shape == (64, shape.dim) and b.dtype == D64
    assert shape(b).abs().max() < 1e-6
    ref = shape.boundary_points(2000) if shape.dim == 2 else torch.nn.functional.normalize(
        torch.randn(2000, 3, dtype=D64, generator=torch.Generator().manual_seed(0)), dim=-1) * 0.05
    # every point of the outline has a sample near it: 64 evenly spread samples of a ~0.4 m outline
    # are ~6 mm apart; the 3D sphere's 64 samples ~2.2 cm
    cover = torch.cdist(ref, b).min(-1).values.max()
    assert cover < (0.01 if shape.dim == 2 else 0.03)
    assert torch.equal(b, sampled_boundary(shape, 64))


def test_sampled_boundary_refuses_bad_input():
    from torchcontact.sdf.base import sampled_boundary

    with pytest.raises(ValueError, match="n must be an integer >= 1"):
        sampled_boundary(Tee(), 0)

    class Empty(Box2D):  # a shape whose bounds hold no surface
        def bounds(self):
            return (1.0, 1.0), (1.2, 1.2)

    with pytest.raises(ValueError, match="no zero level set"):
        sampled_boundary(Empty([0.1, 0.1]), 8)
