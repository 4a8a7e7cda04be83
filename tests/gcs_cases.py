"""Problems shared by the GCS tests: a 20 cm box, its friction constants and planner, and a face
contact mode's constants."""
import math

import numpy as np
import pytest

pytest.importorskip("gcsopt")

from torchcontact.planners.gcs import GCSConfig, GCSPlanner, ModeConstants, PolygonGeometry  # noqa: E402

BOX = np.array([[-0.1, -0.1], [0.1, -0.1], [0.1, 0.1], [-0.1, 0.1]])
F_MAX = 0.5 * 9.81
TAU_MAX = F_MAX * math.hypot(0.1, 0.1) * 0.3


def box_planner(**cfg):
    return GCSPlanner(BOX, 1.0, F_MAX, TAU_MAX, 0.01, 0.5, GCSConfig(**cfg))


def mode_constants():
    return ModeConstants(mass=1.0, f_max=F_MAX, tau_max=TAU_MAX, finger_radius=0.01, finger_friction=0.5,
                         inertia=PolygonGeometry(BOX).inertia(1.0), workspace=(-1, 1, -1, 1), force_max=10 * F_MAX,
                         finger_bound=0.3, finger_weight=1.0)
