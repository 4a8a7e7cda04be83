"""torchcontact: batched, differentiable planning for contact-rich nonprehensile manipulation.

The public API (see the README):

- ``torchcontact.sdf``: signed distance functions (``Box2D``, ``Circle``, ``Ellipse``, ``Polygon``,
  ``Tee``, ``Union``, ``Box``, ``Sphere``, ``Cylinder``, ``Capsule``, ``MeshSDF``, ``NeuralSDF``,
  ``GridSDF``; ``NativeSDF(sdf)`` for the fastest CPU queries), phi > 0 outside.
- ``PlanarPushing``, ``Pusher``, ``LimitSurface``: the quasi-static pusher-slider model.
- ``MPPI``, ``MPPIConfig``: batched sampling MPC; ``PushingObjective``, ``PushingCostConfig``,
  ``Obstacle``: the seed's SDF-based pushing costs.
- ``CRISP``, ``CRISPConfig``: batched trust-region SQP for contact-implicit trajectory optimisation;
  ``PushBoxNLP``, ``PolygonFaceNLP``, ``SDFPushNLP``: its planar pushing problems.
- ``ArmKinematics``, ``EndEffector``, ``ArmPushing``: the xArm6 (one description for pytorch-kinematics
  and MuJoCo) and the object pushed by its tip.
- ``GCSPlanner``, ``GCSConfig``: planning through contact modes with a Graph of Convex Sets (loaded on
  first use: it needs cvxpy and gcsopt).
"""
from . import sdf
from .dynamics import ArmPushing, LimitSurface, PlanarPushing, Pusher
from .robots import ArmKinematics, EndEffector
from .planners import MPPI, MPPIConfig, Obstacle, PushingCostConfig, PushingObjective
from .planners.crisp import CRISP, CRISPConfig, PolygonFaceNLP, PushBoxNLP, SDFPushNLP

__version__ = "0.1.0"


def __getattr__(name):
    # GCS pulls in cvxpy and gcsopt (a second of imports): only when asked for
    if name in ("GCSPlanner", "GCSConfig"):
        from .planners import gcs

        return getattr(gcs, name)
    raise AttributeError(f"module 'torchcontact' has no attribute {name!r}")

__all__ = ["sdf", "LimitSurface", "PlanarPushing", "Pusher", "MPPI", "MPPIConfig", "Obstacle",
           "PushingCostConfig", "PushingObjective", "CRISP", "CRISPConfig", "PushBoxNLP", "PolygonFaceNLP",
           "SDFPushNLP", "ArmKinematics", "EndEffector", "ArmPushing", "GCSPlanner", "GCSConfig"]
