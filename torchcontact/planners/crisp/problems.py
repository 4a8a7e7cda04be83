"""Contact-implicit planar pushing problems for CRISP: the object moves quasi-statically under
contact forces (ellipsoidal limit surface, explicit Euler), complementarity written as CRISP does
(lambda >= 0, gap >= 0, -lambda gap >= 0; no smoothing).

- :class:`PushBoxNLP`: CRISP's push box exactly: u = [c_x, c_y, lambda_1..4], one force per face.
- :class:`PolygonFaceNLP`: any polygon (the Tee: 8 faces), one inward force per face.
- :class:`SDFPushNLP`: any SDF shape, one force along the inward SDF normal at c.

Every problem has x = (p_x m, p_y m, theta rad), cost w_goal |x_N - x*|^2 + w_force sum lambda^2
(the paper's 100 and 1e-3) and params ``{"goal": (B, 3)}``, optionally ``"rho" (B,)`` m and ``"f_max"
(B,)`` N in place of the limit surface's (per problem, differentiable: see ``sensitivity``).
"""
from __future__ import annotations

import itertools

import numpy as np
import torch

from ...dynamics.limit_surface import LimitSurface
from ...geometry import body_to_world2d, world_to_body2d
from ...dynamics.object_models import ROTATIONS, _euler  # the seed's explicit-Euler object model, shared with MPPI's tools
from ...sdf.base import SDF
from .nlp import TrajectoryNLP


def _pair_index(pairs, faces):
    """The faces of each exclusivity pair as two 0/1 selection matrices ``(faces, pairs)``: the
    products -lambda_i lambda_j of all pairs in three ops instead of three per pair (a Tee has 28
    pairs). Matrices, not index tensors: under CRISP's batched backward the gradient of an indexing
    op runs once per output row."""
    sel = torch.zeros(2, faces, len(pairs), dtype=torch.float64)
    for k, (i, j) in enumerate(pairs):
        sel[0, i, k] = sel[1, j, k] = 1.0
    return sel[0], sel[1]


