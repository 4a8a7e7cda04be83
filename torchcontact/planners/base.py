"""The closed-loop planner interface every shipped planner implements (mppi, crisp-mppi, gcs-mppi, crisp-ik)."""
from __future__ import annotations

from abc import ABC, abstractmethod

import torch


class ClosedLoopPlanner(ABC):
    """B problems planned in lockstep, one control step per :meth:`act`."""

    @abstractmethod
    def reset(self, batch_size: int, seeds=None) -> None:
        """Start ``batch_size`` fresh problems; ``seeds (B,)`` int: one random stream per problem."""

    @abstractmethod
    def act(self, state: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """Commands for ``state (B, nx)`` towards ``goal (B, 3)``: pusher velocities ``(B, 2)`` m/s, or the
        arm's joint velocities ``(B, 6)`` rad/s."""
