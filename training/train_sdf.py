"""Fit a NeuralSDF to a ground-truth SDF (a mesh, its footprint, or any analytic SDF).

    python -m training.train_sdf MESH --out CKPT [--dim 2|3] [--steps N] [--seed S]

Samples (ANCHORS section 6): half near the surface (surface points plus Gaussian noise of 1 mm and
5 mm), a quarter on the surface, a quarter uniform in the padded bounds, redrawn every step.
Loss: L1 on distances clamped to +-delta, plus an eikonal term (|grad| = 1) and normal alignment
on surface points. Deterministic for a seed on one machine (single-threaded sampling).
"""
from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import torch
from tqdm import tqdm

from torchcontact.sdf.base import SDF
from torchcontact.sdf.neural import NeuralSDF


def _sampler(gt: SDF, surface: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor, g: torch.Generator,
             noise: tuple[float, ...] = (0.001, 0.005)):
    def draw(n):
        k = n // 4
        idx = torch.randint(0, len(surface), (3 * k,), generator=g)
        s = surface[idx]
        # the near half split evenly between the noise scales (m)
        cuts = [2 * k * i // len(noise) for i in range(len(noise) + 1)]
        near = torch.cat([s[a:b] + sd * torch.randn(b - a, s.shape[1], generator=g, dtype=s.dtype)
                          for sd, a, b in zip(noise, cuts[:-1], cuts[1:])])
        on = s[2 * k:]
        uni = torch.rand(n - 3 * k, s.shape[1], generator=g, dtype=s.dtype) * (hi - lo) + lo
        return near, on, uni
    return draw


def default_arch(dim: int) -> dict:
    """The architecture ``train`` uses unless told otherwise: a multiresolution grid and a small MLP.

    2D: 6 levels from 8 to 128 cells and a 2 x 16 MLP: as accurate on every shape of ``data/`` as 8
    levels and 2 x 32, with faster queries, which MPPI gains on every sample and step; 5 levels lose
    accuracy.

    3D grids stop at 48 cells per axis and add tri-planes of 128 cells (xy, xz, yz), so a checkpoint
    (grids stored as float16) stays under 1 MB: a dense 128^3 level would take 27 MB, the planes take
    0.2 MB and give the flat faces and rims of prisms, the common pushing objects, the finer pitch.
    """
    if dim == 2:
        return dict(encoding="grid", hidden=16, layers=2, levels=6, features=2, base_resolution=8, finest_resolution=128,
                    activation="silu")
    return dict(encoding="grid", hidden=32, layers=2, levels=7, features=2, base_resolution=6, finest_resolution=48,
                activation="silu", planes=[128])


DEFAULT_STEPS = {2: 800, 3: 1300}  # about 15 s and 55 s on 2 CPU cores for a 10 cm shape
# A planar footprint keeps a wide box: MPPI reads its SDF far from the object (reach, approach).
# A 3D SDF is judged near its surface: a tight box shaped like the object puts the 48 cells of the
# finest grid where the surface is (a flat prism's top and bottom edges held most sign errors; a
# pad of 0.1 instead of 0.25 took the Tee from 99.897 to 99.942 % and the L-bracket from 99.896 to
# 99.942 %). Outside the box the value is extrapolated (NeuralSDF.forward), so signs stay right.
DEFAULT_BOX = {2: dict(pad=0.5, anisotropic=False), 3: dict(pad=0.1, anisotropic=True)}


def train(gt: SDF, surface: torch.Tensor, steps: int | None = None, seed: int = 0, batch: int = 4096, lr: float = 1e-2,
          delta: float = 0.05, eikonal: float = 0.05, normal: float = 0.05, progress: bool = True,
          pad: float | None = None, anisotropic: bool | None = None, noise: tuple[float, ...] = (0.001, 0.005),
          surface_weight: float = 1.0, **arch) -> NeuralSDF:
    """``surface``: points on the ground truth's surface ``(N, dim)`` float64, m. ``steps`` defaults
    to ``DEFAULT_STEPS[dim]``; ``arch`` overrides :func:`default_arch`.

    The network's box is the shape's bounds grown by ``pad`` times its largest extent on every side,
    a cube, or with ``anisotropic`` a box of that shape (defaults: :data:`DEFAULT_BOX`). ``noise``:
    standard deviations (m) of the near-surface samples; ``surface_weight`` scales the on-surface loss.
    """
    steps = DEFAULT_STEPS[gt.dim] if steps is None else int(steps)
    pad = DEFAULT_BOX[gt.dim]["pad"] if pad is None else float(pad)
    anisotropic = DEFAULT_BOX[gt.dim]["anisotropic"] if anisotropic is None else bool(anisotropic)
    torch.manual_seed(seed)
    g = torch.Generator().manual_seed(seed)
    lo, hi = (torch.tensor(b, dtype=torch.float64) for b in gt.bounds())
    margin = pad * (hi - lo).max()
    lo, hi = lo - margin, hi + margin
    centre = ((lo + hi) / 2).float()
    scale = float((hi - lo).max() / 2)
    axis = ((hi - lo) / 2 / scale).float() if anisotropic else torch.ones(gt.dim)
    half = scale * axis.double()
    lo, hi = centre.double() - half, centre.double() + half  # sample the whole box the network sees
    model = NeuralSDF(dim=gt.dim, centre=centre, scale=scale, axis_scale=axis, seed=seed,
                      **{**default_arch(gt.dim), **arch})
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps, eta_min=lr * 0.02)
    draw = _sampler(gt, surface, lo, hi, g, tuple(noise))
    t0 = time.perf_counter()
    for _ in tqdm(range(steps), desc="train-sdf", disable=not progress):
        near, on, uni = draw(batch)
        x = torch.cat((near, uni))
        with torch.no_grad():
            target = gt(x).clamp(-delta, delta).float()
            _, n_on = gt.distance_and_normal(on)
        xf = torch.cat((x, on)).float().requires_grad_(True)
        pred = model(xf)
        (grad,) = torch.autograd.grad(pred.sum(), xf, create_graph=True)
        m = len(x)
        loss = (pred[:m].clamp(-delta, delta) - target).abs().mean() / scale
        loss = loss + surface_weight * pred[m:].abs().mean() / scale
        loss = loss + eikonal * ((grad.norm(dim=-1) - 1) ** 2).mean()
        loss = loss + normal * (1 - torch.nn.functional.cosine_similarity(grad[m:], n_on.float(), dim=-1)).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    model.meta.update(bounds=(lo.tolist(), hi.tolist()),
                      training=dict(steps=steps, seed=seed, batch=batch, lr=lr, delta=delta, eikonal=eikonal,
                                    normal=normal, pad=pad, anisotropic=anisotropic, noise=list(noise),
                                    surface_weight=surface_weight, seconds=round(time.perf_counter() - t0, 2)))
    return model.eval()


