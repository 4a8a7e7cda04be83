"""Forward model for sampling MPC: a velocity-controlled pusher and a quasi-statically sliding object.

State ``(..., 5)``: object pose (x m, y m, theta rad) then pusher position (x m, y m), world frame.
Control ``(..., 2)``: pusher velocity (m/s), world frame.

Each step the pusher moves by its command. If it ends inside the object, the part of its motion
made in contact drives the object through the motion cone of the contact (Lynch & Mason 1996) on
the ellipsoidal limit surface: inside the friction cone the contact sticks and the contact point
moves with the pusher; outside it slides and the force lies on the cone edge. The normal comes
from the object's SDF, so any shape works. Any overlap is resolved in full along the normal, and
the second-order part of the rotation is cancelled, so penetration stays below 0.5 mm for a 1 cm
disk at 0.3 m/s (tested on box, circle, ellipse, Tee and an L); ``project=2`` adds passes that
translate the object out of the remaining overlap, below 1e-6 m (tested), at about 1.5x the cost. Sub-steps keep each pusher move below ``max_substep``
(default: the pusher radius) so the pusher cannot tunnel through the object.

The hot loop works on separate coordinate tensors (structure of arrays): per-op overhead, not
arithmetic, bounds a CPU rollout, so every avoided stack/cat/select counts.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from .._checks import check_finite, check_last_dim, check_positive
from ..sdf.base import SDF
from .limit_surface import LimitSurface

_EPS = 1e-9
_PATCH = 0.05  # softmin width of a multi-disk pusher's contact patch, in disk radii


@dataclass(frozen=True)
class Pusher:
    """Pusher geometry: a union of disks of ``radius`` centred at ``offsets`` (world frame, m; it does not rotate).

    Use :meth:`disk` or :meth:`cube`.
    """

    radius: float
    offsets: tuple[tuple[float, float], ...] = ((0.0, 0.0),)
    kind: str = "disk"
    half_side: float = 0.0

    @staticmethod
    def disk(radius: float) -> "Pusher":
        return Pusher(check_positive("radius", radius))

    @staticmethod
    def cube(half_side: float, points_per_side: int = 2) -> "Pusher":
        """A square of ``half_side`` (m) as disks of radius h / points_per_side along its edges.

        Neighbouring disks are one radius apart, so the edges are scalloped by at most
        (1 - sqrt(3)/2) * radius = 0.134 * h / points_per_side.
        """
        h = check_positive("half_side", half_side)
        n = int(points_per_side)
        if n < 1:
            raise ValueError(f"points_per_side must be >= 1, got {points_per_side!r}")
        rho = h / n
        inner = h - rho
        m = max(1, math.ceil(2 * inner / rho)) if inner > 0 else 0
        s = [-inner + 2 * inner * i / m for i in range(m + 1)] if m else [0.0]
        pts = set()
        for a in s:
            for p in ((a, -inner), (a, inner), (-inner, a), (inner, a)):
                pts.add((round(p[0], 12), round(p[1], 12)))
        return Pusher(rho, tuple(sorted(pts)), "cube", h)

    def support(self, direction: torch.Tensor) -> torch.Tensor:
        """How far the pusher reaches from its centre along unit world ``direction (..., 2)`` -> ``(...)`` m
        (its radius for a disk; for a cube, more towards a corner than towards a face)."""
        o = torch.as_tensor(self.offsets, dtype=direction.dtype, device=direction.device)  # (J, 2)
        return (direction @ o.T).amax(-1) + self.radius


class PlanarPushing:
    """Quasi-static pusher-slider dynamics; see the module docstring for state and control."""

    nx = 5
    nu = 2

    def __init__(
        self,
        sdf: SDF,
        limit_surface: LimitSurface,
        pusher: Pusher,
        pusher_friction: float = 0.3,
        dt: float = 0.05,
        max_speed: float = 0.3,
        max_substep: float | None = None,
        project: int | None = None,
    ):
        if sdf.dim != 2:
            raise ValueError(f"PlanarPushing needs a 2D SDF, got a {sdf.dim}D {type(sdf).__name__}")
        self.sdf = sdf
        self.ls = limit_surface
        self.pusher = pusher
        self.mu_p = check_positive("pusher_friction", pusher_friction, allow_zero=True)
        self.rho = self.ls.rho  # m, tau_max / f_max: the only limit-surface ratio the motion depends on
        self.dt = check_positive("dt", dt)
        self.max_speed = check_positive("max_speed", max_speed)
        self.max_substep = check_positive("max_substep", max_substep if max_substep is not None else pusher.radius)
        self.substeps = max(1, math.ceil(self.max_speed * self.dt / self.max_substep - 1e-9))
        # Without passes the overlap left by one sub-step (corners, the turning normal) is resolved at
        # the next; one pass helps where a pusher wedges into a concave corner and touches two faces.
        self.project = int(project) if project is not None else (0 if sdf.convex else 1)
        if self.project < 0:
            raise ValueError(f"project must be the number of projection passes (>= 0), got {project!r}")
        self._offsets: dict = {}
        self._consts: dict = {}
        self._substep_compiled = None
        self.residual = None  # a TwistResidual correcting each control step's object motion, or None

    def _c(self, ref):
        """Constants as 0-dim tensors: an op with a Python scalar costs about 2.5x one with a tensor on CPU."""
        key = (ref.device, ref.dtype)
        if key not in self._consts:
            t = lambda v: torch.tensor(v, dtype=ref.dtype, device=ref.device)  # noqa: E731
            self._consts[key] = dict(r=t(self.pusher.radius), eps=t(_EPS), zero=t(0.0), one=t(1.0), half=t(0.5))
        return self._consts[key]

    # --- physical parameters ---------------------------------------------------------------------
    def with_params(self, rho=None, pusher_friction=None, residual=None) -> "PlanarPushing":
        """This model with other physical parameters, as tensors that may require grad and may differ
        per problem: ``rho`` m (tau_max / f_max of the limit surface) and ``pusher_friction``, each a
        float or a tensor that broadcasts against the batch dims of the states it steps (``(B, 1)`` for
        MPPI's ``(B, K)`` rollouts of B problems, ``(B,)`` for B states). ``residual``: a
        :class:`~torchcontact.dynamics.residual.TwistResidual` applied after every control step
        (its ``dt`` and ``max_speed`` must be this model's). The SDF, pusher and dt are shared."""
        import copy

        out = copy.copy(self)
        out._consts, out._offsets, out._substep_compiled = {}, {}, None
        if rho is not None:
            out.rho = _check_param("rho", rho, positive=True)
        if pusher_friction is not None:
            out.mu_p = _check_param("pusher_friction", pusher_friction, positive=False)
        if residual is not None:
            residual.check_scales(self.dt, self.max_speed)
            out.residual = residual
        return out

    @property
    def params(self) -> dict:
        """``{"rho": m, "pusher_friction": -}``: floats, or the tensors :meth:`with_params` set."""
        return {"rho": self.rho, "pusher_friction": self.mu_p}

    def physics(self, ref):
        """``(k = 1/rho^2, mu, 1/k)`` as tensors like ``ref`` for :meth:`substep`: the cached constants, or
        the parameter tensors of :meth:`with_params`."""
        if not (torch.is_tensor(self.rho) or torch.is_tensor(self.mu_p)):  # floats: cached 0-dim tensors
            C = self._c(ref)
            if "k" not in C:
                t = lambda v: torch.tensor(v, dtype=ref.dtype, device=ref.device)  # noqa: E731
                k = 1.0 / self.rho ** 2
                C.update(k=t(k), mu=t(self.mu_p), inv_k=t(1.0 / k))
            return C["k"], C["mu"], C["inv_k"]
        rho = torch.as_tensor(self.rho, dtype=ref.dtype, device=ref.device)
        mu = torch.as_tensor(self.mu_p, dtype=ref.dtype, device=ref.device)
        inv_k = rho * rho
        return 1.0 / inv_k, mu, inv_k

    def _offsets_like(self, ref):
        key = (ref.device, ref.dtype)
        if key not in self._offsets:
            o = torch.tensor(self.pusher.offsets, dtype=ref.dtype, device=ref.device)
            self._offsets[key] = (o[:, 0], o[:, 1])
        return self._offsets[key]

    # --- contact geometry -----------------------------------------------------------------------
    def _contact(self, bx, by, c, s):
        """Gap and outward gradient at the pusher's body-frame centre ``(bx, by)``; for a multi-disk pusher,
        of its deepest disk, whose centre is returned. All ``(...)``."""
        r = self._c(bx)["r"]
        if len(self.pusher.offsets) == 1:
            phi, gx, gy = self.sdf.distance_and_gradient_xy(bx, by)
            return phi - r, gx, gy, bx, by
        ox, oy = self._offsets_like(bx)
        c, s = c[..., None], s[..., None]
        px = bx[..., None] + (c * ox + s * oy)
        py = by[..., None] + (c * oy - s * ox)
        phi, gx, gy = self.sdf.distance_and_gradient_xy(px, py)
        # A flat face pressed on a flat face touches along a line: average the disks within about
        # ``_PATCH`` of the deepest (softmin weights), so the contact sits at the patch's centre
        # instead of flipping between its ends.
        w = torch.softmax(-phi / (_PATCH * self.pusher.radius), dim=-1)
        avg = lambda v: (w * v).sum(-1)  # noqa: E731
        gxm, gym = avg(gx), avg(gy)
        norm = torch.hypot(gxm, gym).clamp_min(_EPS)
        return avg(phi) - r, gxm / norm, gym / norm, avg(px), avg(py)

    def contact(self, state: torch.Tensor):
        """Gap between pusher and object and the contact frame in the object's body frame.

        ``state: (..., 5) -> gap (...) m, contact point (..., 2) m, unit inward normal (..., 2)``.
        """
        gap, gx, gy, bx, by, _, _ = self.contact_fields(state)
        phi = gap + self.pusher.radius
        point = torch.stack((bx - phi * gx, by - phi * gy), dim=-1)
        return gap, point, -torch.stack((gx, gy), dim=-1)

    def contact_fields(self, state: torch.Tensor):
        """:meth:`contact` as separate contiguous fields, for costs over whole trajectories.

        ``state: (..., 5) -> gap, grad_x, grad_y (outward, body frame), centre_x, centre_y (body), cos, sin``
        of the object's angle, each ``(...)``.
        """
        # one copy to contiguous fields: strided element-wise ops are several times slower on CPU
        ox, oy, th, px, py = state.movedim(-1, 0).contiguous().unbind(0)
        c, s = torch.cos(th), torch.sin(th)
        rx, ry = px - ox, py - oy
        return self._contact(c * rx + s * ry, c * ry - s * rx, c, s) + (c, s)

    # --- one sub-step on coordinates --------------------------------------------------------------
    def substep(self, ox, oy, th, px, py, dx, dy, k, mu, inv_k):
        """Advance the object given the pusher's end position ``(px, py)`` and move ``(dx, dy)``; all ``(...)``;
        ``k, mu, inv_k``: :meth:`physics`."""
        c, s = torch.cos(th), torch.sin(th)
        rx, ry = px - ox, py - oy
        bx, by = c * rx + s * ry, c * ry - s * rx
        vx, vy = c * dx + s * dy, c * dy - s * dx
        C = self._c(ox)
        gap, gx, gy, bx, by = self._contact(bx, by, c, s)
        phi = gap + C["r"]
        cx, cy = bx - phi * gx, by - phi * gy  # contact point on the surface
        # Inward normal n = -g. The contact point must move out of the overlap by depth = max(0, -gap)
        # along n, and along the surface by the part of the move made in contact: the fraction
        # -gap / (v.n), 0 when outside (gap >= 0) or moving out (v.g >= 0): no adhesion. The normal
        # turns along the path, so the depth can exceed v.n: it is resolved in full anyway.
        vg = vx * gx + vy * gy
        frac = (gap.clamp_max(C["zero"]) * vg / (vg * vg + C["eps"] ** 2)).clamp(C["zero"], C["one"])
        depth = (-gap).clamp_min(C["zero"])
        extra = depth + frac * vg
        vx, vy = vx * frac - extra * gx, vy * frac - extra * gy
        fx, fy, dth = self._motion_cone_xy(cx, cy, gx, gy, vx, vy, depth, k, mu, inv_k)
        # Second-order term of the rotation: the contact point moves by (R(dth) - I) c, not dth c_perp;
        # the difference, -dth^2 c / 2, would open an overlap along the normal. Cancel its normal part.
        corr = (dth * dth * C["half"]) * (cx * gx + cy * gy)
        fx, fy = fx - corr * gx, fy - corr * gy
        ox = ox + (c * fx - s * fy)
        oy = oy + (s * fx + c * fy)
        th = th + dth
        for _ in range(self.project):
            # Rotation leaves a second-order overlap; translate the object out along the normal.
            c, s = torch.cos(th), torch.sin(th)
            rx, ry = px - ox, py - oy
            gap, gx, gy, _, _ = self._contact(c * rx + s * ry, c * ry - s * rx, c, s)
            depth = (-gap).clamp_min(C["zero"])
            ox = ox - depth * (c * gx - s * gy)  # along the world inward normal -R g
            oy = oy - depth * (s * gx + c * gy)
        return ox, oy, th

    def _motion_cone_xy(self, cx, cy, gx, gy, vx, vy, vn, k, mu, inv_k):
        """Object displacement for a contact point (cx, cy) with outward normal g moved by v (body frame).

        Returns body-frame translation (fx, fy) m and rotation rad. With k = 1/rho^2 the contact point
        moves by M f = f + k c_perp (c_perp . f) for a force direction f: sticking solves M f = v
        (Sherman-Morrison); sliding puts f on the friction-cone edge and matches the normal motion vn.
        """
        C = self._c(cx)
        coef = (cx * vy - cy * vx) / (cx * cx + cy * cy + inv_k)
        fsx, fsy = vx + coef * cy, vy - coef * cx
        fn = -(fsx * gx + fsy * gy)
        ft = fsx * gy - fsy * gx  # along t = (-n_y, n_x) = (g_y, -g_x)
        stick = ft.abs() <= mu * fn
        ms = mu * torch.sign(ft)
        fex, fey = ms * gy - gx, -(gy + ms * gx)  # n + ms t
        cpn = cy * gx - cx * gy
        cpe = cx * fey - cy * fex
        alpha = vn / (k * cpn * cpe + C["one"]).clamp_min(C["eps"])
        fx = torch.where(stick, fsx, alpha * fex)
        fy = torch.where(stick, fsy, alpha * fey)
        return fx, fy, k * (cx * fy - cy * fx)

    def motion_cone(self, c: torch.Tensor, n: torch.Tensor, vc: torch.Tensor):
        """Object displacement caused by moving the contact point ``c`` by ``vc`` against inward normal ``n``.

        ``c, n, vc: (..., 2)`` body frame (m, unit, m) ``-> (translation (..., 2) m, rotation (...) rad)``.
        """
        vn = (vc * n).sum(-1)
        fx, fy, dth = self._motion_cone_xy(c[..., 0], c[..., 1], -n[..., 0], -n[..., 1], vc[..., 0], vc[..., 1],
                                           vn.clamp_min(0.0), *self.physics(c))
        return torch.stack((fx, fy), dim=-1), dth

    # --- public stepping ------------------------------------------------------------------------
    def step(self, state: torch.Tensor, control: torch.Tensor) -> torch.Tensor:
        """One control period ``dt``. ``state: (..., 5), control: (..., 2) m/s -> (..., 5)``; each axis of the
        control is clamped to +-``max_speed`` (the speed the sub-steps are sized for)."""
        check_last_dim("state", state, 5, " (object x, y, theta, pusher x, y)")
        check_last_dim("control", control, 2, " (pusher vx, vy)")
        check_finite("state", state)
        check_finite("control", control)
        batch = _batch("state", state.shape[:-1], "control", control.shape[:-1])
        state, control = state.expand(batch + (5,)), control.expand(batch + (2,)).clamp(-self.max_speed, self.max_speed)
        ox, oy, th, px, py = state.unbind(-1)
        h = self.dt / self.substeps
        dx, dy = control[..., 0] * h, control[..., 1] * h
        phys = self.physics(state)
        start = (ox, oy, th, px, py)
        for _ in range(self.substeps):
            px, py = px + dx, py + dy
            ox, oy, th = self.substep(ox, oy, th, px, py, dx, dy, *phys)
        if self.residual is not None:
            ox, oy, th = self.residual.correct(*start, control[..., 0], control[..., 1], ox, oy, th)
        return torch.stack((ox, oy, th, px, py), dim=-1)

    def rollout(self, state: torch.Tensor, controls: torch.Tensor, validate: bool = True) -> torch.Tensor:
        """Roll out a control sequence. ``state: (..., 5), controls: (..., T, 2) m/s -> states (..., T+1, 5)``;
        controls clamped as in :meth:`step`.

        ``validate=False`` skips the finite checks of state and controls, the host synchronisations
        (planners check the state once per command instead).
        """
        check_last_dim("state", state, 5, " (object x, y, theta, pusher x, y)")
        check_last_dim("controls", controls, 2, " (pusher vx, vy)")
        if controls.ndim < 2:
            raise ValueError(f"controls must have shape (..., T, 2), got {tuple(controls.shape)}")
        if validate:
            check_finite("state", state)
            check_finite("controls", controls)
        batch = _batch("state", state.shape[:-1], "controls", controls.shape[:-2])
        T, S = controls.shape[-2], self.substeps
        x0 = state.to(controls.dtype).expand(batch + (5,))
        ox, oy, th = x0[..., 0], x0[..., 1], x0[..., 2]
        h = self.dt / S
        controls = controls.clamp(-self.max_speed, self.max_speed)
        # The pusher is open loop: its whole path is one cumulative sum per axis, outside the loop.
        dxs = (controls[..., 0] * h).expand(batch + (T,))
        dys = (controls[..., 1] * h).expand(batch + (T,))
        pxs = x0[..., 3:4] + torch.cumsum(dxs.repeat_interleave(S, dim=-1), dim=-1)  # (..., T*S)
        pys = x0[..., 4:5] + torch.cumsum(dys.repeat_interleave(S, dim=-1), dim=-1)
        step = self._substep_compiled if self._substep_compiled is not None else self.substep
        phys = self.physics(controls)
        xs, ys, ths = [ox], [oy], [th]
        res = self.residual
        for t in range(T):
            if res is not None:
                at = (x0[..., 3], x0[..., 4]) if t == 0 else (pxs[..., t * S - 1], pys[..., t * S - 1])
                start = (ox, oy, th) + at
            for j in range(S):
                i = t * S + j
                ox, oy, th = step(ox, oy, th, pxs[..., i], pys[..., i], dxs[..., t], dys[..., t], *phys)
            if res is not None:
                ox, oy, th = res.correct(*start, controls[..., t, 0], controls[..., t, 1], ox, oy, th)
            xs.append(ox)
            ys.append(oy)
            ths.append(th)
        # Stored fields first, (5, ..., T+1), and returned as a (..., T+1, 5) view: the costs read
        # each field over the whole trajectory, and a compiled cost reads strided (AoS) fields one
        # scalar at a time (no vectorised cos/sin), slower than the rollout itself.
        fields = torch.stack((torch.stack(xs, -1), torch.stack(ys, -1), torch.stack(ths, -1),
                              torch.cat((x0[..., 3:4], pxs[..., S - 1::S]), -1),
                              torch.cat((x0[..., 4:5], pys[..., S - 1::S]), -1)))
        return fields.movedim(0, -1)

    def compile(self, **kwargs) -> "PlanarPushing":
        """Compile the sub-step with ``torch.compile`` (one fused kernel per sub-step); returns self.

        The first rollout after this pays the compilation (tens of seconds on a 2-core CPU).
        """
        kwargs.setdefault("dynamic", False)
        self._substep_compiled = torch.compile(self.substep, **kwargs)
        return self


def _batch(a: str, sa, b: str, sb) -> torch.Size:
    """The broadcast batch shape of two arguments, or a ValueError naming both and their shapes."""
    try:
        return torch.broadcast_shapes(sa, sb)
    except RuntimeError:
        raise ValueError(f"{a} batch dims {tuple(sa)} and {b} batch dims {tuple(sb)} do not broadcast") from None


def _check_param(name: str, value, positive: bool):
    """A physical parameter as given (float or tensor), checked finite and > 0 (``positive``) or >= 0."""
    if torch.is_tensor(value):
        v = value.detach()
        bad = ~torch.isfinite(v) | ((v <= 0) if positive else (v < 0))
        if bad.any():
            raise ValueError(f"{name} must be finite and {'> 0' if positive else '>= 0'} everywhere, got "
                             f"{v[bad].flatten()[0].item()!r} (at index {bad.nonzero()[0].tolist()})")
        return value
    return check_positive(name, value, allow_zero=not positive)
