"""One CRISP QP (push box, N = 100, the first iteration from the all-zero guess, mu = 10 and, as
later in a solve, mu = 1e4) solved by ProxSuite (sparse backend), OSQP, Clarabel and PIQP.

    python benchmarks/crisp_qp_solvers.py [--repeats 3] [--penalised] [--json out.json]

The force signs and contact ranges are bounds on the step (``CRISPConfig.exact_bounds``); ``--penalised``
keeps them as l1-penalised rows with slacks, as before.
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import finish  # noqa: E402

from torchcontact.dynamics.limit_surface import LimitSurface  # noqa: E402
from torchcontact.planners.crisp import CRISP, CRISPConfig, PushBoxNLP  # noqa: E402
from torchcontact.planners.crisp.nlp import evaluate  # noqa: E402


def first_qp(mu: float, exact_bounds: bool = True):
    ls = LimitSurface(mass=1.0, friction=0.5, radius=math.hypot(0.5, 0.25), c=0.4, gravity=9.8)
    nlp = PushBoxNLP((1.0, 0.5), ls, 0.02)
    solver = CRISP(nlp, 100, CRISPConfig(exact_bounds=exact_bounds))
    n, me, mi = solver.dims
    x0 = torch.zeros(1, 3, dtype=torch.float64)
    goal = torch.tensor([[3.0, 0.0, math.radians(240)]], dtype=torch.float64)
    solver.probe(x0, {"goal": goal})
    ev = evaluate(nlp, torch.zeros(1, n, dtype=torch.float64), x0, {"goal": goal}, True)
    H, Aeq, Ain, Hq, A, C, G = solver._qp_matrices(ev.hess[0], ev.jac_eq[0], ev.jac_in[0])
    g, b, lo, hi = solver._qp_vectors(ev.grad[0], ev.c_eq[0], ev.c_in[0], np.full(me, mu), np.full(mi, mu), 1.0)
    return solver, (Hq, g, A, b, C, lo, hi, G)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--penalised", action="store_true", help="the bound rows as penalised rows (exact_bounds off)")
    ap.add_argument("--json")
    a = ap.parse_args(argv)
    rows = []
    for mu in (10.0, 1e4):
        solver, qp = first_qp(mu, exact_bounds=not a.penalised)
        ref = None
        for name in ("clarabel", "piqp", "osqp", "proxsuite"):
            solver.cfg = CRISPConfig(qp_solver=name, exact_bounds=not a.penalised)
            ts = []
            for _ in range(a.repeats if name != "proxsuite" else 1):
                mats = {0: (None, None, None, *qp)}
                steps, ok, fail = {}, {}, {0: []}
                t = time.perf_counter()
                solver._solve_qps([None], mats, [0], steps, ok, fail)  # a fresh solver each time
                ts.append(time.perf_counter() - t)
            diff = None
            if ok[0]:
                ref = steps[0] if ref is None else ref
                diff = float(np.abs(steps[0] - ref).max())  # step difference from Clarabel's
            rows.append(dict(qp_solver=name, penalty=mu, exact_bounds=not a.penalised, ms=1e3 * float(np.median(ts)), solved=bool(ok[0]),
                             message=fail[0][0] if fail[0] else "", step_difference=diff))
            print(f"mu {mu:8.0f} {name:10s} {rows[-1]['ms']:10.1f} ms  solved {ok[0]}  step diff {diff}  "
                  f"{rows[-1]['message']}", flush=True)
    return finish(rows, a.json)


if __name__ == "__main__":
    main()
