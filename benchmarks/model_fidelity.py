"""How well the torch model predicts MuJoCo: random open-loop pushes of 1 s on every task shape.

    python benchmarks/model_fidelity.py [--pushes 30] [--seed 0] [--json out.json]

For each task file, pushes start 5 mm from the object on a random side and move at 0.05-0.2 m/s
towards a random point of the object for 1 s. Both the torch model (built from the task file) and
MuJoCo (scene from the same file) run the same commands; we report the final object pose error.
Nothing is tuned per shape: every parameter comes from the task file.
"""
from __future__ import annotations

import argparse
import glob
import math
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine, write_json  # noqa: E402

from torchcontact.sim import SimState, build_scene  # noqa: E402
from torchcontact.sysid import random_pushes  # noqa: E402  (the protocol, shared with torchcontact record)
from torchcontact.tasks import load_task  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pushes", type=int, default=30)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    import mujoco

    rows = []
    for path in sorted(glob.glob(str(ROOT / "configs" / "tasks" / "*.yaml"))):
        task = load_task(path)
        if task.robot.kind == "xarm6":  # the pusher model's fidelity (the arm's tip is another study)
            continue
        rng = np.random.default_rng(args.seed)
        starts, vels = random_pushes(task, args.pushes, rng)
        model = task.model()
        steps = int(round(1.0 / task.dt))
        U = torch.tensor(vels, dtype=torch.float64)[:, None].expand(-1, steps, 2)
        pred = model.rollout(torch.tensor(starts), U)[:, -1].numpy()
        m = build_scene(task).model()
        io = SimState(m, task)
        sub = int(round(task.dt / m.opt.timestep))
        sim = []
        for s, v in zip(starts, vels):
            d = mujoco.MjData(m)
            io.set_planar(d, s)
            mujoco.mj_forward(m, d)
            d.ctrl[:] = v
            for _ in range(steps * sub):
                mujoco.mj_step(m, d)
            sim.append(io.planar(d))
        sim = np.stack(sim)
        moved = np.linalg.norm(sim[:, :2] - starts[:, :2], axis=1)
        pe = np.linalg.norm(sim[:, :2] - pred[:, :2], axis=1)
        ae = np.abs((sim[:, 2] - pred[:, 2] + math.pi) % (2 * math.pi) - math.pi)
        rows.append(dict(task=task.name, shape=task.object.shape, pushes=len(starts),
                         mean_moved=float(moved.mean()), pos_err_mean=float(pe.mean()), pos_err_max=float(pe.max()),
                         ang_err_mean=float(ae.mean()), ang_err_max=float(ae.max())))
    print(f"machine: {machine()}; {args.pushes} pushes of 1 s per task, seed {args.seed}")
    print(f"{'task':<22} {'shape':<8} {'moved m':>8} {'pos err mean':>12} {'max':>7} {'ang err mean':>12} {'max':>7}")
    for r in rows:
        print(f"{r['task']:<22} {r['shape']:<8} {r['mean_moved']:>8.3f} {r['pos_err_mean']:>12.4f} {r['pos_err_max']:>7.4f} "
              f"{r['ang_err_mean']:>12.4f} {r['ang_err_max']:>7.4f}")
    if args.json:
        write_json(args.json, rows)
    return rows


if __name__ == "__main__":
    main()