class _PlanarPushNLP(TrajectoryNLP):
    constant_hessian = True  # w_goal |x_N - x*|^2 + w_force sum lambda^2, lambda a part of u
    required_params = ("goal",)  # (B, 3) the goal pose in the start frame
    nx = 3

    def __init__(self, ls: LimitSurface, dt: float, w_goal: float = 100.0, w_force: float = 1e-3,
                 w_goal_theta: float | None = None, max_force: float | None = None, contact_margin: float = 0.0,
                 rotation: str = "paper"):
        self.ls, self.dt = ls, float(dt)
        # "paper": CRISP's rotation rate tau / (mu m g c r); "limit_surface": the ellipsoidal limit
        # surface's tau / (mu m g (c r)^2), the one the object obeys (see dynamics.object_models)
        if rotation not in ROTATIONS:
            raise ValueError(f"rotation must be one of {ROTATIONS}, got {rotation!r}")
        self.rotation = rotation
        # optional inset (m) of a face's contacts from its ends: a pusher executing the plan slips off
        # a corner; 0 is CRISP's formulation
        self.margin = float(contact_margin)
        if self.margin < 0:
            raise ValueError(f"contact_margin must be >= 0 m, got {contact_margin!r}")
        # optional |force| bound per contact (N): caps the planned object speed at max_force / (mu m g)
        self.max_force = None if max_force is None else float(max_force)
        self.w_goal, self.w_force = float(w_goal), float(w_force)
        self.w_theta = float(w_goal if w_goal_theta is None else w_goal_theta)
        self.obstacles: list[SDF] = []

    # --- obstacles ------------------------------------------------------------------------------
    def set_obstacles(self, object_sdf: SDF, obstacles, margin: float = 0.01, samples: int = 8):
        """Keep the object ``margin`` m clear of static obstacles (2D SDFs in their own frames) at every
        knot. Their poses come per problem as ``params["obstacles"] (B, n_obs, 3)`` in the plan's
        frame. Rows per knot: ``samples`` points on the object's boundary against each obstacle's SDF,
        and ``samples`` points on each obstacle's boundary against the object's SDF (so neither a
        corner of the object nor one of an obstacle gets inside the other)."""
        obstacles = list(obstacles)
        if any(o.dim != 2 for o in obstacles) or object_sdf.dim != 2:
            raise ValueError("set_obstacles needs 2D SDFs for the object and every obstacle")
        if margin < 0:
            raise ValueError(f"obstacle margin must be >= 0 m, got {margin!r}")
        base = self.n_ineq - self._n_obstacle_rows()
        self.obstacles, self.obstacle_margin = obstacles, float(margin)
        self._object_sdf = object_sdf
        self._object_points = object_sdf.boundary_points(samples).to(torch.float64)
        self._obstacle_points = [o.boundary_points(samples).to(torch.float64) for o in obstacles]
        self.n_ineq = base + self._n_obstacle_rows()
        if self.names_ineq:
            self.names_ineq = tuple(self.names_ineq[:base]) + tuple(
                [f"clear_object_{j + 1}_{i + 1}" for j in range(len(obstacles)) for i in range(len(self._object_points))]
                + [f"clear_obstacle_{j + 1}_{i + 1}" for j, q in enumerate(self._obstacle_points) for i in range(len(q))])
        return self

    def _n_obstacle_rows(self) -> int:
        if not self.obstacles:
            return 0
        return len(self.obstacles) * len(self._object_points) + sum(len(q) for q in self._obstacle_points)

    def inequalities(self, s, params):
        out = self._contact_inequalities(s, params)
        if not self.obstacles:
            return out
        if "obstacles" not in params:
            raise ValueError("this problem has obstacles: params needs 'obstacles' (B, n_obs, 3), their poses "
                             "in the plan's frame")
        _, _, x = self.split(s)
        xo = x[..., None, :]                          # the knot after the step, over the points: (..., 1, 3)
        pose = params["obstacles"].to(x)              # (..., n_obs, 3), broadcast over the steps
        if pose.shape[-2] != len(self.obstacles):
            raise ValueError(f"params['obstacles'] must hold {len(self.obstacles)} poses, got {pose.shape[-2]}")
        m = self.obstacle_margin
        world = body_to_world2d(self._object_points.to(x), xo)  # (..., P, 2)
        rows = [obs(world_to_body2d(world, pose[..., j, None, :])) - m for j, obs in enumerate(self.obstacles)]
        rows += [self._object_sdf(world_to_body2d(body_to_world2d(q.to(x), pose[..., j, None, :]), xo)) - m
                 for j, q in enumerate(self._obstacle_points)]
        return torch.cat([out] + rows, dim=-1)

    def forces(self, u):
        """``u: (..., nu) -> body force (..., 2) N, torque (...) N m, force magnitudes (..., k)``."""
        raise NotImplementedError

    def push_control(self, direction: torch.Tensor) -> torch.Tensor:
        """A control that pushes the object along body-frame unit ``direction (B, 2)``: the contact
        on the face (or surface point) behind it, a small force there. ``-> (B, nu)``."""
        raise NotImplementedError

    def initial_guess(self, goal: torch.Tensor, N: int) -> torch.Tensor:
        """``goal (B, 3)`` relative to x0 = 0 -> ``z0 (B, N (nu + nx))``: states at rest, every control a
        small push from behind the object as seen from the goal. The all-zero guess (the paper's) is a
        stationary point when the goal is near: with no force and the contact inside, the
        complementarity's linearisation forbids the first push, and CRISP "converges" without moving."""
        e = goal[:, :2] / goal[:, :2].norm(dim=-1, keepdim=True).clamp_min(1e-9)
        w = torch.zeros(goal.shape[0], N, self.nu + self.nx, dtype=goal.dtype)
        w[..., :self.nu] = self.push_control(e)[:, None]
        return w.reshape(goal.shape[0], -1)

    def path_guess(self, path: torch.Tensor) -> torch.Tensor:
        """``path (B, N + 1, 3)`` object poses from x0 = 0 (m, rad) -> ``z0 (B, N (nu + nx))``: the
        states along the path, each step's control a small push along that step's motion (in the
        object's frame at the step). A guess for a plan of another homotopy class than the straight
        push of :meth:`initial_guess`: round an obstacle on one side, say."""
        d = path[:, 1:, :2] - path[:, :-1, :2]
        th = path[:, :-1, 2]
        c, s = torch.cos(th), torch.sin(th)
        body = torch.stack((c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]), -1)
        body = body / body.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        B, N = body.shape[:2]
        u = self.push_control(body.reshape(B * N, 2)).reshape(B, N, -1)
        return self.pack(path.to(u), u)

    def _seed_force(self) -> float:
        return 0.1 * (self.max_force if self.max_force is not None else self.ls.f_max)

    def _bounded(self, ineq, magnitudes):
        """Append ``max_force - magnitude >= 0`` when a force bound is set."""
        return ineq if self.max_force is None else torch.cat((ineq, self.max_force - magnitudes), dim=-1)

    def _n_bound(self, k):
        return 0 if self.max_force is None else k

    def defect(self, s, params):
        x, u, xn = self.split(s)
        fb, tau, _ = self.forces(u)
        return xn - _euler(x, fb, tau, self.ls, self.dt, self.rotation, params.get("rho"), params.get("f_max"))

    def stage_cost(self, s, params):
        # u = [c_x, c_y, force magnitudes] in every model here: the magnitudes without the forces
        return self.w_force * (s[..., self.nx + 2:self.nx + self.nu] ** 2).sum(-1)

    def terminal_cost(self, x, params):
        e = x - params["goal"]
        return self.w_goal * (e[..., :2] ** 2).sum(-1) + self.w_theta * e[..., 2] ** 2


