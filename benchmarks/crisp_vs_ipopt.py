"""CRISP against IPOPT on the same contact-implicit NLP, from the all-zero initial guess.

    python benchmarks/crisp_vs_ipopt.py [--goals 18] [--tee [--tee-goals 6]] [--repeat 3] [--json out.json]

Push box (CRISP's example): box 1.0 x 0.5 m, m = 1 kg, mu = 0.5, g = 9.8, c = 0.4, N = 100,
dt = 0.02, goal 3 m away with a 240 deg turn, plus ``--goals`` more goals 3 m away in directions
spread around the circle (same turn). Push T (``--tee``): the Push-T block (8 faces) at 1 px = 1 mm,
m = 1 kg, N = 50, dt = 0.05, goal (0.2, 0.1) m away with a 90 deg turn, plus ``--tee-goals`` more at
that distance in directions around the circle. Starts and goals are float64 for both solvers. IPOPT (casadi 3.x, MUMPS) solves
the identical NLP: the casadi functions are checked against the torch ones at a random point before
any timing. Success = converged with max violation <= 1e-6 (both), IPOPT's "Solve_Succeeded".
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
from common import machine, write_json  # noqa: E402

from torchcontact.dynamics.limit_surface import LimitSurface  # noqa: E402
from torchcontact.planners.crisp import CRISP, CRISPConfig, PolygonFaceNLP, PushBoxNLP  # noqa: E402
from torchcontact.planners.crisp.nlp import evaluate  # noqa: E402
from torchcontact.sdf import tee_vertices  # noqa: E402


def casadi_nlp(nlp, N, x0, goal):
    """The same NLP in casadi: decision vector z in CRISP's layout, constraints [defects; ineqs]."""
    import casadi as ca

    nx, nu = nlp.nx, nlp.nu
    z = ca.SX.sym("z", N * (nx + nu))
    cons, cost = [], 0
    x = ca.DM(x0)
    for k in range(N):
        w = z[k * (nx + nu):(k + 1) * (nx + nu)]
        u, xn = w[:nu], w[nu:]
        fb, tau, lam = _forces_ca(nlp, u)
        c, s = ca.cos(x[2]), ca.sin(x[2])
        v = ca.vertcat(c * fb[0] - s * fb[1], s * fb[0] + c * fb[1]) / nlp.ls.f_max
        w_ = tau / (nlp.ls.f_max * nlp.ls.rho)
        cons.append(xn - (x + nlp.dt * ca.vertcat(v, w_)))
        cons.append(_ineq_ca(nlp, u))
        cost += nlp.w_force * ca.sumsqr(lam)
        x = xn
    e = x - ca.DM(goal)
    cost += nlp.w_goal * (e[0] ** 2 + e[1] ** 2) + nlp.w_theta * e[2] ** 2
    g = ca.vertcat(*cons)
    n_eq = nx
    lbg, ubg = [], []
    for _ in range(N):
        lbg += [0.0] * n_eq + [0.0] * nlp.n_ineq
        ubg += [0.0] * n_eq + [ca.inf] * nlp.n_ineq
    return z, cost, g, lbg, ubg


def _forces_ca(nlp, u):
    import casadi as ca

    if isinstance(nlp, PushBoxNLP):
        lam = u[2:]
        fb = ca.vertcat(lam[1] + lam[3], lam[0] + lam[2])
    else:
        lam = u[2:]
        n = nlp.n_out.numpy()
        fb = ca.vertcat(-ca.dot(lam, ca.DM(n[:, 0])), -ca.dot(lam, ca.DM(n[:, 1])))
    return fb, u[0] * fb[1] - u[1] * fb[0], lam


