"""crisp-mppi's first CRISP plans for per-trial goals, in the planner's own model (no MuJoCo).

    python benchmarks/crisp_first_plans.py configs/tasks/push_cube_with_cube.yaml [--planner crisp-mppi]
        [--trials 20] [--only 0,2,3,17,18] [--detour 0.12]

Each trial's first plan, as the closed loop makes it (the object at the task's start, the goals of
``--goals around``, one batched CRISP call): its status, where it ends against its goal, and how close
the planned object centre comes to an obstacle's centre. Tells a closed-loop miss whose plan never
reached the goal from one whose plan did. ``--detour D``: each trial is also solved from two more
guesses, the object's path bent through a waypoint D m to either side of the obstacle nearest the
straight line to its goal (pushed along the path at rest speed, the controls of ``push_control``).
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
    ap.add_argument("--detour", type=float, default=None,
                    help="also solve from guesses through a waypoint this far (m) to either side of the obstacle "
                         "nearest the straight line")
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
    c, s = np.cos(task.start.object[2]), np.sin(task.start.object[2])  # the plans are in the start frame
    for j, i in enumerate(idx.tolist()):
        rel = res.states[j].numpy()
        xy = np.asarray(task.start.object[:2]) + rel[:, :2] @ np.array([[c, s], [-s, c]])
        err = np.linalg.norm(xy[-1] - goals[i, :2].numpy())
        near = np.linalg.norm(xy[:, None] - obstacles[None, :, :2], axis=-1).min() if len(obstacles) else np.inf
        print(f"| {i} | {np.round(goals[i].numpy(), 3).tolist()} | {res.status[j]} | {res.iterations[j]} | "
              f"{100 * err:.1f} cm | {100 * near:.1f} cm |")
    if a.detour is None or not len(obstacles):
        return
    if any(task.start.object):
        raise SystemExit("--detour builds its guesses in the world frame: the task's object must start at (0, 0, 0)")
    print("\n| trial | detour side | status | iterations | plan's end from the goal |\n|---|---|---|---|---|")
    nlp, N = ref.nlp, ref.cfg.horizon
    for j, i in enumerate(idx.tolist()):
        g = goals[i, :2].numpy()
        e = g / np.linalg.norm(g)
        n = np.array([-e[1], e[0]])
        ahead = obstacles[:, :2] @ e
        lateral = np.abs(obstacles[:, :2] @ n) + 1e9 * ((ahead < 0) | (ahead > np.linalg.norm(g)))
        k = int(np.argmin(lateral))
        for side in (1, -1):
            z0 = detour_guess(nlp, N, g, obstacles[k, :2] + side * a.detour * n)
            pen = tuple(np.atleast_2d(x[j]) for x in args[3])
            r = ref.solver.solve(args[0][j:j + 1], {key: v[j:j + 1] for key, v in args[1].items()}, z0=z0, penalties=pen)
            err = np.linalg.norm(r.states[0, -1, :2].numpy() - g)
            print(f"| {i} | {'left' if side > 0 else 'right'} | {r.status[0]} | {r.iterations[0]} | {100 * err:.1f} cm |")


def detour_guess(nlp, N: int, goal_xy, waypoint) -> torch.Tensor:
    """``z0 (1, n)``: the object along start -> waypoint -> goal at even spacing, no turn, each step's control
    a push along the path's direction."""
    L1, L2 = np.linalg.norm(waypoint), np.linalg.norm(goal_xy - waypoint)
    s = np.linspace(0, L1 + L2, N + 1)[:, None]
    pts = np.where(s <= L1, s / L1 * waypoint, waypoint + (s - L1) / L2 * (goal_xy - waypoint))
    states = torch.tensor(np.concatenate((pts, np.zeros((N + 1, 1))), 1))[None]
    d = np.diff(pts, axis=0)
    d = torch.tensor(d / np.linalg.norm(d, axis=1, keepdims=True))
    return nlp.pack(states, nlp.push_control(d)[None])


if __name__ == "__main__":
    main()