class PushBoxNLP(_PlanarPushNLP):
    """CRISP's push box: a box of full size ``(2a, 2b)``; faces 1..4 = bottom (y = -b, pushes +y),
    left (x = -a, +x), top (y = b, -y), right (x = a, -x), so F_b = (lambda_2 + lambda_4,
    lambda_1 + lambda_3) with lambda_3, lambda_4 <= 0, tau = c_x F_y - c_y F_x. Per step 18
    inequalities: 4 signs, 4 gaps (c inside the box), 4 complementarities, 6 exclusivities."""

    nu = 6

    def __init__(self, size, ls: LimitSurface, dt: float, **kw):
        super().__init__(ls, dt, **kw)
        self.a, self.b = 0.5 * float(size[0]), 0.5 * float(size[1])
        self.sign = torch.tensor([1.0, 1.0, -1.0, -1.0], dtype=torch.float64)
        self.pairs = list(itertools.combinations(range(4), 2))
        self._first, self._second = _pair_index(self.pairs, 4)
        # F_b = lambda @ _to_force; the gaps = c @ _to_gap + (b, a, b, a): with 0/1 weights, the same
        # values to the bit as the sums written out, in one op each
        self._to_force = torch.tensor([[0.0, 1.0], [1.0, 0.0], [0.0, 1.0], [1.0, 0.0]], dtype=torch.float64)
        self._to_gap = torch.tensor([[0.0, 1.0, 0.0, -1.0], [1.0, 0.0, -1.0, 0.0]], dtype=torch.float64)
        self._gap0 = torch.tensor([self.b, self.a, self.b, self.a], dtype=torch.float64)
        if self.margin >= min(self.a, self.b):
            raise ValueError(f"contact_margin must be below half the shorter side ({min(self.a, self.b)} m), "
                             f"got {self.margin}")
        self.n_ineq = 18 + self._n_bound(4) + (8 if self.margin > 0 else 0)
        self.names_ineq = tuple([f"sign_{i + 1}" for i in range(4)] + [f"gap_{i + 1}" for i in range(4)]
                                + [f"complementarity_{i + 1}" for i in range(4)]
                                + [f"exclusive_{i + 1}{j + 1}" for i, j in self.pairs])

    def forces(self, u):
        lam = u[..., 2:]
        fb = lam @ self._to_force.to(u)
        return fb, u[..., 0] * fb[..., 1] - u[..., 1] * fb[..., 0], lam

    def push_control(self, direction):
        # faces 1..4 push along +y, +x, -y, -x from (0, -b), (-a, 0), (0, b), (a, 0)
        pushes = torch.tensor([[0.0, 1.0], [1.0, 0.0], [0.0, -1.0], [-1.0, 0.0]], dtype=direction.dtype)
        face = (direction @ pushes.T).argmax(-1)
        points = torch.tensor([[0.0, -self.b], [-self.a, 0.0], [0.0, self.b], [self.a, 0.0]], dtype=direction.dtype)
        u = torch.zeros(direction.shape[0], 6, dtype=direction.dtype)
        u[:, :2] = points[face]
        u[torch.arange(len(face)), 2 + face] = self.sign.to(direction)[face] * self._seed_force()
        return u

    def _contact_inequalities(self, s, params):
        _, u, _ = self.split(s)
        mag = u[..., 2:] * self.sign.to(u)  # >= 0 when pushing
        gap = u[..., :2] @ self._to_gap.to(u) + self._gap0.to(u)
        excl = -((mag @ self._first.to(u)) * (mag @ self._second.to(u)))
        out = self._bounded(torch.cat((mag, gap, -mag * gap, excl), dim=-1), mag)
        if self.margin > 0:
            cx, cy = u[..., 0], u[..., 1]
            # a pushing face's contact at least margin from its ends: bottom/top along x, left/right along y
            along = torch.stack((cx, cy, cx, cy), dim=-1)
            half = torch.tensor([self.a, self.b, self.a, self.b], dtype=u.dtype) - self.margin
            out = torch.cat((out, mag * (half - along), mag * (half + along)), dim=-1)
        return out


