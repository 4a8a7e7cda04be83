"""Force-controlled object models of the seed (and CRISP), for contact-implicit trajectory optimisation.

The object moves by explicit Euler: p' = p + dt R(theta) F_b / (mu m g), theta' = theta + dt tau / (mu m g c r),
F_b and tau from the contact point c (body frame) and the contact force. That rotation rate is the CRISP
paper's; it is not the ellipsoidal limit surface's, whose twist is (F / f_max^2, tau / tau_max^2): scaled
to the same translation, theta' = tau / (mu m g rho^2) with rho = c r. The two differ by a factor 1 / rho
(26 for a 10 cm box), so a plan in the paper's model turns far less than the object does under the same
push. ``rotation="limit_surface"`` gives the consistent rate (what a closed loop plans with).
"""
from __future__ import annotations

import torch

from .._checks import check_last_dim
from ..sdf.base import SDF
from .limit_surface import LimitSurface


ROTATIONS = ("paper", "limit_surface")


_QUARTER_TURN = ((0.0, 1.0), (-1.0, 0.0))  # F @ this = (-F_y, F_x)


def _euler(state: torch.Tensor, force_b: torch.Tensor, torque: torch.Tensor, ls: LimitSurface, dt: float,
           rotation: str = "paper", rho=None, f_max=None):
    """One explicit-Euler step; ``rho`` m and ``f_max`` N (floats or tensors broadcasting against the
    batch dims, as differentiable parameters) replace the limit surface's where given."""
    # R(theta) F as cos F + sin (-F_y, F_x): the same values, to the bit, as rotating component by
    # component, in a third of the ops (CRISP differentiates this function at every SQP iteration,
    # and each op's backward costs more than its forward)
    theta = state[..., 2:]
    rho = ls.rho if rho is None else rho
    f_max = ls.f_max if f_max is None else f_max
    f_vec = f_max[..., None] if torch.is_tensor(f_max) else f_max  # over the force's components
    v = (torch.cos(theta) * force_b + torch.sin(theta) * (force_b @ force_b.new_tensor(_QUARTER_TURN))) / f_vec
    w = torque / (f_max * (rho if rotation == "paper" else rho ** 2))
    return state + dt * torch.cat((v, w[..., None]), dim=-1)


def face_model_step(state: torch.Tensor, control: torch.Tensor, ls: LimitSurface, dt: float) -> torch.Tensor:
    """The analytic face model of a box: CRISP's push-box formulation.

    ``state: (..., 3) (x m, y m, theta rad)``, ``control: (..., 6) [c_x, c_y (body m), lambda_1..4 (N)]``
    where lambda_1, lambda_3 act along body y and lambda_2, lambda_4 along body x:
    F_b = (lambda_2 + lambda_4, lambda_1 + lambda_3), tau = c_x F_y - c_y F_x. Returns ``(..., 3)``.
    """
    check_last_dim("state", state, 3, " (x, y, theta)")
    check_last_dim("control", control, 6, " (c_x, c_y, lambda_1..4)")
    lam = control[..., 2:]
    fb = torch.stack((lam[..., 1] + lam[..., 3], lam[..., 0] + lam[..., 2]), dim=-1)
    torque = control[..., 0] * fb[..., 1] - control[..., 1] * fb[..., 0]
    return _euler(state, fb, torque, ls, dt)


def sdf_normal_model_step(
    state: torch.Tensor, control: torch.Tensor, sdf: SDF, ls: LimitSurface, dt: float
) -> torch.Tensor:
    """The SDF-normal model for any shape: force lambda along the inward normal n = -grad(phi)/|grad(phi)| at c.

    ``state: (..., 3)``, ``control: (..., 3) [c_x, c_y (body m), lambda (N)] -> (..., 3)``.
    Differentiable in the control (the normal comes from autograd and keeps its graph).
    """
    check_last_dim("state", state, 3, " (x, y, theta)")
    check_last_dim("control", control, 3, " (c_x, c_y, lambda)")
    c = control[..., :2]
    _, n_out = sdf.distance_and_normal(c)
    fb = -n_out * control[..., 2:3]
    torque = c[..., 0] * fb[..., 1] - c[..., 1] * fb[..., 0]
    return _euler(state, fb, torque, ls, dt)
