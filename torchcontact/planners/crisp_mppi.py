"""CRISP-guided MPPI's settings and CRISP's problem for a task's object.

CRISP plans the object trajectory and the contact points and forces from the current object pose
to the goal; it is re-planned at a lower rate, when the object drifts from the plan or the plan
gets old (:mod:`~torchcontact.planners.reference`). MPPI then scores every rollout with
J = alpha J_CRISP + (1 - alpha) J_SDF (:mod:`~torchcontact.planners.hybrid_objective`); ``crisp-ik``
drives the pusher along the plan's contact points directly
(:mod:`~torchcontact.planners.contact_tracking`), the seed's baseline.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..dynamics.limit_surface import LimitSurface
from ..config import from_dict
from .crisp import CRISPConfig, PolygonFaceNLP, PushBoxNLP, SDFPushNLP
from .hybrid_objective import APPROACH_MODES


@dataclass
class CRISPPlanConfig:
    """The object-level plan and how MPPI follows it (lengths m, times s, steps: control steps); the
    reasoning behind each rule: ``docs/design/crisp_mppi.md``."""

    horizon: int = 30               # CRISP knots (>= 2)
    dt: float = 0.1                 # s per knot (> 0)
    object_speed: float = 0.5       # planned object speed bound, a fraction of the pusher's top speed (> 0)
    replan_distance: float = 0.03   # m of object drift from the plan that triggers a re-plan (>= 0)
    replan_angle: float = 0.25      # rad of drift that triggers a re-plan (>= 0)
    replan_every: int = 40          # control steps: a plan older than this is redone (>= 0)
    replan_min: int = 10            # control steps: never re-plan more often (>= 0)
    replan_async: bool = False      # re-plans solved in a background thread, taken up replan_delay steps later
    replan_delay: int = 10          # control steps from asking for a re-plan to taking it up (>= 1 when async)
    replan_queue: bool = False      # a problem's re-plan queues behind the others' instead of waiting for them
    replan_iterations: int | None = None  # SQP iterations a re-plan may take (>= 1; None: CRISP's limit)
    engage_distance: float = 0.02   # m: the plan's clock runs once the pusher is this close to its contact (>= 0)
    contact_frame: str = "plan"     # the plan's contact for engagement and J_CRISP: on "plan" (its object) or "object" (the real one)
    window_wait_factor: float = 0.0  # straight trips at top speed the window holds while the pusher travels (>= 0; 0: none)
    goal_while_waiting: bool = True  # J_SDF's goal term on while the pusher travels to the contact
    alpha: float = 0.5              # J = alpha J_CRISP + (1 - alpha) J_SDF, in [0, 1]
    handover_distance: float = 0.03  # m from the goal within which J_SDF alone finishes (>= 0)
    handover_angle: float = 0.3      # rad from the goal within which J_SDF alone finishes (>= 0)
    stall_steps: int | None = 40    # control steps without stall_progress before J_SDF takes over (>= 1; None: never)
    stall_progress: float = 0.01    # m of goal-error progress (angles by orientation_scale) that is not a stall (>= 0)
    stall_replans: int = 0          # fresh plans a stalled problem gets before that handover (>= 0)
    revivals: int = 0               # fresh plans per episode for a problem idle near the goal under J_SDF (>= 0)
    revive_progress: float = 0.002  # m in stall_steps below which J_SDF counts as idle (>= 0)
    approach_under_plan: str = "when_blocked"  # J_SDF's approach term under a plan: "when_blocked" (to the plan's contact) or "always"
    track: float = 10.0             # weight of the object-pose distance to the plan (>= 0)
    contact: float = 5.0            # weight of the pusher-to-planned-contact distance while the plan pushes (>= 0)
    orientation_scale: float = 0.1  # m per rad in the pose distances (>= 0)
    max_faces: int = 8              # polygons with more faces plan with the SDF-normal model (>= 3)
    obstacle_margin: float | None = 0.01  # m the planned object keeps from obstacles (>= 0; None: left to J_SDF)
    detour_clearance: float | None = 0.02  # m beyond both bounding circles for the detour guesses (>= 0; None: no detours)
    contact_margin: float | None = None  # m inset of face contacts from corners (>= 0; None: the pusher's radius)
    goal_weight: float | None = None  # the plan's cost of a goal error of one tolerance (> 0; None: CRISP's absolute 100)
    crisp: dict = field(default_factory=lambda: {"qp_solver": "clarabel"})  # the re-plans' CRISPConfig

    def __post_init__(self):
        def need(ok: bool, name: str, expected: str):
            if not ok:
                raise ValueError(f"crisp.{name} must be {expected}, got {getattr(self, name)!r}")

        def integer(v):
            return isinstance(v, int) and not isinstance(v, bool)

        need(integer(self.horizon) and self.horizon >= 2, "horizon", "an integer >= 2 (knots)")
        need(integer(self.max_faces) and self.max_faces >= 3, "max_faces", "an integer >= 3")
        for name in ("stall_replans", "revivals", "replan_every", "replan_min", "replan_delay"):
            need(integer(getattr(self, name)) and getattr(self, name) >= 0, name, "an integer >= 0")
        need(self.stall_steps is None or (integer(self.stall_steps) and self.stall_steps >= 1), "stall_steps",
             "an integer >= 1 or null")
        for name in ("dt", "object_speed"):
            need(_finite(getattr(self, name)) and getattr(self, name) > 0, name, "finite and > 0")
        for name in ("replan_distance", "replan_angle", "engage_distance", "handover_distance", "handover_angle",
                     "stall_progress", "track", "contact", "orientation_scale"):
            need(_finite(getattr(self, name)) and getattr(self, name) >= 0, name, "finite and >= 0")
        need(_finite(self.alpha) and 0 <= self.alpha <= 1, "alpha", "in [0, 1]")
        for name in ("obstacle_margin", "contact_margin"):
            need(getattr(self, name) is None or (_finite(getattr(self, name)) and getattr(self, name) >= 0), name,
                 ">= 0 m or null")
        need(isinstance(self.crisp, dict), "crisp", "a mapping of CRISPConfig fields")
        from_dict(CRISPConfig, dict(self.crisp), "planner", "crisp.crisp")  # the re-plans' solver settings
        need(self.contact_frame in ("plan", "object"), "contact_frame", "'plan' or 'object'")
        need(self.approach_under_plan in APPROACH_MODES, "approach_under_plan",
             f"one of {', '.join(map(repr, APPROACH_MODES))}")
        need(self.window_wait_factor >= 0, "window_wait_factor", ">= 0")
        need(self.revive_progress >= 0, "revive_progress", ">= 0 m")
        need(self.detour_clearance is None or self.detour_clearance >= 0, "detour_clearance", ">= 0 m or null")
        need(not self.replan_async or self.replan_delay >= 1, "replan_delay", ">= 1 control step")
        need(self.replan_iterations is None or self.replan_iterations >= 1, "replan_iterations", ">= 1 or null")
        need(self.goal_weight is None or self.goal_weight > 0, "goal_weight", "> 0 or null")


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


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