def _ineq_ca(nlp, u):
    import casadi as ca

    cx, cy = u[0], u[1]
    if isinstance(nlp, PushBoxNLP):
        sgn = [1, 1, -1, -1]
        mag = [sgn[i] * u[2 + i] for i in range(4)]
        gap = [cy + nlp.b, cx + nlp.a, nlp.b - cy, nlp.a - cx]
        out = mag + gap + [-mag[i] * gap[i] for i in range(4)] + [-mag[i] * mag[j] for i, j in nlp.pairs]
        return ca.vertcat(*out)
    lam = [u[2 + i] for i in range(len(nlp.L))]
    a0, t, n, L = (nlp.a0.numpy(), nlp.t.numpy(), nlp.n_out.numpy(), nlp.L.numpy())
    d = [(cx - a0[i, 0]) * n[i, 0] + (cy - a0[i, 1]) * n[i, 1] for i in range(len(L))]
    s = [(cx - a0[i, 0]) * t[i, 0] + (cy - a0[i, 1]) * t[i, 1] for i in range(len(L))]
    out = (lam + [lam[i] * d[i] for i in range(len(L))] + [-lam[i] * d[i] for i in range(len(L))]
           + [lam[i] * s[i] for i in range(len(L))] + [lam[i] * (L[i] - s[i]) for i in range(len(L))]
           + [-lam[i] * lam[j] for i, j in nlp.pairs])
    return ca.vertcat(*out)


def check_same_nlp(nlp, N, x0, goal):
    import casadi as ca

    z, cost, g, _, _ = casadi_nlp(nlp, N, x0, goal)
    f = ca.Function("f", [z], [cost, g])
    zz = np.random.default_rng(0).uniform(-0.3, 0.3, z.shape[0])
    cv, gv = (np.asarray(v).ravel() for v in f(zz))
    ev = evaluate(nlp, torch.tensor(zz)[None], torch.tensor(x0, dtype=torch.float64)[None],
                  {"goal": torch.tensor(goal, dtype=torch.float64)[None]}, derivatives=True)
    # (with derivatives: torch's first batched backward imports sympy, about 0.5 s once per process,
    # which would otherwise land in the first timed solve)
    ours = np.concatenate([np.concatenate((ev.c_eq[0].reshape(N, -1)[k], ev.c_in[0].reshape(N, -1)[k]))
                           for k in range(N)])
    assert abs(cv[0] - ev.cost[0]) < 1e-9 * max(1, abs(cv[0])) and np.abs(gv - ours).max() < 1e-9, "NLPs differ"


def ipopt(nlp, N, x0, goal, max_iter=3000):
    import casadi as ca

    z, cost, g, lbg, ubg = casadi_nlp(nlp, N, x0, goal)
    solver = ca.nlpsol("s", "ipopt", {"x": z, "f": cost, "g": g},
                       {"print_time": False, "ipopt": {"print_level": 0, "max_iter": max_iter, "tol": 1e-6,
                                                       "constr_viol_tol": 1e-6}})
    t = time.perf_counter()
    sol = solver(x0=np.zeros(z.shape[0]), lbg=lbg, ubg=ubg)
    dt = time.perf_counter() - t
    st = solver.stats()
    gv = np.asarray(sol["g"]).ravel()
    viol = float(np.maximum(np.maximum(np.array(lbg) - gv, gv - np.array(ubg)), 0).max())
    return dict(solver="ipopt", success=bool(st["success"]) and viol <= 1e-6, status=st["return_status"],
                iterations=int(st["iter_count"]), time_s=dt, max_violation=viol, cost=float(sol["f"]),
                **goal_error(np.asarray(sol["x"]).ravel()[-nlp.nx:], goal))


def goal_error(x_end, goal):
    """The plan's end state against the goal: position (m) and orientation (rad) errors. A converged
    solve may still end far from the goal (a local optimum of the cost 100 |x_N - x*|^2)."""
    x_end, goal = np.asarray(x_end, dtype=np.float64), np.asarray(goal, dtype=np.float64)
    return dict(goal_position_error=float(np.linalg.norm(x_end[:2] - goal[:2])),
                goal_angle_error=float(abs(x_end[2] - goal[2])))


