"""NativeSDF: the generated C kernels give the wrapped SDF's values and gradients for every
architecture, in float32 and float64, on any batch shape; NaN stays NaN; bad input is refused."""
import copy
import shutil
from pathlib import Path

import pytest
import torch

from torchcontact.sdf import Box2D, GridSDF, NativeSDF, NeuralSDF, Tee
from torchcontact.sdf import native

ROOT = Path(__file__).resolve().parents[1]
needs_cc = pytest.mark.skipif(shutil.which("cc") is None and shutil.which("gcc") is None, reason="no C compiler")
pytestmark = needs_cc


def _model(dim, encoding="grid", activation="silu", layers=2, hidden=16, planes=()):
    m = NeuralSDF(dim=dim, hidden=hidden, layers=layers, encoding=encoding, levels=3, features=2, base_resolution=4,
                  finest_resolution=12, frequencies=6, activation=activation, scale=0.1, seed=3,
                  centre=[0.01] * dim, axis_scale=[1.0] * (dim - 1) + [0.5], planes=planes)
    with torch.no_grad():  # non-trivial features and weights, so every term of the gradient counts
        for G in [*getattr(m, "grids", []), *getattr(m, "planes", [])]:
            G.normal_(0, 0.2)
    return m.requires_grad_(False)


def _points(dim, dtype, n=700):
    g = torch.Generator().manual_seed(0)
    # inside the box, past it on one axis and on several, on its faces and corners
    return torch.cat(((torch.rand(n, dim, generator=g, dtype=torch.float64) * 2 - 1) * 0.2,
                      torch.tensor([[0.11] + [0.01] * (dim - 1), [-0.09] * dim, [0.01] * dim], dtype=torch.float64))).to(dtype)


# grid encodings in 2D and 3D (with tri-planes), Fourier features, both activations, widths that
# are not a multiple of the kernel's output groups, and no hidden layer at all
CASES = [(2, "grid", "silu", 2, 16, ()), (3, "grid", "silu", 2, 16, ()), (3, "grid", "silu", 3, 7, (20, 9)),
         (2, "fourier", "softplus", 2, 16, ()), (3, "fourier", "silu", 1, 5, ()), (2, "grid", "silu", 0, 16, ())]


@pytest.mark.parametrize("dim, encoding, activation, layers, hidden, planes", CASES)
def test_native_neural_sdf_matches_autograd(dim, encoding, activation, layers, hidden, planes):
    m = _model(dim, encoding, activation, layers, hidden, planes)
    m64 = copy.deepcopy(m).double()
    p64 = _points(dim, torch.float64)
    d0, g0 = m64.autograd_distance_and_gradient(p64)
    # a float64 network: the same function to rounding
    d1, g1 = NativeSDF(m64).distance_and_gradient(p64)
    assert d1.dtype == torch.float64 and torch.allclose(d1, d0, atol=1e-12) and torch.allclose(g1, g0, atol=1e-9)
    # a float32 network computes in float32 whatever the points' dtype, as its forward() does
    nat = NativeSDF(m)
    for p in (p64, p64.float()):
        d2, g2 = nat.distance_and_gradient(p)
        assert d2.dtype == p.dtype and g2.dtype == p.dtype
        assert torch.allclose(d2.double(), d0, atol=1e-6) and torch.allclose(g2.double(), g0, atol=2e-4)
    dw, gw = m.distance_and_gradient(p64)
    assert torch.allclose(nat.distance_and_gradient(p64)[0], dw, atol=1e-6)
    assert int(((p64 - 0.01).abs() / (0.1 * m64.axis_scale) > 1).any(-1).sum()) > 50  # the outside branch is hit


