"""The plans in force and how the closed loop follows them: plan clocks, engagement and the window.

A plan source (CRISP, GCS) hands :class:`Plans` on a grid of N knots of ``dt`` s; :class:`PlanFollower`
keeps them in the world frame per problem, runs each plan's clock while the pusher is engaged (near
the planned contact, or while the plan does not push), and cuts the reference window MPPI tracks.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from ..geometry import body_to_world2d, world_to_body2d, wrap_angle
from .contact_tracking import pusher_reach
from .hybrid_objective import ReferenceWindow

@dataclass
class Plans:
    """Plans of b problems on the follower's grid (N knots), world frame."""

    obj: torch.Tensor           # (b, N + 1, 3) object poses (m, m, rad)
    contact_body: torch.Tensor  # (b, N, 2) the pusher's centre at each knot, object frame m
    active: torch.Tensor        # (b, N) 1 where the plan pushes
    planned: torch.Tensor       # (b,) bool: a plan (False: a rest at the current pose, J_SDF drives)


class PlanFollower:
    """B problems' plans in force, their clocks, engagement and reference windows.

    ``cfg`` (a ``CRISPPlanConfig``, checked there) gives the grid (``horizon`` knots of ``dt`` s) and the engagement
    rules (``engage_distance`` m, ``contact_frame``, ``window_wait_factor``); ``model`` the object's SDF and the pusher; ``max_speed`` m/s the pusher's.
    """

    def __init__(self, cfg, model, max_speed: float):
        self.cfg, self.model, self.max_speed = cfg, model, float(max_speed)
        self.dt_control = 0.0
        self.reset(0)

    def reset(self, B: int):
        N, f64 = self.cfg.horizon, dict(dtype=torch.float64)
        self.B = B
        self.obj = torch.zeros(B, N + 1, 3, **f64)
        self.contact = torch.zeros(B, N, 2, **f64)       # world, at the knots
        self.contact_body = torch.zeros(B, N, 2, **f64)  # pusher centre in the object frame
        self.active = torch.zeros(B, N, **f64)
        self.planned = torch.zeros(B, dtype=torch.bool)  # the reference is a plan (a GCS plan can fail)
        self.has_plan = torch.zeros(B, dtype=torch.bool)  # a plan to follow (none yet, or restarted)
        self.age = torch.zeros(B, dtype=torch.long)       # control steps the plan's clock has run
        self.since = torch.zeros(B, dtype=torch.long)     # control steps since the plan was made
        self.engaged = torch.ones(B, dtype=torch.bool)    # the pusher at the plan's contact (its clock runs)
        self.ever_engaged = torch.zeros(B, dtype=torch.bool)  # reached a plan's contact while it pushed
        self.blocked = torch.zeros(B, dtype=torch.bool)   # the object between the pusher and the contact
        self.wait = torch.zeros(B, **f64)                  # s the pusher needs to reach the plan's contact

    # --- the plans ----------------------------------------------------------------------------------
    def adopt(self, idx, plans: Plans, age=0, since=0):
        """Make ``plans`` the plans in force of problems ``idx``, their clocks at ``age`` and ``since``
        control steps (ints or ``(b,)`` long)."""
        self.obj[idx], self.contact_body[idx], self.active[idx] = plans.obj, plans.contact_body, plans.active
        self.contact[idx] = body_to_world2d(plans.contact_body, plans.obj[:, :-1])
        self.planned[idx] = plans.planned
        self.has_plan[idx] = True
        self.age[idx], self.since[idx] = age, since

    def at(self, t: torch.Tensor, rows=slice(None)):
        """Reference of the plans ``rows`` (all by default) at plan times ``t (b, M)`` s: object
        ``(b, M, 3)``, contact ``(b, M, 2)``, active ``(b, M)``."""
        N, dt = self.cfg.horizon, self.cfg.dt
        u = (t / dt).clamp(0, N)
        i = self.knot(t)
        f = (u - i).unsqueeze(-1)
        plan_obj = self.obj[rows]
        a = torch.gather(plan_obj, 1, i[..., None].expand(-1, -1, 3))
        b = torch.gather(plan_obj, 1, (i + 1)[..., None].expand(-1, -1, 3))
        d = b - a
        d = torch.cat((d[..., :2], wrap_angle(d[..., 2:])), -1)
        obj = a + f * d
        # the knot's contact, on the object where the plan has it at t (not where it was at the knot)
        contact = body_to_world2d(self.contact_body_at(t, rows), obj)
        active = torch.gather(self.active[rows], 1, i) * (u < N)
        return obj, contact, active

    def knot(self, t: torch.Tensor) -> torch.Tensor:
        """The plan's knot (long, same shape) at plan times ``t`` s, held at the last one past the end."""
        return (t / self.cfg.dt).clamp_min(0).floor().long().clamp(max=self.cfg.horizon - 1)

    def contact_body_at(self, t: torch.Tensor, rows=slice(None)) -> torch.Tensor:
        """The plan's contact (the pusher's centre, object frame, m) of the plans ``rows`` at plan times
        ``t (b, M)`` s -> ``(b, M, 2)``."""
        return torch.gather(self.contact_body[rows], 1, self.knot(t)[..., None].expand(-1, -1, 2))

    def clock(self) -> torch.Tensor:
        """``(B,)`` s: each plan's time now, the plan's end where there is no plan to follow."""
        end = self.cfg.horizon * self.cfg.dt
        return torch.where(self.has_plan, (self.age.double() * self.dt_control).clamp_max(end), end)

    def drift(self, state: torch.Tensor):
        """How far each object is from its plan now: ``state (B, >=3)`` float64 -> ``(m (B,), rad (B,))``."""
        e = state[:, :3] - self.at(self.clock()[:, None])[0][:, 0]
        return e[:, :2].norm(dim=-1), wrap_angle(e[:, 2]).abs()

    # --- following -------------------------------------------------------------------------------
    def observe(self, state: torch.Tensor):
        """Engagement at ``state (B, 5)`` float64 (object pose, pusher): whether each plan's clock runs
        (the pusher near the planned contact, or the plan not pushing), the wait for the pusher to get
        there, the episode's engagement latch, and whether the object blocks the straight way."""
        cfg = self.cfg
        t = (self.age.double() * self.dt_control)[:, None]
        _, q, act = self.at(t)
        if cfg.contact_frame == "object":
            q = body_to_world2d(self.contact_body_at(t), state[:, None, :3])
        gap = (state[:, 3:5] - q[:, 0]).norm(dim=-1)
        near = gap < cfg.engage_distance
        self.engaged = near | (act[:, 0] == 0)
        self.wait = torch.where(self.engaged, 0.0, (gap - cfg.engage_distance) / self.max_speed)
        self.ever_engaged |= near & (act[:, 0] > 0)
        seg = state[:, None, 3:5] + torch.linspace(0, 1, 9, dtype=state.dtype)[None, :, None] * (
            q[:, :1] - state[:, None, 3:5])
        body = world_to_body2d(seg, state[:, None, :3])
        # (half the pusher's reach: its radius for a disk; a cube's corners reach farther)
        clear = self.model.sdf(body.to(torch.float64)) > 0.5 * pusher_reach(self.model.pusher)
        self.blocked = ~clear.all(dim=-1) & (act[:, 0] > 0)

    def tick(self, engaged: torch.Tensor | None = None):
        """Advance the clocks of the engaged plans by one control step; ``engaged (B,)`` bool replaces
        :meth:`observe`'s test where given."""
        self.age += (self.engaged if engaged is None else engaged).long()
        self.since += 1

    def window(self, T: int, dtype, device) -> ReferenceWindow:
        """The reference over the MPPI horizon: times age*dt + max(0, k*dt - f wait), k = 1..T, f the
        ``window_wait_factor``; the contact in the object frame too where ``contact_frame``
        is ``"object"``."""
        ahead = torch.arange(1, T + 1, dtype=torch.float64) * self.dt_control
        if self.cfg.window_wait_factor > 0:
            ahead = (ahead - self.cfg.window_wait_factor * self.wait[:, None]).clamp_min(0)
        t = self.clock()[:, None] + ahead
        obj, contact, active = self.at(t)
        kw = dict(dtype=dtype, device=device)
        body = self.contact_body_at(t).to(**kw) if self.cfg.contact_frame == "object" else None
        return ReferenceWindow(obj.to(**kw), contact.to(**kw), active.to(**kw), body)

    def contact_now(self) -> torch.Tensor:
        """``(B, 2)`` the plan's contact now (the pusher's centre, object frame, m)."""
        return self.contact_body_at(self.clock()[:, None])[:, 0]