def crisp(nlp, N, x0, goal, qp_solver="clarabel", qp_eps=None):
    """``qp_solver``: a CRISPConfig.qp_solver, or one with ``-dense`` appended: the QPs then store the
    per-step blocks dense (``sparsity_probes=0``, as before the structural sparsity, and so no exact
    bounds), or with ``-penalised``: the bound rows stay l1-penalised rows (``exact_bounds=False``)."""
    name = "crisp" if qp_solver == "clarabel" else f"crisp-{qp_solver}"
    dense = qp_solver.endswith("-dense")
    penalised = qp_solver.endswith("-penalised")
    qp_solver = qp_solver.removesuffix("-dense").removesuffix("-penalised")
    extra = {} if qp_eps is None else {"qp_eps_abs": qp_eps}
    solver = CRISP(nlp, N, CRISPConfig(qp_solver=qp_solver, sparsity_probes=0 if dense else 4,
                                       exact_bounds=not (dense or penalised), **extra))
    res = solver.solve(torch.tensor([x0], dtype=torch.float64), {"goal": torch.tensor([goal], dtype=torch.float64)})
    return dict(solver=name, success=res.status[0] == "converged", status=res.status[0],
                iterations=res.iterations[0], time_s=res.time[0], max_violation=res.max_violation[0],
                cost=res.cost[0], **goal_error(res.states[0, -1].numpy(), goal))


