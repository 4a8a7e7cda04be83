"""Batched inverse kinematics of the tip: damped least squares on the pytorch-kinematics Jacobian,
with the end effector held vertical (the stick pointing down at the table)."""
from __future__ import annotations

import torch

from ..geometry import wrap_angle

READY = (0.0, 0.2, -1.0, 0.0, 0.8, 0.0)  # rad: elbow up, the flange above the table


class IKError(ValueError):
    pass


def check_joint_targets(kin, q: torch.Tensor, what: str = "q") -> None:
    """Refuse joint angles outside the limits (by more than 1e-9 rad) with the joint, value and range."""
    q = torch.as_tensor(q, dtype=kin.dtype)
    lo, hi = kin.lower, kin.upper
    bad = (q < lo - 1e-9) | (q > hi + 1e-9)
    if bad.any():
        idx = bad.nonzero()[0].tolist()
        j = idx[-1]
        v = float(q[tuple(idx)])
        raise IKError(f"{what}: {kin.joint_names[j]} = {v:.4f} rad is outside its limits "
                      f"[{float(lo[j]):.4f}, {float(hi[j]):.4f}] rad")


def solve_ik(kin, target: torch.Tensor, q0: torch.Tensor | None = None, vertical: bool = True,
             iterations: int = 200, damping: float = 0.02, tol: float = 1e-4, max_step: float = 0.3):
    """Joint angles that put the tip at ``target (B, 3)`` m (world), stick vertical if ``vertical``.

    Starts from ``q0 (B, 6)`` (default: a ready pose turned towards the target); steps are projected
    onto the joint limits. Returns ``(q (B, 6), position error (B,) m, axis error (B,) rad)``; the caller
    decides what is close enough (:func:`reach` raises).
    """
    target = torch.as_tensor(target, dtype=kin.dtype)
    B = target.shape[0]
    if q0 is None:
        q0 = torch.tensor(READY, dtype=kin.dtype).repeat(B, 1)
        d = target[:, :2] - torch.tensor(kin.base_pos[:2], dtype=kin.dtype)
        q0[:, 0] = torch.atan2(d[:, 1], d[:, 0]) - kin.base_yaw
        q0[:, 0] = wrap_angle(q0[:, 0])
    q = torch.as_tensor(q0, dtype=kin.dtype).clone()
    check_joint_targets(kin, q, "q0")
    down = torch.tensor([0.0, 0.0, -1.0], dtype=kin.dtype)
    eye = torch.eye(6 if vertical else 3, dtype=kin.dtype)
    for _ in range(iterations):
        R, t = kin.rotations_translations(q)
        e_p = target - t[:, 7]
        z = R[:, 6, :, 2]  # the flange's z axis: the stick
        e_w = torch.linalg.cross(z, down.expand_as(z))
        J = kin.jacobian(q)
        if vertical:
            e, Jr = torch.cat((e_p, e_w), -1), J
        else:
            e, Jr = e_p, J[:, :3]
        JJt = Jr @ Jr.transpose(-1, -2) + damping ** 2 * eye
        dq = (Jr.transpose(-1, -2) @ torch.linalg.solve(JJt, e[..., None]))[..., 0]
        dq = dq * (max_step / dq.abs().amax(-1, keepdim=True).clamp_min(max_step))
        q = kin.clamp(q + dq)
        if e_p.norm(dim=-1).max() < tol and (not vertical or e_w.norm(dim=-1).max() < 1e-3):
            break
    R, t = kin.rotations_translations(q)
    pos_err = (target - t[:, 7]).norm(dim=-1)
    ang = torch.acos((-R[:, 6, 2, 2]).clamp(-1.0, 1.0))
    return q, pos_err, ang


def reach(kin, target: torch.Tensor, what="target", tol: float = 2e-3, angle_tol: float = 0.05,
          q0: torch.Tensor | None = None) -> torch.Tensor:
    """:func:`solve_ik` that raises :class:`IKError` naming the point when the arm cannot reach it with
    the stick vertical (position error above ``tol`` m or tilt above ``angle_tol`` rad). ``what``: a
    name for every row of ``target (B, 3)``, or one for all."""
    q, e, a = solve_ik(kin, target, q0)
    bad = (e > tol) | (a > angle_tol)
    if bad.any():
        i = int(bad.nonzero()[0])
        name = what if isinstance(what, str) else what[i]
        raise IKError(f"{name} {[round(float(v), 4) for v in target[i]]} m is out of the xArm6's reach with its base "
                      f"at {list(kin.base_pos)} m, yaw {kin.base_yaw} rad: best tip error {float(e[i]) * 1e3:.1f} mm, "
                      f"tilt {float(a[i]):.3f} rad")
    return q


class ResolvedRate:
    """Tip velocity commands to joint velocities: damped least squares on the Jacobian, holding the tip at
    ``height`` m and the stick vertical; joint speeds capped at ``joint_speed`` rad/s (all joints scaled
    together, so the tip keeps its direction). A joint that would leave its limits within the step is
    stopped there, and counted in :attr:`limit_stops`, not clipped silently."""

    def __init__(self, kin, height: float, joint_speed: float, dt: float, damping: float = 0.02, gain: float = 5.0):
        self.kin, self.height, self.joint_speed, self.dt = kin, float(height), float(joint_speed), float(dt)
        self.damping, self.gain = float(damping), float(gain)
        self.limit_stops = 0

    def joint_velocities(self, q: torch.Tensor, v_xy: torch.Tensor) -> torch.Tensor:
        """``q (B, 6)`` rad, ``v_xy (B, 2)`` m/s -> ``(B, 6)`` rad/s."""
        q = q.to(self.kin.dtype)
        R, t = self.kin.rotations_translations(q)
        z = R[:, 6, :, 2]
        down = torch.tensor([0.0, 0.0, -1.0], dtype=q.dtype).expand_as(z)
        v = torch.cat((v_xy.to(q.dtype), self.gain * (self.height - t[:, 7, 2:3]),
                       self.gain * torch.linalg.cross(z, down)), dim=-1)
        J = self.kin.jacobian(q)
        A = J @ J.transpose(-1, -2) + self.damping ** 2 * torch.eye(6, dtype=q.dtype)
        qd = (J.transpose(-1, -2) @ torch.linalg.solve(A, v[..., None]))[..., 0]
        qd = qd * (self.joint_speed / qd.abs().amax(-1, keepdim=True).clamp_min(self.joint_speed))
        nxt = q + self.dt * qd
        out = (nxt < self.kin.lower) | (nxt > self.kin.upper)
        self.limit_stops += int(out.sum())
        return torch.where(out, torch.zeros_like(qd), qd)
