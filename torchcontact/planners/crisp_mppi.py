"""CRISP-guided MPPI (the seed's hybrid reward) and the CRISP+IK baseline for the pusher.

CRISP plans the object trajectory and the contact points and forces from the current object pose
to the goal; it is re-planned at a lower rate, when the object drifts from the plan or the plan
gets old. MPPI then scores every rollout with J = alpha J_CRISP + (1 - alpha) J_SDF: J_SDF the
pushing objective of :mod:`~torchcontact.planners.costs`, J_CRISP the distance of the rollout's
object poses and pusher positions from the plan's, time-aligned (the plan's clock runs from the
moment it was made). ``crisp-ik`` drives the pusher along the plan's contact points directly (for
a point pusher the inverse kinematics is the identity), the seed's baseline.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch

from ..config import from_dict
from ..dynamics.limit_surface import LimitSurface
from ..geometry import body_to_world2d, rotate2d, world_to_body2d, wrap_angle
from .contact_tracking import pusher_reach
from .crisp import CRISP, CRISPConfig, CRISPResult, PolygonFaceNLP, PushBoxNLP, SDFPushNLP
from .hybrid_objective import ReferenceWindow


@dataclass
class CRISPPlanConfig:
    """The object-level plan and how MPPI follows it (lengths m, times s, steps: control steps); the
    reasoning behind each rule: ``docs/design/crisp_mppi.md``."""

    horizon: int = 30               # CRISP knots
    dt: float = 0.1                 # s per knot
    object_speed: float = 0.5       # planned object speed bound, as a fraction of the pusher's
    replan_distance: float = 0.03   # m of object drift from the plan that triggers a new plan
    replan_angle: float = 0.25      # rad
    replan_every: int = 40          # steps: a plan older than this is redone
    replan_min: int = 10            # steps: never re-plan more often
    replan_async: bool = False      # re-plans solved in a background thread, taken up replan_delay steps later
    replan_delay: int = 10          # steps
    replan_queue: bool = False      # a problem's re-plan queues behind the others' instead of waiting for them
    replan_iterations: int | None = None  # SQP iterations a re-plan may take (None: CRISP's limit)
    engage_distance: float = 0.02   # m: the plan's clock waits until the pusher is this close to its contact
    engage_frame: str = "plan"      # where that contact is: "plan" (the plan's object) or "object" (the real one)
    contact_frame: str = "plan"     # J_CRISP's contact term, measured on "plan" or on each rollout's "object"
    window_waits: bool = False      # the reference window holds while the pusher travels to the contact
    window_wait_factor: float = 1.0  # the hold, in straight-line trips at top speed
    goal_while_waiting: bool = True  # J_SDF's goal term on while the pusher travels to the contact
    alpha: float = 0.5              # J = alpha J_CRISP + (1 - alpha) J_SDF
    handover_distance: float = 0.03  # m from the goal: J_SDF alone finishes the push
    handover_angle: float = 0.3      # rad
    stall_steps: int | None = None  # steps without stall_progress: J_SDF alone takes over (None: never)
    stall_progress: float = 0.01    # m (with orientation_scale)
    stall_replans: int = 0          # fresh plans a stalled problem gets before that handover
    revivals: int = 0               # fresh plans per episode for a problem idle near the goal under J_SDF
    revive_progress: float = 0.002  # m in stall_steps: below it J_SDF counts as idle
    approach_under_plan: str = "when_blocked"  # J_SDF's approach under a plan: always/never/until_engaged/when_blocked
    track: float = 10.0             # weight of the object-pose distance (m, with orientation_scale)
    contact: float = 5.0            # weight of the pusher-to-planned-contact distance while pushing
    orientation_scale: float = 0.1  # m per rad
    max_faces: int = 8              # polygons with more faces use the SDF-normal model
    obstacle_margin: float | None = 0.01  # m the planned object keeps clear of obstacles (None: left to J_SDF)
    detour_clearance: float | None = 0.02  # m: blocked first plans also solved round the obstacle (None: straight only)
    contact_margin: float | None = None  # m, inset of face contacts from corners; None: the pusher's radius
    goal_weight: float | None = None  # the plan's cost of a goal error of one tolerance (None: CRISP's absolute 100)
    crisp: dict = field(default_factory=lambda: {"qp_solver": "clarabel"})  # the re-plans' CRISPConfig


def object_nlp(task, cfg: CRISPPlanConfig):
    """The CRISP problem for the task's object: CRISP's push box for boxes, the face model for
    polygons with at most ``max_faces`` faces (the Tee), else the SDF-normal model."""
    o = task.object
    ls = task.limit_surface()
    ls = LimitSurface(ls.mass, ls.friction, ls.radius, ls.c, ls.gravity)
    max_force = cfg.object_speed * task.robot.max_speed * ls.f_max  # v = F / (mu m g)
    kw = dict(max_force=max_force, rotation="limit_surface")
    margin = task.robot.radius if cfg.contact_margin is None else float(cfg.contact_margin)
    if cfg.goal_weight is not None:
        if not cfg.goal_weight > 0:
            raise ValueError(f"crisp.goal_weight must be > 0 or null, got {cfg.goal_weight!r}")
        kw["w_goal"] = cfg.goal_weight / task.tolerance.position ** 2
        kw["w_goal_theta"] = cfg.goal_weight / task.tolerance.orientation ** 2
    if task.tolerance.orientation >= math.pi:  # orientation is not part of the goal (a disk, say)
        kw["w_goal_theta"] = 0.0
    poly = o.polygon()
    if o.shape == "box":
        nlp = PushBoxNLP(o.size, ls, cfg.dt, contact_margin=min(margin, 0.25 * min(o.size)), **kw)
    elif poly is not None and len(poly) <= cfg.max_faces:
        shortest = float(np.linalg.norm(np.roll(poly, -1, 0) - np.asarray(poly), axis=1).min())
        nlp = PolygonFaceNLP(poly, ls, cfg.dt, contact_margin=min(margin, 0.25 * shortest), **kw)
    else:
        nlp = SDFPushNLP(o.sdf(), ls, cfg.dt, **kw)
    if task.obstacles and cfg.obstacle_margin is not None:
        nlp.set_obstacles(o.sdf(), [ob.sdf() for ob in task.obstacles], cfg.obstacle_margin)
    return nlp


# what a CRISP status means, for a reader of a plan record
CRISP_STATUS = {
    "converged": "a feasible local optimum (constraint violation below the tolerance)",
    "penalty_maxed": "the penalties reached their cap with constraints still violated (max_violation)",
    "iteration_limit": "stopped at the iteration limit before converging",
    "qp_failure": "the QP solver failed repeatedly (qp_failures)",
    "time_limit": "stopped at the time limit before converging",
}


@dataclass
class _PendingPlan:
    """An asynchronous re-plan: its solve, the problems it is for, what adopting it needs, and the
    control steps since it was asked for."""

    future: object
    idx: list
    context: tuple
    waited: int = 0
    dropped: set = field(default_factory=set)  # problems planned afresh meanwhile: not adopted


class CRISPReference:
    """Batched CRISP plans in the world frame, re-planned per problem when needed."""

    def __init__(self, task, cfg: CRISPPlanConfig, model):
        self.cfg, self.model = cfg, model
        self.max_speed = float(task.robot.max_speed)  # m/s, of the pusher or the arm's tip
        self.nlp = object_nlp(task, cfg)
        self.obstacle_poses = torch.tensor([ob.pose for ob in task.obstacles] if self.nlp.obstacles else [],
                                           dtype=torch.float64).reshape(-1, 3)
        # bounding radii (m) of the object and the obstacles about their frames' origins, for detours
        self._object_radius = _bounding_radius(task.object.sdf())
        self._obstacle_radii = torch.tensor([_bounding_radius(ob.sdf()) for ob in task.obstacles]
                                            if self.nlp.obstacles else [], dtype=torch.float64)
        for name in ("stall_replans", "revivals"):
            if not (isinstance(getattr(cfg, name), int) and getattr(cfg, name) >= 0):
                raise ValueError(f"crisp.{name} must be an integer >= 0, got {getattr(cfg, name)!r}")
        for name in ("engage_frame", "contact_frame"):
            if getattr(cfg, name) not in ("plan", "object"):
                raise ValueError(f"crisp.{name} must be 'plan' or 'object', got {getattr(cfg, name)!r}")
        if not cfg.window_wait_factor >= 0:
            raise ValueError(f"crisp.window_wait_factor must be >= 0, got {cfg.window_wait_factor!r}")
        if not cfg.revive_progress >= 0:
            raise ValueError(f"crisp.revive_progress must be >= 0 m, got {cfg.revive_progress!r}")
        if cfg.detour_clearance is not None and not cfg.detour_clearance >= 0:
            raise ValueError(f"crisp.detour_clearance must be >= 0 m or null, got {cfg.detour_clearance!r}")
        self.solver = CRISP(self.nlp, cfg.horizon, from_dict(CRISPConfig, dict(cfg.crisp), "planner", "crisp.crisp"))
        self.B = 0
        self.plans = 0
        self.last_status: list[str] = []
        self._jobs: list[_PendingPlan] = []  # asynchronous re-plans, oldest first
        self._executor = None
        if cfg.replan_async and cfg.replan_delay < 1:
            raise ValueError(f"crisp.replan_delay must be >= 1 control step, got {cfg.replan_delay}")
        if cfg.replan_iterations is not None and cfg.replan_iterations < 1:
            raise ValueError(f"crisp.replan_iterations must be >= 1 or null, got {cfg.replan_iterations}")

    def reset(self, B: int):
        self._drop_jobs()
        self.B = B
        N = self.cfg.horizon
        self.obj = torch.zeros(B, N + 1, 3, dtype=torch.float64)
        self.contact = torch.zeros(B, N, 2, dtype=torch.float64)  # world, at the knots
        self.contact_body = torch.zeros(B, N, 2, dtype=torch.float64)  # pusher centre in the object frame
        self.active = torch.zeros(B, N, dtype=torch.float64)
        self.u = torch.zeros(B, N, self.nlp.nu, dtype=torch.float64)  # the plans' controls, for warm starts
        self._reset_clocks(B)
        _, me, mi = self.solver.dims
        self.mu_eq = np.full((B, me), self.solver.cfg.penalty)  # the plans' final CRISP penalties
        self.mu_in = np.full((B, mi), self.solver.cfg.penalty)
        self.plans = 0
        self.results: list[CRISPResult | None] = [None] * B  # each problem's plan in force, as CRISP returned it
        self.first_plans: list[dict | None] = [None] * B  # each problem's first plan of the episode (record())

    def _reset_clocks(self, B: int):
        self.age = torch.zeros(B, dtype=torch.long)  # control steps the plan's clock has run
        self.has_plan = torch.zeros(B, dtype=torch.bool)  # (B,): a plan to follow (none yet, or restarted)
        self.engaged = torch.ones(B, dtype=torch.bool)  # (B,): the pusher at the plan's contact (its clock runs)
        # whether each problem's reference is a plan (CRISP always returns one; a GCS plan can fail)
        self.planned = torch.zeros(B, dtype=torch.bool)
        # whether the pusher has reached a plan's contact while it pushes, ever in this episode
        self.ever_engaged = torch.zeros(B, dtype=torch.bool)
        self.blocked = torch.zeros(B, dtype=torch.bool)
        self.since = torch.zeros(B, dtype=torch.long)  # control steps since the plan was made
        # engaged control steps since an asynchronous re-plan was asked for: the new plan's clock
        # starts there when it is taken up (the object moved under the old plan meanwhile)
        self.pending_age = torch.zeros(B, dtype=torch.long)
        self.wait = torch.zeros(B, dtype=torch.float64)  # s the pusher needs to reach the plan's contact

    def at(self, t: torch.Tensor, rows=slice(None)):
        """Reference of the plans ``rows`` (all by default) at plan times ``t (b, M)`` s: object
        ``(b, M, 3)``, contact ``(b, M, 2)``, active ``(b, M)``."""
        N, dt = self.cfg.horizon, self.cfg.dt
        u = (t / dt).clamp(0, N)
        i = self._knot(t)
        f = (u - i).unsqueeze(-1)
        plan_obj = self.obj[rows]
        a = torch.gather(plan_obj, 1, i[..., None].expand(-1, -1, 3))
        b = torch.gather(plan_obj, 1, (i + 1)[..., None].expand(-1, -1, 3))
        d = b - a
        d = torch.cat((d[..., :2], wrap_angle(d[..., 2:])), -1)
        obj = a + f * d
        # the knot's contact, on the object where the plan has it at t (not where it was at the knot)
        contact = body_to_world2d(self._contact_body_at(t, rows), obj)
        active = torch.gather(self.active[rows], 1, i) * (u < N)
        return obj, contact, active

    def _clock(self, dt_control: float) -> torch.Tensor:
        """``(B,)`` s: each plan's time now, the plan's end where there is no plan to follow."""
        end = self.cfg.horizon * self.cfg.dt
        return torch.where(self.has_plan, (self.age.double() * dt_control).clamp_max(end), end)

    def _knot(self, t: torch.Tensor) -> torch.Tensor:
        """The plan's knot (long, same shape) at plan times ``t`` s, held at the last one past the end."""
        return (t / self.cfg.dt).clamp_min(0).floor().long().clamp(max=self.cfg.horizon - 1)

    def _contact_body_at(self, t: torch.Tensor, rows=slice(None)) -> torch.Tensor:
        """The plan's contact (the pusher's centre, object frame, m) of the plans ``rows`` at plan times
        ``t (b, M)`` s -> ``(b, M, 2)``."""
        return torch.gather(self.contact_body[rows], 1, self._knot(t)[..., None].expand(-1, -1, 2))

    def update(self, state: torch.Tensor, goal: torch.Tensor, dt_control: float):
        """Re-plan the problems that need it. ``state (B, 5)``, ``goal (B, 3)``."""
        cfg = self.cfg
        self._dt_control = float(dt_control)
        st = state.detach().double().cpu()
        t_now = self._clock(dt_control)[:, None]
        ref_now, _, _ = self.at(t_now)
        e = st[:, :3] - ref_now[:, 0]
        drift = e[:, :2].norm(dim=-1)
        turn = wrap_angle(e[:, 2]).abs()
        first = ~self.has_plan
        need = first | (self.since >= cfg.replan_every) | (
            (self.since >= cfg.replan_min) & ((drift > cfg.replan_distance) | (turn > cfg.replan_angle)))
        for job in self._jobs:
            need[job.idx] = first[job.idx]
        idx = need.nonzero().flatten().tolist()
        if cfg.replan_async and idx:
            later = [i for i in idx if not first[i]]
            idx = [i for i in idx if first[i]]
            if later and (cfg.replan_queue or not self._jobs):
                self._submit(later, st[later, :3], goal.detach().double().cpu()[later], t_now[later, 0])
        if idx:
            for job in self._jobs:  # one solver: a fresh plan (restart) waits for the background solves
                job.future.result()
            self._plan(idx, st[idx, :3], goal.detach().double().cpu()[idx], t_now[idx, 0])
            self.age[idx] = 0
            self.has_plan[idx] = True
            self.since[idx] = 0
        while self._jobs and self._jobs[0].waited >= cfg.replan_delay:
            self._take_up()
        # The object-level plan does not know how long the pusher needs to reach its first contact
        # (around the object, say): its clock only runs while the pusher is engaged, i.e. near the
        # planned contact, or while the plan does not push.
        t = (self.age.double() * dt_control)[:, None]
        _, q, act = self.at(t)
        if cfg.engage_frame == "object":
            q = body_to_world2d(self._contact_body_at(t), st[:, None, :3])
        gap = (st[:, 3:5] - q[:, 0]).norm(dim=-1)
        near = gap < self.cfg.engage_distance
        self.engaged = near | (act[:, 0] == 0)
        self.wait = torch.where(self.engaged, 0.0, (gap - cfg.engage_distance) / self.max_speed)
        self.ever_engaged |= near & (act[:, 0] > 0)
        # the object stands between the pusher and the planned contact: the straight way is blocked
        seg = st[:, None, 3:5] + torch.linspace(0, 1, 9, dtype=st.dtype)[None, :, None] * (q[:, :1] - st[:, None, 3:5])
        body = world_to_body2d(seg, st[:, None, :3])
        # (half the pusher's reach: its radius for a disk; a cube's corners reach farther)
        clear = self.model.sdf(body.to(torch.float64)) > 0.5 * pusher_reach(self.model.pusher)
        self.blocked = ~clear.all(dim=-1) & (act[:, 0] > 0)

    def _warm_start(self, idx, first, pose, c, s, t0):
        """The previous plans from ``t0`` on, in the current object frame (zeros where ``first``, no
        plan yet): re-planning then starts next to a solution instead of from zero."""
        N, dt = self.cfg.horizon, self.cfg.dt
        t = t0[:, None] + torch.arange(N + 1, dtype=torch.float64) * dt
        obj, _, _ = self.at(t, idx)
        rel_p = rotate2d(obj[..., :2] - pose[:, None, :2], c[:, None], -s[:, None])
        rel = torch.cat((rel_p, wrap_angle(obj[..., 2:] - pose[:, None, 2:])), -1)
        k = (t0 / dt).round().long()[:, None] + torch.arange(N)
        u = torch.gather(self.u[idx], 1, k.clamp(max=N - 1)[..., None].expand(-1, -1, self.u.shape[-1])).clone()
        u[..., 2:] *= (k < N)[..., None]  # past the old plan's end the object rests: no force
        z0 = self.nlp.pack(rel, u)
        z0[first] = 0.0
        return z0

    def restart(self, idx):
        """Plan the problems ``idx`` afresh at the next :meth:`update`, as first plans are: the straight
        guess (and the detours), the base penalties, no iteration cap. A pending re-plan of theirs is
        dropped when it is taken up."""
        if not len(idx):
            return
        self.has_plan[idx] = False
        self.mu_eq[idx] = self.solver.cfg.penalty
        self.mu_in[idx] = self.solver.cfg.penalty
        for job in self._jobs:
            job.dropped.update(int(i) for i in idx)

    def _plan(self, idx, pose, goal, t0):
        args, ctx = self._prepare(idx, pose, goal, t0)
        self._adopt(idx, self._solve(args, ~self.has_plan[idx]), *ctx)

    def _solve(self, args, first):
        """CRISP on prepared ``args``; ``first (b,)`` bool: no previous plan (no iteration cap)."""
        cap = None if bool(first.any()) else self.cfg.replan_iterations
        return self.solver.solve(*args[:2], z0=args[2], penalties=args[3], max_iterations=cap)

    def _prepare(self, idx, pose, goal, t0):
        """The CRISP problem of a re-plan: ``(solve arguments, context for _adopt)``."""
        # solve in the object's current frame (x0 = 0), as the quasi-static model is invariant to it
        c, s = torch.cos(pose[:, 2]), torch.sin(pose[:, 2])
        rel = rotate2d(goal[:, :2] - pose[:, :2], c, -s)
        g_rel = torch.cat((rel, wrap_angle(goal[:, 2:] - pose[:, 2:])), -1)
        first = ~self.has_plan[idx]
        z0 = self._warm_start(idx, first, pose, c, s, t0)
        # no plan yet, or one that no longer pushes: start from a push from behind the object (from
        # zero forces CRISP cannot start a push towards a near goal)
        u0 = z0.reshape(len(idx), self.cfg.horizon, -1)[..., :self.nlp.nu]
        idle = self.nlp.forces(u0)[2].abs().flatten(1).amax(-1) < 1e-3 * self.nlp.ls.f_max
        straight = first | idle
        z0 = torch.where(straight[:, None], self.nlp.initial_guess(g_rel, self.cfg.horizon), z0)
        # a re-plan starts from the penalties its previous plan ended with (reset() holds the base
        # penalty for a first plan): the penalty rounds that made that plan feasible are not repeated
        pen = (self.mu_eq[idx].copy(), self.mu_in[idx].copy())
        params = {"goal": g_rel}
        owner = torch.arange(len(idx))
        if len(self.obstacle_poses):  # the obstacles in each plan's frame
            o = self.obstacle_poses[None]
            params["obstacles"] = torch.cat((world_to_body2d(o[..., :2], pose[:, None]),
                                             wrap_angle(o[..., 2:] - pose[:, None, 2:])), -1)
            if self.cfg.detour_clearance is not None:
                extra, z_extra = self._detours(g_rel, params["obstacles"], straight)
                owner = torch.cat((owner, extra))
                z0 = torch.cat((z0, z_extra))
                params = {k: v[owner] for k, v in params.items()}
                pen = tuple(p[owner.numpy()] for p in pen)
        x0 = torch.zeros(len(owner), 3, dtype=torch.float64)
        return (x0, params, z0, pen), (pose, c, s, owner)

    def _detours(self, goal: torch.Tensor, obstacles: torch.Tensor, straight: torch.Tensor):
        """Guesses round the first obstacle on each straight problem's line to its goal. ``goal (b, 3)``
        and ``obstacles (b, n_obs, 3)`` in the plan frames, ``straight (b,)`` bool -> ``(owner (e,)``
        the problem of each guess, ``z0 (e, n))``, two guesses (left, right) per blocked problem."""
        N = self.cfg.horizon
        dist = goal[:, :2].norm(dim=-1, keepdim=True).clamp_min(1e-9)
        e = goal[:, None, :2] / dist[..., None]                           # (b, 1, 2)
        n = torch.stack((-e[..., 1], e[..., 0]), -1)
        ahead = (obstacles[..., :2] * e).sum(-1)                          # (b, n_obs)
        lateral = (obstacles[..., :2] * n).sum(-1)
        reach = self._obstacle_radii + self._object_radius
        hit = straight[:, None] & (ahead > 0) & (ahead < dist) & (lateral.abs() < reach)
        first = torch.where(hit, ahead, torch.inf).argmin(-1)             # the nearest blocking obstacle
        rows = hit.any(-1).nonzero().flatten()
        if not len(rows):
            return rows, torch.zeros(0, self.solver.dims[0], dtype=torch.float64)
        k = first[rows]
        centre = obstacles[rows, k, :2]
        side = n[rows, 0] * (reach[k] + self.cfg.detour_clearance)[:, None]
        owner = torch.cat((rows, rows))
        waypoint = torch.cat((centre + side, centre - side))              # (2r, 2)
        end = goal[owner]
        # object poses along 0 -> waypoint -> goal at even spacing, the turn spread evenly over the path
        L1, L2 = waypoint.norm(dim=-1), (end[:, :2] - waypoint).norm(dim=-1)
        arc = torch.linspace(0, 1, N + 1, dtype=torch.float64)[None] * (L1 + L2)[:, None]   # (2r, N + 1)
        f1 = (arc / L1[:, None].clamp_min(1e-9)).clamp(max=1)[..., None]
        f2 = ((arc - L1[:, None]) / L2[:, None].clamp_min(1e-9)).clamp(0, 1)[..., None]
        xy = f1 * waypoint[:, None] + f2 * (end[:, None, :2] - waypoint[:, None])
        th = (arc / (L1 + L2)[:, None].clamp_min(1e-9)) * end[:, 2:]
        return owner, self.nlp.path_guess(torch.cat((xy, th[..., None]), -1))

    def _best(self, res, owner: torch.Tensor, b: int):
        """The best plan of each of ``b`` problems among the solves ``res`` (``owner (n,)``: the problem
        of each): the lowest cost among the feasible ones (violation <= 1e-3), else the least violation."""
        if len(owner) == b:
            return res
        viol = torch.tensor(res.max_violation, dtype=torch.float64)
        key = torch.where(viol <= 1e-3, torch.tensor(res.cost, dtype=torch.float64), 1e30 * (1 + viol))
        best = torch.full((b,), torch.inf, dtype=torch.float64).scatter_reduce(0, owner, key, "amin")
        # the first solve of each problem that attains its best (the straight one on a tie)
        hit = (key == best[owner]).double() * torch.arange(len(owner), 0, -1, dtype=torch.float64)
        pick = torch.zeros(b, dtype=torch.float64).scatter_reduce(0, owner, hit, "amax")
        return res.take((len(owner) - pick).long().tolist())

    def _submit(self, idx, pose, goal, t0):
        from concurrent.futures import ThreadPoolExecutor

        if self._executor is None:
            self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="crisp-replan")
        args, ctx = self._prepare(idx, pose, goal, t0)
        fut = self._executor.submit(self._solve, args, torch.zeros(len(idx), dtype=torch.bool))
        self._jobs.append(_PendingPlan(fut, idx, ctx))
        self.pending_age[idx] = 0

    def _take_up(self):
        """Adopt the oldest asynchronous re-plan (waiting for it if it is still running)."""
        job = self._jobs.pop(0)
        res = job.future.result()
        *ctx, owner = job.context
        res = self._best(res, owner, len(job.idx))
        keep = [j for j, i in enumerate(job.idx) if i not in job.dropped]
        if not keep:
            return
        idx = [job.idx[j] for j in keep]
        self._adopt(idx, res.take(keep), *(v[keep] for v in ctx))
        self.age[idx] = self.pending_age[idx]
        self.since[idx] = job.waited

    def _drop_jobs(self):
        if self._jobs:
            try:
                for job in self._jobs:  # let the thread finish before the arrays change shape
                    job.future.result()
            finally:
                self._jobs = []

    def _adopt(self, idx, res, pose, c, s, owner=None):
        if owner is not None:
            res = self._best(res, owner, len(idx))
        self.mu_eq[idx], self.mu_in[idx] = res.penalties
        self.plans += len(idx)
        self.last_status = res.status
        for j, i in enumerate(idx):
            self.results[i] = res.take([j])
        states = res.states  # (b, N + 1, 3) in the start frame
        wp = rotate2d(states[..., :2], c[:, None], s[:, None]) + pose[:, None, :2]
        obj = torch.cat((wp, states[..., 2:] + pose[:, None, 2:]), -1)
        u = res.controls
        cb = u[..., :2]
        _, n_out = self.model.sdf.distance_and_normal(cb.to(torch.float64))
        th = obj[:, :-1, 2]
        # the pusher's centre touching the surface at c: its reach towards the object (the pusher does
        # not turn, so a cube reaches farther towards a face it meets at an angle)
        reach = self.model.pusher.support(-rotate2d(n_out, torch.cos(th), torch.sin(th)))
        q_body = cb + reach[..., None] * n_out
        q = rotate2d(q_body, torch.cos(th), torch.sin(th)) + obj[:, :-1, :2]
        mag = self.nlp.forces(u)[2].abs().sum(-1)
        # a push: a force worth the name (1 % of the bound, or of the plan's largest) at a point on the
        # surface; a converged plan leaves tiny forces at interior points where it does not push
        scale = self.nlp.max_force if self.nlp.max_force is not None else mag.amax(-1, keepdim=True).clamp_min(1e-9)
        on_surface = self.model.sdf(cb.to(torch.float64)).abs() < 2e-3
        active = ((mag > 1e-2 * scale) & on_surface).double()
        self.obj[idx], self.contact[idx], self.active[idx], self.u[idx] = obj, q, active, u
        self.planned[idx] = True
        self.contact_body[idx] = q_body
        for i in idx:
            if self.first_plans[i] is None:
                self.first_plans[i] = self.record(i)

    def record(self, i: int) -> dict:
        """Problem ``i``'s plan in force, JSON-ready, world frame: CRISP's ``status`` (and ``why``),
        ``iterations``, ``cost``, ``max_violation``, ``solve_time`` s; ``object (N+1, 3)`` poses,
        ``contact (N, 2)`` pusher centres m, ``active (N,)`` pushing or not, ``controls``, ``dt`` s."""
        res = self.results[i]
        status = res.status[0]
        return dict(solver="crisp", status=status, converged=status == "converged", why=CRISP_STATUS.get(status, status),
                    iterations=res.iterations[0], cost=res.cost[0], max_violation=res.max_violation[0],
                    solve_time=res.time[0], dt=self.cfg.dt, horizon_s=self.cfg.horizon * self.cfg.dt,
                    object=self.obj[i].tolist(), contact=self.contact[i].tolist(), active=self.active[i].tolist(),
                    contact_body=self.contact_body[i].tolist(), controls=res.controls[0].tolist(),
                    qp_failures=res.qp_failures[0] if res.qp_failures else [])

    def current_contact_body(self) -> torch.Tensor:
        """``(B, 2)`` the plan's contact now (the pusher's centre, object frame, m)."""
        return self._contact_body_at(self._clock(self._dt_control)[:, None])[:, 0]

    def window(self, T: int, dt_control: float, dtype, device) -> ReferenceWindow:
        """The reference over the MPPI horizon: times age*dt + k*dt, k = 1..T (with ``window_waits``,
        ``age*dt + max(0, k*dt - wait)``); the contact in the object frame too where ``contact_frame``
        is ``"object"``."""
        ahead = torch.arange(1, T + 1, dtype=torch.float64) * dt_control
        if self.cfg.window_waits:
            ahead = (ahead - self.cfg.window_wait_factor * self.wait[:, None]).clamp_min(0)
        t = self._clock(dt_control)[:, None] + ahead
        obj, contact, active = self.at(t)
        kw = dict(dtype=dtype, device=device)
        body = self._contact_body_at(t).to(**kw) if self.cfg.contact_frame == "object" else None
        return ReferenceWindow(obj.to(**kw), contact.to(**kw), active.to(**kw), body)

    def tick(self, engaged: torch.Tensor | None = None):
        """Advance the clocks of the engaged plans by one control step. ``engaged (B,)`` bool, if given,
        replaces :meth:`update`'s own test (crisp-ik's tracker knows where the pusher is in the
        object's current frame)."""
        step = (self.engaged if engaged is None else engaged).long()
        self.age += step
        self.since += 1
        for job in self._jobs:
            job.waited += 1
        self.pending_age += step  # (read only for problems with a pending re-plan, reset when it is asked)


def _bounding_radius(sdf, samples: int = 64) -> float:
    """The radius (m) about the SDF's frame origin of the circle that holds the 2D shape."""
    return float(sdf.boundary_points(samples).double().norm(dim=-1).max())
