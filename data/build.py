"""Regenerate data/meshes (every task shape plus shapes no primitive describes) and data/sdf
(a trained 2D footprint checkpoint for each). One command, deterministic for the seed:

    python data/build.py [--steps 800] [--seed 0] [--meshes-only]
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
    p.add_argument("--steps", type=int, default=800)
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

        gt, surface, h = ground_truth(str(path), 2, seed=a.seed)
        model = train(gt, surface, steps=a.steps, seed=a.seed, progress=False)
        acc = accuracy(model, gt, surface)
        model.meta.update(shape=name, mesh_hash=h, source=f"data/meshes/{name}.obj", accuracy=acc)
        model.save(HERE / "sdf" / f"{name}_2d.pt")
        summary[name] = dict(seconds=model.meta["training"]["seconds"], **acc)
        print(f"{name:10s} {summary[name]['seconds']:6.1f} s  MAE near {acc['mae_near_mm']:.3f} mm  sign "
              f"{100 * acc['sign_accuracy']:.3f} %  normal median {acc['normal_error_median_deg']:.2f} deg  "
              f"chamfer {acc['chamfer_mm']:.3f} mm", flush=True)
    if summary:
        (HERE / "sdf" / "summary.json").write_text(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
