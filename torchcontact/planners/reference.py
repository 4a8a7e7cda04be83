"""The closed loop's reference: a plan source, the follower of its plans, and when to re-plan.

Each control step :meth:`Reference.update` re-plans the problems that need it (no plan yet, a plan
older than ``replan_every`` steps, or an object that drifted from its plan by ``replan_distance`` m or
``replan_angle`` rad, at most every ``replan_min`` steps), first plans at once and re-plans in the
background where ``replan_async`` is set, then updates the follower's engagement. :meth:`tick` runs
the clocks after the control step.
"""
from __future__ import annotations

import torch

from .plan_follower import PlanFollower
from .plan_sources import AsyncReplans, CRISPPlanSource


class Reference:
    """B problems' plans from ``source`` (:class:`~torchcontact.planners.plan_sources.CRISPPlanSource`
    or a GCS source), followed by a :class:`~torchcontact.planners.plan_follower.PlanFollower`; ``cfg``
    a ``CRISPPlanConfig``."""

    def __init__(self, cfg, model, max_speed: float, source):
        self.cfg, self.model, self.source = cfg, model, source
        self.follower = PlanFollower(cfg, model, max_speed)
        self.replans = AsyncReplans(cfg.replan_delay) if cfg.replan_async else None
        self.first_plans: list[dict | None] = []

    def reset(self, B: int):
        if self.replans is not None:
            self.replans.reset(B)
        self.follower.reset(B)
        self.source.reset(B)
        self.first_plans = [None] * B  # each problem's first plan of the episode (record())

    def update(self, state: torch.Tensor, goal: torch.Tensor, dt_control: float):
        """Re-plan the problems that need it and observe engagement. ``state (B, 5)``, ``goal (B, 3)``."""
        cfg, f = self.cfg, self.follower
        f.dt_control = float(dt_control)
        st, goal = state.detach().double().cpu(), goal.detach().double().cpu()
        t_now = f.clock()
        drift, turn = f.drift(st)
        first = ~f.has_plan
        need = first | (f.since >= cfg.replan_every) | (
            (f.since >= cfg.replan_min) & ((drift > cfg.replan_distance) | (turn > cfg.replan_angle)))
        pending = self.replans.pending() if self.replans is not None else []
        need[pending] = first[pending]
        idx = need.nonzero().flatten().tolist()
        if self.replans is not None and idx:
            later = [i for i in idx if not first[i]]
            idx = [i for i in idx if first[i]]
            if later and (cfg.replan_queue or not self.replans.jobs):
                self.replans.submit(self.source.prepare(later, st[later], goal[later], t_now[later], first[later], f),
                                    self.source.solve)
        if idx:
            if self.replans is not None:
                self.replans.wait()  # one solver: a fresh plan (restart) waits for the background solves
            request = self.source.prepare(idx, st[idx], goal[idx], t_now[idx], first[idx], f)
            self._adopt(idx, self.source.finish(request, self.source.solve(request)))
        if self.replans is not None:
            for job, res in self.replans.due():
                keep = [j for j, i in enumerate(job.request.idx) if i not in job.dropped]
                if keep:
                    idx = [job.request.idx[j] for j in keep]
                    self._adopt(idx, self.source.finish(job.request, res, keep), self.replans.pending_age[idx],
                                job.waited)
        f.observe(st)

    def _adopt(self, idx, plans, age=0, since=0):
        self.follower.adopt(idx, plans, age, since)
        for i in idx:
            if self.first_plans[i] is None:
                self.first_plans[i] = self.source.record(i, self.follower)

    def restart(self, idx):
        """Plan the problems ``idx`` afresh at the next :meth:`update`, as first plans are: the straight
        guess (and the detours), the base penalties, no iteration cap. A pending re-plan of theirs is
        dropped when it is taken up."""
        if not len(idx):
            return
        self.follower.has_plan[idx] = False
        self.source.restart(idx)
        if self.replans is not None:
            self.replans.drop(idx)

    def tick(self, engaged: torch.Tensor | None = None):
        """Advance the clocks of the engaged plans by one control step. ``engaged (B,)`` bool, if given,
        replaces the follower's own test (crisp-ik's tracker knows where the pusher is in the object's
        current frame)."""
        step = (self.follower.engaged if engaged is None else engaged).long()
        self.follower.tick(engaged)
        if self.replans is not None:
            self.replans.tick(step)

    def record(self, i: int) -> dict:
        """Problem ``i``'s plan in force, JSON-ready (the source's record)."""
        return self.source.record(i, self.follower)


class CRISPReference(Reference):
    """CRISP plans of ``task``'s object (:class:`~torchcontact.planners.plan_sources.CRISPPlanSource`)."""

    def __init__(self, task, cfg, model):
        super().__init__(cfg, model, float(task.robot.max_speed), CRISPPlanSource(task, cfg, model))
