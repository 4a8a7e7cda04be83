"""Per-trial goals for closed-loop evaluation.

A task file gives one goal; its 20 trials differ only by start noise (1 cm, 0.1 rad), so a success
rate says little about goals in other directions, where the pusher must first go round the object.
``goals_around`` turns the task's goal about the object's start, as CRISP's push-box benchmark spreads
its goals round a circle: the same distance and the same turn, every direction.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from ..tasks import Task

GOAL_MODES = ("task", "around")


def goals_around(task: Task, trials: int) -> np.ndarray:
    """``(trials, 3)`` goals (m, m, rad): trial ``i``'s is the task's goal turned by ``2 pi i / trials``
    about the object's start position, with the task's goal orientation (so the same turn from the
    start). Trial 0's is the task's own goal. Not checked here: ``run_closed_loop`` checks the goals it
    is given once (:func:`check_goals`: on the table, within the arm's reach, clear of obstacles)."""
    if trials < 1:
        raise ValueError(f"trials must be >= 1, got {trials}")
    sx, sy = task.start.object[:2]
    gx, gy, gth = task.goal
    phi = 2 * math.pi * np.arange(trials) / trials
    c, s = np.cos(phi), np.sin(phi)
    dx, dy = gx - sx, gy - sy
    goals = np.stack((sx + c * dx - s * dy, sy + s * dx + c * dy, np.full(trials, float(gth))), axis=1)
    goals[0] = task.goal  # exactly, not through the rotation's round-off
    return goals


def make_goals(task: Task, trials: int, mode: str = "task") -> np.ndarray:
    """``(trials, 3)``: ``mode`` "task" repeats the task's goal, "around" is :func:`goals_around`."""
    if mode == "task":
        return np.tile(np.asarray(task.goal, dtype=np.float64), (trials, 1))
    if mode == "around":
        return goals_around(task, trials)
    raise ValueError(f"goals must be one of {GOAL_MODES}, got {mode!r}")


def check_goals(task: Task, goals) -> np.ndarray:
    """``goals (trials, 3)`` as float64, or a ValueError naming the trial: not finite, off the table, out
    of the arm's reach (the task's own checks, on a copy with that goal) or with the object at the goal
    overlapping an obstacle (MuJoCo's signed distance between their geoms)."""
    goals = np.asarray(goals, dtype=np.float64)
    if goals.ndim != 2 or goals.shape[1] != 3:
        raise ValueError(f"goals must have shape (trials, 3), got {goals.shape}")
    bad = ~np.isfinite(goals).all(axis=1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(f"goals: trial {i}'s goal {goals[i].tolist()} is not finite")
    sim = _ObstacleCheck(task) if task.obstacles else None
    for i, g in enumerate(goals):
        if np.array_equal(g, np.asarray(task.goal, dtype=np.float64)):
            continue
        try:
            dataclasses.replace(task, goal=[float(v) for v in g])
        except ValueError as e:
            raise ValueError(f"goals: trial {i}'s goal {np.round(g, 4).tolist()}: {e}") from None
        gap = sim.gap(g) if sim is not None else math.inf
        if gap < 0:
            raise ValueError(f"goals: trial {i}'s goal {np.round(g, 4).tolist()} puts the object "
                             f"{-gap:.4f} m into an obstacle")
    return goals


class _ObstacleCheck:
    """The object's signed distance to the nearest obstacle at a pose, read from the task's scene."""

    def __init__(self, task: Task):
        import mujoco

        from .scene import ArmSimState, SimState, build_scene

        self._mj = mujoco
        m = build_scene(task).model()
        self.data = mujoco.MjData(m)
        self.io = ArmSimState(m, task) if task.robot.kind == "xarm6" else SimState(m, task)

    def gap(self, pose) -> float:
        self.io.set_object_pose(self.data, pose)
        self._mj.mj_forward(self.io.m, self.data)
        return self.io.obstacle_clearance(self.data)[0]
