"""Contact modes of planar pushing with a point finger, each owning its convex set.

The object is a polygon (convex, or non-convex when one region per face keeps clear of it: the Tee) (vertices counter-clockwise about its centre of mass, m) resting on
the table; the finger is a disk of radius ``r``. A **face-contact mode** (one per face) has N knots
with, per knot, the contact location ``lambda`` on the face, the rotation ``(c, s) = (cos th, sin th)``
and the position ``p``, and per interval the normal and friction forces ``(c_n, c_f)`` of the finger
on the object (body frame, sticking: ``|c_f| <= mu_p c_n``). Quasi-static with the ellipsoidal limit
surface (ANCHORS section 2): the body twist is proportional to the body wrench,

    p_{k+1} - p_k = h R_k f_B / f_max^2,   c_k s_{k+1} - s_k c_{k+1} = h tau / tau_max^2,

with ``tau = p_c x f_B`` and ``c^2 + s^2 = 1`` per knot: a QCQP, relaxed by :func:`qcqp.shor_constraints`.
A **non-collision mode** (one per face) lets the finger move around the resting object through the
half-plane outside that face, cut back at concave corners (a linear set in the object's frame, so the
mode is convex as it is).
The cost is the seed's kinetic energy: ``k_v |p_{k+1} - p_k|^2 + k_w |r_{k+1} - r_k|^2`` in contact
(``k_v = m / 2h``, ``k_w = I / 4h``) and ``k_f |f_{k+1} - f_k|^2`` for the finger in free motion.

Every mode exposes its first and last **boundary** ``(p_x, p_y, c, s, f_x, f_y)`` (``f``: the finger
centre in the object frame) as affine cvxpy expressions: the graph's edges equate them.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .qcqp import QCQP, SparseMoments


@dataclass
class PolygonGeometry:
    """A simple polygon's faces: vertices ``v (V, 2)`` (CCW, m, about the centre of mass), edge vectors
    ``e``, unit tangents ``t``, outward normals ``n`` and offsets ``d = n . v`` (m); ``concave[i]``:
    vertex i is a reflex (inward) corner.

    Convex polygons get the paper's non-collision regions, the half-plane outside each face. For a
    non-convex one (the Tee) a face's half-plane can hold the object itself, so a region is cut back
    at the face's concave ends (the finger stays a radius from the neighbouring face's line) and every
    region is checked against the object's convex pieces: a shape whose regions still meet it (a deep
    U, say) is refused with a message."""

    vertices: np.ndarray

    def __post_init__(self):
        v = np.asarray(self.vertices, dtype=np.float64)
        if v.ndim != 2 or v.shape[1] != 2 or len(v) < 3:
            raise ValueError(f"vertices must be a (V >= 3, 2) array, got shape {v.shape}")
        if not np.all(np.isfinite(v)):
            raise ValueError("vertices must be finite")
        e = np.roll(v, -1, axis=0) - v
        if np.any(np.linalg.norm(e, axis=1) < 1e-9):
            raise ValueError("vertices must not repeat (a face of zero length)")
        area = 0.5 * float((v[:, 0] * np.roll(v, -1, 0)[:, 1] - np.roll(v, -1, 0)[:, 0] * v[:, 1]).sum())
        if area <= 0:
            raise ValueError("vertices must be counter-clockwise, got a clockwise polygon")
        # turn at vertex i, between face i - 1 and face i
        ep = np.roll(e, 1, axis=0)
        cross = ep[:, 0] * e[:, 1] - ep[:, 1] * e[:, 0]
        self.vertices = v
        self.e = e
        self.length = np.linalg.norm(e, axis=1)
        self.t = e / self.length[:, None]
        self.n = np.stack((self.t[:, 1], -self.t[:, 0]), axis=1)
        self.d = (self.n * v).sum(1)
        self.concave = cross < -1e-12
        self.convex = not self.concave.any()
        if self.convex and np.any(self.d <= 0):
            raise ValueError("the centre of mass (the origin) must lie inside the polygon")
        self._regions_checked: dict = {}  # (radius, bound) -> why a region meets the object, or None

    @property
    def faces(self) -> int:
        return len(self.vertices)

    @property
    def radius(self) -> float:
        return float(np.linalg.norm(self.vertices, axis=1).max())

    def inertia(self, mass: float) -> float:
        """Polar moment of inertia about the centroid of a uniform lamina, kg m^2."""
        v, w = self.vertices, np.roll(self.vertices, -1, axis=0)
        cr = v[:, 0] * w[:, 1] - w[:, 0] * v[:, 1]
        area = cr.sum() / 2
        j = (cr * ((v ** 2).sum(1) + (v * w).sum(1) + (w ** 2).sum(1))).sum() / 12
        return float(mass * j / area)

    def finger_on_face(self, i: int, lam, radius: float):
        """Finger centre (object frame) touching face ``i`` at ``lam in [0, 1]``: ``v + lam e + r n``."""
        return self.vertices[i] + np.multiply.outer(lam, self.e[i]) + radius * self.n[i]

    def lam_bounds(self, radius: float) -> tuple[np.ndarray, np.ndarray]:
        """Contact locations a finger of ``radius`` reaches on each face: ``[lo, hi]`` in [0, 1], cut by
        a radius at concave ends (where the neighbouring face stands in the way)."""
        lo = np.where(self.concave, radius / self.length, 0.0)
        hi = 1.0 - np.where(np.roll(self.concave, -1), radius / self.length, 0.0)
        if np.any(lo >= hi):
            bad = int(np.nonzero(lo >= hi)[0][0])
            raise ValueError(f"face {bad} ({self.length[bad]:.4f} m) is too short for a finger of radius {radius} m "
                             f"between its concave corners")
        return lo, hi

    def region(self, i: int, radius: float) -> tuple[np.ndarray, np.ndarray]:
        """Non-collision region of face ``i`` in the object frame: ``A f >= b``, ``A (m, 2)``."""
        A, b = [self.n[i]], [self.d[i] + radius]
        if self.concave[i]:  # the face's start: stay a radius along the face from the corner
            A.append(self.t[i])
            b.append(float(self.t[i] @ self.vertices[i]) + radius)
        if self.concave[(i + 1) % self.faces]:
            A.append(-self.t[i])
            b.append(-float(self.t[i] @ self.vertices[(i + 1) % self.faces]) + radius)
        return np.array(A), np.array(b)

    def regions_of(self, f: np.ndarray, radius: float) -> list[int]:
        """Faces whose non-collision region holds the finger centre ``f (2,)``."""
        out = []
        for j in range(self.faces):
            A, b = self.region(j, radius)
            if np.all(A @ f >= b - 1e-9):
                out.append(j)
        return out

    def check_regions(self, radius: float, bound: float) -> None:
        """Every face's region (within ``|f|_inf <= bound``) clear of the object grown by ``radius``
        (each convex piece offset by it, a superset of the true growth); raises ValueError if not."""
        if self.convex:
            return  # a half-plane outside a face of a convex polygon never meets it
        key = (float(radius), float(bound))  # (every graph built checks: the Tee's are 16 LPs)
        if key not in self._regions_checked:
            self._regions_checked[key] = self._region_conflict(radius, bound)
        if self._regions_checked[key] is not None:
            raise ValueError(self._regions_checked[key])

    def _region_conflict(self, radius: float, bound: float) -> str | None:
        """Why a face's region meets the grown object (:meth:`check_regions`), or None."""
        from scipy.optimize import linprog

        from ...polygons import convex_pieces

        pieces = []
        for P in convex_pieces(self.vertices):
            E = np.roll(P, -1, 0) - P
            N = np.stack((E[:, 1], -E[:, 0]), 1) / np.linalg.norm(E, axis=1, keepdims=True)
            pieces.append((N, (N * P).sum(1) + radius))
        for i in range(self.faces):
            A, b = self.region(i, radius)
            for N, c in pieces:
                # max s: A f >= b + s, N f <= c - s: s > 0 means the region enters the grown piece
                res = linprog([0, 0, -1], A_ub=np.vstack((np.hstack((-A, np.ones((len(A), 1)))),
                                                          np.hstack((N, np.ones((len(N), 1)))))),
                              b_ub=np.concatenate((-b, c)), bounds=[(-bound, bound)] * 2 + [(None, 1.0)], method="highs")
                if res.status == 0 and -res.fun > 1e-7:
                    return (f"face {i}'s non-collision region meets the object: this shape needs a finer "
                            f"free-space decomposition than one region per face")
        return None


