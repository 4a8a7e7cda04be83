"""MuJoCo verification: scenes generated from task files and the closed-loop runner.
The planners never import this package."""
from .scene import Scene, SimState, build_scene

__all__ = ["Scene", "SimState", "build_scene"]
