"""GCS planning through contact on seeded random start/goal pairs, against the paper's figures.

    python benchmarks/gcs_planar_pushing.py [--pairs 100] [--task configs/tasks/push_box.yaml] [--json OUT]

Per pair: the object's start and goal poses uniform in a 0.6 x 0.6 m square with orientations in
[-pi/2, pi/2], the finger 0.2 m (or twice the object's circumradius if larger) from the start's
centre in a random direction outside the object; the task file gives the polygon, mass, friction and
finger. Reported: relaxation time (setup + Clarabel), rounding time (CRISP on the candidate paths),
the gap (C_round - C_relax) / C_relax and rounding success. The paper (MOSEK, a desktop): box 7.05 s
with a 8.33 % mean gap, Tee 83.6 s with 10.4 %, 100 % rounding success. The Tee is not convex: its
non-collision regions are cut back at its two concave corners (``PolygonGeometry.region``).
"""
from __future__ import annotations

import argparse
import math
import sys
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine, write_json  # noqa: E402

from torchcontact.planners.gcs import GCSConfig, GCSPlanner  # noqa: E402
from torchcontact.tasks import load_task  # noqa: E402


def pairs(n: int, radius: float, seed: int):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        start = np.array([*rng.uniform(-0.3, 0.3, 2), rng.uniform(-math.pi / 2, math.pi / 2)])
        goal = np.array([*rng.uniform(-0.3, 0.3, 2), rng.uniform(-math.pi / 2, math.pi / 2)])
        a = rng.uniform(0, 2 * math.pi)
        finger = start[:2] + max(0.2, 2 * radius) * np.array([math.cos(a), math.sin(a)])
        out.append((start, finger, goal))
    return out


def bound_only(a, planner, task, only):
    """``--bound-only``: each pair's bound (and, with ``--plans``, the earlier plans' gap against it)."""
    import json

    from tqdm import tqdm

    plans = {}
    for f in (a.plans.split(",") if a.plans else []):
        for r in json.loads(Path(f).read_text())["rows"]:
            if r.get("success"):
                plans[r["pair"]] = min(plans.get(r["pair"], math.inf), r["rounded_cost"])
    rows = []
    for i, (start, finger, goal) in enumerate(tqdm(pairs(a.pairs, planner.geom.radius, a.seed), desc=task.name)):
        if only is not None and i not in only:
            continue
        b = planner.bound(start, finger, goal)
        row = dict(pair=i, start=start.tolist(), finger=finger.tolist(), goal=goal.tolist(), bound=b["bound"],
                   values=b["values"], statuses=b["statuses"], relaxation_time=b["time"])
        if i in plans:
            row.update(rounded_cost=plans[i], gap=(plans[i] - b["bound"]) / b["bound"])
        rows.append(row)
    print(f"machine: {machine()}")
    t = np.array([r["relaxation_time"] for r in rows])
    print(f"{task.name}: {len(rows)} pairs, relaxation mean {t.mean():.2f} s, median {np.median(t):.2f} s, "
          f"max {t.max():.2f} s")
    g = 100 * np.array([r["gap"] for r in rows if "gap" in r and np.isfinite(r["gap"])])
    if len(g):
        print(f"  gap of the earlier plans against this bound: mean {g.mean():.1f} %, median {np.median(g):.1f} %, "
              f"max {g.max():.1f} %, min {g.min():.2f} % ({len(g)} pairs)")
    if a.json:
        write_json(a.json, dict(task=a.task, machine=machine(), bound_only=True, plans=a.plans, rows=rows))
    return rows


