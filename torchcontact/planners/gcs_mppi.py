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

from ..geometry import body_to_world2d
from .crisp_mppi import CRISPPlanConfig, CRISPReference
from .gcs import GCSConfig, GCSPlan, GCSPlanner

# The reference a GCS plan fills: 8 s of 0.1 s knots by default (a plan is a few modes of 1-2 s), and
# re-plans at most every 2 s and at least every 5 s.
GCS_REFERENCE_DEFAULTS = dict(horizon=80, dt=0.1, replan_min=40, replan_every=100, replan_distance=0.03,
                              replan_angle=0.25)


class GCSReference(CRISPReference):
    """CRISPReference's windows and clocks, filled by GCS plans."""

    def __init__(self, task, cfg: CRISPPlanConfig, model, gcs_cfg: GCSConfig):
        self.cfg, self.model = cfg, model
        self.max_speed = float(task.robot.max_speed)
        self.planner = GCSPlanner.from_task(task, gcs_cfg)
        self.B = 0
        self.plans = 0
        self.last_status: list[str] = []
        self.failures = 0
        self._jobs, self._executor = [], None
        if cfg.stall_replans:
            raise ValueError("crisp.stall_replans is not supported by gcs-mppi (a stalled GCS plan is handed over "
                             "to J_SDF at once)")
        if cfg.revivals:
            raise ValueError("crisp.revivals is not supported by gcs-mppi (a GCS plan is not restarted)")
        if cfg.replan_async:
            raise ValueError("crisp.replan_async is not supported by gcs-mppi (GCS re-plans one problem at a "
                             "time, in the loop)")

    def reset(self, B: int):
        self.B = B
        N = self.cfg.horizon
        self.obj = torch.zeros(B, N + 1, 3, dtype=torch.float64)
        self.contact = torch.zeros(B, N, 2, dtype=torch.float64)
        self.contact_body = torch.zeros(B, N, 2, dtype=torch.float64)
        self.active = torch.zeros(B, N, dtype=torch.float64)
        self._reset_clocks(B)
        self.plans = 0
        self.failures = 0
        self.gcs_plans: list[GCSPlan | None] = [None] * B  # each problem's last GCS plan (None: none, or it raised)
        self.messages: list[str] = ["not planned"] * B  # each problem's last plan status, or why it raised
        self.first_plans: list[dict | None] = [None] * B  # each problem's first plan of the episode (record())

    def update(self, state: torch.Tensor, goal: torch.Tensor, dt_control: float):
        self._state = state.detach().double().cpu()
        super().update(state, goal, dt_control)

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

    def _plan(self, idx, pose, goal, t0):
        N, dt = self.cfg.horizon, self.cfg.dt
        status = []
        for j, i in enumerate(idx):
            p = pose[j].numpy()
            f0 = self._finger_start(p, self._state[i, 3:5].numpy())
            try:
                plan = self.planner.plan(p, f0, goal[j].numpy())
            except ValueError as exc:  # the finger too far from the object, say: no reference
                plan, msg = None, str(exc)
            else:
                msg = plan.status
            status.append(msg)
            self.plans += 1
            self.gcs_plans[i], self.messages[i] = plan, msg
            if self.first_plans[i] is None:
                self.first_plans[i] = self.record(i)
            if plan is None or not plan.success:
                self.failures += 1
                # no plan: J_SDF alone drives this problem until a re-plan succeeds (the planner
                # hands it over); the reference rests at the current pose, so drift still re-plans
                self.obj[i] = torch.as_tensor(p).expand(N + 1, 3)
                self.active[i] = 0.0
                self.planned[i] = False
                continue
            self.planned[i] = True
            t = np.arange(N + 1) * dt
            obj, _ = plan.sample(t)
            # finger (object frame) and whether the plan pushes, per reference step
            fb = np.stack([np.interp(t[:-1], plan.times, plan.states[:, 4 + a]) for a in range(2)], -1)
            step_contact = np.array([n.startswith("contact") for n in plan.step_modes], dtype=np.float64)
            k = np.clip(np.searchsorted(plan.times, t[:-1] + 0.5 * dt) - 1, 0, len(step_contact) - 1)
            act = step_contact[k] * (t[:-1] < plan.times[-1])
            self.obj[i] = torch.as_tensor(obj)
            self.contact_body[i] = torch.as_tensor(fb)
            self.contact[i] = body_to_world2d(self.contact_body[i], self.obj[i, :-1])
            self.active[i] = torch.as_tensor(act)
        self.last_status = status

    def record(self, i: int) -> dict:
        """Problem ``i``'s last GCS plan as :func:`gcs_plan_record` gives it."""
        return gcs_plan_record(self.gcs_plans[i], self.messages[i])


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
