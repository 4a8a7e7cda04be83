"""Where the closed loop's plans come from: CRISP plans of the task's object, and re-plans solved in the
background.

A plan source has three steps, so that a solve can run on another thread: :meth:`CRISPPlanSource.prepare`
(the problem, from the loop's state and the plans in force), :meth:`~CRISPPlanSource.solve` (touches only
the request and the solver) and :meth:`~CRISPPlanSource.finish` (the best solve of each problem as
:class:`~torchcontact.planners.plan_follower.Plans`). :class:`AsyncReplans` runs solves in a background
thread and hands them back a fixed number of control steps later, so a run does not depend on the
machine's speed.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from ..config import from_dict
from ..geometry import rotate2d, world_to_body2d, wrap_angle
from .crisp import CRISP, CRISPConfig, CRISPResult
from .crisp_mppi import CRISP_STATUS, object_nlp
from .plan_follower import PlanFollower, Plans


@dataclass
class PlanRequest:
    """A re-plan of problems ``idx``: the solver's arguments and what :meth:`CRISPPlanSource.finish`
    needs (the plan frames, and which problem each solve is for: detours add solves)."""

    idx: list           # the problems
    first: torch.Tensor  # (b,) bool: no previous plan (the solve has no iteration cap)
    args: tuple         # the solver's (x0, params, z0, penalties); a GCS source's own
    pose: torch.Tensor  # (b, 3) the objects' poses: each plan's frame
    owner: torch.Tensor  # (n,) long: the problem of each solve (n >= b with detours)


class CRISPPlanSource:
    """Batched CRISP plans of ``task``'s object from the current pose to the goal, solved in the
    object's frame; re-plans warm-start from the plan in force and its final penalties."""

    def __init__(self, task, cfg, model):
        self.cfg, self.model = cfg, model
        self.nlp = object_nlp(task, cfg)
        self.obstacle_poses = torch.tensor([ob.pose for ob in task.obstacles] if self.nlp.obstacles else [],
                                           dtype=torch.float64).reshape(-1, 3)
        # bounding radii (m) of the object and the obstacles about their frames' origins, for detours
        self.object_radius = bounding_radius(task.object.sdf())
        self.obstacle_radii = torch.tensor([bounding_radius(ob.sdf()) for ob in task.obstacles]
                                           if self.nlp.obstacles else [], dtype=torch.float64)
        self.solver = CRISP(self.nlp, cfg.horizon, from_dict(CRISPConfig, dict(cfg.crisp), "planner", "crisp.crisp"))
        self.plans = 0
        self.last_status: list[str] = []
        self.reset(0)

    def reset(self, B: int):
        N = self.cfg.horizon
        self.u = torch.zeros(B, N, self.nlp.nu, dtype=torch.float64)  # the plans' controls, for warm starts
        _, me, mi = self.solver.dims
        self.mu_eq = np.full((B, me), self.solver.cfg.penalty)  # the plans' final CRISP penalties
        self.mu_in = np.full((B, mi), self.solver.cfg.penalty)
        self.plans = 0
        self.results: list[CRISPResult | None] = [None] * B  # each problem's plan in force, as CRISP returned it

    def restart(self, idx):
        """The next plans of ``idx`` start from the base penalties, as first plans do."""
        self.mu_eq[idx] = self.solver.cfg.penalty
        self.mu_in[idx] = self.solver.cfg.penalty

    # --- the three steps ------------------------------------------------------------------------
    def prepare(self, idx, state, goal, t0, first, follower: PlanFollower) -> PlanRequest:
        """The CRISP problems of ``idx`` at ``state (b, >=3)``, ``goal (b, 3)`` (world, float64), the
        plans in force read from ``t0 (b,)`` s on; ``first (b,)`` bool: no plan in force."""
        # solve in the object's current frame (x0 = 0), as the quasi-static model is invariant to it
        pose = state[:, :3]
        c, s = torch.cos(pose[:, 2]), torch.sin(pose[:, 2])
        rel = rotate2d(goal[:, :2] - pose[:, :2], c, -s)
        g_rel = torch.cat((rel, wrap_angle(goal[:, 2:] - pose[:, 2:])), -1)
        z0 = self._warm_start(idx, first, pose, c, s, t0, follower)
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
                extra, z_extra = self.detours(g_rel, params["obstacles"], straight)
                owner = torch.cat((owner, extra))
                z0 = torch.cat((z0, z_extra))
                params = {k: v[owner] for k, v in params.items()}
                pen = tuple(p[owner.numpy()] for p in pen)
        x0 = torch.zeros(len(owner), 3, dtype=torch.float64)
        return PlanRequest(list(idx), first, (x0, params, z0, pen), pose, owner)

    def solve(self, request: PlanRequest) -> CRISPResult:
        """CRISP on the request (a first plan has no iteration cap, a re-plan ``replan_iterations``)."""
        x0, params, z0, pen = request.args
        cap = None if bool(request.first.any()) else self.cfg.replan_iterations
        return self.solver.solve(x0, params, z0=z0, penalties=pen, max_iterations=cap)

    def finish(self, request: PlanRequest, res: CRISPResult, keep=None) -> Plans:
        """The best solve of each requested problem (of those at positions ``keep``, all by default) as
        world-frame plans; records their results and final penalties."""
        res = best_solves(res, request.owner, len(request.idx))
        idx, pose = request.idx, request.pose
        if keep is not None:
            res, idx, pose = res.take(keep), [idx[j] for j in keep], pose[keep]
        c, s = torch.cos(pose[:, 2]), torch.sin(pose[:, 2])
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
        mag = self.nlp.forces(u)[2].abs().sum(-1)
        # a push: a force worth the name (1 % of the bound, or of the plan's largest) at a point on the
        # surface; a converged plan leaves tiny forces at interior points where it does not push
        scale = self.nlp.max_force if self.nlp.max_force is not None else mag.amax(-1, keepdim=True).clamp_min(1e-9)
        on_surface = self.model.sdf(cb.to(torch.float64)).abs() < 2e-3
        active = ((mag > 1e-2 * scale) & on_surface).double()
        self.u[idx] = u
        return Plans(obj, q_body, active, torch.ones(len(idx), dtype=torch.bool))

    def record(self, i: int, follower: PlanFollower) -> dict:
        """Problem ``i``'s plan in force, JSON-ready, world frame: CRISP's ``status`` (and ``why``),
        ``iterations``, ``cost``, ``max_violation``, ``solve_time`` s; ``object (N+1, 3)`` poses,
        ``contact (N, 2)`` pusher centres m, ``active (N,)`` pushing or not, ``controls``, ``dt`` s."""
        res = self.results[i]
        status = res.status[0]
        return dict(solver="crisp", status=status, converged=status == "converged", why=CRISP_STATUS.get(status, status),
                    iterations=res.iterations[0], cost=res.cost[0], max_violation=res.max_violation[0],
                    solve_time=res.time[0], dt=self.cfg.dt, horizon_s=self.cfg.horizon * self.cfg.dt,
                    object=follower.obj[i].tolist(), contact=follower.contact[i].tolist(),
                    active=follower.active[i].tolist(), contact_body=follower.contact_body[i].tolist(),
                    controls=res.controls[0].tolist(), qp_failures=res.qp_failures[0] if res.qp_failures else [])

    # --- guesses ---------------------------------------------------------------------------------
    def _warm_start(self, idx, first, pose, c, s, t0, follower: PlanFollower):
        """The plans in force from ``t0`` on, in the current object frame (zeros where ``first``, no
        plan yet): re-planning then starts next to a solution instead of from zero."""
        N, dt = self.cfg.horizon, self.cfg.dt
        t = t0[:, None] + torch.arange(N + 1, dtype=torch.float64) * dt
        obj, _, _ = follower.at(t, idx)
        rel_p = rotate2d(obj[..., :2] - pose[:, None, :2], c[:, None], -s[:, None])
        rel = torch.cat((rel_p, wrap_angle(obj[..., 2:] - pose[:, None, 2:])), -1)
        k = (t0 / dt).round().long()[:, None] + torch.arange(N)
        u = torch.gather(self.u[idx], 1, k.clamp(max=N - 1)[..., None].expand(-1, -1, self.u.shape[-1])).clone()
        u[..., 2:] *= (k < N)[..., None]  # past the old plan's end the object rests: no force
        z0 = self.nlp.pack(rel, u)
        z0[first] = 0.0
        return z0

    def detours(self, goal: torch.Tensor, obstacles: torch.Tensor, straight: torch.Tensor):
        """Guesses round the first obstacle on each straight problem's line to its goal. ``goal (b, 3)``
        and ``obstacles (b, n_obs, 3)`` in the plan frames, ``straight (b,)`` bool -> ``(owner (e,)``
        the problem of each guess, ``z0 (e, n))``, two guesses (left, right) per blocked problem."""
        N = self.cfg.horizon
        dist = goal[:, :2].norm(dim=-1, keepdim=True).clamp_min(1e-9)
        e = goal[:, None, :2] / dist[..., None]                           # (b, 1, 2)
        n = torch.stack((-e[..., 1], e[..., 0]), -1)
        ahead = (obstacles[..., :2] * e).sum(-1)                          # (b, n_obs)
        lateral = (obstacles[..., :2] * n).sum(-1)
        reach = self.obstacle_radii + self.object_radius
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


