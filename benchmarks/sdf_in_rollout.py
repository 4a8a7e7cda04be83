"""The planar push rollout (K samples x T steps, eager) with each kind of object SDF: the analytic
shape, its trained neural SDF through autograd and through the generated C kernel (``NativeSDF(sdf)``,
what a task file with ``sdf: neural`` now plans with), and a 256^2 grid of it, both ways.

    python benchmarks/sdf_in_rollout.py [--task configs/tasks/push_tee_neural.yaml] [--K 1024] [--T 30]
        [--repeats 7] [--json out.json]

The neural task's model is built from the task file; its analytic twin (``push_tee.yaml`` for the Tee,
``push_box.yaml`` for the box) gives the reference row. Median of the repeats, interleaved.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine, median_ms, write_json  # noqa: E402

from torchcontact.sdf import GridSDF, NativeSDF, Transformed  # noqa: E402
from torchcontact.tasks import load_task  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default=str(ROOT / "configs" / "tasks" / "push_tee_neural.yaml"))
    ap.add_argument("--K", type=int, default=1024)
    ap.add_argument("--T", type=int, default=30)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--json")
    a = ap.parse_args(argv)
    task = load_task(a.task)
    model = task.model()
    sdf = model.sdf
    if not (isinstance(sdf, Transformed) and isinstance(sdf.sdf, NativeSDF)):
        raise SystemExit(f"{a.task}: its planner SDF is {type(sdf).__name__}, not a native neural SDF")
    twin = ROOT / "configs" / "tasks" / Path(a.task).name.replace("_neural", "")
    variants = {"analytic (" + twin.name + ")": load_task(twin).model().sdf,
                "neural, autograd": Transformed(sdf.sdf.sdf, sdf.pose),
                "neural, native (the task's)": sdf}
    grid = GridSDF(variants["neural, autograd"], 256)
    variants["grid 256^2 of it, torch"] = grid
    variants["grid 256^2 of it, native"] = NativeSDF(grid)
    g = torch.Generator().manual_seed(0)
    x0 = torch.tensor(task.planar_start(), dtype=torch.float32)
    x = x0.expand(a.K, 5).contiguous()
    u = (torch.rand(a.K, a.T, 2, generator=g) * 2 - 1) * 0.2
    fns = {}
    for name, s in variants.items():
        m = task.model()
        m.sdf = s
        fns[name] = (lambda m=m: m.rollout(x, u, validate=False))
    ms = median_ms(fns, a.repeats, warmup=1)
    rows = [dict(sdf=k, K=a.K, T=a.T, ms=round(v, 2)) for k, v in ms.items()]
    print(f"machine: {machine()}; {Path(a.task).name}, K={a.K}, T={a.T}, {torch.get_num_threads()} threads")
    for r in rows:
        print(f"{r['sdf']:<34} {r['ms']:>9.1f} ms")
    if a.json:
        task_path = Path(a.task).resolve()
        write_json(a.json, dict(task=str(task_path.relative_to(ROOT) if task_path.is_relative_to(ROOT) else task_path), rows=rows))
    return rows


if __name__ == "__main__":
    main()
