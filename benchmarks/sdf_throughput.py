"""Value-and-gradient queries per second of the analytic, neural, grid and exact mesh SDFs.

    python benchmarks/sdf_throughput.py [--repeats 5] [--json out.json]

The Push-T block: analytic ``Tee`` (polygon), the trained ``data/sdf/tee_2d.pt`` and ``tee_3d.pt``, a 256^2
``GridSDF`` of it, and exact mesh distances of ``data/meshes/tee.obj`` (libigl, and trimesh's
``signed_distance`` at 1e4 points when rtree is installed). The neural and grid SDFs also through
``CompiledSDF(sdf)`` (``torch.compile`` of the closed-form column query; compile time reported, not
timed) and ``NativeSDF(sdf)`` (the generated C kernel; its build is not timed either). Median of the
repeats; the last column is each SDF's throughput over trimesh's at 1e4 points in the same run.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine, median_ms, write_json  # noqa: E402

from torchcontact.sdf import CompiledSDF, GridSDF, MeshSDF, NativeSDF, NeuralSDF, Tee  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--json")
    a = ap.parse_args(argv)
    tee = Tee()
    neural = NeuralSDF.load(ROOT / "data" / "sdf" / "tee_2d.pt")
    neural3 = NeuralSDF.load(ROOT / "data" / "sdf" / "tee_3d.pt")
    grid = GridSDF(tee, 256)
    mesh = MeshSDF(ROOT / "data" / "meshes" / "tee.obj")
    compiled = {"neural 2D (compiled)": CompiledSDF(neural), "neural 3D (compiled)": CompiledSDF(neural3),
                "grid 256^2 (compiled)": CompiledSDF(grid)}
    native = {"neural 2D (native)": NativeSDF(neural), "neural 3D (native)": NativeSDF(neural3),
              "grid 256^2 (native)": NativeSDF(grid)}
    rows, compile_s = [], {}
    for n in (10_000, 100_000, 1_000_000):
        g = torch.Generator().manual_seed(0)
        p2 = (torch.rand(n, 2, generator=g) * 2 - 1) * 0.1
        p3 = torch.cat((p2.double(), torch.full((n, 1), 0.02, dtype=torch.float64)), -1)

        p3f = p3.float()
        fns = {"analytic (Tee polygon)": lambda: tee.distance_and_gradient(p2),
               "neural 2D (autograd)": lambda: neural.distance_and_gradient(p2),
               "neural 3D (autograd)": lambda: neural3.distance_and_gradient(p3f),
               "grid 256^2": lambda: grid.distance_and_gradient(p2),
               "mesh (libigl, 3D)": lambda: mesh.distance_and_gradient(p3)}
        for name, c in compiled.items():
            q = p3f if "3D" in name else p2
            t0 = time.perf_counter()
            c.distance_and_gradient(q)  # compiles for this size (block sizes and the ragged tail)
            compile_s.setdefault(name, []).append(round(time.perf_counter() - t0, 1))
            fns[name] = (lambda c=c, q=q: c.distance_and_gradient(q))
        for name, c in native.items():
            q = p3f if "3D" in name else p2
            fns[name] = (lambda c=c, q=q: c.distance_and_gradient(q))
        reps = max(1, a.repeats if n < 1_000_000 else 3)
        for name, ms in median_ms(fns, reps, warmup=1).items():
            rows.append(dict(sdf=name, points=n, ms=round(ms, 3), points_per_s=round(n / ms * 1e3)))
        if n == 10_000:
            try:
                import trimesh  # noqa: F401
                import rtree  # noqa: F401

                tm = mesh.mesh
                pts = p3.numpy()
                ms = median_ms({"t": lambda: trimesh.proximity.signed_distance(tm, pts)}, 3, warmup=0)["t"]
                rows.append(dict(sdf="mesh (trimesh, 3D, value only)", points=n, ms=round(ms, 1),
                                 points_per_s=round(n / ms * 1e3)))
            except ImportError:
                pass
    print(f"machine: {machine()}")
    ref = next((r["points_per_s"] for r in rows if r["sdf"].startswith("mesh (trimesh")), None)
    print(f"{'sdf':<34} {'points':>9} {'ms':>10} {'M points/s':>11} {'x trimesh':>10}")
    for r in rows:
        if ref:
            r["x_trimesh"] = round(r["points_per_s"] / ref, 1)
        x = f"{r['x_trimesh']:>9.0f}x" if ref else ""
        print(f"{r['sdf']:<34} {r['points']:>9} {r['ms']:>10.2f} {r['points_per_s'] / 1e6:>11.3f} {x}")
    print("first-call (compile) seconds per size:", compile_s)
    if a.json:
        write_json(a.json, dict(rows=rows, compile_seconds=compile_s))
    return rows


if __name__ == "__main__":
    main()