def ground_truth(mesh_path: str, dim: int, n_surface: int = 20000, seed: int = 0):
    """(SDF, surface points, mesh hash) for a mesh file: the mesh itself (3D) or its footprint (2D)."""
    import trimesh

    from torchcontact.sdf.mesh import MeshSDF

    m = MeshSDF(mesh_path)
    if dim == 3:
        pts, _ = trimesh.sample.sample_surface(m.mesh, n_surface, seed=seed)
        return m, torch.tensor(pts, dtype=torch.float64), m.hash
    fp = m.footprint()
    return fp, fp.boundary_points(n_surface), m.hash


@dataclasses.dataclass(frozen=True)
class TrainJob:
    """One mesh to fit a neural SDF to (what ``torchcontact train-sdf`` runs per mesh, here or on Ray)."""

    mesh: str  # the mesh file
    dim: int = 2  # 2: the footprint at the table; 3: the solid
    steps: int | None = None  # optimiser steps (None: DEFAULT_STEPS[dim])
    seed: int = 0  # of the samples and the initial weights
    progress: bool = False  # a bar over the steps


def train_mesh(job: TrainJob) -> NeuralSDF:
    """The trained model of ``job``, its ``meta`` holding the shape's name, the mesh hash and source, and
    the accuracy against the mesh (:func:`torchcontact.sdf.report.accuracy`), ready to ``save``."""
    from torchcontact.sdf.report import accuracy

    gt, surface, h = ground_truth(job.mesh, job.dim, seed=job.seed)
    model = train(gt, surface, steps=job.steps, seed=job.seed, progress=job.progress)
    model.meta.update(shape=Path(job.mesh).stem, mesh_hash=h, source=str(job.mesh),
                      accuracy=accuracy(model, gt, surface))
    return model


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("mesh")
    p.add_argument("--out", required=True)
    p.add_argument("--dim", type=int, default=2, choices=(2, 3))
    p.add_argument("--steps", type=int, default=None, help="default: 800 in 2D, 1300 in 3D")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    torch.set_num_threads(max(1, torch.get_num_threads()))
    model = train_mesh(TrainJob(a.mesh, a.dim, a.steps, a.seed, progress=True))
    model.save(a.out)
    print(f"trained {a.dim}D SDF of {a.mesh} in {model.meta['training']['seconds']} s -> {a.out}")
    return model


if __name__ == "__main__":
    main()
