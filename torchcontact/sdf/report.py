"""Accuracy of a learned SDF against its ground truth: the figures a checkpoint carries and
``torchcontact sdf-report`` prints."""
from __future__ import annotations


import torch

from .base import SDF


def accuracy(model: SDF, gt: SDF, surface: torch.Tensor, n: int = 200_000, near: float = 0.01, seed: int = 0) -> dict:
    """MAE within ``near`` m of the surface and farther out (mm), sign accuracy, median and 95th
    percentile normal angular error at the surface (deg), and the Chamfer distance (mm) between
    the model's zero level set (surface points projected by one Newton step) and the true surface."""
    g = torch.Generator().manual_seed(seed)
    lo, hi = (torch.tensor(b, dtype=torch.float64) for b in gt.bounds())
    pad = 0.25 * (hi - lo).max()
    lo, hi = lo - pad, hi + pad
    idx = torch.randint(0, len(surface), (n // 2,), generator=g)
    close = surface[idx] + 0.004 * torch.randn(n // 2, surface.shape[1], generator=g, dtype=torch.float64)
    uni = torch.rand(n - n // 2, surface.shape[1], generator=g, dtype=torch.float64) * (hi - lo) + lo
    p = torch.cat((close, uni))
    with torch.no_grad():
        d = model(p.float()).double()
        ref = gt(p)
    is_near = ref.abs() < near
    err = (d - ref).abs()
    s = surface[torch.randint(0, len(surface), (min(5000, len(surface)),), generator=g)]
    _, n_ref = gt.distance_and_normal(s)
    dm, n_m = (t.detach() for t in model.distance_and_normal(s.float()))
    ang = torch.rad2deg(torch.acos((n_m.double() * n_ref).sum(-1).clamp(-1, 1)))
    # the model's zero set near the true surface: one Newton step from surface samples
    proj = s - dm.double()[:, None] * n_m.double()
    chamfer = gt(proj).abs().mean() + dm.double().abs().mean()
    return dict(mae_near_mm=1e3 * float(err[is_near].mean()), mae_far_mm=1e3 * float(err[~is_near].mean()),
                sign_accuracy=float(((d > 0) == (ref > 0)).double().mean()),
                normal_error_median_deg=float(ang.median()), normal_error_p95_deg=float(ang.quantile(0.95)),
                chamfer_mm=1e3 * float(chamfer) / 2, samples=n, near_band_m=near)


def slice_figure(model: SDF, gt: SDF, path: str, z: float = 0.0, res: int = 300) -> str:
    """PNG of the model's SDF (2D, or the z slice of a 3D one) with its zero level set and the true outline."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..files import atomic_path

    lo, hi = gt.bounds()
    pad = 0.2 * max(h - l for l, h in zip(lo, hi))
    xs = torch.linspace(lo[0] - pad, hi[0] + pad, res, dtype=torch.float64)
    ys = torch.linspace(lo[1] - pad, hi[1] + pad, res, dtype=torch.float64)
    X, Y = torch.meshgrid(xs, ys, indexing="xy")
    P = torch.stack((X, Y), -1)
    if gt.dim == 3:
        P = torch.cat((P, torch.full_like(X[..., None], z)), -1)
    with torch.no_grad():
        D = model(P.float()).double()
        R = gt(P)
    fig, axs = plt.subplots(1, 2, figsize=(13, 4.8), layout="constrained")  # room for each colour bar's label
    lim = float(D.abs().max())
    im = axs[0].contourf(X, Y, D, levels=30, cmap="RdBu_r", vmin=-lim, vmax=lim)
    axs[0].contour(X, Y, D, levels=[0.0], colors="k", linewidths=1.2)
    axs[0].contour(X, Y, R, levels=[0.0], colors="lime", linewidths=1.0, linestyles="--")
    fig.colorbar(im, ax=axs[0], label="learned phi (m)", shrink=0.9, pad=0.02)
    axs[0].set_title("learned phi; zero set black, true outline green")
    e = axs[1].contourf(X, Y, 1e3 * (D - R).abs(), levels=30, cmap="magma")
    axs[1].contour(X, Y, R, levels=[0.0], colors="lime", linewidths=1.0)
    fig.colorbar(e, ax=axs[1], label="|error| (mm)", shrink=0.9, pad=0.02)
    axs[1].set_title("absolute error")
    for a in axs:
        a.set_aspect("equal")
        a.set_xlabel("x (m)")
        a.set_ylabel("y (m)")
    tmp = atomic_path(path)
    fig.savefig(tmp, dpi=100, bbox_inches="tight")
    plt.close(fig)
    import os

    os.replace(tmp, path)
    return path