def test_shipped_checkpoints_and_grids_match_their_eager_queries():
    for name in ("tee_2d", "tee_3d"):
        m = NeuralSDF.load(ROOT / "data" / "sdf" / f"{name}.pt")
        p = (torch.rand(3, 3000, m.dim, generator=torch.Generator().manual_seed(1)) * 2 - 1) * 0.15
        d0, g0 = m.distance_and_gradient(p)
        d1, g1 = NativeSDF(m).distance_and_gradient(p)
        assert d1.shape == d0.shape and g1.shape == g0.shape
        assert torch.allclose(d1, d0, atol=2e-7) and torch.allclose(g1, g0, atol=1e-4)
    p = (torch.rand(5000, 2, generator=torch.Generator().manual_seed(2)) * 2 - 1) * 0.3  # past the grid too
    for grid in (GridSDF(Tee(), 64), GridSDF(Box2D([0.1, 0.06]), (40, 30))):
        for dtype in (torch.float32, torch.float64):
            q = p.to(dtype)
            d0, g0 = grid.distance_and_gradient(q)
            d1, g1 = NativeSDF(grid).distance_and_gradient(q)
            tol = 1e-12 if dtype == torch.float64 else 1e-6
            assert torch.allclose(d1, d0, atol=tol) and torch.allclose(g1, g0, atol=tol * 10)
    from torchcontact.sdf import Box

    g3 = GridSDF(Box([0.1, 0.06, 0.04]), 24)
    q = (torch.rand(4000, 3, generator=torch.Generator().manual_seed(3), dtype=torch.float64) * 2 - 1) * 0.12
    d0, g0 = g3.distance_and_gradient(q)
    d1, g1 = NativeSDF(g3).distance_and_gradient(q)
    assert torch.allclose(d1, d0, atol=1e-12) and torch.allclose(g1, g0, atol=1e-10)


def test_native_queries_any_layout_threads_and_empty_input():
    nat = NativeSDF(_model(2))
    p = _points(2, torch.float32, n=9000)  # past PARALLEL_MIN: split across threads
    d, g = nat.distance_and_gradient(p)
    one = NativeSDF(nat.sdf, threads=1)
    d1, g1 = one.distance_and_gradient(p)
    assert torch.equal(d, d1) and torch.equal(g, g1)  # each point's arithmetic does not depend on the split
    # a strided view, columns, and broadcast columns all give the same answers
    pt = p.T.contiguous().T
    assert not pt.is_contiguous()
    dt_, gt_ = nat.distance_and_gradient(pt)
    assert torch.equal(dt_, d) and torch.equal(gt_, g)
    dc, gx, gy = nat.distance_and_gradient_xy(p[:, 0], p[:, 1])
    assert torch.equal(dc, d) and torch.equal(torch.stack((gx, gy), -1), g)
    db, *_ = nat.value_and_gradient_columns((p[:5, 0, None], p[None, :3, 1]))
    assert db.shape == (5, 3)
    assert torch.allclose(db, nat(torch.stack(torch.broadcast_tensors(p[:5, 0, None], p[None, :3, 1]), -1)))
    e, ge = nat.distance_and_gradient(torch.zeros(0, 4, 2))
    assert e.shape == (0, 4) and ge.shape == (0, 4, 2)
    with pytest.raises(ValueError, match="needs a 2D SDF"):
        NativeSDF(_model(3)).distance_and_gradient_xy(p[:, 0], p[:, 1])


def test_nan_stays_nan_and_graphs_take_the_wrapped_path():
    nat = NativeSDF(_model(2))
    p = torch.tensor([[float("nan"), 0.0], [0.02, 0.01], [0.0, float("nan")]])
    d, g = nat.distance_and_gradient(p)
    assert torch.isnan(d[[0, 2]]).all() and torch.isnan(g[[0, 2]]).all()
    assert torch.isfinite(d[1]) and torch.isfinite(g[1]).all()
    grid = NativeSDF(GridSDF(Tee(), 32))
    dg, gg = grid.distance_and_gradient(p)
    assert torch.isnan(dg[[0, 2]]).all() and torch.isnan(gg[[0, 2]]).all() and torch.isfinite(dg[1])
    # points that require grad: the wrapped SDF's autograd path, differentiable again
    q = _points(2, torch.float32, n=20).requires_grad_(True)
    _, gq = nat.distance_and_gradient(q)
    assert gq.requires_grad
    (h,) = torch.autograd.grad(gq.sum(), q)
    _, g_ref = nat.sdf.distance_and_gradient(q)
    (h_ref,) = torch.autograd.grad(g_ref.sum(), q)
    assert torch.allclose(h, h_ref, equal_nan=True)  # (the norm past the box has NaN second derivatives at 0)


