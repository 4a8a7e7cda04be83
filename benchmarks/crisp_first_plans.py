"""crisp-mppi's first CRISP plans for per-trial goals, in the planner's own model (no MuJoCo).

    python benchmarks/crisp_first_plans.py configs/tasks/push_cube_with_cube.yaml [--planner crisp-mppi]
        [--trials 20] [--only 0,2,3,17,18]

Each trial's first plan, as the closed loop makes it (the object at the task's start, the goals of
``--goals around``, one batched CRISP call): its status, where it ends against its goal, and how close
the planned object centre comes to an obstacle's centre. Tells a closed-loop miss whose plan never
reached the goal from one whose plan did.
"""
from __future__ import annotations

import argparse

import numpy as np
import torch

from torchcontact.planners.factory import load_planner_config, make_planner
from torchcontact.sim.goals import goals_around
from torchcontact.tasks import load_task


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("task")
    ap.add_argument("--planner", default="crisp-mppi")
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--only", default=None, help="comma-separated trial numbers (default: all)")
    a = ap.parse_args(argv)
    task = load_task(a.task)
    planner = make_planner(task, load_planner_config(a.planner, []))
    ref = planner.reference
    goals = torch.tensor(goals_around(task, a.trials), dtype=torch.float64)
    idx = torch.tensor([int(i) for i in a.only.split(",")] if a.only else list(range(a.trials)))
    ref.reset(a.trials)
    pose = torch.tensor([task.start.object] * len(idx), dtype=torch.float64)
    args, _ = ref._prepare(idx, pose, goals[idx], torch.zeros(len(idx), dtype=torch.float64))
    res = ref._solve(args, torch.ones(len(idx), dtype=torch.bool))
    obstacles = np.array([ob.pose for ob in task.obstacles]).reshape(-1, 3)
    print("| trial | goal | status | iterations | plan's end from the goal | closest centre-to-obstacle centre |")
    print("|---|---|---|---|---|---|")
    for j, i in enumerate(idx.tolist()):
        # the plan is in the object's start frame
        c, s = np.cos(task.start.object[2]), np.sin(task.start.object[2])
        rel = res.states[j].numpy()
        xy = np.asarray(task.start.object[:2]) + rel[:, :2] @ np.array([[c, s], [-s, c]])
        err = np.linalg.norm(xy[-1] - goals[i, :2].numpy())
        near = np.linalg.norm(xy[:, None] - obstacles[None, :, :2], axis=-1).min() if len(obstacles) else np.inf
        print(f"| {i} | {np.round(goals[i].numpy(), 3).tolist()} | {res.status[j]} | {res.iterations[j]} | "
              f"{100 * err:.1f} cm | {100 * near:.1f} cm |")


if __name__ == "__main__":
    main()