@dataclass
class ModeConstants:
    """Physical constants shared by the modes (SI)."""

    mass: float
    f_max: float           # mu m g, N
    tau_max: float         # f_max r c, N m
    finger_radius: float   # m
    finger_friction: float
    inertia: float         # kg m^2
    workspace: tuple       # (x_min, x_max, y_min, y_max) of the object's position, m
    force_max: float       # N, bound on c_n (keeps the relaxation bounded)
    finger_bound: float    # m, |f|_inf bound of the finger in the object frame in free motion
    finger_weight: float   # k_f of the free motion, per m^2


BOUNDARY = ("px", "py", "c", "s", "fx", "fy")


class ContactMode:
    """Face ``face`` in sticking contact for ``knots`` knots over ``duration`` s: a QCQP and its Shor set."""

    kind = "contact"

    def __init__(self, geom: PolygonGeometry, face: int, k: ModeConstants, knots: int = 4, duration: float = 2.0,
                 name: str | None = None, lifted: bool = False):
        """``lifted``: each interval's turn also as variables of its block (:meth:`_lift`): the same plans,
        a tighter relaxation, about twice the solve time."""
        if knots < 2:
            raise ValueError(f"knots must be >= 2, got {knots}")
        self.geom, self.face, self.k, self.knots, self.duration = geom, face, k, knots, duration
        self.h = duration / (knots - 1)
        self.name = name or f"contact_{face}"
        self.lifted = bool(lifted)
        self.qcqp = self._build()

    def _build(self) -> QCQP:
        g, k, i, N, h = self.geom, self.k, self.face, self.knots, self.h
        lam_lo, lam_hi = (float(x[i]) for x in g.lam_bounds(k.finger_radius))
        q = QCQP()
        lam = [q.var(f"lam{j}") for j in range(N)]
        c = [q.var(f"c{j}") for j in range(N)]
        s = [q.var(f"s{j}") for j in range(N)]
        px = [q.var(f"px{j}") for j in range(N)]
        py = [q.var(f"py{j}") for j in range(N)]
        cn = [q.var(f"cn{j}") for j in range(N - 1)]
        cf = [q.var(f"cf{j}") for j in range(N - 1)]
        v, e, t, nin = g.vertices[i], g.e[i], g.t[i], -g.n[i]
        a = h / k.f_max ** 2
        b = h / k.tau_max ** 2
        x0, x1, y0, y1 = k.workspace
        mu = k.finger_friction
        for j in range(N):
            q.add_eq("so2", {(0, 0): -1.0, (c[j], c[j]): 1.0, (s[j], s[j]): 1.0})
            q.add_lin(f"@{j}", {0: -lam_lo, lam[j]: 1.0})
            q.add_lin(f"@{j}", {0: lam_hi, lam[j]: -1.0})
            for var, lo, hi in ((c[j], -1, 1), (s[j], -1, 1), (px[j], x0, x1), (py[j], y0, y1)):
                q.add_lin(f"@{j}", {0: -lo, var: 1.0})
                q.add_lin(f"@{j}", {0: hi, var: -1.0})
        for j in range(N - 1):
            # p_{k+1} - p_k = a R_k f_B: world-frame, so the bilinear terms are rotation x force, both
            # tightly bounded (the body-frame form R_k'(p_{k+1} - p_k) = a f_B pairs the rotation with
            # the positions, whose McCormick bounds span the workspace; on six box problems the two
            # gave about the same bounds)
            Rf = [{}, {}]
            for var, coef_x, coef_y in ((cn[j], nin[0], nin[1]), (cf[j], t[0], t[1])):
                # R f = (c fx - s fy, s fx + c fy)
                Rf[0][(c[j], var)] = Rf[0].get((c[j], var), 0.0) + coef_x
                Rf[0][(s[j], var)] = Rf[0].get((s[j], var), 0.0) - coef_y
                Rf[1][(s[j], var)] = Rf[1].get((s[j], var), 0.0) + coef_x
                Rf[1][(c[j], var)] = Rf[1].get((c[j], var), 0.0) + coef_y
            for pos, row in ((px, Rf[0]), (py, Rf[1])):
                terms = {(0, pos[j + 1]): 1.0, (0, pos[j]): -1.0}
                for key, val in row.items():
                    terms[key] = terms.get(key, 0.0) - a * val
                q.add_eq("force_balance", _ordered(terms))
            # redundant forms of the same law, exact on SO(2) but not implied in the relaxation (they
            # cut off relaxed plans that turn the push's direction through mixed rotations): the body
            # frame R_k'(p_{k+1} - p_k) = a f_B, and |p_{k+1} - p_k|^2 = a^2 (c_n^2 + c_f^2)
            fB = [{cn[j]: nin[0], cf[j]: t[0]}, {cn[j]: nin[1], cf[j]: t[1]}]
            dpx = {(c[j], px[j + 1]): 1.0, (c[j], px[j]): -1.0, (s[j], py[j + 1]): 1.0, (s[j], py[j]): -1.0}
            dpy = {(s[j], px[j + 1]): -1.0, (s[j], px[j]): 1.0, (c[j], py[j + 1]): 1.0, (c[j], py[j]): -1.0}
            for row, f in ((dpx, fB[0]), (dpy, fB[1])):
                terms = dict(row)
                for var, coef in f.items():
                    terms[(0, var)] = terms.get((0, var), 0.0) - a * coef
                q.add_eq("force_balance_body", _ordered(terms))
            q.add_eq("speed", _ordered({(px[j + 1], px[j + 1]): 1.0, (px[j], px[j]): 1.0, (px[j], px[j + 1]): -2.0,
                                        (py[j + 1], py[j + 1]): 1.0, (py[j], py[j]): 1.0, (py[j], py[j + 1]): -2.0,
                                        (cn[j], cn[j]): -a * a, (cf[j], cf[j]): -a * a}))
            # tau = p_c x f_B, p_c = v + lam e: c_n (v x n_in) + c_f (v x t) + lam c_n (e x n_in)
            vxn, vxt, exn = _cross(v, nin), _cross(v, t), _cross(e, nin)
            terms = {(c[j], s[j + 1]): 1.0, (s[j], c[j + 1]): -1.0,
                     (0, cn[j]): -b * vxn, (0, cf[j]): -b * vxt, (lam[j], cn[j]): -b * exn}
            q.add_eq("torque_balance", _ordered(terms))
            # cos of the turn per interval >= 0: the rotation law fixes only its sine, so without this
            # a knot can turn by pi - dtheta instead of dtheta (the rounding found such plans, and the
            # relaxation is tighter with it)
            q.add_ineq("turn", {(c[j], c[j + 1]): 1.0, (s[j], s[j + 1]): 1.0})
            q.add_lin(f"@{j}", {cn[j]: 1.0})
            q.add_lin(f"@{j}", {0: k.force_max, cn[j]: -1.0})
            q.add_lin(f"@{j}", {cn[j]: mu, cf[j]: -1.0})
            q.add_lin(f"@{j}", {cn[j]: mu, cf[j]: 1.0})
            kv, kw = k.mass / (2 * h), k.inertia / (4 * h)
            for var, w in ((px, kv), (py, kv), (c, kw), (s, kw)):
                q.add_cost({(var[j + 1], var[j + 1]): w, (var[j], var[j]): w, (var[j], var[j + 1]): -2 * w})
        self.idx = dict(lam=lam, c=c, s=s, px=px, py=py, cn=cn, cf=cf)
        if self.lifted:
            self._lift(q)
        return q

    def _lift(self, q: QCQP) -> None:
        """Per interval j, three more variables: ``w = lam c_n`` (so the torque is linear in the block) and
        the turn ``(cd, sd) = (cos, sin)`` of the step, with

            sd = h tau / tau_max^2 (linear),  cd^2 + sd^2 >= 1,  0 <= cd <= 1,  |sd| <= 1,
            r_{j+1} = R(cd, sd) r_j,  c_j c_{j+1} + s_j s_{j+1} = cd,  lo c_n <= w <= hi c_n.

        All hold on every plan of the QCQP. In the plain relaxation a mode's rotation moves through mixed
        moments (its first moments cross the unit disk's inside, |(c, s)| down to 0.03) with steps whose
        mean sine, the torque, stays near zero, so the object turns with hardly any force. Here the linear
        torque's products with the block's variables tie each step's turn to the forces and to the rotation
        it turns, which raises the bound (``docs/design/gcs_planner.md``)."""
        g, k, i, N, h = self.geom, self.k, self.face, self.knots, self.h
        lam_lo, lam_hi = (float(x[i]) for x in g.lam_bounds(k.finger_radius))
        v, e, t, nin = g.vertices[i], g.e[i], g.t[i], -g.n[i]
        b = h / k.tau_max ** 2
        vxn, vxt, exn = _cross(v, nin), _cross(v, t), _cross(e, nin)
        I = self.idx
        lifted = {"w": [], "cd": [], "sd": []}
        for j in range(N - 1):
            for name in lifted:
                lifted[name].append(q.var(f"{name}{j}"))
            w, cd, sd = (lifted[name][-1] for name in ("w", "cd", "sd"))
            lam, cn, cf = I["lam"][j], I["cn"][j], I["cf"][j]
            cj, sj, cj1, sj1 = I["c"][j], I["s"][j], I["c"][j + 1], I["s"][j + 1]
            q.add_eq("lift_w", _ordered({(0, w): 1.0, (lam, cn): -1.0}))
            q.add_lin(f"@{j}", {w: 1.0, cn: -lam_lo})
            q.add_lin(f"@{j}", {w: -1.0, cn: lam_hi})
            q.add_lin_eq("lift_torque", {sd: 1.0, cn: -b * vxn, cf: -b * vxt, w: -b * exn})
            # (the side of cd^2 + sd^2 = 1 that matters: with cd <= 1 it gives cd >= 1 - sd^2, a turn only
            # with torque. As an equality Clarabel stopped 0.5 % above a box pair's optimum, AlmostSolved)
            q.add_ineq("lift_so2", {(0, 0): -1.0, (cd, cd): 1.0, (sd, sd): 1.0})
            for row in ({cd: 1.0}, {0: 1.0, cd: -1.0}, {0: 1.0, sd: -1.0}, {0: 1.0, sd: 1.0}):
                q.add_lin(f"@{j}", row)
            q.add_eq("lift_compose", _ordered({(0, cj1): 1.0, (cd, cj): -1.0, (sd, sj): 1.0}))
            q.add_eq("lift_compose", _ordered({(0, sj1): 1.0, (sd, cj): -1.0, (cd, sj): -1.0}))
            q.add_eq("lift_cos", _ordered({(cj, cj1): 1.0, (sj, sj1): 1.0, (0, cd): -1.0}))
        I.update(lifted)

    # --- the convex set ------------------------------------------------------------------------
    def cliques(self) -> list[list[int]]:
        """One clique per interval: knot j, knot j + 1 and the forces of interval j (and, lifted, its turn
        variables). Every term of the QCQP lives in one of them, so the chain of 13 x 13 (16 x 16) blocks
        is as tight as the full moment matrix."""
        I, N = self.idx, self.knots
        knot = lambda j: [I[k][j] for k in ("lam", "c", "s", "px", "py")]  # noqa: E731
        lifted = lambda j: [I[k][j] for k in ("w", "cd", "sd")] if self.lifted else []  # noqa: E731
        return [knot(j) + knot(j + 1) + [I["cn"][j], I["cf"][j]] + lifted(j) for j in range(N - 1)]

    def conic_key(self) -> tuple:
        """What this mode's convex set depends on (see conic_cache.py), for one geometry."""
        return ("contact", self.face, self.knots, self.duration, self.lifted, repr(self.k))

    def add_to(self, vertex, constraints: bool = True):
        """Declare the block moment matrices on a gcsopt vertex with the relaxation's constraints and cost
        (``constraints=False``: the variables only, for a vertex that shares an identical mode's conic form)."""
        mom = SparseMoments(self.qcqp, self.cliques())
        mom.variables(vertex.add_variable)
        if constraints and hasattr(vertex, "direct"):  # (conic_cache.SharedConicVertex: compiled without cvxpy)
            vertex.direct = lambda: mom.conic_program(vertex.name, vertex.binary_variable)
        elif constraints:
            vertex.add_constraints(mom.constraints())
            vertex.add_cost(mom.cost())
        return mom

    def boundary(self, mom, which: str):
        """``(px, py, c, s, fx, fy)`` at the first (``"in"``) or last (``"out"``) knot, affine in the blocks."""
        import cvxpy as cp

        j = 0 if which == "in" else self.knots - 1
        I = self.idx
        f = self.geom.finger_on_face(self.face, 0.0, self.k.finger_radius)
        lam = mom.first(I["lam"][j])
        e = self.geom.e[self.face]
        return cp.hstack((mom.first(I["px"][j]), mom.first(I["py"][j]), mom.first(I["c"][j]), mom.first(I["s"][j]),
                          f[0] + lam * e[0], f[1] + lam * e[1]))

    def values(self, mom) -> dict:
        """Per-knot relaxed values (first moments) after a solve."""
        y = mom.first_values()
        return {key: y[np.asarray(ix) - 1] for key, ix in self.idx.items()}