class PolygonFaceNLP(_PlanarPushNLP):
    """Any polygon (counter-clockwise ``vertices (F, 2)`` m, convex or not: the Tee has 8 faces),
    u = [c_x, c_y, lambda_1..F], lambda_i >= 0 pushing along face i's inward normal.

    A force needs its contact point on its face: lambda_i d_i = 0 (d_i: signed distance of c to the
    face's line; both signs as inequalities), lambda_i s_i >= 0 and lambda_i (L_i - s_i) >= 0 (s_i: the
    position along the face of length L_i), and one face at a time (-lambda_i lambda_j >= 0)."""

    def __init__(self, vertices, ls: LimitSurface, dt: float, **kw):
        super().__init__(ls, dt, **kw)
        v = torch.as_tensor(np.asarray(vertices, dtype=np.float64))
        if v.ndim != 2 or v.shape[1] != 2 or len(v) < 3:
            raise ValueError(f"vertices must have shape (F >= 3, 2), got {tuple(v.shape)}")
        e = torch.roll(v, -1, 0) - v
        L = e.norm(dim=-1)
        if (L < 1e-9).any():
            raise ValueError("vertices has a zero-length face (repeated vertex)")
        self.a0, self.t, self.L = v, e / L[:, None], L
        self.n_out = torch.stack((self.t[:, 1], -self.t[:, 0]), dim=-1)  # outward for counter-clockwise
        F = len(v)
        self.nu = 2 + F
        self.pairs = list(itertools.combinations(range(F), 2))
        self._first, self._second = _pair_index(self.pairs, F)
        if self.margin > 0 and 2 * self.margin >= float(L.min()):
            raise ValueError(f"contact_margin must be below half the shortest face ({float(L.min()) / 2:.4g} m), "
                             f"got {self.margin}")
        self.n_ineq = 5 * F + len(self.pairs) + self._n_bound(F)

    def push_control(self, direction):
        face = (direction @ (-self.n_out.to(direction)).T).argmax(-1)  # inward normal most along it
        u = torch.zeros(direction.shape[0], self.nu, dtype=direction.dtype)
        u[:, :2] = (self.a0 + 0.5 * self.L[:, None] * self.t).to(direction)[face]  # the face's middle
        u[torch.arange(len(face)), 2 + face] = self._seed_force()
        return u

    def forces(self, u):
        c, lam = u[..., :2], u[..., 2:]
        fb = -(lam[..., :, None] * self.n_out.to(u)).sum(-2)
        return fb, c[..., 0] * fb[..., 1] - c[..., 1] * fb[..., 0], lam

    def _contact_inequalities(self, s, params):
        _, u, _ = self.split(s)
        c, lam = u[..., None, :2], u[..., 2:]
        rel = c - self.a0.to(u)
        d = (rel * self.n_out.to(u)).sum(-1)
        along = (rel * self.t.to(u)).sum(-1)
        excl = -((lam @ self._first.to(u)) * (lam @ self._second.to(u)))
        m = self.margin
        return self._bounded(torch.cat((lam, lam * d, -lam * d, lam * (along - m), lam * (self.L.to(u) - m - along), excl),
                                       dim=-1), lam)


class SDFPushNLP(_PlanarPushNLP):
    """The seed's SDF-normal model for any 2D SDF: u = [c_x, c_y, lambda], force lambda along
    n = -grad(phi)/|grad(phi)| at c, tau = c x F; phi(c) >= 0, lambda >= 0, -lambda phi(c) >= 0."""

    nu = 3
    names_ineq = ("gap", "sign", "complementarity")

    def __init__(self, sdf: SDF, ls: LimitSurface, dt: float, **kw):
        super().__init__(ls, dt, **kw)
        self.n_ineq = 3 + self._n_bound(1)
        if sdf.dim != 2:
            raise ValueError(f"SDFPushNLP needs a 2D SDF, got a {sdf.dim}D one")
        self.sdf = sdf

    def push_control(self, direction):
        """The contact on the surface behind the object seen from ``direction``, a small force. At c = 0
        (inside, where an SDF's gradient may vanish, as at a disk's centre) the gap constraint has no
        usable linearisation, so this shape needs the guess whatever the goal."""
        from ..costs import support_distance

        lo, hi = self.sdf.bounds()
        radius = 1.5 * max(abs(v) for v in lo + hi)
        u = torch.zeros(direction.shape[0], 3, dtype=direction.dtype)
        u[:, :2] = -direction * support_distance(self.sdf, -direction, radius)[:, None]
        u[:, 2] = self._seed_force()
        return u

    def _phi(self, c):
        d, g = self.sdf.distance_and_gradient(c)
        return d, g / g.norm(dim=-1, keepdim=True).clamp_min(1e-9)

    def forces(self, u):
        c, lam = u[..., :2], u[..., 2:]
        _, n = self._phi(c)
        fb = -n * lam
        return fb, c[..., 0] * fb[..., 1] - c[..., 1] * fb[..., 0], lam

    def _contact_inequalities(self, s, params):
        _, u, _ = self.split(s)
        d, _ = self._phi(u[..., :2])
        lam = u[..., 2]
        return self._bounded(torch.stack((d, lam, -lam * d), dim=-1), lam[..., None])