def best_solves(res: CRISPResult, owner: torch.Tensor, b: int) -> CRISPResult:
    """The best plan of each of ``b`` problems among the solves ``res`` (``owner (n,)``: the problem of
    each): the lowest cost among the feasible ones (violation <= 1e-3), else the least violation."""
    if len(owner) == b:
        return res
    viol = torch.tensor(res.max_violation, dtype=torch.float64)
    key = torch.where(viol <= 1e-3, torch.tensor(res.cost, dtype=torch.float64), 1e30 * (1 + viol))
    best = torch.full((b,), torch.inf, dtype=torch.float64).scatter_reduce(0, owner, key, "amin")
    # the first solve of each problem that attains its best (the straight one on a tie)
    hit = (key == best[owner]).double() * torch.arange(len(owner), 0, -1, dtype=torch.float64)
    pick = torch.zeros(b, dtype=torch.float64).scatter_reduce(0, owner, hit, "amax")
    return res.take((len(owner) - pick).long().tolist())


def bounding_radius(sdf, samples: int = 64) -> float:
    """The radius (m) about the SDF's frame origin of the circle that holds the 2D shape."""
    return float(sdf.boundary_points(samples).double().norm(dim=-1).max())


@dataclass
class PendingPlan:
    """A re-plan solving in the background: its solve, its request, the control steps since it was
    asked for, and the problems planned afresh meanwhile (not adopted)."""

    future: object
    request: PlanRequest
    waited: int = 0
    dropped: set = field(default_factory=set)