class FreeMode:
    """The finger moves through the half-plane outside face ``face`` while the object rests."""

    kind = "free"

    def __init__(self, geom: PolygonGeometry, face: int, k: ModeConstants, knots: int = 2, duration: float = 1.0,
                 name: str | None = None, pose=None):
        """``pose``: the object's resting pose ``(p_x, p_y, c, s)`` where it is known (before the first
        push it is the start's): the set then holds it fixed instead of leaving it to the edges."""
        if knots < 2:
            raise ValueError(f"knots must be >= 2, got {knots}")
        self.geom, self.face, self.k, self.knots, self.duration = geom, face, k, knots, duration
        self.h = duration / (knots - 1)
        self.name = name or f"free_{face}"
        self.fixed_pose = None if pose is None else np.asarray(pose, dtype=np.float64).reshape(4)

    def conic_key(self) -> tuple:
        """What this mode's convex set depends on (see conic_cache.py), for one geometry."""
        pose = None if self.fixed_pose is None else tuple(self.fixed_pose.tolist())
        return ("free", self.face, self.knots, self.duration, pose, repr(self.k))

    def add_to(self, vertex, constraints: bool = True):
        import cvxpy as cp

        k, g, i = self.k, self.geom, self.face
        pose = vertex.add_variable(4)
        f = vertex.add_variable((self.knots, 2))
        self.pose, self.f = pose, f
        if not constraints:
            return pose, f
        x0, x1, y0, y1 = k.workspace
        cons = [pose[0] >= x0, pose[0] <= x1, pose[1] >= y0, pose[1] <= y1,
                cp.norm(pose[2:4]) <= 1,
                cp.abs(f) <= k.finger_bound]
        A, b = g.region(i, k.finger_radius)
        cons += [f @ A.T >= b[None, :]]
        if self.fixed_pose is not None:
            cons.append(pose == self.fixed_pose)
        vertex.add_constraints(cons)
        vertex.add_cost(k.finger_weight * cp.sum_squares(f[1:] - f[:-1]))
        self.pose, self.f = pose, f
        return pose, f

    def boundary(self, vars_, which: str):
        import cvxpy as cp

        pose, f = vars_
        j = 0 if which == "in" else self.knots - 1
        return cp.hstack((pose, f[j]))


def _cross(a, b) -> float:
    return float(a[0] * b[1] - a[1] * b[0])


def _ordered(terms: dict) -> dict:
    """Keys (i, j) with i <= j, summed."""
    out: dict = {}
    for (i, j), v in terms.items():
        key = (i, j) if i <= j else (j, i)
        out[key] = out.get(key, 0.0) + v
    return out
