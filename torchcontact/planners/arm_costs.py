"""The seed's arm-level MPPI terms for end-effector-mediated pushing with the xArm6.

The planar pushing objective (goal, reach, approach, speed cap, alignment, penetration, obstacles)
scores the object and the tip's planar path; the arm adds joint effort and smoothness, the
end effector's uprightness J_rpy, the tip height, link clearance from the table and the object,
and a joint-limit barrier. Rollout states are ``(..., T+1, 12)``: object pose, q, tip xyz.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence

import torch

from .._checks import check_positive
from ..geometry import world_to_body2d
from .costs import PushingCostConfig, PushingObjective, effort, smoothness


@dataclass
class ArmCostConfig:
    """Weights (and margins in m / rad) of the arm's terms."""

    joint_effort: float = 0.01
    joint_smoothness: float = 0.05
    rpy: float = 5.0              # 1 - cos(tilt of the stick from vertical), per step
    height: float = 2000.0        # (tip z - pushing height)^2, m^2, per step
    table_clearance: float = 1000.0
    table_margin: float = 0.01    # m between any link capsule (the tip excepted) and the table
    object_clearance: float = 1000.0
    object_margin: float = 0.01   # m between link capsules (not the rod and tip) and the object
    joint_limit: float = 100.0
    joint_margin: float = 0.1     # rad

    def __post_init__(self):
        for k, v in self.__dict__.items():
            check_positive(k, v, allow_zero=True)


class ArmObjective:
    """J_SDF for the arm: the planar objective on (object, tip xy) plus the arm terms.

    ``push_height``: tip height (m) that pushes the object's side (half its height, say).
    """

    def __init__(self, model, push_height: float, planar: PushingCostConfig | None = None,
                 arm: ArmCostConfig | None = None, obstacles: Sequence = ()):
        self.model = model
        self.kin = model.kin
        self.push_height = float(push_height)
        self.planar = PushingObjective(model.planar, planar, obstacles)
        self.cfg = arm if arm is not None else ArmCostConfig()
        # link capsules checked against the object: all but the rod (the last, just above the tip);
        # against the table: all but the base's, which stands on it
        self._links = torch.arange(len(self.kin.capsule_radius) - 1)
        self._moving = (self.kin.capsule_link > 0).nonzero().flatten()

    def approach_to(self, states: torch.Tensor, goal: torch.Tensor, point: torch.Tensor) -> torch.Tensor:
        """The planar objective's approach term towards ``point`` for the tip: ``states (B, K, T+1, 12)``,
        ``goal (B, 1, 3)``, ``point (B, 1, 2)`` m (object frame) -> ``(B, K)``."""
        return self.planar.approach_to(self.model.planar_states(states), goal, point)

    def __call__(self, states: torch.Tensor, controls: torch.Tensor, ctx: Mapping[str, torch.Tensor]):
        c = self.cfg
        dt = self.model.dt
        planar_states = self.model.planar_states(states)
        tip_v = (states[..., 1:, 9:11] - states[..., :-1, 9:11]) / dt
        terms = self.planar(planar_states, tip_v, {"goal": ctx["goal"]})
        q = states[..., 1:, 3:9]
        terms["joint_effort"] = c.joint_effort * effort(controls).sum(-1)
        u_prev = ctx.get("u_prev")
        terms["joint_smoothness"] = c.joint_smoothness * smoothness(
            controls, None if u_prev is None else u_prev.expand(controls.shape[:-2] + (6,))).sum(-1)
        R, t = self.kin.rotations_translations(q)
        tilt = 1.0 + R[..., 6, 2, 2]  # 1 - cos(angle between the stick and straight down)
        terms["rpy"] = c.rpy * tilt.sum(-1)
        dz = states[..., 1:, 11] - self.push_height
        terms["height"] = c.height * (dz * dz).sum(-1)
        p0, p1 = self.kin.capsules(q, (R, t))
        r = self.kin.capsule_radius
        m = self._moving
        low = torch.minimum(p0[..., m, 2], p1[..., m, 2]) - r[m]  # (..., T, C): lowest point of each capsule
        terms["table_clearance"] = c.table_clearance * ((c.table_margin - low).clamp_min(0.0) ** 2).sum((-1, -2))
        if c.object_clearance:
            pts = torch.stack((p0, 0.5 * (p0 + p1), p1), dim=-2)[..., self._links, :, :]  # (..., T, C', 3, 3)
            obj = states[..., 1:, None, None, :3]
            phi = self.model.sdf(world_to_body2d(pts[..., :2], obj)) - r[self._links, None]
            above = pts[..., 2] - r[self._links, None] - self.model.height  # > 0: over the object's top
            gap = torch.maximum(phi, above)
            terms["object_clearance"] = c.object_clearance * ((c.object_margin - gap).clamp_min(0.0) ** 2).sum((-1, -2, -3))
        lo, hi = self.kin.lower, self.kin.upper
        bar = (c.joint_margin - (q - lo)).clamp_min(0.0) ** 2 + (c.joint_margin - (hi - q)).clamp_min(0.0) ** 2
        terms["joint_limit"] = c.joint_limit * bar.sum((-1, -2))
        return terms
