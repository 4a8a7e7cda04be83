"""CRISP's QP solvers on near push-box goals, from all zeros and from a push from behind.

    python benchmarks/crisp_near_goals.py [--goals 30] [--qp-solvers clarabel,piqp] [--json out.json]

CRISP's push box (1.0 x 0.5 m, m = 1 kg, mu = 0.5, c = 0.4) with N = 20 knots of 0.05 s and seeded
random goals 0.2-0.8 m away in any direction, turned by up to 1.5 rad either way. From all zeros no
force can act while the contact point sits inside the box (the linearised complementarity
-lambda gap >= 0 prices any force at mu gap), so a near goal, whose cost gradient is small, can leave
the SQP at or near zero: which minimiser of the degenerate first QPs the solver returns decides
whether it leaves. "behind" starts from ``nlp.initial_guess`` (a push from behind the box towards the
goal), as the closed-loop planners do. A goal counts as reached when the solve converged and its plan
ends within 5 cm and 0.1 rad of the goal.
"""
from __future__ import annotations

import argparse
import math
import statistics
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine, write_json  # noqa: E402

from torchcontact.dynamics.limit_surface import LimitSurface  # noqa: E402
from torchcontact.planners.crisp import CRISP, CRISPConfig, PushBoxNLP  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--goals", type=int, default=30)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--qp-solvers", default="clarabel,piqp")
    ap.add_argument("--json")
    a = ap.parse_args(argv)
    ls = LimitSurface(mass=1.0, friction=0.5, radius=math.hypot(0.5, 0.25), c=0.4, gravity=9.8)
    nlp, N = PushBoxNLP((1.0, 0.5), ls, 0.05), 20
    rng = np.random.default_rng(a.seed)
    r, phi, th = rng.uniform(0.2, 0.8, a.goals), rng.uniform(-math.pi, math.pi, a.goals), rng.uniform(-1.5, 1.5, a.goals)
    goals = torch.tensor(np.stack((r * np.cos(phi), r * np.sin(phi), th), 1), dtype=torch.float64)
    rows, summary = [], []
    for q in a.qp_solvers.split(","):
        for guess in ("zero", "behind"):
            runs = []
            for k, g in enumerate(goals):
                z0 = None if guess == "zero" else nlp.initial_guess(g[None], N)
                res = CRISP(nlp, N, CRISPConfig(qp_solver=q)).solve(torch.zeros(1, 3, dtype=torch.float64),
                                                                    {"goal": g[None]}, z0=z0)
                end = res.states[0, -1].numpy()
                pos, ang = float(np.linalg.norm(end[:2] - g[:2].numpy())), float(abs(end[2] - float(g[2])))
                runs.append(dict(qp_solver=q, guess=guess, goal=g.tolist(), status=res.status[0],
                                 iterations=res.iterations[0], time_s=res.time[0], goal_position_error=pos,
                                 goal_angle_error=ang,
                                 reached=res.status[0] == "converged" and pos < 0.05 and ang < 0.1))
            rows += runs
            s = dict(qp_solver=q, guess=guess, reached=sum(x["reached"] for x in runs),
                     converged=sum(x["status"] == "converged" for x in runs), goals=len(runs),
                     median_position_error=statistics.median(x["goal_position_error"] for x in runs),
                     median_time_s=statistics.median(x["time_s"] for x in runs))
            summary.append(s)
            print(f"{q:9s} from {guess:6s}: reached {s['reached']}/{s['goals']} (converged {s['converged']}), "
                  f"median end {100 * s['median_position_error']:.1f} cm from the goal, median "
                  f"{s['median_time_s']:.2f} s", flush=True)
    print(f"machine: {machine()}")
    if a.json:
        write_json(a.json, {"summary": summary, "rows": rows})


if __name__ == "__main__":
    main()