def _median_run(runs):
    """One row for the repeated solves of one problem by one solver: the median time, every time kept.
    The solves are deterministic, so everything but the time must agree between repeats."""
    keys = ("status", "iterations", "cost")
    if any(tuple(r[k] for k in keys) != tuple(runs[0][k] for k in keys) for r in runs):
        raise RuntimeError(f"repeated solves of one problem differ: {[tuple(r[k] for k in keys) for r in runs]}")
    row = dict(runs[0])
    row["times_s"] = [r["time_s"] for r in runs]
    row["time_s"] = float(np.median(row["times_s"]))
    return row


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--goals", type=int, default=18)
    ap.add_argument("--tee", action="store_true", help="also push T")
    ap.add_argument("--tee-goals", type=int, default=0,
                    help="push T: this many more goals at the same distance in directions around the circle")
    ap.add_argument("--no-ipopt", action="store_true")
    ap.add_argument("--qp-solvers", default="clarabel,piqp",
                    help="CRISP's QP solvers to run, comma-separated; NAME-dense: with dense per-step blocks; "
                         "NAME-penalised: the bound rows penalised, not exact")
    ap.add_argument("--qp-eps", type=float, default=None,
                    help="CRISPConfig.qp_eps_abs, the QPs' absolute tolerance (default: the config's)")
    ap.add_argument("--batched", action="store_true",
                    help="also solve each group's goals (push box, push T) in one batched CRISP call per QP solver")
    ap.add_argument("--repeat", type=int, default=1,
                    help="solve every problem this many times with each solver, interleaved; report the median time")
    ap.add_argument("--json")
    a = ap.parse_args(argv)
    problems = []
    ls = LimitSurface(mass=1.0, friction=0.5, radius=math.hypot(0.5, 0.25), c=0.4, gravity=9.8)
    box = PushBoxNLP((1.0, 0.5), ls, 0.02)
    turn = math.radians(240)
    problems.append(("push_box", box, 100, [3.0, 0.0, turn]))
    for k in range(a.goals):
        ang = 2 * math.pi * (k + 0.5) / a.goals
        problems.append((f"push_box_{k}", box, 100, [3 * math.cos(ang), 3 * math.sin(ang), turn]))
    if a.tee:
        v = np.asarray(tee_vertices())
        ls_t = LimitSurface(mass=1.0, friction=0.5, radius=float(np.linalg.norm(v, axis=1).max()), c=0.4, gravity=9.8)
        tee = PolygonFaceNLP(v, ls_t, 0.05)
        problems.append(("push_t", tee, 50, [0.2, 0.1, math.pi / 2]))
        r = math.hypot(0.2, 0.1)
        for k in range(a.tee_goals):
            ang = math.atan2(0.1, 0.2) + 2 * math.pi * (k + 1) / (a.tee_goals + 1)
            problems.append((f"push_t_{k}", tee, 50, [r * math.cos(ang), r * math.sin(ang), math.pi / 2]))
    rows = []
    for name, nlp, N, goal in problems:
        x0 = [0.0, 0.0, 0.0]
        check_same_nlp(nlp, N, x0, goal)
        solvers = [lambda q=q: crisp(nlp, N, x0, goal, q, a.qp_eps) for q in a.qp_solvers.split(",")]
        solvers += [] if a.no_ipopt else [lambda: ipopt(nlp, N, x0, goal)]
        runs = [[] for _ in solvers]
        for _ in range(a.repeat):  # interleaved, so a slow spell of the machine hits every solver alike
            for k, solve in enumerate(solvers):
                runs[k].append(solve())
        runs = [_median_run(rs) for rs in runs]
        for r in runs:
            r.update(problem=name, N=N, goal=goal)
            rows.append(r)
            print(f"{name:12s} {r['solver']:14s} {r['status']:22s} it {r['iterations']:4d}  {r['time_s']:7.2f} s  "
                  f"viol {r['max_violation']:.1e}  cost {r['cost']:.4f}  end {100 * r['goal_position_error']:.1f} cm "
                  f"{r['goal_angle_error']:.2f} rad from the goal", flush=True)
    print(f"machine: {machine()}")
    for solver in sorted({r["solver"] for r in rows}):
        for group in ("push_box", "push_t"):
            rs = [r for r in rows if r["solver"] == solver and r["problem"].startswith("push_t") == (group == "push_t")]
            if rs:
                ok = [r for r in rs if r["success"]]
                t = np.array([r["time_s"] for r in rs])
                print(f"{solver:6s} {group:9s} success {len(ok)}/{len(rs)}  median time "
                      f"{np.median(t):.2f} s (mean {t.mean():.2f}, total {t.sum():.1f})  median iterations "
                      f"{np.median([r['iterations'] for r in rs]):.0f}  end from the goal: median "
                      f"{100 * np.median([r['goal_position_error'] for r in rs]):.1f} cm, worst "
                      f"{100 * max(r['goal_position_error'] for r in rs):.1f} cm and "
                      f"{max(r['goal_angle_error'] for r in rs):.2f} rad")
    # paired by problem: the same NLP, so the ratio of each problem's times is the fairest comparison
    times = {(r["problem"], r["solver"]): r["time_s"] for r in rows}
    for solver in sorted({r["solver"] for r in rows} - {"ipopt"}):
        for group in ("push_box", "push_t"):
            ratio = np.array([t / times[(p, "ipopt")] for (p, sv), t in times.items()
                              if sv == solver and (p, "ipopt") in times and p.startswith("push_t") == (group == "push_t")])
            if len(ratio):
                print(f"{solver:6s} {group:9s} time / IPOPT's, per problem: median {np.median(ratio):.2f}, "
                      f"faster on {int((ratio < 1).sum())}/{len(ratio)}")
    batched = []
    if a.batched:
        for group in ("push_box", "push_t"):
            probs = [p for p in problems if p[0].startswith("push_t") == (group == "push_t")]
            if not probs:
                continue
            nlp, N = probs[0][1], probs[0][2]
            goals = torch.tensor([p[3] for p in probs], dtype=torch.float64)
            for q in a.qp_solvers.split(","):
                q = q.removesuffix("-dense").removesuffix("-penalised")
                extra = {} if a.qp_eps is None else {"qp_eps_abs": a.qp_eps}
                solver = CRISP(nlp, N, CRISPConfig(qp_solver=q, **extra))
                t0 = time.perf_counter()
                res = solver.solve(torch.zeros(len(probs), 3, dtype=torch.float64), {"goal": goals})
                wall = time.perf_counter() - t0
                seq = [r["time_s"] for r in rows if r["problem"] in {p[0] for p in probs}
                       and r["solver"] == ("crisp" if q == "clarabel" else f"crisp-{q}")]
                b = dict(group=group, qp_solver=q, problems=len(probs), wall_s=wall,
                         converged=sum(st == "converged" for st in res.status),
                         median_iterations=float(np.median(res.iterations)), sequential_total_s=float(sum(seq)))
                batched.append(b)
                print(f"batched {group:9s} crisp-{q:9s} {len(probs)} problems in one call: {wall:.2f} s "
                      f"({wall / len(probs):.2f} s a problem), converged {b['converged']}/{len(probs)}; "
                      f"one at a time: {sum(seq):.1f} s", flush=True)
    if a.json:
        write_json(a.json, {"rows": rows, "batched": batched} if a.batched else rows)
    return rows


if __name__ == "__main__":
    main()