def test_builds_are_cached_and_bad_input_is_refused(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCHCONTACT_CACHE", str(tmp_path))
    monkeypatch.setattr(native, "_LIBS", {})
    a = NativeSDF(_model(2, hidden=9))
    built = sorted(p.name for p in (tmp_path / "native").iterdir())
    assert len(built) == 1 and built[0].endswith(".so")  # no temporary file left behind
    b = NativeSDF(_model(2, hidden=9))  # another checkpoint of the same architecture: no new build
    assert sorted(p.name for p in (tmp_path / "native").iterdir()) == built
    p = _points(2, torch.float32, n=50)
    assert torch.allclose(b(p), b.sdf(p), atol=1e-6)  # the cached build reads b's own weights
    with pytest.raises(TypeError, match="NeuralSDF or a GridSDF"):
        NativeSDF(Tee())
    with pytest.raises(ValueError, match="threads must be a positive"):
        NativeSDF(_model(2), threads=0)
    with pytest.raises(ValueError, match=r"shape \(\.\.\., 2\)"):
        a.distance_and_gradient(torch.zeros(4, 3))
    monkeypatch.setattr(native, "_LIBS", {})
    monkeypatch.setenv("CC", "/nonexistent/cc")
    with pytest.raises(RuntimeError, match="needs a C compiler.*nonexistent"):
        NativeSDF(_model(2, hidden=11))


def test_native_sdf_runs_inside_torch_compile_as_one_op():
    nat = NativeSDF(_model(2))

    def f(x, y):
        d, gx, gy = nat.distance_and_gradient_xy(x * 1.0, y)
        return d * 2.0 + gx - gy

    x, y = _points(2, torch.float32, n=300).unbind(-1)
    compiled = torch.compile(f, fullgraph=True)  # fullgraph: no graph break at the kernel
    d, gx, gy = nat.distance_and_gradient_xy(x, y)
    assert torch.allclose(compiled(x, y), d * 2.0 + gx - gy, atol=1e-6)
    p = torch.stack((x, y), -1)
    dp, gp = torch.compile(lambda q: nat.distance_and_gradient(q), fullgraph=True)(p)
    assert torch.allclose(dp, d) and torch.allclose(gp, torch.stack((gx, gy), -1))


def test_torch_func_transforms_take_the_wrapped_path():
    nat = NativeSDF(_model(2))
    # (not the box's faces, where grid_sample's autograd takes a zero slope at the border)
    p = _points(2, torch.float32, n=40)[:40]
    d = torch.func.vmap(nat)(p[:, None]).squeeze(-1)
    assert torch.allclose(d, nat(p), atol=1e-6)
    g = torch.func.vmap(torch.func.grad(lambda q: nat(q)))(p)
    assert torch.allclose(g, nat.distance_and_gradient(p)[1], atol=1e-4)


def test_a_read_only_cache_and_a_compiler_without_openmp_still_build(tmp_path, monkeypatch):
    blocker = tmp_path / "a_file"
    blocker.write_text("")  # the cache folder would sit under a file: it cannot be made (root ignores chmod)
    monkeypatch.setenv("TORCHCONTACT_CACHE", str(blocker / "cache"))
    monkeypatch.setattr(native, "_LIBS", {})
    monkeypatch.setattr(native, "_fallback_dir", lambda: tmp_path / "fallback")
    # a compiler wrapper that refuses -fopenmp, as Apple's clang does
    cc = shutil.which("cc") or shutil.which("gcc")
    wrapper = tmp_path / "cc-no-openmp"
    wrapper.write_text(f'#!/bin/sh\nfor a in "$@"; do [ "$a" = -fopenmp ] && exit 1; done\nexec {cc} "$@"\n')
    wrapper.chmod(0o755)
    monkeypatch.setenv("CC", str(wrapper))
    m = _model(2, hidden=13)
    nat = NativeSDF(m)
    p = _points(2, torch.float32, n=5000)[:5000]  # (not the box's faces: grid_sample's border slope)
    d, g = nat.distance_and_gradient(p)  # past PARALLEL_MIN, on one thread without OpenMP
    d0, g0 = m.distance_and_gradient(p)
    assert torch.allclose(d, d0, atol=1e-6) and torch.allclose(g, g0, atol=2e-4)
    assert [f.suffix for f in (tmp_path / "fallback").iterdir()] == [".so"]
