"""Batched xArm6 kinematics: a pytorch-kinematics chain built from :func:`~torchcontact.robots.xarm6.urdf`,
and a fused forward pass for the planners' hot loop.

pytorch-kinematics is the reference (and gives the Jacobian), but its forward pass took about
200 ms for the 15,360 configurations of one MPPI iteration (512 samples x 30 steps) on this 2-core
CPU. :meth:`ArmKinematics.frames` instead chains the same joint table (``JOINTS``, the one the URDF
and the MJCF come from) as 3x3 rotations and translations, a few milliseconds for the same batch;
the tests hold it to pytorch-kinematics and to MuJoCo.

Every method takes joint angles ``q: (..., 6)`` rad with any leading batch shape and returns world-
frame quantities (the arm's base pose applied), in the kinematics' dtype and device.
"""
from __future__ import annotations

import math

import numpy as np
import torch

from .xarm6 import CAPSULES, JOINTS, LINKS, VELOCITY_LIMIT, EndEffector, lower_limits, rpy_matrix, upper_limits, urdf


class ArmKinematics:
    """Forward kinematics, the tip Jacobian and link capsules of an xArm6 at ``base_pos`` (m) and
    ``base_yaw`` (rad) in the world."""

    def __init__(self, base_pos=(0.0, 0.0, 0.0), base_yaw: float = 0.0, ee: EndEffector | None = None,
                 dtype=torch.float32, device="cpu"):
        import pytorch_kinematics as pk

        self.ee = ee or EndEffector()
        self.chain = pk.build_serial_chain_from_urdf(urdf(self.ee).encode(), "tip").to(dtype=dtype, device=device)
        self.dtype, self.device = dtype, torch.device(device)
        c, s = math.cos(base_yaw), math.sin(base_yaw)
        T = torch.eye(4, dtype=dtype, device=device)
        T[0, 0], T[0, 1], T[1, 0], T[1, 1] = c, -s, s, c
        T[:3, 3] = torch.tensor(base_pos, dtype=dtype, device=device)
        self.base = T
        self.base_pos, self.base_yaw = tuple(float(v) for v in base_pos), float(base_yaw)
        self.lower = torch.tensor(lower_limits(), dtype=dtype, device=device)
        self.upper = torch.tensor(upper_limits(), dtype=dtype, device=device)
        self.velocity_limit = VELOCITY_LIMIT
        caps = CAPSULES + self.ee.capsules()
        self.capsule_link = torch.tensor([LINKS.index(c[0]) for c in caps], device=device)
        self._cap_p0 = torch.tensor([c[1] for c in caps], dtype=dtype, device=device)
        self._cap_p1 = torch.tensor([c[2] for c in caps], dtype=dtype, device=device)
        self.capsule_radius = torch.tensor([c[3] for c in caps], dtype=dtype, device=device)
        self.joint_names = tuple(j[0] for j in JOINTS)
        self._R0 = torch.tensor(np.array([rpy_matrix(j[4]) for j in JOINTS]), dtype=dtype, device=device)  # (6, 3, 3)
        self._t0 = torch.tensor([j[3] for j in JOINTS], dtype=dtype, device=device)  # (6, 3)
        self._tip = torch.tensor([0.0, 0.0, self.ee.stick_length], dtype=dtype, device=device)

    def _q(self, q: torch.Tensor) -> torch.Tensor:
        if q.shape[-1] != 6:
            raise ValueError(f"q must have shape (..., 6) (joint angles, rad), got {tuple(q.shape)}")
        return q.to(dtype=self.dtype, device=self.device).reshape(-1, 6)

    def rotations_translations(self, q: torch.Tensor, tip_only: bool = False):
        """World rotations ``(..., 8, 3, 3)`` and origins ``(..., 8, 3)`` m of link_base, link1..link6
        and the tip (the fused forward pass); ``tip_only``: just the tip's origin ``(..., 3)``."""
        q = q.to(dtype=self.dtype, device=self.device)
        if q.shape[-1] != 6:
            raise ValueError(f"q must have shape (..., 6) (joint angles, rad), got {tuple(q.shape)}")
        lead = q.shape[:-1]
        q = q.reshape(-1, 6)
        n = q.shape[0]
        c, s = torch.cos(q), torch.sin(q)
        R = self.base[:3, :3].expand(n, 3, 3)
        t = self.base[:3, 3].expand(n, 3)
        Rs, ts = [R], [t]
        for i in range(6):
            # child = parent * origin_i * Rz(q_i); products with the constant origin as one GEMM over
            # all rows (a batched 3x3 matmul is several times slower on a CPU)
            R2 = R.reshape(-1, 3)
            t = t + (R2 @ self._t0[i]).reshape(n, 3)
            RO = (R2 @ self._R0[i]).reshape(n, 3, 3)
            ci, si = c[:, i, None], s[:, i, None]
            x, y = RO[..., 0], RO[..., 1]
            R = torch.stack((ci * x + si * y, ci * y - si * x, RO[..., 2]), dim=-1)
            if not tip_only:
                Rs.append(R)
                ts.append(t)
        tip = t + (R.reshape(-1, 3) @ self._tip).reshape(n, 3)
        if tip_only:
            return tip.reshape(lead + (3,))
        ts.append(tip)
        Rs.append(R)
        return torch.stack(Rs, dim=-3).reshape(lead + (8, 3, 3)), torch.stack(ts, dim=-2).reshape(lead + (8, 3))

    def frames(self, q: torch.Tensor) -> torch.Tensor:
        """World frames of link_base, link1..link6 and the tip: ``q (..., 6) -> (..., 8, 4, 4)``."""
        R, t = self.rotations_translations(q)
        T = torch.zeros(R.shape[:-2] + (4, 4), dtype=R.dtype, device=R.device)
        T[..., :3, :3], T[..., :3, 3], T[..., 3, 3] = R, t, 1.0
        return T

    def frames_pk(self, q: torch.Tensor) -> torch.Tensor:
        """:meth:`frames` by pytorch-kinematics (the reference): ``(..., 6) -> (..., 8, 4, 4)``."""
        fk = self.chain.forward_kinematics(self._q(q), end_only=False)
        mats = self.base @ torch.stack([fk[n].get_matrix() for n in LINKS + ("tip",)], dim=1)
        return mats.reshape(q.shape[:-1] + (8, 4, 4))

    def tip(self, q: torch.Tensor) -> torch.Tensor:
        """Centre of the end effector's tip: ``(..., 6) -> (..., 3)`` m."""
        return self.rotations_translations(q, tip_only=True)

    def flange(self, q: torch.Tensor) -> torch.Tensor:
        """The link6 frame: ``(..., 6) -> (..., 4, 4)``."""
        return self.frames(q)[..., 6, :, :]

    def jacobian(self, q: torch.Tensor) -> torch.Tensor:
        """Geometric Jacobian of the tip in the world frame, rows (v_x, v_y, v_z, w_x, w_y, w_z):
        ``(..., 6) -> (..., 6, 6)``."""
        J = self.chain.jacobian(self._q(q))
        R = self.base[:3, :3]
        J = torch.cat((R @ J[:, :3], R @ J[:, 3:]), dim=1)
        return J.reshape(q.shape[:-1] + (6, 6))

    def planar_projector(self, q: torch.Tensor, damping: float = 1e-3) -> torch.Tensor:
        """Joint-velocity projector onto the motions that keep the tip's height and the stick's tilt
        (to first order): I - Jc^+ Jc with Jc the tip's z and the roll and pitch rate rows of the
        Jacobian. ``q (..., 6) -> (..., 6, 6)``; what is left moves the tip in x, y and turns it about z."""
        J = self.jacobian(q)
        Jc = J[..., [2, 3, 4], :]
        A = Jc @ Jc.transpose(-1, -2) + damping ** 2 * torch.eye(3, dtype=J.dtype, device=J.device)
        pinv = Jc.transpose(-1, -2) @ torch.linalg.inv(A)
        return torch.eye(6, dtype=J.dtype, device=J.device) - pinv @ Jc

    def capsules(self, q: torch.Tensor, frames=None):
        """Link capsules in the world: ``(..., 6) -> p0 (..., C, 3), p1 (..., C, 3)`` m; radii in
        :attr:`capsule_radius` ``(C,)``, their links (indices into LINKS) in :attr:`capsule_link`.
        ``frames``: :meth:`rotations_translations` of ``q`` if known."""
        R, t = self.rotations_translations(q) if frames is None else frames
        R, t = R[..., self.capsule_link, :, :], t[..., self.capsule_link, :]
        p0 = (R @ self._cap_p0[..., None])[..., 0] + t
        p1 = (R @ self._cap_p1[..., None])[..., 0] + t
        return p0, p1

    def clamp(self, q: torch.Tensor) -> torch.Tensor:
        return torch.maximum(torch.minimum(q, self.upper), self.lower)