class AsyncReplans:
    """Re-plans solved one at a time on a background thread, oldest first, each taken up ``delay``
    control steps after it was asked for (waiting for it if it is still running)."""

    def __init__(self, delay: int):
        if delay < 1:
            raise ValueError(f"crisp.replan_delay must be >= 1 control step, got {delay}")
        self.delay = int(delay)
        self.jobs: list[PendingPlan] = []
        self._executor = None
        self.reset(0)

    def reset(self, B: int):
        """Finish the running solves (the arrays they fill change shape) and forget them."""
        try:
            self.wait()
        finally:
            self.jobs = []
        # engaged control steps since each problem's re-plan was asked for: the new plan's clock
        # starts there when it is taken up (the object moved under the old plan meanwhile)
        self.pending_age = torch.zeros(B, dtype=torch.long)

    def submit(self, request: PlanRequest, solve):
        from concurrent.futures import ThreadPoolExecutor

        if self._executor is None:
            self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="crisp-replan")
        self.jobs.append(PendingPlan(self._executor.submit(solve, request), request))
        self.pending_age[request.idx] = 0

    def pending(self) -> list[int]:
        """The problems with a re-plan under way."""
        return [i for job in self.jobs for i in job.request.idx]

    def wait(self):
        """Block until every submitted solve has finished (one solver at a time)."""
        for job in self.jobs:
            job.future.result()

    def due(self):
        """Pop the re-plans whose delay has passed, oldest first, each with its result."""
        while self.jobs and self.jobs[0].waited >= self.delay:
            job = self.jobs.pop(0)
            yield job, job.future.result()

    def drop(self, idx):
        """The pending re-plans of ``idx`` are not adopted (those problems are planned afresh)."""
        for job in self.jobs:
            job.dropped.update(int(i) for i in idx)

    def tick(self, engaged: torch.Tensor):
        """One control step: ``engaged (B,)`` long, the problems whose plan clocks ran."""
        for job in self.jobs:
            job.waited += 1
        self.pending_age += engaged
