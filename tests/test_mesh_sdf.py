"""Mesh ground truth (libigl) and the grid SDF: values against closed forms, signs on open meshes,
gradients against autograd and finite differences, footprints, bad meshes."""

import numpy as np
import pytest
import torch
import trimesh

from torchcontact.sdf import Box, Sphere, Tee
from torchcontact.sdf.mesh import GridSDF, MeshSDF, load_mesh

D64 = torch.float64


def pts(n, scale, dim=3):
    return (torch.rand(n, dim, dtype=D64) * 2 - 1) * scale


def test_mesh_sdf_of_a_box_is_exact():
    m = MeshSDF(trimesh.creation.box((0.1, 0.2, 0.05)))
    p = pts(20000, 0.2)
    assert torch.allclose(m(p), Box([0.1, 0.2, 0.05])(p), atol=1e-12)
    lo, hi = m.bounds()
    assert np.allclose(lo, [-0.05, -0.1, -0.025]) and np.allclose(hi, [0.05, 0.1, 0.025])


def test_mesh_sdf_of_a_sphere_is_close_and_gradients_are_unit():
    mesh = trimesh.creation.icosphere(subdivisions=4, radius=0.05)
    m = MeshSDF(mesh)
    p = pts(5000, 0.1)
    # the polyhedron lies inside the sphere, within the chord sagitta (~0.1 mm here)
    assert (m(p) - Sphere(0.05)(p)).abs().max() < 3e-4
    d, g = m.distance_and_gradient(p)
    assert torch.allclose(g.norm(dim=-1), torch.ones(5000, dtype=D64), atol=1e-9)
    # autograd sees the same gradient through the custom function
    q = p[:200].clone().requires_grad_(True)
    (gq,) = torch.autograd.grad(m(q).sum(), q)
    assert torch.allclose(gq, g[:200])
    h = 1e-6
    fd = torch.stack([(m(p[:200] + h * e) - m(p[:200] - h * e)) / (2 * h) for e in torch.eye(3, dtype=D64)], -1)
    ok = (fd.norm(dim=-1) - 1).abs() < 1e-3
    assert ok.float().mean() > 0.95 and (fd[ok] - g[:200][ok]).norm(dim=-1).max() < 1e-3


def test_open_mesh_keeps_signs_by_winding_number():
    mesh = trimesh.creation.box((0.1, 0.1, 0.1))
    mesh.update_faces(np.arange(len(mesh.faces)) != 0)  # punch a hole: one triangle gone
    with pytest.warns(UserWarning, match="not watertight"):
        m = MeshSDF(mesh)
    inside = pts(500, 0.03)
    outside = pts(2000, 0.3)
    outside = outside[(outside.abs() > 0.08).any(-1)]
    assert (m(inside) < 0).all() and (m(outside) > 0).all()


def test_bad_meshes_are_refused(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        load_mesh(tmp_path / "nope.obj")
    bad = tmp_path / "bad.obj"
    bad.write_text("this is not a mesh\n")
    with pytest.raises(ValueError, match="empty|could not be read"):
        load_mesh(bad)
    flat = trimesh.Trimesh(vertices=[[0, 0, 0], [1, 0, 0], [0, 1, 0]], faces=[[0, 1, 2]])
    with pytest.raises(ValueError, match="degenerate"):
        load_mesh(flat)
    with pytest.warns(UserWarning, match="100 m across.*millimetres"):
        load_mesh(trimesh.creation.box((100.0, 60.0, 50.0)))  # a 10 cm part exported in mm


def test_footprint_of_an_extruded_tee_is_the_tee():
    tee = Tee()
    v = tee.vertices.numpy()
    # extrude the outline into a prism: triangulated caps + side quads
    from torchcontact.polygons import triangulate

    n = len(v)
    V = np.vstack((np.column_stack((v, np.zeros(n))), np.column_stack((v, np.full(n, 0.04)))))
    F = [[a, c, b] for a, b, c in triangulate(v)] + [[a + n, b + n, c + n] for a, b, c in triangulate(v)]
    for i in range(n):
        j = (i + 1) % n
        F += [[i, j, j + n], [i, j + n, i + n]]
    mesh = trimesh.Trimesh(V, np.array(F), process=True)
    assert mesh.is_watertight
    fp = MeshSDF(mesh).footprint()
    q = pts(5000, 0.1, dim=2)
    assert torch.allclose(fp(q), tee(q), atol=1e-9)


@pytest.mark.parametrize("sdf, res, dim", [(Tee(), 256, 2), (Sphere(0.05), 48, 3)])
def test_grid_sdf_accuracy_and_exact_interpolant_gradient(sdf, res, dim):
    g = GridSDF(sdf, res)
    lo, hi = (torch.tensor(b, dtype=D64) for b in g.bounds())
    inside = torch.rand(20000, dim, dtype=D64) * (hi - lo) + lo
    err = (g(inside) - sdf(inside)).abs()
    cell = float(g.cell.max())
    assert err.mean() < 0.01 * cell and err.max() < cell
    anywhere = (torch.rand(5000, dim, dtype=D64) * 2 - 1) * (hi - lo)  # also outside the grid
    d1, g1 = g.distance_and_gradient(anywhere)
    d2, g2 = g.autograd_distance_and_gradient(anywhere)
    assert torch.allclose(d1, d2) and torch.allclose(g1, g2, atol=1e-10)
    out = anywhere[((anywhere < lo) | (anywhere > hi)).any(-1)]
    assert (g(out) >= sdf(out) - 1e-6).all()  # outside the box it never underestimates


def test_grid_sdf_bad_resolution():
    with pytest.raises(ValueError, match="resolution"):
        GridSDF(Tee(), 1)


def test_grid_sdf_coordinate_form_matches_points_form():
    g = GridSDF(Tee(), 64)
    p = (torch.rand(3, 700, 2, dtype=D64) * 2 - 1) * 0.2  # inside and outside the grid
    d, grad = g.distance_and_gradient(p)
    d2, gx, gy = g.distance_and_gradient_xy(p[..., 0], p[..., 1])
    assert torch.equal(d, d2) and torch.equal(torch.stack((gx, gy), -1), grad)
    assert gx.is_contiguous() and gy.is_contiguous()
