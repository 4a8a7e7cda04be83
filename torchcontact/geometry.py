"""SE(2) / SE(3) helpers. Poses are (x, y, theta) in m and rad; all functions broadcast over leading dims."""
from __future__ import annotations

import math

import torch


def wrap_angle(theta: torch.Tensor) -> torch.Tensor:
    """Wrap angles to [-pi, pi). ``theta: (...) rad -> (...) rad``."""
    # theta - 2 pi floor((theta + pi) / 2 pi) is remainder's formula; written out it compiles to
    # a vectorised floor, much cheaper on a CPU than the compiled fmod of torch.remainder.
    return theta - (2.0 * math.pi) * torch.floor((theta + math.pi) * (0.5 / math.pi))


def rotate2d(v: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """Rotate 2D vectors by the angle with the given cosine and sine. ``v: (..., 2), cos/sin: (...) -> (..., 2)``."""
    x, y = v[..., 0], v[..., 1]
    return torch.stack((cos * x - sin * y, sin * x + cos * y), dim=-1)


def world_to_body2d(points: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
    """Express world points in the body frame of a planar pose.

    ``points: (..., 2) m, pose: (..., 3) (m, m, rad) -> (..., 2) m``; leading dims broadcast.
    """
    c, s = torch.cos(pose[..., 2]), torch.sin(pose[..., 2])
    return rotate2d(points - pose[..., :2], c, -s)


def body_to_world2d(points: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`world_to_body2d`. ``points: (..., 2) m, pose: (..., 3) -> (..., 2) m``."""
    c, s = torch.cos(pose[..., 2]), torch.sin(pose[..., 2])
    return rotate2d(points, c, s) + pose[..., :2]


def world_to_body3d(points: torch.Tensor, T: torch.Tensor) -> torch.Tensor:
    """World points into the frame of pose ``T`` (body-to-world). ``points: (..., 3), T: (..., 4, 4) -> (..., 3)``."""
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    return torch.einsum("...ji,...j->...i", R, points - t)


def pose2d_to_se3(pose: torch.Tensor, z: float = 0.0) -> torch.Tensor:
    """Planar pose to a homogeneous transform about the z axis. ``pose: (..., 3) -> (..., 4, 4)``."""
    c, s = torch.cos(pose[..., 2]), torch.sin(pose[..., 2])
    T = torch.zeros(pose.shape[:-1] + (4, 4), dtype=pose.dtype, device=pose.device)
    T[..., 0, 0], T[..., 0, 1], T[..., 1, 0], T[..., 1, 1] = c, -s, s, c
    T[..., 2, 2] = 1.0
    T[..., 3, 3] = 1.0
    T[..., 0, 3], T[..., 1, 3] = pose[..., 0], pose[..., 1]
    T[..., 2, 3] = z
    return T
