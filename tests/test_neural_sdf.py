"""Neural SDFs: training reaches the accuracy targets on a 2D shape, checkpoints round-trip with
their metadata and are validated on load, the shipped checkpoints match their meshes."""
import json
from pathlib import Path

import pytest
import yaml
import torch

from torchcontact.sdf import Circle, CompiledSDF, NeuralSDF
from torchcontact.sdf.report import accuracy
from training.train_sdf import ground_truth, train

ROOT = Path(__file__).resolve().parents[1]


def test_training_fits_a_disk_deterministically():
    gt = Circle(0.05)
    surface = gt.boundary_points(5000)
    a = train(gt, surface, steps=300, seed=1, batch=2048, progress=False)
    b = train(gt, surface, steps=300, seed=1, batch=2048, progress=False)
    p = torch.rand(100, 2)
    assert torch.equal(a(p), b(p))  # same seed, same weights
    acc = accuracy(a, gt, surface, n=20000)
    assert acc["mae_near_mm"] < 1.0 and acc["sign_accuracy"] > 0.995 and acc["normal_error_median_deg"] < 5


def test_checkpoint_round_trip_and_validation(tmp_path):
    m = NeuralSDF(dim=2, hidden=16, layers=2, frequencies=8, scale=0.2, seed=3, meta={"shape": "x", "mesh_hash": "ab"})
    m.save(tmp_path / "m.pt")
    assert [p.name for p in tmp_path.iterdir()] == ["m.pt"]
    m2 = NeuralSDF.load(tmp_path / "m.pt")
    p = torch.randn(50, 2) * 0.1
    assert torch.equal(m(p), m2(p)) and m2.meta["shape"] == "x" and m2.arch == m.arch
    with pytest.raises(ValueError, match="does not exist"):
        NeuralSDF.load(tmp_path / "none.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="could not be read"):
        NeuralSDF.load(tmp_path / "junk.pt")
    torch.save({"format": "something else"}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="is not a torchcontact.NeuralSDF"):
        NeuralSDF.load(tmp_path / "other.pt")
    blob = torch.load(tmp_path / "m.pt", weights_only=True)
    blob["arch"]["hidden"] = 99
    torch.save(blob, tmp_path / "bad.pt")
    with pytest.raises(ValueError, match="do not match the architecture"):
        NeuralSDF.load(tmp_path / "bad.pt")
    for what, edit, match in (("nan", lambda sd: next(v for k, v in sd.items() if v.is_floating_point() and v.dim() > 1)
                               .view(-1).__setitem__(0, float("nan")), "holds NaN or inf"),
                              ("scale", lambda sd: sd["scale"].fill_(0.0), "scale must be finite and > 0")):
        blob = torch.load(tmp_path / "m.pt", weights_only=True)
        edit(blob["state_dict"])
        torch.save(blob, tmp_path / f"{what}.pt")
        with pytest.raises(ValueError, match=match):  # it would load and plan NaN
            NeuralSDF.load(tmp_path / f"{what}.pt")


def test_a_task_refuses_a_checkpoint_trained_on_another_mesh():
    from torchcontact.config import ConfigError
    from torchcontact.tasks import task_from_dict

    root = Path(__file__).resolve().parents[1]
    data = yaml.safe_load((root / "configs" / "tasks" / "push_box_neural.yaml").read_text())
    data["object"]["checkpoint"] = str(root / "data" / "sdf" / "tee_2d.pt")
    with pytest.raises(ConfigError, match="trained on another mesh .*tee.obj.*box.obj"):
        task_from_dict(data, "box.yaml", base=root / "configs" / "tasks")


def test_grid_encoding_round_trip_gradient_and_blocks(tmp_path):
    from torchcontact.sdf import neural

    m = NeuralSDF(dim=3, hidden=16, layers=2, encoding="grid", levels=3, features=2, base_resolution=4,
                  finest_resolution=16, activation="silu", scale=0.1, seed=2, planes=[24])
    with torch.no_grad():  # non-trivial features, so float16 storage is exercised
        for G in [*m.grids, *m.planes]:
            G.normal_(0, 0.1)
    m.save(tmp_path / "g.pt")
    m2 = NeuralSDF.load(tmp_path / "g.pt")
    assert m2.arch == m.arch and m2.grids[0].dtype == torch.float32 and len(m2.planes) == 3
    assert torch.load(tmp_path / "g.pt", weights_only=True)["state_dict"]["planes.0"].dtype == torch.float16
    with pytest.raises(ValueError, match="planes .* need dim 3"):
        NeuralSDF(dim=2, encoding="grid", planes=[16])
    with pytest.raises(ValueError, match="planes .* the grid encoding"):  # not silently dropped
        NeuralSDF(dim=3, encoding="fourier", planes=[16])
    p = torch.randn(3000, 3) * 0.08
    assert torch.allclose(m(p), m2(p), atol=1e-4 * 0.1)  # float16 features, scale 0.1 m
    # the gradient through the grid encoding is the true derivative of the model
    x = (torch.rand(20, 3, dtype=torch.float64) * 1.6 - 0.8) * 0.1
    m64 = m2.double()
    assert torch.autograd.gradcheck(lambda q: m64(q), (x.requires_grad_(True),), eps=1e-6, atol=1e-5)
    # queries past one block give the same values and gradients as one pass
    big = torch.randn(neural.QUERY_BLOCK + 1000, 3) * 0.08
    d, g = m2.distance_and_gradient(big)
    d1, g1 = m2.autograd_distance_and_gradient(big)
    assert torch.allclose(d, d1) and torch.allclose(g, g1, atol=1e-6)


@pytest.mark.parametrize("dim, encoding, activation, layers, planes",
                         [(2, "grid", "silu", 2, ()), (3, "grid", "silu", 2, ()), (3, "grid", "silu", 2, (20, 9)),
                          (2, "fourier", "softplus", 2, ()), (3, "fourier", "silu", 1, ()), (2, "grid", "silu", 0, ())])
def test_closed_form_columns_match_autograd(dim, encoding, activation, layers, planes):
    m = NeuralSDF(dim=dim, hidden=16, layers=layers, encoding=encoding, levels=3, features=2, base_resolution=4,
                  finest_resolution=12, frequencies=6, activation=activation, scale=0.1, seed=3,
                  centre=[0.01] * dim, axis_scale=[1.0] * (dim - 1) + [0.5], planes=planes)
    with torch.no_grad():
        for G in [*getattr(m, "grids", []), *getattr(m, "planes", [])]:
            G.normal_(0, 0.2)
    m = m.double()
    g = torch.Generator().manual_seed(0)
    # inside the box, past it on one axis, past it on several, and on the box's faces and corners
    p = torch.cat(((torch.rand(500, dim, generator=g, dtype=torch.float64) * 2 - 1) * 0.2,
                   torch.tensor([[0.11] + [0.01] * (dim - 1), [-0.09] * dim], dtype=torch.float64)))
    d0, g0 = m.autograd_distance_and_gradient(p)
    d1, *g1 = m.value_and_gradient_columns(p.unbind(-1))
    assert torch.allclose(d1, d0, atol=1e-12) and torch.allclose(torch.stack(g1, -1), g0, atol=1e-9)
    assert int(((p - 0.01).abs() / (0.1 * m.axis_scale) > 1).any(-1).sum()) > 50  # the outside branch is hit


def test_compiled_neural_and_grid_sdfs_match_eager():
    from torchcontact.sdf import GridSDF, Tee

    m = NeuralSDF(dim=2, hidden=16, layers=2, encoding="grid", levels=3, features=2, base_resolution=4,
                  finest_resolution=16, activation="silu", scale=0.1, seed=2).requires_grad_(False)
    with torch.no_grad():
        for G in m.grids:
            G.normal_(0, 0.1)
    c = CompiledSDF(m, block=700)  # three blocks, the last ragged
    p = (torch.rand(4, 400, 2, generator=torch.Generator().manual_seed(1)) * 2 - 1) * 0.15
    d0, g0 = m.distance_and_gradient(p)
    d1, g1 = c.distance_and_gradient(p)
    assert d1.shape == d0.shape and g1.shape == g0.shape
    assert torch.allclose(d1, d0, atol=1e-6) and torch.allclose(g1, g0, atol=1e-4)
    assert torch.allclose(c(p), m(p), atol=1e-6)
    # points that need a graph go through the eager path, differentiable again
    q = p[0, :5].clone().requires_grad_(True)
    _, gq = c.distance_and_gradient(q)
    assert gq.requires_grad
    grid = CompiledSDF(GridSDF(Tee(), 64))
    x, y = p[..., 0], p[..., 1]
    e = grid.sdf.distance_and_gradient_xy(x, y)
    for a, b in zip(grid.distance_and_gradient_xy(x, y), e):
        assert torch.allclose(a, b, atol=1e-6)
    # every SDF has the column form: planar ones through their closed-form x, y query
    from torchcontact.sdf import Box2D, Sphere

    for sdf, q in ((Box2D([0.1, 0.06]), p), (Sphere(0.05), torch.cat((p, p[..., :1]), -1))):
        dq, gq = sdf.distance_and_gradient(q)
        dc, *gc = sdf.value_and_gradient_columns(q.unbind(-1))
        assert torch.allclose(dc, dq, atol=1e-7) and torch.allclose(torch.stack(gc, -1), gq, atol=1e-6)
    with pytest.raises(TypeError, match="wraps an SDF"):
        CompiledSDF(lambda p: p)


def test_every_compiled_sdf_compiles_its_own_graph():
    """Dynamo's recompile budget is per code object; CompiledSDFs of one class must not share it."""
    from torch._dynamo.testing import CompileCounter

    counter = CompileCounter()
    nets = [NeuralSDF(dim=2, hidden=h, layers=1, encoding="grid", levels=2, base_resolution=4, finest_resolution=8,
                      activation="silu").requires_grad_(False) for h in (4, 6, 8)]
    p = torch.rand(50, 2, generator=torch.Generator().manual_seed(0)) * 0.1
    with torch._dynamo.config.patch(recompile_limit=1):
        for m in nets:
            d, g = CompiledSDF(m, backend=counter).distance_and_gradient(p)
            assert torch.allclose(d, m(p), atol=1e-6)
    assert counter.frame_count == 3  # shared, the second and third would have run eager


def test_bad_architectures_are_refused(tmp_path):
    with pytest.raises(ValueError, match="encoding must be one of"):
        NeuralSDF(encoding="hash")
    with pytest.raises(ValueError, match="activation must be one of"):
        NeuralSDF(activation="relu")
    m = NeuralSDF(dim=2, hidden=8, layers=1, frequencies=4)
    m.save(tmp_path / "m.pt")
    blob = torch.load(tmp_path / "m.pt", weights_only=True)
    blob["arch"]["encoding"] = "octree"
    torch.save(blob, tmp_path / "new.pt")
    with pytest.raises(ValueError, match="unsupported architecture"):
        NeuralSDF.load(tmp_path / "new.pt")


def test_anisotropic_box_scales_each_axis_and_extrapolates_in_metres(tmp_path):
    m = NeuralSDF(dim=3, hidden=8, layers=1, encoding="grid", levels=2, features=2, base_resolution=4,
                  finest_resolution=8, activation="silu", scale=0.1, axis_scale=(1.0, 1.0, 0.25))
    # the box is 0.1 m in x and y but 0.025 m in z: past it the value grows one metre per metre
    d = m(torch.tensor([[0.0, 0.0, 0.025], [0.0, 0.0, 0.225], [0.1, 0.0, 0.0], [0.3, 0.0, 0.0]]))
    assert abs(float(d[1] - d[0]) - 0.2) < 1e-6 and abs(float(d[3] - d[2]) - 0.2) < 1e-6
    m.save(tmp_path / "a.pt")
    assert torch.equal(NeuralSDF.load(tmp_path / "a.pt").axis_scale, m.axis_scale)
    # a checkpoint written before axis_scale existed loads as the cube it was
    blob = torch.load(tmp_path / "a.pt", weights_only=True)
    del blob["state_dict"]["axis_scale"]
    torch.save(blob, tmp_path / "old.pt")
    assert torch.equal(NeuralSDF.load(tmp_path / "old.pt").axis_scale, torch.ones(3))
    for bad in ((1.0, 0.0, 1.0), (1.0, 2.0, 1.0), (1.0, 1.0)):
        with pytest.raises(ValueError, match="axis_scale must have 3 entries in"):
            NeuralSDF(dim=3, encoding="grid", axis_scale=bad)


def test_3d_training_box_follows_a_flat_shape():
    import trimesh

    from torchcontact.sdf import Box

    gt = Box([0.1, 0.1, 0.02])
    surface = torch.tensor(trimesh.sample.sample_surface(trimesh.creation.box((0.1, 0.1, 0.02)), 2000, seed=0)[0])
    m = train(gt, surface, steps=2, batch=256, progress=False)
    lo, hi = (torch.tensor(b) for b in m.meta["bounds"])
    # bounds grown by a tenth of the largest extent (0.01 m) on every side, flat like the box
    assert torch.allclose(hi - lo, torch.tensor([0.12, 0.12, 0.04], dtype=hi.dtype), atol=1e-6)
    assert torch.allclose(m.axis_scale, torch.tensor([1.0, 1.0, 0.04 / 0.12]), atol=1e-6)
    m2 = train(gt, surface, steps=2, batch=256, progress=False, anisotropic=False, pad=0.5)
    assert torch.equal(m2.axis_scale, torch.ones(3))


def test_far_field_stays_positive():
    m = NeuralSDF(dim=2, scale=0.1)
    far = torch.tensor([[1.0, 0.0], [0.0, -3.0]])
    assert (m(far) > 0.5).all()


@pytest.mark.parametrize("name, dim", [("tee", 2), ("star", 2), ("l_bracket", 2), ("tee", 3), ("mug", 3), ("star", 3)])
def test_shipped_checkpoints_match_their_meshes(name, dim):
    ckpt = ROOT / "data" / "sdf" / f"{name}_{dim}d.pt"
    m = NeuralSDF.load(ckpt)
    gt, surface, h = ground_truth(str(ROOT / "data" / "meshes" / f"{name}.obj"), dim)
    assert m.meta["mesh_hash"] == h and m.dim == dim
    assert ckpt.stat().st_size < 1_000_000
    acc = accuracy(m, gt, surface, n=40000)
    # the targets (the star, 3D, is the closest: 99.922 % on 200,000 points, BENCHMARKS.md)
    assert acc["mae_near_mm"] < 0.5 and acc["normal_error_median_deg"] < 2.0
    assert acc["sign_accuracy"] > 0.999


def test_train_sdf_and_report_cli(tmp_path):
    from torchcontact.cli import main

    mesh = ROOT / "data" / "meshes" / "box.obj"
    assert main(["train-sdf", str(mesh), "--out", str(tmp_path / "box.pt"), "--steps", "60"]) == 0
    assert main(["sdf-report", str(tmp_path / "box.pt"), str(mesh), "--out", str(tmp_path / "rep")]) == 0
    rep = json.loads((tmp_path / "rep" / "sdf_report.json").read_text())
    assert {"mae_near_mm", "mae_far_mm", "sign_accuracy", "normal_error_median_deg", "normal_error_p95_deg",
            "chamfer_mm"} <= set(rep)
    assert (tmp_path / "rep" / "sdf_slices.png").stat().st_size > 10_000
