"""MuJoCo verification: scenes generated from task files and the closed-loop runner.
The planners never import this package."""
import os

if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
    os.environ["MUJOCO_GL"] = "egl"  # offscreen rendering on a headless machine
from .scene import Scene, SimState, build_scene

__all__ = ["Scene", "SimState", "build_scene"]
