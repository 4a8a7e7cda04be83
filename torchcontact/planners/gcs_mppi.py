"""GCS plans tracked by MPPI in the closed loop (``gcs-mppi``), like crisp-mppi.

The GCS planner decides the mode sequence (which face to push, how the finger goes round) and the
object and finger trajectories; :class:`GCSReference` turns a rounded plan into the same reference
window crisp-mppi's hybrid reward reads (object poses, the finger's planned contact in the object's
frame, whether the plan pushes), and re-plans on drift as crisp-mppi does. GCS solves one problem
at a time (seconds each, a relaxation per plan), so it re-plans seldom.
"""
from __future__ import annotations

import math

import numpy as np
import torch

from .crisp_mppi import CRISPPlanConfig
from .gcs import GCSConfig, GCSPlan, GCSPlanner
from .plan_follower import Plans
from .plan_sources import PlanRequest
from .reference import Reference

# The reference a GCS plan fills: 8 s of 0.1 s knots by default (a plan is a few modes of 1-2 s), and
# re-plans at most every 2 s and at least every 5 s.
GCS_REFERENCE_DEFAULTS = dict(horizon=80, dt=0.1, replan_min=40, replan_every=100, replan_distance=0.03,
                              replan_angle=0.25)


class GCSPlanSource:
    """GCS plans, one problem at a time, on a reference grid of ``cfg.horizon`` knots of ``cfg.dt`` s:
    the plan source of :class:`GCSReference` (the steps of
    :class:`~torchcontact.planners.plan_sources.CRISPPlanSource`)."""

    def __init__(self, task, cfg: CRISPPlanConfig, gcs_cfg: GCSConfig):
        if cfg.stall_replans:
            raise ValueError("crisp.stall_replans is not supported by gcs-mppi (a stalled GCS plan is handed over "
                             "to J_SDF at once)")
        if cfg.revivals:
            raise ValueError("crisp.revivals is not supported by gcs-mppi (a GCS plan is not restarted)")
        if cfg.replan_async:
            raise ValueError("crisp.replan_async is not supported by gcs-mppi (GCS re-plans one problem at a "
                             "time, in the loop)")
        self.cfg = cfg
        self.planner = GCSPlanner.from_task(task, gcs_cfg)
        self.plans = 0
        self.last_status: list[str] = []
        self.reset(0)

    def reset(self, B: int):
        self.plans = 0
        self.failures = 0
        self.gcs_plans: list[GCSPlan | None] = [None] * B  # each problem's last GCS plan (None: none, or it raised)
        self.messages: list[str] = ["not planned"] * B  # each problem's last plan status, or why it raised

    def restart(self, idx):
        """GCS plans hold no solver state between plans: a fresh plan is a plain re-plan."""

    def _finger_start(self, pose: np.ndarray, finger: np.ndarray) -> np.ndarray:
        """The pusher's position, moved out of the object's faces to its radius plus 1 mm if it sits
        closer (in contact, say): GCS starts in a non-collision mode."""
        g, r = self.planner.geom, self.planner.finger_radius
        c, s = math.cos(pose[2]), math.sin(pose[2])
        R = np.array([[c, -s], [s, c]])
        f = R.T @ (finger - pose[:2])
        gap = f @ g.n.T - g.d
        j = int(np.argmax(gap))
        if gap[j] < r + 1e-3:
            f = f + (r + 1e-3 - gap[j]) * g.n[j]
        return pose[:2] + R @ f

    def prepare(self, idx, state, goal, t0, first, follower) -> PlanRequest:
        """GCS's problems of ``idx``: the object poses, finger starts and goals (the plans in force only
        for their contacts, kept where a plan fails)."""
        return PlanRequest(list(idx), first, (state, goal, follower.contact_body[idx].clone()), state[:, :3],
                           torch.arange(len(idx)))

    def solve(self, request: PlanRequest) -> list:
        """``[(plan or None, message)]``: GCS on each problem (``None`` where it raised)."""
        state, goal, _ = request.args
        out = []
        for j in range(len(request.idx)):
            p = state[j, :3].numpy()
            try:
                plan = self.planner.plan(p, self._finger_start(p, state[j, 3:5].numpy()), goal[j].numpy())
            except ValueError as exc:  # the finger too far from the object, say: no reference
                out.append((None, str(exc)))
            else:
                out.append((plan, plan.status))
        return out

    def finish(self, request: PlanRequest, res: list, keep=None) -> Plans:
        """The GCS plans on the reference grid; a failed one rests at the current pose (not planned: J_SDF
        alone drives it until a re-plan succeeds, and drift still re-plans)."""
        N, dt = self.cfg.horizon, self.cfg.dt
        state, _, old_contact = request.args
        b = len(request.idx)
        obj = state[:, None, :3].expand(b, N + 1, 3).clone()
        contact_body, active = old_contact.clone(), torch.zeros(b, N, dtype=torch.float64)
        planned = torch.zeros(b, dtype=torch.bool)
        t = np.arange(N + 1) * dt
        for j, (i, (plan, msg)) in enumerate(zip(request.idx, res)):
            self.plans += 1
            self.gcs_plans[i], self.messages[i] = plan, msg
            if plan is None or not plan.success:
                self.failures += 1
                continue
            planned[j] = True
            o, _ = plan.sample(t)
            # finger (object frame) and whether the plan pushes, per reference step
            fb = np.stack([np.interp(t[:-1], plan.times, plan.states[:, 4 + a]) for a in range(2)], -1)
            step_contact = np.array([n.startswith("contact") for n in plan.step_modes], dtype=np.float64)
            k = np.clip(np.searchsorted(plan.times, t[:-1] + 0.5 * dt) - 1, 0, len(step_contact) - 1)
            obj[j], contact_body[j] = torch.as_tensor(o), torch.as_tensor(fb)
            active[j] = torch.as_tensor(step_contact[k] * (t[:-1] < plan.times[-1]))
        self.last_status = [m for _, m in res]
        return Plans(obj, contact_body, active, planned)

    def record(self, i: int, follower=None) -> dict:
        """Problem ``i``'s last GCS plan as :func:`gcs_plan_record` gives it."""
        return gcs_plan_record(self.gcs_plans[i], self.messages[i])


