"""Robot models: the xArm6 (one description for pytorch-kinematics and MuJoCo)."""
from .kinematics import ArmKinematics
from .xarm6 import EndEffector

__all__ = ["ArmKinematics", "EndEffector"]
