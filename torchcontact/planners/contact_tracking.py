"""Executing a CRISP contact plan directly: the seed's CRISP + IK baseline for a planar pusher.

The plan gives, per knot, the object pose and the pusher centre touching the planned contact
point. Executing it needs two things the object-level plan does not say: how the pusher gets to
a contact (around the object, not through it) and how it follows a contact when the object has
drifted from the plan. :class:`ContactTracker` answers both in the object's *current* frame: the
planned contact, expressed relative to the planned object pose, is placed on the object where it
is now. The result is a pusher target per step; for the pusher the inverse kinematics is the
identity (the arm maps the same targets through its IK).
"""
from __future__ import annotations

import math

import torch

from ..geometry import body_to_world2d, rotate2d, world_to_body2d


def capped_velocity(delta: torch.Tensor, max_speed: float, dt: float) -> torch.Tensor:
    """Velocity that covers ``delta (..., 2)`` m in one step of ``dt`` s, capped at ``max_speed`` m/s -> ``(..., 2)``."""
    v = delta / dt
    return v * (max_speed / v.norm(dim=-1, keepdim=True).clamp_min(max_speed)).clamp(max=1.0)


def pusher_reach(pusher) -> float:
    """Radius (m) of the disk about the pusher's centre that holds all of it."""
    return pusher.radius + max(math.hypot(x, y) for x, y in pusher.offsets)


def route_velocity(model, pose: torch.Tensor, pusher: torch.Tensor, target_body: torch.Tensor, clearance: float,
                   max_speed: float, dt: float, samples: int = 16) -> torch.Tensor:
    """Pusher velocity towards a point outside the object, around the object where the straight line is blocked.

    ``pose: (B, 3)`` object (m, rad), ``pusher: (B, 2)`` world m, ``target_body: (B, 2)`` body frame m
    (at least ``clearance`` m off the surface) -> ``(B, 2)`` m/s world. Blocked: some point of the
    segment comes within ``clearance / 2`` of the surface (pusher reach included). Then the pusher
    follows the ``clearance`` level set of the SDF, turning the way that is shorter around the object's
    centre, with a normal correction that holds it on that level set.
    """
    sdf, reach = model.sdf, pusher_reach(model.pusher)
    p = world_to_body2d(pusher, pose)
    frac = torch.linspace(0.0, 1.0, samples, dtype=p.dtype, device=p.device)[:, None]
    seg = p[:, None] + frac * (target_body - p)[:, None]
    blocked = (sdf(seg) - reach).amin(-1) < 0.5 * clearance
    c, s = torch.cos(pose[:, 2]), torch.sin(pose[:, 2])
    straight = capped_velocity(rotate2d(target_body - p, c, s), max_speed, dt)
    phi, g = sdf.distance_and_normal(p)
    gap = phi - reach
    tangent = torch.stack((-g[:, 1], g[:, 0]), -1)  # counter-clockwise around a convex shape
    turn = torch.sign(p[:, 0] * target_body[:, 1] - p[:, 1] * target_body[:, 0])
    turn = torch.where(turn == 0, torch.ones_like(turn), turn)
    hold = ((clearance - gap) / clearance).clamp(-1.0, 1.0)
    d = turn[:, None] * tangent + hold[:, None] * g
    around = rotate2d(d / d.norm(dim=-1, keepdim=True).clamp_min(1e-9), c, s) * max_speed
    return torch.where(blocked[:, None], around, straight)


class ContactTracker:
    """Pusher commands that execute the plans of a :class:`~torchcontact.planners.plan_follower.PlanFollower`.

    Per problem and step: while the plan pushes and the pusher is at the planned contact (within
    ``engage`` m, in the object's current frame), move the contact as the plan moves it, closing a
    gap that opens by at most ``press`` m per step; while the plan pushes but the pusher is elsewhere,
    go to the contact's approach point ``clearance`` m out along the normal (around the object), then
    in along the normal; while the plan does not push, go to the approach point of its next push.
    """

    def __init__(self, follower, model, max_speed: float, dt: float, clearance: float = 0.01,
                 press: float = 0.002, engage: float | None = None):
        self.ref, self.model, self.max_speed, self.dt = follower, model, float(max_speed), float(dt)
        self.clearance, self.press = float(clearance), float(press)
        self.engage = float(engage if engage is not None else follower.cfg.engage_distance)

    def _contact_body(self, t: torch.Tensor):
        """Planned pusher centre in the planned object frame at plan times ``t (B, M)`` s, with the
        outward normal there and the plan's activity: ``(B, M, 2), (B, M, 2), (B, M)``."""
        obj, q, act = self.ref.at(t)
        qb = world_to_body2d(q, obj)
        _, n = self.model.sdf.distance_and_normal(qb)
        return qb, n, act, obj

    def act(self, state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``state: (B, 5)`` (float64, CPU) -> pusher velocity ``(B, 2)`` m/s, engaged ``(B,)`` bool
        (the plan's clock should run: engaged in a push, or the plan does not push now)."""
        ref, dt = self.ref, self.dt
        pose, p = state[:, :3], state[:, 3:5]
        B = state.shape[0]
        n_look = int(math.ceil(ref.cfg.horizon * ref.cfg.dt / dt)) + 1
        t = (ref.age.double()[:, None] + torch.arange(n_look + 1, dtype=torch.float64)) * dt
        qb, nb, act, obj = self._contact_body(t)
        rows = torch.arange(B)
        # the current (k = 0) or else the next push of the plan
        pushing = act > 0
        k = torch.where(pushing, torch.arange(n_look + 1, dtype=torch.float64), float("inf")).amin(-1)
        has = torch.isfinite(k)
        k = k.nan_to_num(0.0, posinf=0.0).long()
        q_now = body_to_world2d(qb[rows, k], pose)
        pre = qb[rows, k] + nb[rows, k] * self.clearance
        at_contact = (p - q_now).norm(dim=-1) < self.engage
        now = pushing[:, 0]
        engaged = now & at_contact
        # in contact: the plan's contact displacement over one step, relative to the planned pose, on
        # the object as it is now
        rel = world_to_body2d(body_to_world2d(qb[:, 1], obj[:, 1]), obj[:, 0])
        gap = self.model.sdf(world_to_body2d(p, pose)) - pusher_reach(self.model.pusher)
        # close a gap that opened (the simulator's contact is soft), never press on a touching pusher:
        # the object would move by the press every step
        press = gap.clamp(0.0, self.press)
        target = body_to_world2d(rel - press[:, None] * nb[:, 1], pose)
        track = capped_velocity(target - p, self.max_speed, dt)
        # approaching: to the approach point around the object, then straight in along the normal
        near_pre = (p - body_to_world2d(pre, pose)).norm(dim=-1) < self.clearance + self.engage
        go_in = capped_velocity(q_now - p, self.max_speed, dt)
        route = route_velocity(self.model, pose, p, pre, self.clearance, self.max_speed, dt)
        approach = torch.where(near_pre[:, None], go_in, route)
        v = torch.where(engaged[:, None], track, approach)
        v = torch.where(has[:, None], v, torch.zeros_like(v))
        return v, engaged | ~now
