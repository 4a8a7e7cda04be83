"""Rounding a GCS path: the nonconvex problem on one fixed mode sequence, solved by CRISP.

The path's modes are laid end to end on one knot sequence (a mode of N knots gives N - 1 steps; the
last knot of a mode is the first of the next, which is the edges' continuity). State per knot
``x = (p_x, p_y, c, s, f_x, f_y)`` (object pose with its rotation as (cos, sin), finger centre in the
object frame, m), control per step ``u = (c_n, c_f)`` (N, body frame). A contact step of face i keeps
the finger on the face at both knots and moves the object by the limit surface; a free step keeps the
object still and the finger in the face's half-plane with zero force. The last step also meets the
goal pose exactly. The cost is the modes' kinetic energy, the same function the relaxation minimises,
so the gap (C_round - C_relax) / C_relax compares like with like.
"""
from __future__ import annotations

import numpy as np
import torch

from ..crisp.nlp import TrajectoryNLP
from .modes import ContactMode, FreeMode, ModeConstants, PolygonGeometry

NX, NU = 6, 2


class ModeSequenceNLP(TrajectoryNLP):
    """The steps of a fixed mode sequence as a CRISP :class:`TrajectoryNLP` (params ``{"goal": (B, 4)}``:
    ``(p_x, p_y, c, s)``, or ``{"goal": (B, 6)}`` to fix the finger's final position too)."""

    nx, nu = NX, NU
    constant_hessian = True  # the kinetic energy: quadratic, with per-step weights that do not depend on z

    def __init__(self, geom: PolygonGeometry, k: ModeConstants, modes: list, finger_goal: bool = False):
        if not modes:
            raise ValueError("modes must not be empty")
        self.geom, self.k, self.modes = geom, k, modes
        rows = []
        for m in modes:
            for _ in range(m.knots - 1):
                rows.append((m.kind == "contact", m.face, m.h))
        N = len(rows)
        self.N = N
        contact = torch.tensor([r[0] for r in rows], dtype=torch.float64)
        face = np.array([r[1] for r in rows])
        self.h = torch.tensor([r[2] for r in rows], dtype=torch.float64)
        self.is_contact = contact.bool()
        f64 = lambda a: torch.as_tensor(a, dtype=torch.float64)  # noqa: E731
        self.v, self.e = f64(geom.vertices[face]), f64(geom.e[face])
        self.t, self.n = f64(geom.t[face]), f64(geom.n[face])
        self.d, self.L = f64(geom.d[face]), f64(geom.length[face])
        lo, hi = geom.lam_bounds(k.finger_radius)
        self.t_lo, self.t_hi = f64(lo[face] * geom.length[face]), f64(hi[face] * geom.length[face])
        # each free step's region A f >= b, padded to 3 rows with 0 f >= -1
        A = np.zeros((N, 3, 2))
        b = np.full((N, 3), -1.0)
        for j, fc in enumerate(face):
            Ai, bi = geom.region(int(fc), k.finger_radius)
            A[j, :len(Ai)], b[j, :len(bi)] = Ai, bi
        self.RA, self.Rb = f64(A), f64(b)
        last = torch.zeros(N, dtype=torch.float64)
        last[-1] = 1.0
        self.last = last
        self.finger_goal = bool(finger_goal)
        ng = 6 if finger_goal else 4
        self.n_ineq = 10 + 2 * ng
        kv = torch.tensor([m.k.mass / (2 * m.h) if m.kind == "contact" else 0.0
                           for m in modes for _ in range(m.knots - 1)], dtype=torch.float64)
        kw = torch.tensor([m.k.inertia / (4 * m.h) if m.kind == "contact" else 0.0
                           for m in modes for _ in range(m.knots - 1)], dtype=torch.float64)
        self.kv, self.kw = kv, kw
        self.kf = torch.where(self.is_contact, 0.0, k.finger_weight).to(torch.float64)

    # the step tensors are (N, ...) and broadcast against s (B, N, ns)
    def defect(self, s, params):
        x, u, xn = self.split(s)
        k = self.k
        p, c, sn, f = x[..., :2], x[..., 2], x[..., 3], x[..., 4:]
        pn, cn_, sn_, fn = xn[..., :2], xn[..., 2], xn[..., 3], xn[..., 4:]
        dp = pn - p
        fB = -u[..., :1] * self.n + u[..., 1:2] * self.t
        pc = f - k.finger_radius * self.n
        tau = pc[..., 0] * fB[..., 1] - pc[..., 1] * fB[..., 0]
        h = self.h
        RfB = torch.stack((c * fB[..., 0] - sn * fB[..., 1], sn * fB[..., 0] + c * fB[..., 1]), dim=-1)
        on_face = (f * self.n).sum(-1) - self.d - k.finger_radius
        on_face_n = (fn * self.n).sum(-1) - self.d - k.finger_radius
        contact = torch.cat((dp - h[:, None] * RfB / k.f_max ** 2,
                             (c * sn_ - sn * cn_ - h * tau / k.tau_max ** 2)[..., None],
                             (cn_ ** 2 + sn_ ** 2 - 1)[..., None],
                             on_face[..., None], on_face_n[..., None]), dim=-1)
        free = torch.cat((dp, (cn_ - c)[..., None], (sn_ - sn)[..., None], torch.zeros_like(dp)), dim=-1)
        return torch.where(self.is_contact[:, None], contact, free)

    def inequalities(self, s, params):
        x, u, xn = self.split(s)
        k = self.k
        f, fn = x[..., 4:], xn[..., 4:]
        cn, cf = u[..., 0], u[..., 1]
        one = torch.ones_like(cn)
        tk = ((f - self.v) * self.t).sum(-1)
        tn = ((fn - self.v) * self.t).sum(-1)
        mu = k.finger_friction
        turn = x[..., 2] * xn[..., 2] + x[..., 3] * xn[..., 3]  # cos of the step's turn >= 0, as in the relaxation
        contact = torch.stack((mu * cn - cf, mu * cn + cf, cn, turn,
                               tk - self.t_lo, self.t_hi - tk, tn - self.t_lo, self.t_hi - tn, one, one), dim=-1)
        # the finger in the step's region at both knots: (A f - b) for 3 padded rows each
        rk = (self.RA * f[..., None, :]).sum(-1) - self.Rb
        rn = (self.RA * fn[..., None, :]).sum(-1) - self.Rb
        free = torch.cat((torch.stack((cn, -cn, cf, -cf), dim=-1), rk, rn), dim=-1)
        rows = torch.where(self.is_contact[:, None], contact, free)
        g = params["goal"]  # (B, 1, 4 or 6)
        ng = g.shape[-1]
        err = (xn[..., :ng] - g) * self.last[:, None]
        return torch.cat((rows, err, -err), dim=-1)

    def stage_cost(self, s, params):
        x, u, xn = self.split(s)
        d = xn - x
        return (self.kv * (d[..., :2] ** 2).sum(-1) + self.kw * (d[..., 2:4] ** 2).sum(-1)
                + self.kf * (d[..., 4:] ** 2).sum(-1))

    def terminal_cost(self, x, params):
        return torch.zeros(x.shape[:-1], dtype=x.dtype)

    def cost(self, states: np.ndarray) -> float:
        """Kinetic energy of a knot sequence ``(N + 1, 6)``, the relaxation's cost function."""
        d = np.diff(states, axis=0)
        return float((self.kv.numpy() * (d[:, :2] ** 2).sum(1) + self.kw.numpy() * (d[:, 2:4] ** 2).sum(1)
                      + self.kf.numpy() * (d[:, 4:] ** 2).sum(1)).sum())


