"""MPPI from near-goal states with the pusher on the wrong side, in the planner's own torch model.

    python benchmarks/wrong_side_starts.py [--task configs/tasks/push_tee.yaml] [--planner mppi]
        [--distance 0.065] [--steps 400] [--set costs.approach_path=around] [--json out.json]

The object is put ``--distance`` m from the goal in 8 directions, at the goal's orientation (where
the Tee's MuJoCo misses ended, BENCHMARKS.md), with the pusher beside it in 3 places: behind it seen
from the goal, to its left and to its right (the nearest free spot along each ray). Every problem
runs in one batch for ``--steps`` control steps of the torch model; a problem counts as reached the
first time it is within the task's tolerance. No MuJoCo: this isolates the cost's local minima.
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine, write_json  # noqa: E402

from torchcontact.evaluate import load_planner_config, make_planner  # noqa: E402
from torchcontact.tasks import load_task  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def wrong_side_starts(task, distance: float, directions: int = 8) -> np.ndarray:
    """``(directions * 3, 5)`` planar states: object ``distance`` from the goal, pusher beside it."""
    model = task.planar_model()
    goal = np.asarray(task.goal, dtype=np.float64)
    out = []
    for a in np.linspace(0, 2 * math.pi, directions, endpoint=False):
        obj = goal + np.array([distance * math.cos(a), distance * math.sin(a), 0.0])
        for pa in (a, a + math.pi / 2, a - math.pi / 2):  # behind (seen from the goal), left, right
            for r in np.linspace(0.06, 0.2, 30):
                s = np.concatenate((obj, obj[:2] + r * np.array([math.cos(pa), math.sin(pa)])))
                if float(model.contact(torch.tensor(s))[0]) > 0.005:
                    out.append(s)
                    break
    return np.stack(out)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default=str(ROOT / "configs" / "tasks" / "push_tee.yaml"))
    ap.add_argument("--planner", default="mppi")
    ap.add_argument("--distance", type=float, default=0.065)
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--json")
    a = ap.parse_args(argv)
    task = load_task(a.task)
    cfg = load_planner_config(a.planner, a.set)
    starts = wrong_side_starts(task, a.distance)
    model = task.planar_model()
    x = torch.tensor(starts, dtype=torch.float32)
    B = len(x)
    planner = make_planner(task, cfg)
    planner.reset(B, seeds=list(range(B)))
    goal = torch.tensor(task.goal, dtype=torch.float32).expand(B, 3)
    reached = np.full(B, -1)
    for k in tqdm(range(a.steps), desc="wrong-side starts"):
        x = model.step(x, planner.act(x, goal))
        pe = (x[:, :2] - goal[:, :2]).norm(dim=1)
        ae = ((x[:, 2] - goal[:, 2] + math.pi) % (2 * math.pi) - math.pi).abs()
        ok = ((pe < task.tolerance.position) & (ae < task.tolerance.orientation)).numpy()
        reached[(reached < 0) & ok] = k + 1
    rows = [dict(start=s.tolist(), reached_step=int(r), final=f.tolist()) for s, r, f in zip(starts, reached, x.numpy())]
    print(f"{machine()}\n{task.name} / {a.planner} {' '.join(a.set)}: reached {(reached >= 0).sum()}/{B} "
          f"within {a.steps} steps; median step {np.median(reached[reached >= 0]) if (reached >= 0).any() else '-'}")
    for i, r in enumerate(rows):
        if r["reached_step"] < 0:
            print(f"  not reached: start {np.round(r['start'], 3).tolist()} -> {np.round(r['final'], 3).tolist()}")
    if a.json:
        write_json(a.json, dict(task=task.name, planner=a.planner, overrides=a.set, distance=a.distance,
                                steps=a.steps, machine=machine(), rows=rows))


if __name__ == "__main__":
    main()
