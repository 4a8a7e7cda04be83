"""How far crisp-mppi's CRISP plans end from their goals: the closed loop's object-level problem
(the task's object, the planner config's knots, force bound and weights) from seeded starts near
the goal, first plans from the push-from-behind guess, as the loop makes them.

    python benchmarks/crisp_plan_reach.py [--tasks a.yaml,b.yaml] [--planner crisp-mppi]
        [--goal-weights none,4] [--starts 12] [--seed 0] [--json out.json]

The starts lie ``--distances`` m from the goal in seeded random directions, each with a seeded
random remaining turn of up to 0.3 rad. A plan that ends farther from its goal than the task's
tolerance hands MPPI a reference that holds the object outside the goal region until J_SDF takes
over (``handover_distance``) or the plan is given up (``stall_steps``).
"""
from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import finish  # noqa: E402

from torchcontact.config import from_dict  # noqa: E402
from torchcontact.planners.crisp_mppi import CRISPPlanConfig  # noqa: E402
from torchcontact.planners.reference import CRISPReference  # noqa: E402
from torchcontact.planners.factory import load_planner_config  # noqa: E402
from torchcontact.tasks import load_task  # noqa: E402

TASKS = ("configs/tasks/push_box.yaml,configs/tasks/push_rectangle.yaml,configs/tasks/push_tee.yaml,"
         "configs/tasks/xarm6_push_cube.yaml,configs/tasks/xarm6_push_tee.yaml")


def starts(distances, per_distance, seed):
    """``-> (S, 3)`` goals relative to the object's start (m, m, rad), seeded."""
    rng = np.random.default_rng(seed)
    out = []
    for d in distances:
        for _ in range(per_distance):
            a = rng.uniform(-math.pi, math.pi)
            out.append([d * math.cos(a), d * math.sin(a), rng.uniform(-0.3, 0.3)])
    return torch.tensor(out, dtype=torch.float64)


def reach(task_path, planner, goal_weight, goals):
    task = load_task(task_path)
    plan_cfg = from_dict(CRISPPlanConfig, {**dict(load_planner_config(planner).crisp), "goal_weight": goal_weight},
                         "planner", "crisp")
    ref = CRISPReference(task, plan_cfg, task.model())  # the closed loop's problem and solver
    nlp, solver = ref.source.nlp, ref.source.solver
    t = time.perf_counter()
    res = solver.solve(torch.zeros(len(goals), 3, dtype=torch.float64), {"goal": goals},
                       z0=nlp.initial_guess(goals, plan_cfg.horizon))
    elapsed = time.perf_counter() - t
    end = res.states[:, -1]
    pos = (end[:, :2] - goals[:, :2]).norm(dim=-1)
    ang = (end[:, 2] - goals[:, 2]).abs()
    if task.tolerance.orientation >= math.pi:
        ang = torch.zeros_like(ang)
    inside = (pos <= task.tolerance.position) & (ang <= task.tolerance.orientation)
    half = (pos <= 0.5 * task.tolerance.position) & (ang <= 0.5 * task.tolerance.orientation)
    return [dict(task=task.name, goal_weight=goal_weight, distance=float(g[:2].norm()), turn=float(g[2]),
                 end_position_error=float(p), end_angle_error=float(a), within_tolerance=bool(i), within_half_tolerance=bool(h), status=s,
                 iterations=it, max_violation=v, batch_time_s=elapsed)
            for g, p, a, i, h, s, it, v in zip(goals, pos, ang, inside, half, res.status, res.iterations, res.max_violation)]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tasks", default=TASKS)
    ap.add_argument("--planner", default="crisp-mppi", help="planner config whose crisp section sets the problem")
    ap.add_argument("--goal-weights", default="none,4", help="crisp.goal_weight values; none: CRISP's absolute 100")
    ap.add_argument("--distances", default="0.015,0.02,0.03,0.05,0.1")
    ap.add_argument("--starts", type=int, default=4, help="starts per distance")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json")
    a = ap.parse_args(argv)
    goals = starts([float(d) for d in a.distances.split(",")], a.starts, a.seed)
    weights = [None if w.strip().lower() == "none" else float(w) for w in a.goal_weights.split(",")]
    rows = []
    for path in a.tasks.split(","):
        for w in weights:
            rs = reach(path, a.planner, w, goals)
            rows += rs
            pos = [r["end_position_error"] for r in rs]
            print(f"{rs[0]['task']:18s} goal_weight {str(w):5s} plans ending within the tolerance "
                  f"{sum(r['within_tolerance'] for r in rs):3d}/{len(rs)}, half of it "
                  f"{sum(r['within_half_tolerance'] for r in rs):3d}/{len(rs)}  end error median {1e3 * statistics.median(pos):5.1f} mm, "
                  f"worst {1e3 * max(pos):5.1f} mm  converged {sum(r['status'] == 'converged' for r in rs)}/{len(rs)}  "
                  f"batch {rs[0]['batch_time_s']:.1f} s", flush=True)
    return finish(rows, a.json)


if __name__ == "__main__":
    main()
