"""Regenerate data/meshes (every task shape plus shapes no primitive describes) and data/sdf
(a trained 2D footprint checkpoint and a 3D checkpoint for each). One command, deterministic for
the seed on one machine:

    python data/build.py [--dims 2,3] [--seed 0] [--meshes-only]
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np
import trimesh

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))


def prism(outline: np.ndarray, height: float) -> trimesh.Trimesh:
    """A watertight prism over a simple counter-clockwise outline, bottom at z = 0."""
    from torchcontact.sim.decompose import triangulate

    n = len(outline)
    V = np.vstack((np.column_stack((outline, np.zeros(n))), np.column_stack((outline, np.full(n, height)))))
    tris = triangulate(outline)
    F = [[a, c, b] for a, b, c in tris] + [[a + n, b + n, c + n] for a, b, c in tris]
    for i in range(n):
        j = (i + 1) % n
        F += [[i, j, j + n], [i, j + n, i + n]]
    m = trimesh.Trimesh(V, np.asarray(F), process=True)
    assert m.is_watertight, "prism is not watertight"
    return m


def shapes() -> dict[str, trimesh.Trimesh]:
    from torchcontact.sdf import tee_vertices

    out = {}
    out["box"] = trimesh.creation.box((0.1, 0.1, 0.05), transform=trimesh.transformations.translation_matrix([0, 0, 0.025]))
    out["rectangle"] = trimesh.creation.box((0.16, 0.06, 0.05),
                                            transform=trimesh.transformations.translation_matrix([0, 0, 0.025]))
    out["circle"] = trimesh.creation.cylinder(radius=0.05, height=0.05, sections=64,
                                              transform=trimesh.transformations.translation_matrix([0, 0, 0.025]))
    out["tee"] = prism(tee_vertices(), 0.04)
    # shapes no primitive describes
    out["l_bracket"] = prism(np.array([[0, 0], [0.1, 0], [0.1, 0.03], [0.03, 0.03], [0.03, 0.08], [0, 0.08]]) -
                             np.array([0.04, 0.03]), 0.04)
    t = np.linspace(0, 2 * math.pi, 10, endpoint=False)
    r = np.where(np.arange(10) % 2 == 0, 0.055, 0.025)
    out["star"] = prism(np.column_stack((r * np.cos(t), r * np.sin(t))), 0.03)
    # a mug-like body of revolution: a flared cup wall profile (radius, height)
    profile = np.array([[0.0, 0.0], [0.04, 0.0], [0.045, 0.02], [0.047, 0.08], [0.0, 0.08]])
    out["mug"] = trimesh.creation.revolve(profile, sections=48)
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--dims", default="2,3", help="which checkpoints to train: 2, 3 or 2,3")
    p.add_argument("--steps", type=int, default=None, help="default: 800 in 2D, 1300 in 3D")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--meshes-only", action="store_true")
    a = p.parse_args(argv)
    (HERE / "meshes").mkdir(exist_ok=True)
    (HERE / "sdf").mkdir(exist_ok=True)
    summary = {}
    for name, mesh in shapes().items():
        path = HERE / "meshes" / f"{name}.obj"
        mesh.export(path)
        if a.meshes_only:
            continue
        from torchcontact.sdf.report import accuracy
        from training.train_sdf import ground_truth, train

        for dim in (int(d) for d in a.dims.split(",")):
            gt, surface, h = ground_truth(str(path), dim, seed=a.seed)
            model = train(gt, surface, steps=a.steps, seed=a.seed, progress=False)
            acc = accuracy(model, gt, surface)
            model.meta.update(shape=name, mesh_hash=h, source=f"data/meshes/{name}.obj", accuracy=acc)
            key = f"{name}_{dim}d"
            model.save(HERE / "sdf" / f"{key}.pt")
            summary[key] = dict(seconds=model.meta["training"]["seconds"], **acc)
            print(f"{key:12s} {summary[key]['seconds']:6.1f} s  MAE near {acc['mae_near_mm']:.3f} mm  sign "
                  f"{100 * acc['sign_accuracy']:.3f} %  normal median {acc['normal_error_median_deg']:.2f} deg  "
                  f"chamfer {acc['chamfer_mm']:.3f} mm", flush=True)
    if summary:
        old = json.loads((HERE / "sdf" / "summary.json").read_text()) if (HERE / "sdf" / "summary.json").exists() else {}
        old = {k: v for k, v in old.items() if k.endswith(("_2d", "_3d"))}  # drop entries of the old layout
        (HERE / "sdf" / "summary.json").write_text(json.dumps({**old, **summary}, indent=1))


if __name__ == "__main__":
    main()
