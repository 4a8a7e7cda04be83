"""The closed-loop planner interface every shipped planner implements (mppi, crisp-mppi, gcs-mppi, crisp-ik)."""
from __future__ import annotations

from abc import ABC, abstractmethod

import torch


def check_goal(goal: torch.Tensor, batch: int) -> torch.Tensor:
    """``goal (B, 3)``: finite poses (x m, y m, theta rad) within 1 km of the origin; a ValueError naming
    what is wrong otherwise."""
    if goal.ndim != 2 or goal.shape != (batch, 3):
        raise ValueError(f"goal must have shape ({batch}, 3) (x m, y m, theta rad per problem), got {tuple(goal.shape)}")
    if not bool(torch.isfinite(goal).all()) or bool((goal[:, :2].abs() > 1e3).any()):
        raise ValueError(f"goal must be finite poses within 1000 m of the origin, got {goal.tolist()}")
    return goal


class ClosedLoopPlanner(ABC):
    """B problems planned in lockstep, one control step per :meth:`act`."""

    @abstractmethod
    def reset(self, batch_size: int, seeds=None) -> None:
        """Start ``batch_size`` fresh problems; ``seeds (B,)`` int: one random stream per problem."""

    @abstractmethod
    def act(self, state: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """Commands for ``state (B, nx)`` towards ``goal (B, 3)``: pusher velocities ``(B, 2)`` m/s, or the
        arm's joint velocities ``(B, 6)`` rad/s."""
