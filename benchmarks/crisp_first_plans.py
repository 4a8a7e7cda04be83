"""crisp-mppi's first CRISP plans for per-trial goals, in the planner's own model (no MuJoCo).

    python benchmarks/crisp_first_plans.py configs/tasks/push_cube_with_cube.yaml [--planner crisp-mppi]
        [--trials 20] [--only 0,2,3,17,18] [--detour-clearance 0.02 | --no-detours]

Each trial's first plan, as the closed loop makes it (the object at the task's start, the goals of
``--goals around``, one batched CRISP call): every guess it was solved from (the straight push, and
with ``crisp.detour_clearance`` two guesses round the first obstacle on the straight line), each
solve's status, where it ends against its goal, how close the planned object centre comes to an
obstacle's centre, and which plan the reference keeps. Tells a closed-loop miss whose plan never
reached the goal from one whose plan did.
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from torchcontact.planners.factory import load_planner_config, make_planner
from torchcontact.planners.plan_sources import best_solves
from torchcontact.sim.goals import goals_around
from torchcontact.tasks import load_task


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("task")
    ap.add_argument("--planner", default="crisp-mppi")
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--only", default=None, help="comma-separated trial numbers (default: all)")
    ap.add_argument("--detour-clearance", type=float, default=None, help="crisp.detour_clearance (m; default: the config's)")
    ap.add_argument("--no-detours", action="store_true", help="crisp.detour_clearance null: the straight guess only")
    a = ap.parse_args(argv)
    task = load_task(a.task)
    overrides = ["crisp.detour_clearance=null"] if a.no_detours else (
        [] if a.detour_clearance is None else [f"crisp.detour_clearance={a.detour_clearance}"])
    planner = make_planner(task, load_planner_config(a.planner, overrides))
    ref = planner.reference
    goals = torch.tensor(goals_around(task, a.trials), dtype=torch.float64)
    idx = [int(i) for i in a.only.split(",")] if a.only else list(range(a.trials))
    ref.reset(a.trials)
    pose = torch.tensor([task.start.object] * len(idx), dtype=torch.float64)
    first = torch.ones(len(idx), dtype=torch.bool)
    request = ref.source.prepare(idx, pose, goals[idx], torch.zeros(len(idx), dtype=torch.float64), first, ref.follower)
    owner = request.owner
    t = time.perf_counter()
    res = ref.source.solve(request)
    wall = time.perf_counter() - t
    kept = best_solves(res, owner, len(idx)).z
    obstacles = np.array([ob.pose for ob in task.obstacles]).reshape(-1, 3)
    c, s = np.cos(task.start.object[2]), np.sin(task.start.object[2])  # the plans are in the start frame
    print(f"{len(owner)} solves for {len(idx)} trials in one call: {wall:.1f} s\n")
    print("| trial | goal | guess | status | iterations | plan's end from the goal | closest centre-to-obstacle centre | kept |")
    print("|---|---|---|---|---|---|---|---|")
    seen: dict[int, int] = {}
    for j in sorted(range(len(owner)), key=lambda j: (int(owner[j]), j)):
        o = int(owner[j])
        i = idx[o]
        seen[o] = seen.get(o, -1) + 1
        guess = "straight" if seen[o] == 0 else f"detour {seen[o]}"
        rel = res.states[j].numpy()
        xy = np.asarray(task.start.object[:2]) + rel[:, :2] @ np.array([[c, s], [-s, c]])
        err = np.linalg.norm(xy[-1] - goals[i, :2].numpy())
        near = np.linalg.norm(xy[:, None] - obstacles[None, :, :2], axis=-1).min() if len(obstacles) else np.inf
        keep = "yes" if torch.equal(res.z[j], kept[o]) else ""
        print(f"| {i} | {np.round(goals[i].numpy(), 3).tolist()} | {guess} | {res.status[j]} | {res.iterations[j]} | "
              f"{100 * err:.1f} cm | {100 * near:.1f} cm | {keep} |")


if __name__ == "__main__":
    main()
