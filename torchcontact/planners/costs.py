"""The seed's MPPI cost terms as pure functions, and the weighted objective for planar pushing.

Every term maps trajectory tensors with leading dims ``(...)`` (e.g. B, K) and time ``T`` to a
per-step cost ``(..., T)``; the objective sums over time and applies the weights.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence

import torch

from .._checks import check_positive
from ..geometry import rotate2d, wrap_angle, world_to_body2d
from ..sdf.base import SDF


def goal_tracking(pose: torch.Tensor, goal: torch.Tensor, orientation_scale: float = 0.1, dim: int = -1) -> torch.Tensor:
    """The seed's J_goal = ||T_goal - T_obj||: sqrt(|dp|^2 + (l * wrap(dtheta))^2), ``l`` in m/rad.

    ``pose: (..., T, 3), goal: (..., 3) broadcastable -> (..., T)`` m. ``dim`` names the component
    axis (0 for a fields-first layout ``(3, ..., T)``). Not squared, so it keeps pulling near the goal.
    """
    dx = pose.select(dim, 0) - goal.select(dim, 0)
    dy = pose.select(dim, 1) - goal.select(dim, 1)
    dth = wrap_angle(pose.select(dim, 2) - goal.select(dim, 2)) * orientation_scale
    return (dx * dx + dy * dy + dth * dth + 1e-12).sqrt()


def effort(u: torch.Tensor, dim: int = -1) -> torch.Tensor:
    """``||u||^2``. ``u: (..., T, nu) -> (..., T)``; ``dim``: the control axis."""
    return (u * u).sum(dim)


def smoothness(u: torch.Tensor, u_prev: torch.Tensor | None = None, dim: int = -1) -> torch.Tensor:
    """``||u_t - u_{t-1}||^2``, the first step against ``u_prev`` if given. ``u: (..., T, nu) -> (..., T)``.

    ``u_prev`` has ``u``'s shape without the time axis; ``dim`` is the control axis (time is next to last
    for ``dim=-1`` and last for ``dim=0``).
    """
    t_axis = -2 if dim == -1 else -1
    first = u.narrow(t_axis, 0, 1) if u_prev is None else u_prev.unsqueeze(t_axis).expand_as(u.narrow(t_axis, 0, 1))
    du = u - torch.cat((first, u.narrow(t_axis, 0, u.shape[t_axis] - 1)), dim=t_axis)
    return (du * du).sum(dim)


def speed_cap(speed: torch.Tensor, distance: torch.Tensor, v_near: float, v_far: float, d_near: float,
              tau: float) -> torch.Tensor:
    """Distance-adaptive speed cap: ``max(0, |v| - v_cap(d))^2``,
    v_cap(d) = v_near + (v_far - v_near) * (1 + tanh((d - d_near) / tau)) / 2, d = max(0, phi).

    ``speed: (..., T) m/s, distance: (..., T) m -> (..., T)``.
    """
    d = distance.clamp_min(0.0)
    # (1 + tanh z) / 2 = sigmoid(2 z): the same curve, cheaper compiled on a CPU
    cap = v_near + (v_far - v_near) * torch.sigmoid((d - d_near) * (2.0 / tau))
    return (speed - cap).clamp_min(0.0) ** 2


def clearance(phi: torch.Tensor, d_safe: float) -> torch.Tensor:
    """``max(0, d_safe - phi)``. ``phi: (...) m -> (...) m``."""
    return (d_safe - phi).clamp_min(0.0)


def penetration(phi: torch.Tensor) -> torch.Tensor:
    """``max(0, -phi)^2``. ``phi: (...) m -> (...) m^2``."""
    return (-phi).clamp_min(0.0) ** 2


def contact_alignment(velocity: torch.Tensor, inward_normal: torch.Tensor, distance: torch.Tensor,
                      d_near: float, tau: float, eps: float = 1e-6, dim: int = -1) -> torch.Tensor:
    """Pushes aligned with the surface normal: ``s(d) * (1 - cos(v, n))``, s(d) = (1 - tanh((d - d_near)/tau)) / 2.

    ``velocity, inward_normal: (..., T, 2), distance: (..., T) m -> (..., T)`` in [0, 2]; zero when not moving.
    """
    speed = (velocity * velocity).sum(dim).sqrt()
    cos = (velocity * inward_normal).sum(dim) / speed.clamp_min(eps)
    near = torch.sigmoid((distance - d_near) * (-2.0 / tau))  # (1 - tanh z) / 2
    return near * (1.0 - cos) * (speed > eps)


def support_distance(sdf: SDF, directions: torch.Tensor, radius: float, iterations: int = 8) -> torch.Tensor:
    """Distance from the body origin to the surface along unit ``directions``, by sphere tracing from
    ``radius`` (>= the shape's bounding radius) inward. ``directions: (..., 2) body frame -> (...) m``.

    Exact for star-shaped outlines seen from the origin; elsewhere the first surface hit from outside.
    """
    t = torch.full_like(directions[..., 0], radius)
    for _ in range(iterations):
        t = t - sdf(directions * t[..., None])
    return t



APPROACH_PATHS = ("straight", "around")


def around_distance(px, py, tx, ty):
    """Distance from ``p`` to ``t`` (both relative to a centre, m) measured in polar coordinates about
    it: ``sqrt((|p| - |t|)^2 + (|t| dangle)^2)``, the chord's length to first order near ``t`` and
    growing linearly with the angle to go round. ``(...)`` m each -> ``(...)`` m."""
    ang = torch.atan2(tx * py - ty * px, tx * px + ty * py)
    rt = (tx * tx + ty * ty).sqrt()
    dr = (px * px + py * py).sqrt() - rt
    return (dr * dr + (rt * ang) ** 2).sqrt()


# the weights, which may be tensors (a scalar, or (B, 1) per problem) that require grad
WEIGHTS = ("goal", "goal_terminal", "effort", "smoothness", "speed", "reach", "approach", "alignment", "clearance",
           "penetration")


@dataclass
class PushingCostConfig:
    """Weights and shape parameters of the pushing objective (lengths m, speeds m/s). The weights
    (``WEIGHTS``) may be tensors, a scalar or ``(B, 1)`` per problem, whose gradients reach a plan."""

    goal: float = 1.0
    goal_terminal: float = 20.0
    orientation_scale: float = 0.1  # m per rad of orientation error
    effort: float = 0.01
    smoothness: float = 0.1
    speed: float = 10.0
    v_near: float = 0.1
    v_far: float = 0.3
    d_near: float = 0.03
    tau: float = 0.01
    reach: float = 1.0  # pusher-object gap, draws the pusher to the object
    approach: float = 5.0  # pusher to the point behind the object, opposite the goal direction
    approach_fade: float = 0.05  # m: the approach term fades out within this distance of the goal
    approach_path: str = "around"  # the approach distance: "around" the object (polar) or "straight" (Euclidean)
    alignment: float = 0.01
    clearance: float = 100.0
    d_safe: float = 0.02
    penetration: float = 1000.0

    def __post_init__(self):
        if self.approach_path not in APPROACH_PATHS:
            raise ValueError(f"approach_path must be one of {APPROACH_PATHS}, got {self.approach_path!r}")
        for k, v in self.__dict__.items():
            if k == "approach_path":
                continue
            if torch.is_tensor(v):  # a weight to differentiate: a scalar, or (B, 1) per problem
                if k not in WEIGHTS:
                    raise ValueError(f"{k} must be a number (only the weights {WEIGHTS} may be tensors), got a tensor")
                if not bool(torch.isfinite(v).all() and (v >= 0).all()):
                    raise ValueError(f"{k} must be finite and >= 0 everywhere, got {v!r}")
            else:
                check_positive(k, v, allow_zero=k not in ("tau", "v_far"))


def _on(weight) -> bool:
    """Whether a term is computed: a tensor weight always (its gradient may be wanted), a number if not 0."""
    return torch.is_tensor(weight) or weight != 0


@dataclass
class Obstacle:
    """A static obstacle: a 2D SDF at a world pose (x, y, theta)."""

    sdf: SDF
    pose: Sequence[float] = (0.0, 0.0, 0.0)


class PushingObjective:
    """The seed's weighted sum for :class:`~torchcontact.dynamics.PlanarPushing`.

    Context: ``goal (B, 1, 3)`` (MPPI adds ``u_prev``). Returns name -> ``(B, K)`` weighted costs.
    """

    def __init__(self, model, config: PushingCostConfig | None = None, obstacles: Sequence[Obstacle] = (),
                 object_samples: int = 16):
        self.model = model
        self.cfg = config if config is not None else PushingCostConfig()
        self.obstacles = list(obstacles)
        self._boundary = model.sdf.boundary_points(object_samples) if self.obstacles else None
        self._cache: dict = {}
        lo, hi = model.sdf.bounds()
        self._bound_radius = max(abs(v) for v in lo + hi) * 1.5

    def _obstacle_tensors(self, ref):
        key = (ref.device, ref.dtype)
        if key not in self._cache:
            self._cache[key] = (
                [torch.as_tensor(o.pose, dtype=ref.dtype, device=ref.device) for o in self.obstacles],
                None if self._boundary is None else self._boundary.to(ref),
            )
        return self._cache[key]

    def __call__(self, states: torch.Tensor, controls: torch.Tensor, ctx: Mapping[str, torch.Tensor]):
        c = self.cfg
        # fields-first, contiguous: (5, ..., T+1) and (2, ..., T); element-wise work on strided
        # (..., 2) vectors is several times slower on CPU
        S = states.movedim(-1, 0).contiguous()
        U = controls.movedim(-1, 0).contiguous()
        goal = ctx["goal"].movedim(-1, 0)[..., None]  # (3, B, 1, 1)
        terms: dict[str, torch.Tensor] = {}
        g = goal_tracking(S[:3, ..., 1:], goal, c.orientation_scale, dim=0)
        terms["goal"] = c.goal * g.mean(-1) + c.goal_terminal * g[..., -1]
        terms["effort"] = c.effort * effort(U, dim=0).sum(-1)
        u_prev = ctx.get("u_prev")
        u_prev = None if u_prev is None else u_prev.movedim(-1, 0).expand(U.shape[:-1])
        terms["smoothness"] = c.smoothness * smoothness(U, u_prev, dim=0).sum(-1)
        if _on(c.speed) or _on(c.reach) or _on(c.alignment) or _on(c.penetration):
            gap, gx, gy, _, _, cos, sin = self.model.contact_fields(states[..., :-1, :])
            if _on(c.speed):
                speed = effort(U, dim=0).sqrt()
                terms["speed"] = c.speed * speed_cap(speed, gap, c.v_near, c.v_far, c.d_near, c.tau).sum(-1)
            if _on(c.reach):
                terms["reach"] = c.reach * gap.clamp_min(0.0).mean(-1)
            if _on(c.alignment):
                n_w = -torch.stack((cos * gx - sin * gy, sin * gx + cos * gy))  # inward, world frame
                terms["alignment"] = c.alignment * contact_alignment(U, n_w, gap, c.d_near, c.tau, dim=0).sum(-1)
            if _on(c.penetration):
                terms["penetration"] = c.penetration * penetration(gap).sum(-1)
        if _on(c.approach):
            terms["approach"] = c.approach * self._approach(S, ctx["goal"], ctx.get("approach_point"))
        if self.obstacles:
            obj = states[..., 1:, :3]
            pusher = states[..., :-1, 3:5]
            poses, boundary = self._obstacle_tensors(states)
            r = self.model.pusher.radius
            th = obj[..., 2:3]
            pts = rotate2d(boundary, torch.cos(th), torch.sin(th)) + obj[..., None, :2]  # (..., T, P, 2)
            clear = 0.0
            pen = 0.0
            for o, pose in zip(self.obstacles, poses):
                phi_p = o.sdf(world_to_body2d(pusher, pose)) - r
                phi_o = o.sdf(world_to_body2d(pts, pose)).amin(-1)
                clear = clear + clearance(phi_p, c.d_safe) + clearance(phi_o, c.d_safe)
                pen = pen + penetration(phi_p) + penetration(phi_o)
            terms["clearance"] = c.clearance * clear.sum(-1)
            terms["obstacle_penetration"] = c.penetration * pen.sum(-1)
        return terms

    def approach_to(self, states: torch.Tensor, goal: torch.Tensor, point: torch.Tensor) -> torch.Tensor:
        """The weighted approach term towards ``point`` (object frame, a plan's contact) instead of the
        pushing point behind the object. ``states (B, K, T+1, 5)``, ``goal (B, 1, 3)``, ``point (B, 1, 2)``
        m -> ``(B, K)``."""
        return self.cfg.approach * self._approach(states.movedim(-1, 0), goal, point)

    def _approach(self, S, goal, point=None):
        """Mean distance of the pusher from the pushing point: behind the object, seen from the goal,
        at the start of the horizon (or ``point``, given in the object's frame: a plan's contact); the
        point then rides along with the object.

        ``S: (5, B, K, T+1)`` fields-first states, ``goal: (B, 1, 3)``, ``point: (B, 1, 2)`` m -> ``(B, K)``."""
        o0 = S[:3, :, :1, 0].movedim(0, -1)  # the same for every sample: (B, 1, 3)
        e = goal[..., :2] - o0[..., :2]
        dist = e.norm(dim=-1, keepdim=True)
        e = e / dist.clamp_min(1e-9)
        th = o0[..., 2]
        if point is None:
            eb = rotate2d(-e, torch.cos(th), -torch.sin(th))
            reach = support_distance(self.model.sdf, eb, self._bound_radius) + self.model.pusher.radius
            off = (e * reach[..., None])[..., None, :]  # (B, 1, 1, 2)
        else:
            off = -rotate2d(point, torch.cos(th), torch.sin(th))[..., None, :]
        if self.cfg.approach_path == "around":
            d = around_distance(S[3, ..., 1:] - S[0, ..., 1:], S[4, ..., 1:] - S[1, ..., 1:],
                                -off[..., 0], -off[..., 1]).mean(-1)
        else:
            dx = S[3, ..., 1:] - S[0, ..., 1:] + off[..., 0]
            dy = S[4, ..., 1:] - S[1, ..., 1:] + off[..., 1]
            d = (dx * dx + dy * dy).sqrt().mean(-1)
        fade = torch.tanh(dist[..., 0] / self.cfg.approach_fade)
        return d * fade