class GCSReference(Reference):
    """GCS plans (:class:`GCSPlanSource`) followed as crisp-mppi follows CRISP's."""

    def __init__(self, task, cfg: CRISPPlanConfig, model, gcs_cfg: GCSConfig):
        super().__init__(cfg, model, float(task.robot.max_speed), GCSPlanSource(task, cfg, gcs_cfg))


def gcs_plan_record(p: GCSPlan | None, message: str = "") -> dict:
    """A GCS plan, JSON-ready, world frame: ``status`` (``message`` without a plan), ``modes``,
    ``step_modes``, ``relaxed_cost``, ``rounded_cost``, ``gap``, times (s) and, with a plan, ``times
    (N+1,)``, ``object (N+1, 3)``, ``finger (N+1, 2)`` m, ``controls (N, 2)`` N."""
    if p is None:
        return dict(solver="gcs", status=message, success=False)
    out = dict(solver="gcs", status=p.status, success=p.success, solver_status=p.solver_status, modes=list(p.modes),
               step_modes=list(p.step_modes), relaxed_cost=p.relaxed_cost, rounded_cost=p.rounded_cost, gap=p.gap,
               relaxation_time=p.relaxation_time, rounding_time=p.rounding_time, layers=p.layers,
               candidates=len(p.candidates))
    if p.states is not None:
        out.update(times=p.times.tolist(), object=p.object_poses().tolist(), finger=p.finger_world().tolist(),
                   controls=p.controls.tolist(), horizon_s=float(p.times[-1]))
    return out