def guess_from_relaxation(modes: list, values: list[dict], min_norm: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """States ``(N + 1, 6)`` and controls ``(N, 2)`` from the relaxed solution of each mode on the path.

    ``values[i]``: for a contact mode its :meth:`ContactMode.values`, for a free mode ``{"pose": (4,),
    "f": (knots, 2)}``. Rotations are normalised to the unit circle (the relaxation's (c, s) may lie
    inside it). With ``min_norm > 0``, a knot whose relaxed ``|(c, s)|`` is below it takes its angle
    by interpolation (in knot index, the shorter way round) between the nearest knots above it: where
    the relaxation mixes rotations of opposite sense, its mean rotation nears the origin and its
    direction says nothing about the plan (a 1.4 rad turn of the box relaxed to |(c, s)| = 0.002)."""
    states, controls, norms = [], [], []
    for m, val in zip(modes, values):
        if isinstance(m, ContactMode):
            r = np.stack((val["c"], val["s"]), 1)
            nr = np.linalg.norm(r, axis=1)
            r = r / np.maximum(nr[:, None], 1e-9)
            lo, hi = m.geom.lam_bounds(m.k.finger_radius)
            lam = np.clip(val["lam"], lo[m.face], hi[m.face])
            f = m.geom.finger_on_face(m.face, lam, m.k.finger_radius)
            xs = np.concatenate((np.stack((val["px"], val["py"]), 1), r, f), 1)
            us = np.stack((val["cn"], val["cf"]), 1)
        else:
            pose = np.asarray(val["pose"], dtype=np.float64).copy()
            nr = np.full(m.knots, np.linalg.norm(pose[2:]))
            pose[2:] /= max(nr[0], 1e-9)
            xs = np.concatenate((np.broadcast_to(pose, (m.knots, 4)), val["f"]), 1)
            us = np.zeros((m.knots - 1, 2))
        states.append(xs if not states else xs[1:])
        norms.append(nr if len(norms) == 0 else nr[1:])
        controls.append(us)
    states, norms = np.concatenate(states), np.concatenate(norms)
    if min_norm > 0:
        states[:, 2:4] = _interpolate_weak_rotations(states[:, 2:4], norms, min_norm)
    return states, np.concatenate(controls)


def _interpolate_weak_rotations(r: np.ndarray, norms: np.ndarray, min_norm: float) -> np.ndarray:
    """``r (K, 2)`` unit rotations; those with ``norms < min_norm`` re-angled between reliable knots."""
    good = norms >= min_norm
    if good.all() or not good.any():
        return r
    idx = np.nonzero(good)[0]
    # the reliable angles unwrapped along the path (each step the shorter way round), linear between
    th = np.interp(np.arange(len(r)), idx, np.unwrap(np.arctan2(r[idx, 1], r[idx, 0])))
    return np.stack((np.cos(th), np.sin(th)), 1)


def mode_of_step(modes: list) -> list:
    return [m for m in modes for _ in range(m.knots - 1)]


__all__ = ["ModeSequenceNLP", "guess_from_relaxation", "FreeMode", "ContactMode"]
