"""Flipping a polygon up about a corner with a finger, in the vertical plane: one contact mode's QCQP.

World frame: x horizontal, z up, gravity (0, -m g). The object (convex polygon, vertices CCW about the
centre of mass, m) pivots about vertex ``pivot`` held on the ground at ``pivot_world``; a finger
pushes face ``face`` at ``lambda in [0, 1]`` along it. Per knot k (quasi-static, no velocities):

- rotation ``(c, s)`` with ``c^2 + s^2 = 1`` (SO(2)),
- finger force ``f_F = c_n n_in + c_f t`` in the object frame, ``|c_f| <= mu_F c_n`` (sticking),
- ground force on the object in the world frame ``g = (g_x, g_z)``, ``|g_x| <= mu_G g_z``, and the same
  force in the object frame ``h``: Newton's third law across the two frames ``R h = g``,
- force balance in the world frame ``R f_F + g + (0, -m g) = 0``,
- torque balance about the centre of mass in the object frame ``p_F x f_F + v_pivot x h = 0``,
- every vertex on or above the ground (linear in (c, s) since the pivot is fixed).

The cost is the kinetic energy between knots, ``k |r_{k+1} - r_k|^2`` (the centre of mass moves with
the rotation: ``p = pivot - R v_pivot``), plus a small force regulariser so the forces are defined. All
constraints but the cones and bounds are bilinear: the Shor relaxation is exact iff its moment matrix
has rank one, and the first moments then satisfy every constraint. :func:`solve_flipup` reports both.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .modes import PolygonGeometry, _cross, _ordered
from .qcqp import QCQP, rank_one_ratio, solve_shor

VIOLATIONS = ("force_balance", "torque_balance", "so2", "third_law")


@dataclass
class FlipUpResult:
    """Relaxed solution of one flip-up: status, bound (J), rank ratio (second / first eigenvalue of the
    moment matrix), worst violations at the first moments (forces over m g, torque over m g r, SO(2)
    unitless), and per knot the angle (rad), finger contact point (world, m) and forces (N)."""

    status: str
    cost: float
    rank_ratio: float
    violations: dict
    theta: np.ndarray
    finger_world: np.ndarray
    finger_force: np.ndarray     # (N, 2) (c_n, c_f) object frame
    ground_force: np.ndarray     # (N, 2) world frame
    com_world: np.ndarray        # (N, 2)


class FlipUpProblem:
    """The flip-up QCQP for ``knots`` knots from angle ``theta_start`` to ``theta_goal`` (rad)."""

    def __init__(self, vertices, pivot: int, face: int, mass: float = 1.0, finger_friction: float = 0.5,
                 ground_friction: float = 0.5, gravity: float = 9.81, knots: int = 5, theta_start: float = 0.0,
                 theta_goal: float = -0.4, force_weight: float = 1e-3, contact_margin: float = 0.0):
        self.geom = PolygonGeometry(vertices)
        V = self.geom.faces
        if not 0 <= pivot < V or not 0 <= face < V:
            raise ValueError(f"pivot and face must index the {V} vertices / faces, got {pivot}, {face}")
        if pivot in (face, (face + 1) % V):
            raise ValueError(f"the finger's face {face} must not contain the pivot vertex {pivot}")
        if knots < 2:
            raise ValueError(f"knots must be >= 2, got {knots}")
        self.pivot, self.face, self.mass, self.knots = pivot, face, float(mass), int(knots)
        self.mu_f, self.mu_g, self.gravity = float(finger_friction), float(ground_friction), float(gravity)
        self.theta = (float(theta_start), float(theta_goal))
        self.force_weight = float(force_weight)
        # m kept free at both ends of the finger's face: a finger planned at a corner slips over it
        L = float(self.geom.length[face])
        if not 0 <= contact_margin < L / 2:
            raise ValueError(f"contact_margin must be in [0, {L / 2:.3f}) m (half the face), got {contact_margin!r}")
        self.lam_lo, self.lam_hi = contact_margin / L, 1 - contact_margin / L
        self.pivot_world = np.zeros(2)
        self.q = self._build()

    @property
    def weight(self) -> float:
        return self.mass * self.gravity

    def _build(self) -> QCQP:
        g, N, W = self.geom, self.knots, self.weight
        q = QCQP()
        I = {k: [] for k in ("c", "s", "lam", "cn", "cf", "gx", "gz", "hx", "hz")}
        for j in range(N):
            for k in I:
                I[k].append(q.var(f"{k}{j}"))
        v_p = g.vertices[self.pivot]
        e, t, nin, v0 = g.e[self.face], g.t[self.face], -g.n[self.face], g.vertices[self.face]
        Fmax = 10 * W
        r = g.radius
        Ig = g.inertia(self.mass)
        kw = Ig + self.mass * float(v_p @ v_p)  # rotation about the pivot: k |dr|^2 with I_pivot
        for j in range(N):
            c, s, lam, cn, cf, gx, gz, hx, hz = (I[k][j] for k in I)
            q.add_eq("so2", {(0, 0): -1.0, (c, c): 1.0, (s, s): 1.0})
            # R f_F with f_F = c_n n_in + c_f t: (c fx - s fy, s fx + c fy)
            Rf = [{(c, cn): nin[0], (c, cf): t[0], (s, cn): -nin[1], (s, cf): -t[1]},
                  {(s, cn): nin[0], (s, cf): t[0], (c, cn): nin[1], (c, cf): t[1]}]
            for axis, gvar, grav in ((0, gx, 0.0), (1, gz, -W)):
                terms = dict(Rf[axis])
                terms[(0, gvar)] = 1.0
                terms[(0, 0)] = grav
                q.add_eq("force_balance", _ordered(terms))
            # p_F x f_F, p_F = v0 + lam e: c_n (v0 x n_in) + c_f (v0 x t) + lam c_n (e x n_in); + v_p x h
            q.add_eq("torque_balance", _ordered({
                (0, cn): _cross(v0, nin), (0, cf): _cross(v0, t), (lam, cn): _cross(e, nin),
                (0, hz): v_p[0], (0, hx): -v_p[1]}))
            # R h - g = 0
            q.add_eq("third_law", _ordered({(c, hx): 1.0, (s, hz): -1.0, (0, gx): -1.0}))
            q.add_eq("third_law", _ordered({(s, hx): 1.0, (c, hz): 1.0, (0, gz): -1.0}))
            tag = f"@{j}"
            q.add_lin(tag, {0: -self.lam_lo, lam: 1.0})
            q.add_lin(tag, {0: self.lam_hi, lam: -1.0})
            q.add_lin(tag, {cn: 1.0})
            q.add_lin(tag, {0: Fmax, cn: -1.0})
            q.add_lin(tag, {cn: self.mu_f, cf: -1.0})
            q.add_lin(tag, {cn: self.mu_f, cf: 1.0})
            q.add_lin(tag, {gz: 1.0})
            q.add_lin(tag, {0: Fmax, gz: -1.0})
            q.add_lin(tag, {gz: self.mu_g, gx: -1.0})
            q.add_lin(tag, {gz: self.mu_g, gx: 1.0})
            for var in (hx, hz):
                q.add_lin(tag, {0: Fmax, var: 1.0})
                q.add_lin(tag, {0: Fmax, var: -1.0})
            for var in (c, s):
                q.add_lin(tag, {0: 1.0, var: 1.0})
                q.add_lin(tag, {0: 1.0, var: -1.0})
            # every vertex above the ground: z of pivot + R (v_i - v_p) >= 0
            for i in range(g.faces):
                if i == self.pivot:
                    continue
                d = g.vertices[i] - v_p
                q.add_lin(tag, {0: self.pivot_world[1], s: d[0], c: d[1]})
            wf = self.force_weight / W ** 2
            q.add_cost({(cn, cn): wf, (cf, cf): wf, (gx, gx): wf, (gz, gz): wf})
            if j + 1 < N:
                c1, s1 = I["c"][j + 1], I["s"][j + 1]
                q.add_cost({(c1, c1): kw, (c, c): kw, (c, c1): -2 * kw, (s1, s1): kw, (s, s): kw, (s, s1): -2 * kw})
        for j, th in ((0, self.theta[0]), (N - 1, self.theta[1])):
            q.add_lin_eq("end", {0: -math.cos(th), I["c"][j]: 1.0})
            q.add_lin_eq("end", {0: -math.sin(th), I["s"][j]: 1.0})
        self.idx = I
        self.r = r
        return q

    def values(self, y: np.ndarray) -> dict:
        return {k: y[np.asarray(ix) - 1] for k, ix in self.idx.items()}

    def violations(self, y: np.ndarray) -> dict:
        """Worst residual of each kind at ``y``, normalised: forces by m g, torque by m g r."""
        res = self.q.residuals(y)
        W = self.weight
        return {"force_balance": res.get("force_balance", 0.0) / W,
                "torque_balance": res.get("torque_balance", 0.0) / (W * self.r),
                "so2": res.get("so2", 0.0), "third_law": res.get("third_law", 0.0) / W}


def solve_flipup(problem: FlipUpProblem, **solver_kw) -> FlipUpResult:
    """The Shor relaxation of the flip-up (all pairwise products of the linear inequalities of a knot)."""
    status, cost, X, y = solve_shor(problem.q, products=lambda a, b: a == b, **solver_kw)
    if X is None:
        raise RuntimeError(f"the flip-up relaxation failed: solver status {status}")
    v = problem.values(y)
    th = np.arctan2(v["s"], v["c"])
    g = problem.geom
    R = np.stack((np.stack((np.cos(th), -np.sin(th)), -1), np.stack((np.sin(th), np.cos(th)), -1)), -2)
    vp = g.vertices[problem.pivot]
    com = problem.pivot_world - R @ vp
    pf = g.vertices[problem.face] + np.clip(v["lam"], 0, 1)[:, None] * g.e[problem.face]
    fw = com + (R @ pf[..., None])[..., 0]
    return FlipUpResult(status=status, cost=cost, rank_ratio=rank_one_ratio(X), violations=problem.violations(y),
                        theta=th, finger_world=fw, finger_force=np.stack((v["cn"], v["cf"]), 1),
                        ground_force=np.stack((v["gx"], v["gz"]), 1), com_world=com)


def regular_polygon(sides: int, radius: float = 0.2) -> np.ndarray:
    """CCW vertices of a regular polygon with a horizontal bottom face, circumradius ``radius`` (m)."""
    a0 = -math.pi / 2 - math.pi / sides
    return np.array([[radius * math.cos(a0 + 2 * math.pi * k / sides), radius * math.sin(a0 + 2 * math.pi * k / sides)]
                     for k in range(sides)])


def default_flip(vertices: np.ndarray) -> tuple[int, int]:
    """Pivot: the bottom face's right vertex; finger face: the leftmost face not touching the pivot
    (pushing it turns the object clockwise about the pivot, i.e. theta < 0)."""
    g = PolygonGeometry(vertices)
    bottom = int(np.argmin(g.n[:, 1]))
    ends = (bottom, (bottom + 1) % g.faces)
    pivot = max(ends, key=lambda i: g.vertices[i, 0])
    faces = [i for i in range(g.faces) if pivot not in (i, (i + 1) % g.faces)]
    face = min(faces, key=lambda i: g.n[i, 0])
    return pivot, face


def balance_angle(vertices: np.ndarray, pivot: int) -> float:
    """The (negative) angle at which the centre of mass is above the pivot: past it the object falls
    over by itself."""
    v = np.asarray(vertices)[pivot]
    # R(th) (-v) has zero x: -cos th v_x + sin th v_y = 0
    return float(math.atan(v[0] / v[1])) if v[1] != 0 else -math.pi / 2
