"""The hybrid reward J = alpha J_CRISP + (1 - alpha) J_SDF and the typed data it reads.

A plan source (CRISP or GCS, :mod:`~torchcontact.planners.crisp_mppi`) and the supervisor
(:mod:`~torchcontact.planners.supervisor`) fill a :class:`Guidance` each control step; MPPI hands it
to :class:`HybridObjective` with a sample axis after the batch axis (``(B, 1, ...)``). The objective is
pure: the same rollouts and guidance give the same costs.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from ..geometry import wrap_angle

APPROACH_MODES = ("always", "when_blocked")


@dataclass
class ReferenceWindow:
    """The plan's reference over MPPI's horizon of T control steps (leading dims ``B`` or ``(B, 1)``)."""

    obj: torch.Tensor                        # (B, T, 3) planned object poses, world (m, m, rad)
    contact: torch.Tensor                    # (B, T, 2) planned pusher centres, world m
    active: torch.Tensor                     # (B, T) 1 where the plan pushes, else 0
    contact_body: torch.Tensor | None = None  # (B, T, 2) planned pusher centres, object frame m, or None


@dataclass
class Guidance:
    """What the hybrid objective reads each control step: the window and each problem's hand-over state
    (``(B,)`` flags as 0/1 floats)."""

    window: ReferenceWindow
    on: torch.Tensor            # (B,) 1 where the plan guides; 0 handed over to J_SDF, or no plan
    engaged: torch.Tensor       # (B,) 1 once the pusher reached a plan's contact while it pushed
    blocked: torch.Tensor       # (B,) 1 while the object stands between the pusher and the plan's contact
    waiting: torch.Tensor       # (B,) 1 while the plan's clock waits for the pusher to reach its contact
    contact_now: torch.Tensor   # (B, 2) the plan's contact now, object frame m


def crisp_tracking(obj: torch.Tensor, pusher: torch.Tensor, ref_obj: torch.Tensor, ref_contact: torch.Tensor,
                   active: torch.Tensor, orientation_scale: float, dim: int = -1, in_body: bool = False):
    """J_CRISP per step: object-pose distance and (while the plan pushes) pusher-to-contact distance.

    ``obj: (..., T, 3)``, ``pusher: (..., T, 2)``, ``ref_obj: (..., T, 3)``, ``ref_contact: (..., T, 2)``
    (world, m), ``active: (..., T)`` in [0, 1] -> ``(pose (..., T) m, contact (..., T) m)``. ``dim`` is
    the component axis (0 for the fields-first layout). ``in_body``: ``ref_contact`` is a point of the
    body (object frame) and the pusher is measured from it on ``obj`` itself.
    """
    dx = obj.select(dim, 0) - ref_obj.select(dim, 0)
    dy = obj.select(dim, 1) - ref_obj.select(dim, 1)
    dth = wrap_angle(obj.select(dim, 2) - ref_obj.select(dim, 2)) * orientation_scale
    pose = (dx * dx + dy * dy + dth * dth + 1e-12).sqrt()
    cx, cy = pusher.select(dim, 0), pusher.select(dim, 1)
    if in_body:  # the pusher in each object's frame
        rx, ry = cx - obj.select(dim, 0), cy - obj.select(dim, 1)
        c, s = torch.cos(obj.select(dim, 2)), torch.sin(obj.select(dim, 2))
        cx, cy = c * rx + s * ry, -s * rx + c * ry
    cx = cx - ref_contact.select(dim, 0)
    cy = cy - ref_contact.select(dim, 1)
    return pose, active * (cx * cx + cy * cy + 1e-12).sqrt()


class HybridObjective:
    """J = alpha J_CRISP + (1 - alpha) J_SDF over MPPI rollouts; ``context["guidance"]`` (a
    :class:`Guidance`) carries the plan's window and the hand-over state. Without guidance it is
    (1 - alpha) J_SDF."""

    def __init__(self, sdf_objective, cfg, pusher: slice = slice(3, 5)):
        # cfg: CRISPPlanConfig (alpha, track, contact, orientation_scale, goal_while_waiting,
        # approach_under_plan); pusher: the rollout channels of the pusher's (x, y), 9:11 (the tip) on the arm
        # (the settings are checked by CRISPPlanConfig)
        self.sdf_objective, self.cfg, self.pusher = sdf_objective, cfg, pusher
        self.approach_mode = cfg.approach_under_plan

    def __call__(self, states, controls, ctx):
        g: Guidance | None = ctx.get("guidance")
        a = self.cfg.alpha if g is None else self.cfg.alpha * g.on  # (B, 1) under guidance
        terms = {k: (1 - a) * v for k, v in self.sdf_objective(states, controls, ctx).items()}
        if g is None:
            return terms
        if not self.cfg.goal_while_waiting:
            terms["goal"] = terms["goal"] * (1 - g.on * g.waiting)
        if self.approach_mode != "always" and "approach" in terms:
            terms["approach"] = self._approach(terms["approach"], states, ctx["goal"], a, g)
        if self.cfg.alpha > 0:
            w = g.window
            S = states[..., 1:, :].movedim(-1, 0)
            ref_o = w.obj.movedim(-1, 0)  # (3, B, 1, T)
            in_body = w.contact_body is not None
            ref_c = (w.contact_body if in_body else w.contact).movedim(-1, 0)  # (2, B, 1, T)
            pose, contact = crisp_tracking(S[:3], S[self.pusher], ref_o, ref_c, w.active, self.cfg.orientation_scale,
                                           dim=0, in_body=in_body)
            terms["crisp_track"] = a * self.cfg.track * pose.mean(-1)
            terms["crisp_contact"] = a * self.cfg.contact * contact.mean(-1)
        return terms

    def _approach(self, approach, states, goal, a, g: Guidance):
        """J_SDF's approach term under a plan (``when_blocked``): routed round the object to the plan's
        contact while the object blocks the way, off otherwise."""
        routed = (1 - a) * self.sdf_objective.approach_to(states, goal, g.contact_now)
        return approach * (1 - g.on) + routed * g.on * g.blocked
