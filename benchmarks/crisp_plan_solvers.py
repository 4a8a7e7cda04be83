"""crisp-mppi's first CRISP plans of a task, in its own model (no MuJoCo), per QP solver.

    python benchmarks/crisp_plan_solvers.py configs/tasks/push_circle.yaml [more tasks ...]
        [--qp-solvers piqp,clarabel] [--goals 6] [--set crisp.crisp.rescue_proximal=0.0] [--json out.json]

Goals around the start at 0.1, 0.2, ... m (one per direction, turned +-0.8 rad), each solved alone
from crisp-mppi's push-from-behind guess: the planner's own CRISP problem and CRISPConfig (its
``crisp.crisp`` section), with each QP solver in turn. Prints each solve's status, iterations, time,
its end's distance from the goal (cm) and its largest violation. ``--set`` overrides the planner
config as for ``torchcontact bench``.
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine, write_json  # noqa: E402

from torchcontact.config import from_dict  # noqa: E402
from torchcontact.planners.crisp import CRISP, CRISPConfig  # noqa: E402
from torchcontact.planners.factory import load_planner_config, make_planner  # noqa: E402
from torchcontact.tasks import load_task  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("tasks", nargs="+")
    ap.add_argument("--planner", default="crisp-mppi")
    ap.add_argument("--qp-solvers", default="piqp,clarabel")
    ap.add_argument("--goals", type=int, default=6)
    ap.add_argument("--set", action="append", default=[], help="planner config override, e.g. crisp.crisp.rescue_proximal=0.0")
    ap.add_argument("--json")
    a = ap.parse_args(argv)
    cfg = load_planner_config(a.planner, a.set)
    rows = []
    for path in a.tasks:
        task = load_task(path)
        planner = make_planner(task, cfg)
        nlp, plan = planner.reference.source.nlp, planner.plan_cfg
        goal = torch.tensor([[0.1 * (k + 1) * math.cos(2 * math.pi * k / a.goals + 0.3),
                              0.1 * (k + 1) * math.sin(2 * math.pi * k / a.goals + 0.3), 0.8 * (-1) ** k]
                             for k in range(a.goals)], dtype=torch.float64)
        z0 = nlp.initial_guess(goal, plan.horizon)
        for q in a.qp_solvers.split(","):
            rs = []
            for b in range(len(goal)):
                crisp_cfg = from_dict(CRISPConfig, {**plan.crisp, "qp_solver": q, "time_limit": 60}, "planner", "crisp.crisp")
                r = CRISP(nlp, plan.horizon, crisp_cfg).solve(
                    torch.zeros(1, 3, dtype=torch.float64), {"goal": goal[b:b + 1]}, z0=z0[b:b + 1])
                rs.append(dict(task=task.name, nlp=type(nlp).__name__, qp_solver=q, goal=goal[b].tolist(),
                               status=r.status[0], iterations=r.iterations[0], time_s=r.time[0],
                               end_error=float((r.states[0, -1, :2] - goal[b, :2]).norm()),
                               max_violation=r.max_violation[0]))
            rows += rs
            print(f"{task.name} {type(nlp).__name__} {q}: converged {sum(x['status'] == 'converged' for x in rs)}/{len(rs)}, "
                  f"median {np.median([x['time_s'] for x in rs]):.3f} s; "
                  + ", ".join(f"{x['status'][:4]} {x['iterations']} it {100 * x['end_error']:.0f} cm {x['max_violation']:.1e}"
                              for x in rs), flush=True)
    print(f"machine: {machine()}")
    if a.json:
        write_json(a.json, rows)
    return rows


if __name__ == "__main__":
    main()
