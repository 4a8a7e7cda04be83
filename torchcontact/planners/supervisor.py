"""Who drives each problem of a hybrid planner: the plan's reward or J_SDF alone, as an explicit mode per
problem with named transitions (``docs/design/crisp_mppi.md``, "Handover, stall and revival").

Modes: ``FOLLOW`` (the hybrid reward; J_SDF alone within the handover distance of the goal), ``LATCHED``
(the plan stalled: J_SDF alone for the rest of the episode), ``REVIVED`` (J_SDF sat idle near the goal
outside the tolerance: a fresh plan and the hybrid reward back, near the goal too).

Transitions, once per control step, from the goal error's progress:
- FOLLOW, stalled (``stall_steps`` steps without ``stall_progress``): a fresh plan while ``stall_replans``
  last (mode kept, counters reset), else LATCHED. With ``revivals``, a stall within the handover is left
  to the revival rule instead.
- FOLLOW or LATCHED, within the handover, outside the task's tolerance and idle (``stall_steps`` steps
  without ``revive_progress``), revivals left: REVIVED, with a fresh plan.
- REVIVED, stalled: LATCHED.
"""
from __future__ import annotations

from enum import IntEnum

import torch

from ..geometry import wrap_angle


class Mode(IntEnum):
    FOLLOW = 0
    LATCHED = 1
    REVIVED = 2


def _without_progress(err, best, count, margin: float):
    """``(best, count)`` after one more step: the best error ``err (B,)`` so far, and the steps since it last
    fell ``margin`` (m) below the previous best."""
    better = err < best - margin
    return torch.where(better, err, best), torch.where(better, 0, count + 1)


class Supervisor:
    """The per-problem mode of a hybrid planner. ``cfg``: a ``CRISPPlanConfig`` (its stall, revival and
    handover fields); ``tolerance``: the task's ``(m, rad)``."""

    def __init__(self, cfg, tolerance: tuple[float, float]):
        self.cfg, self.tolerance = cfg, (float(tolerance[0]), float(tolerance[1]))
        self.reset(0)

    def reset(self, B: int) -> None:
        self.mode = torch.full((B,), int(Mode.FOLLOW), dtype=torch.long)
        self.fresh_plans = torch.zeros(B, dtype=torch.long)  # stall re-plans made
        self.revivals = torch.zeros(B, dtype=torch.long)     # revivals made
        self._best = torch.full((B,), float("inf"), dtype=torch.float64)
        self._stalled_for = torch.zeros(B, dtype=torch.long)
        self._best_idle = torch.full((B,), float("inf"), dtype=torch.float64)
        self._idle_for = torch.zeros(B, dtype=torch.long)

    @property
    def active(self) -> bool:
        """Whether stalls are watched at all (``stall_steps`` set)."""
        return self.cfg.stall_steps is not None

    def near(self, state: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """``(B,)`` bool: within the handover distance and angle of the goal. ``state (B, >=3)``, ``goal (B, 3)``."""
        c = self.cfg
        return ((state[:, :2] - goal[:, :2]).norm(dim=-1) < c.handover_distance) & (
            wrap_angle(state[:, 2] - goal[:, 2]).abs() < c.handover_angle)

    def plan_on(self, state: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """``(B,)`` bool: the plan's reward is on (FOLLOW away from the goal, or REVIVED)."""
        near = self.near(state, goal)
        mode = self.mode.to(near.device)
        if self.active:
            near = (near & (mode != Mode.REVIVED)) | (mode == Mode.LATCHED)
        return ~near

    def step(self, state: torch.Tensor, goal: torch.Tensor) -> list[int]:
        """One control step's transitions at ``state (B, >=3)``, ``goal (B, 3)``; returns the problems
        that need a fresh plan (a stall re-plan or a revival)."""
        c = self.cfg
        if not self.active:
            return []
        if self.mode.shape[0] != state.shape[0]:
            self.reset(state.shape[0])
        s, g = state.detach().double().cpu(), goal.detach().double().cpu()
        d_pos = (s[:, :2] - g[:, :2]).norm(dim=-1)
        d_ang = wrap_angle(s[:, 2] - g[:, 2]).abs()
        err = d_pos + c.orientation_scale * d_ang
        self._best, self._stalled_for = _without_progress(err, self._best, self._stalled_for, c.stall_progress)
        self._best_idle, self._idle_for = _without_progress(err, self._best_idle, self._idle_for, c.revive_progress)
        stall = self._stalled_for >= c.stall_steps
        follow, revived = self.mode == Mode.FOLLOW, self.mode == Mode.REVIVED
        near = self.near(s, g) & ~revived  # J_SDF's alone near the goal, latched or not
        outside = (d_pos >= self.tolerance[0]) | (d_ang >= self.tolerance[1])
        revive = (self._idle_for >= c.stall_steps) & near & outside & (self.revivals < c.revivals)
        back = stall & revived
        stall = stall & follow & (~near if c.revivals else torch.ones_like(near))
        fresh = stall & (self.fresh_plans < c.stall_replans)
        restart = fresh | revive
        self.fresh_plans += fresh.long()
        self.revivals += revive.long()
        self.mode[revive] = int(Mode.REVIVED)
        self.mode[(stall & ~fresh) | back] = int(Mode.LATCHED)
        reset = restart | back
        self._stalled_for[reset] = 0
        self._best[reset] = err[reset]
        self._idle_for[reset] = 0
        self._best_idle[reset] = err[reset]
        return restart.nonzero().flatten().tolist()
