"""Planning through contact modes with a Graph of Convex Sets (Graesdal et al., RSS 2024): each
face-contact mode's quasi-static QCQP relaxed to a semidefinite set, non-collision modes as linear
sets, the shortest path's convex relaxation with gcsopt and Clarabel, rounding by CRISP."""
from .modes import ContactMode, FreeMode, ModeConstants, PolygonGeometry
from .planner import GCSConfig, GCSPlan, GCSPlanner, candidate_paths
from .qcqp import QCQP, SparseMoments, rank_one_ratio, shor_constraints, solve_shor

__all__ = ["GCSConfig", "GCSPlan", "GCSPlanner", "ContactMode", "FreeMode", "ModeConstants", "PolygonGeometry",
           "QCQP", "SparseMoments", "shor_constraints", "solve_shor", "rank_one_ratio", "candidate_paths"]
