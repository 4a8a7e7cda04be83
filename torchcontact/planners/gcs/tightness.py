"""The seed's tightness study: how exact is the semidefinite relaxation of one contact mode?

The study's measurements (``torchcontact gcs-tightness --out DIR`` writes them with
:mod:`torchcontact.studies`):

- the flip-up of a triangle, a box and a pentagon (1 kg, centre of mass 0.2 m from every vertex,
  forces reported against the reference force m g) about their bottom-right corner, for goals at 30,
  60 and 90 % of the angle where the centre of mass passes over the pivot: the rank of the relaxed
  moment matrix (second over first eigenvalue) and the worst violation of force balance, torque
  balance, SO(2) and Newton's third law at its first moments;
- the seed's minimal SO(2) problem, ``min sum |x_{k+1} - x_k|^2  s.t. |x_k|^2 = 1`` with fixed ends:
  its semidefinite relaxation against the naive second-order-cone relaxation ``|x_k| <= 1``.
"""
from __future__ import annotations

import math

import numpy as np

from .flipup import VIOLATIONS, FlipUpProblem, balance_angle, default_flip, regular_polygon, solve_flipup
from .qcqp import QCQP, rank_one_ratio, solve_shor

SHAPES = {"triangle": 3, "box": 4, "pentagon": 5}


def so2_qcqp(d: int, theta: float) -> QCQP:
    """``min sum |x_{k+1} - x_k|^2  s.t. |x_k|^2 = 1``, x_0 at angle 0 and x_d at ``theta``; the
    variables are (c_k, s_k) in order."""
    q = QCQP()
    xs = [(q.var(f"c{k}"), q.var(f"s{k}")) for k in range(d + 1)]
    for c, s in xs:
        q.add_eq("so2", {(0, 0): -1.0, (c, c): 1.0, (s, s): 1.0})
    for (c0, s0), (c1, s1) in zip(xs[:-1], xs[1:]):
        q.add_cost({(c1, c1): 1, (c0, c0): 1, (c0, c1): -2, (s1, s1): 1, (s0, s0): 1, (s0, s1): -2})
    for (c, s), ang in ((xs[0], 0.0), (xs[-1], theta)):
        q.add_lin_eq("end", {0: -math.cos(ang), c: 1.0})
        q.add_lin_eq("end", {0: -math.sin(ang), s: 1.0})
    return q


def so2_minimal(d: int = 3, theta: float = 2.0):
    """The minimal SO(2) problem with ``d`` segments from angle 0 to ``theta``: the SDP relaxation's
    points, cost and rank ratio, the SOCP relaxation's points and cost, and the true optimum."""
    import cvxpy as cp

    status, cost, X, y = solve_shor(so2_qcqp(d, theta))
    P = cp.Variable((d + 1, 2))
    cons = [cp.norm(P, axis=1) <= 1, P[0] == [1.0, 0.0], P[-1] == [math.cos(theta), math.sin(theta)]]
    socp = cp.Problem(cp.Minimize(cp.sum_squares(P[1:] - P[:-1])), cons)
    socp.solve(solver="CLARABEL")
    return dict(status=status, sdp_cost=cost, sdp_points=y.reshape(-1, 2).tolist(), sdp_rank_ratio=rank_one_ratio(X),
                socp_cost=float(socp.value), socp_points=P.value.tolist(),
                optimum=d * (2 * math.sin(theta / (2 * d))) ** 2)


def study(fractions=(0.3, 0.6, 0.9), knots: int = 5, friction: float = 1.0, progress: bool = True) -> dict:
    """Run the flip-ups and the minimal problem; ``friction`` is both the finger's and the ground's (at
    0.5 the triangle cannot be held at rest by a finger on its left face: the relaxation says infeasible)."""
    from tqdm import tqdm

    rows = []
    jobs = [(name, f) for name in SHAPES for f in fractions]
    for name, frac in tqdm(jobs, desc="flip-ups", disable=not progress):
        v = regular_polygon(SHAPES[name], 0.2)
        pivot, face = default_flip(v)
        goal = frac * balance_angle(v, pivot)
        pr = FlipUpProblem(v, pivot, face, knots=knots, theta_goal=goal, finger_friction=friction,
                           ground_friction=friction)
        r = solve_flipup(pr)
        rows.append(dict(shape=name, goal_fraction=frac, theta_goal=goal, status=r.status, cost=r.cost,
                         rank_ratio=r.rank_ratio, **{k: r.violations[k] for k in VIOLATIONS},
                         theta=r.theta.tolist(), finger_world=r.finger_world.tolist(),
                         com_world=r.com_world.tolist(), vertices=v.tolist(), pivot=pivot))
    return dict(flipups=rows, so2=so2_minimal(), knots=knots, friction=friction)


def markdown(res: dict) -> str:
    lines = ["| shape | goal (rad) | rank ratio | force balance | torque balance | SO(2) | third law |",
             "|---|---|---|---|---|---|---|"]
    for r in res["flipups"]:
        lines.append(f"| {r['shape']} | {r['theta_goal']:.3f} ({100 * r['goal_fraction']:.0f} %) | {r['rank_ratio']:.2e} | "
                     + " | ".join(f"{r[k]:.1e}" for k in VIOLATIONS) + " |")
    s = res["so2"]
    lines += ["", f"Minimal SO(2) problem (3 segments, 0 -> 2 rad): optimum {s['optimum']:.5f}; SDP "
              f"{s['sdp_cost']:.5f}, rank ratio {s['sdp_rank_ratio']:.1e} (points on the circle); SOCP "
              f"{s['socp_cost']:.5f} (points inside it: |x| = "
              + ", ".join(f"{np.linalg.norm(p):.3f}" for p in s["socp_points"]) + ")",
              "", "Violations at the relaxation's first moments: forces over m g, torque over m g r "
              "(r: the centre of mass to vertex distance), SO(2) |c^2 + s^2 - 1|."]
    return "\n".join(lines) + "\n"
