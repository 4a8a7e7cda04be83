"""CRISP: trust-region SQP with an l1 merit for contact-implicit trajectory optimisation, batched,
with ProxSuite QPs; the planar pushing problems it solves."""
from .nlp import TrajectoryNLP
from .problems import PolygonFaceNLP, PushBoxNLP, SDFPushNLP
from .solver import CRISP, CRISPConfig, CRISPResult

__all__ = ["CRISP", "CRISPConfig", "CRISPResult", "TrajectoryNLP", "PushBoxNLP", "PolygonFaceNLP", "SDFPushNLP"]