def main(argv=None):
    from tqdm import tqdm

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pairs", type=int, default=100)
    ap.add_argument("--task", default="configs/tasks/push_box.yaml")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--candidates", type=int, default=3)
    ap.add_argument("--contact-knots", type=int, default=None, help="GCSConfig.contact_knots (default: GCSConfig's)")
    ap.add_argument("--solver-tol", type=float, default=None, help="GCSConfig.solver_tol (default: GCSConfig's)")
    ap.add_argument("--rounding-starts", type=int, default=None,
                    help="GCSConfig.rounding_starts: perturbed starts added to every rounding (default: GCSConfig's)")
    ap.add_argument("--polish-starts", type=int, default=None,
                    help="GCSConfig.polish_starts: perturbations of the best plan where its gap exceeds polish_gap")
    ap.add_argument("--mode-copies", type=int, default=1, help="GCSConfig.mode_copies: layers of the mode graph")
    ap.add_argument("--fallback-copies", type=int, default=None,
                    help="GCSConfig.fallback_copies: layers of the graph tried when no candidate rounds (0: none; "
                         "default: GCSConfig's)")
    ap.add_argument("--restriction", action="store_true",
                    help="GCSConfig.restriction: round each path from its convex restriction, not from the whole "
                         "graph's relaxed values (off by default, as in GCSConfig)")
    ap.add_argument("--restriction-starts", action=argparse.BooleanOptionalAction, default=None,
                    help="GCSConfig.restriction_starts: round each path from the graph's values and from its convex "
                         "restriction's, in one CRISP batch (default: GCSConfig's, on)")
    ap.add_argument("--tight-candidates", action="store_true",
                    help="GCSConfig.tight_candidates: also round the tight relaxation's candidate paths")
    ap.add_argument("--exact-bounds", action=argparse.BooleanOptionalAction, default=None,
                    help="CRISPConfig.exact_bounds in the rounding (default: GCSConfig's, on)")
    ap.add_argument("--qp-solver", default=None, choices=("clarabel", "piqp", "proxsuite", "osqp"),
                    help="CRISPConfig.qp_solver in the rounding (default: GCSConfig's crisp settings, Clarabel)")
    ap.add_argument("--relaxation-threads", type=int, default=None,
                    help="GCSConfig.relaxation_threads: relaxations solved at once (default: the CPUs available)")
    ap.add_argument("--ranked-paths", type=int, default=None,
                    help="GCSConfig.ranked_paths: also round this many one-push paths with the cheapest restrictions")
    ap.add_argument("--chain-slack", type=int, default=None, help="GCSConfig.chain_slack (default: GCSConfig's)")
    ap.add_argument("--ranked-solves", type=int, default=None, help="GCSConfig.ranked_solves (default: GCSConfig's)")
    ap.add_argument("--lifted-rotations", action=argparse.BooleanOptionalAction, default=None,
                    help="GCSConfig.lifted_rotations: the chain graph's contact modes with lifted turns (default: on)")
    ap.add_argument("--bound-only", action="store_true",
                    help="the relaxations' bound alone (GCSPlanner.bound), no rounding; with --plans, the gap of the "
                         "cheapest earlier plan per pair against it")
    ap.add_argument("--plans", default=None,
                    help="comma-separated JSON files of earlier runs (their rows' rounded_cost per pair), for --bound-only")
    ap.add_argument("--only", default=None, help="comma-separated pair indices to run (of the --pairs drawn)")
    ap.add_argument("--json")
    a = ap.parse_args(argv)
    only = None if a.only is None else {int(v) for v in a.only.split(",")}
    task = load_task(a.task)
    try:
        # options left unset keep GCSConfig's defaults
        extra = {k: v for k, v in (("contact_knots", a.contact_knots), ("solver_tol", a.solver_tol),
                                   ("fallback_copies", a.fallback_copies),
                                   ("rounding_starts", a.rounding_starts), ("polish_starts", a.polish_starts),
                                   ("restriction_starts", a.restriction_starts), ("ranked_paths", a.ranked_paths),
                                   ("chain_slack", a.chain_slack), ("ranked_solves", a.ranked_solves),
                                   ("relaxation_threads", a.relaxation_threads),
                                   ("lifted_rotations", a.lifted_rotations))
                 if v is not None}
        if a.tight_candidates:
            extra["tight_candidates"] = True
        crisp = {**({} if a.exact_bounds is None else {"exact_bounds": a.exact_bounds}),
                 **({} if a.qp_solver is None else {"qp_solver": a.qp_solver})}
        if crisp:
            extra["crisp"] = {**GCSConfig().crisp, **crisp}
        planner = GCSPlanner.from_task(task, GCSConfig(candidates=a.candidates, mode_copies=a.mode_copies,
                                                       restriction=a.restriction, **extra))
    except ValueError as exc:
        print(f"{task.name}: not planned: {exc}")
        return []
    rows = []
    warnings.simplefilter("ignore")  # cvxpy's notes on gcsopt's expressions
    if a.bound_only:
        return bound_only(a, planner, task, only)
    for i, (start, finger, goal) in enumerate(tqdm(pairs(a.pairs, planner.geom.radius, a.seed), desc=task.name)):
        if only is not None and i not in only:
            continue
        try:
            plan = planner.plan(start, finger, goal)
        except ValueError as exc:
            rows.append(dict(pair=i, status=f"refused: {exc}", success=False))
            continue
        rows.append(dict(pair=i, start=start.tolist(), finger=finger.tolist(), goal=goal.tolist(), status=plan.status,
                         success=plan.success, modes=plan.modes, relaxed_cost=plan.relaxed_cost,
                         rounded_cost=plan.rounded_cost, gap=plan.gap, relaxation_time=plan.relaxation_time,
                         rounding_time=plan.rounding_time, candidates=len(plan.candidates), layers=plan.layers,
                         restricted_cost=next((c.get("restricted_cost") for c in plan.candidates
                                               if c.get("path") == plan.modes), None),
                         origin=next((c.get("origin") for c in plan.candidates if c.get("path") == plan.modes), None),
                         path_bound=plan.path_bound, certified_gap=plan.certified_gap,
                         solver_status=plan.solver_status))
    ok = [r for r in rows if r["success"]]
    relaxed = [r for r in rows if "relaxation_time" in r]
    print(f"machine: {machine()}")
    print(f"{task.name}: {len(rows)} pairs, rounding success {len(ok)}/{len(rows)}")
    if relaxed:
        for key in ("relaxation_time", "rounding_time"):
            v = np.array([r[key] for r in relaxed])
            print(f"  {key:16s} mean {v.mean():7.2f} s  median {np.median(v):7.2f} s  max {v.max():7.2f} s")
    if ok:
        g = 100 * np.array([r["gap"] for r in ok])
        print(f"  gap              mean {g.mean():6.1f} %  median {np.median(g):6.1f} %  max {g.max():6.1f} %")
        c = 100 * np.array([r["certified_gap"] for r in ok if np.isfinite(r["path_bound"])])
        if len(c):
            print(f"  certified gap    mean {c.mean():6.1f} %  median {np.median(c):6.1f} %  max {c.max():6.1f} %"
                  f"  (against the paths' bound where higher; {len(c)} plans)")
        modes = np.array([sum(m.startswith("contact") for m in r["modes"]) for r in ok])
        print(f"  contact modes per plan: {np.bincount(modes).tolist()} (count of plans with 0, 1, 2, ... modes)")
        deeper = sum(r["layers"] > a.mode_copies for r in ok)
        if deeper:
            print(f"  plans from the fallback graph ({planner.cfg.fallback_copies} layers): {deeper}")
    if a.json:
        write_json(a.json, dict(task=task.name, machine=machine(), rows=rows))
    return rows


if __name__ == "__main__":
    main()
