"""The object pushed by an xArm6's end-effector tip: joint-velocity control through the forward kinematics
into the quasi-static pusher model.

State ``(..., 9)``: object pose (x m, y m, theta rad), then joint angles q (6, rad).
Control ``(..., 6)``: joint velocities (rad/s), integrated within the joint limits.
:meth:`ArmPushing.rollout` returns the states with the tip position appended, ``(..., T+1, 12)``:
every cost needs it and the forward kinematics is the expensive part, so it is computed once.

The tip is a sphere: it meets the object where its planar position overlaps the object's footprint
and it is low enough to touch the object's side (below the top face); the contact then moves the
object exactly as :class:`~torchcontact.dynamics.PlanarPushing` moves it for a disk pusher of the
tip's radius, sub-stepped along the tip's path.
"""
from __future__ import annotations

import torch

from .._checks import check_finite, check_last_dim
from .pushing import PlanarPushing


class ArmPushing:
    nx = 9
    nu = 6

    def __init__(self, planar: PlanarPushing, kinematics, object_height: float):
        self.planar, self.kin = planar, kinematics
        self.dt = planar.dt
        self.height = float(object_height)
        self.sdf, self.pusher, self.ls = planar.sdf, planar.pusher, planar.ls

    def with_params(self, **params) -> "ArmPushing":
        """This model with the planar model's physical parameters replaced
        (:meth:`PlanarPushing.with_params`: ``rho``, ``pusher_friction``, tensors allowed, ``residual``)."""
        return ArmPushing(self.planar.with_params(**params), self.kin, self.height)

    def tip(self, q: torch.Tensor) -> torch.Tensor:
        """``q (..., 6) -> (..., 3)`` m, world."""
        return self.kin.tip(q)

    def integrate(self, q: torch.Tensor, qdot: torch.Tensor) -> torch.Tensor:
        """One control period: ``q (..., 6), qdot (..., 6) rad/s -> (..., 6)``, within the joint limits."""
        return self.kin.clamp(q + self.dt * qdot)

    def rollout(self, state: torch.Tensor, controls: torch.Tensor, validate: bool = True) -> torch.Tensor:
        """``state: (..., 9), controls: (..., T, 6) rad/s -> (..., T+1, 12)``: object pose, q, tip xyz."""
        check_last_dim("state", state, 9, " (object x, y, theta, then 6 joint angles)")
        check_last_dim("controls", controls, 6, " (joint velocities)")
        if validate:
            check_finite("state", state)
        batch = torch.broadcast_shapes(state.shape[:-1], controls.shape[:-2])
        T = controls.shape[-2]
        x0 = state.to(controls.dtype).expand(batch + (9,))
        q = x0[..., 3:]
        qs = [q]
        for t in range(T):
            q = self.integrate(q, controls[..., t, :])
            qs.append(q)
        Q = torch.stack(qs, dim=-2)  # (..., T+1, 6)
        tip = self.kin.tip(Q)  # one batched forward pass over every sample and step
        obj = self._object_path(x0[..., :3], tip)
        return torch.cat((obj, Q, tip), dim=-1)

    def _object_path(self, obj0: torch.Tensor, tip: torch.Tensor) -> torch.Tensor:
        """Object poses ``(..., T+1, 3)`` for the tip path ``(..., T+1, 3)``, sub-stepped linearly."""
        P = self.planar
        S = P.substeps
        # time-first contiguous fields: element-wise ops on strided views are several times slower
        X = tip[..., 0].movedim(-1, 0).contiguous()
        Y = tip[..., 1].movedim(-1, 0).contiguous()
        # the tip reaches the object's side only below its top face (plus the sphere's radius)
        low = (tip[..., 2] < self.height + self.pusher.radius).movedim(-1, 0).contiguous()
        ox, oy, th = (obj0[..., i].contiguous() for i in range(3))
        phys = P.physics(ox)
        xs, ys, ths = [ox], [oy], [th]
        for t in range(X.shape[0] - 1):
            dx, dy = (X[t + 1] - X[t]) / S, (Y[t + 1] - Y[t]) / S
            nx, ny, nth = ox, oy, th
            for j in range(S):
                nx, ny, nth = P.substep(nx, ny, nth, X[t] + dx * (j + 1), Y[t] + dy * (j + 1), dx, dy, *phys)
            if P.residual is not None:
                ux, uy = (X[t + 1] - X[t]) / self.dt, (Y[t + 1] - Y[t]) / self.dt
                nx, ny, nth = P.residual.correct(ox, oy, th, X[t], Y[t], ux, uy, nx, ny, nth)
            on = low[t + 1]
            ox, oy, th = torch.where(on, nx, ox), torch.where(on, ny, oy), torch.where(on, nth, th)
            xs.append(ox)
            ys.append(oy)
            ths.append(th)
        return torch.stack((torch.stack(xs, -1), torch.stack(ys, -1), torch.stack(ths, -1)), dim=-1)

    def step(self, state: torch.Tensor, control: torch.Tensor) -> torch.Tensor:
        """One control period. ``state: (..., 9), control: (..., 6) -> (..., 9)``."""
        return self.rollout(state, control[..., None, :])[..., -1, :9]

    def planar_states(self, states: torch.Tensor) -> torch.Tensor:
        """Rollout states ``(..., 12) -> (..., 5)``: object pose and tip (x, y), the pusher model's state."""
        return torch.cat((states[..., :3], states[..., 9:11]), dim=-1)
