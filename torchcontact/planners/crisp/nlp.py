"""Trajectory NLPs with per-step structure, their derivatives, and the sparse pattern CRISP's QPs use.

A problem has N steps, states x_k (nx), controls u_k (nu), x_0 fixed by the problem. Every function
is written for one step on ``s_k = [x_k, u_k, x_{k+1}]`` and evaluated for all B problems and N steps
at once:

- ``defect(s, params) -> (..., nx)``: dynamics, = 0 (e.g. x_{k+1} - f(x_k, u_k)),
- ``inequalities(s, params) -> (..., m)``: >= 0 (contact, complementarity, bounds),
- ``stage_cost(s, params) -> (...)`` and ``terminal_cost(x_N, params) -> (...)``.

``params`` holds per-problem tensors with leading ``(B,)`` (goals, ...), broadcast over steps as
``(B, 1, ...)``. The decision vector of one problem is ``z = [u_0, x_1, u_1, x_2, ..., u_{N-1}, x_N]``
(``N (nu + nx)``): each block row of the constraint Jacobian touches two neighbouring blocks, so
the Jacobians are banded and assembled sparse from per-step blocks (no dense Jacobian of z).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import torch


class TrajectoryNLP:
    """Base class: set ``nx``, ``nu``, ``n_ineq`` and implement the four step functions."""

    nx: int
    nu: int
    n_ineq: int
    names_ineq: tuple[str, ...] = ()

    def defect(self, s: torch.Tensor, params: dict) -> torch.Tensor:
        raise NotImplementedError

    def inequalities(self, s: torch.Tensor, params: dict) -> torch.Tensor:
        raise NotImplementedError

    def stage_cost(self, s: torch.Tensor, params: dict) -> torch.Tensor:
        raise NotImplementedError

    def terminal_cost(self, x: torch.Tensor, params: dict) -> torch.Tensor:
        raise NotImplementedError

    # --- layout --------------------------------------------------------------------------------
    def split(self, s: torch.Tensor):
        """``s: (..., 2 nx + nu) -> x_k (..., nx), u_k (..., nu), x_{k+1} (..., nx)``."""
        nx, nu = self.nx, self.nu
        return s[..., :nx], s[..., nx:nx + nu], s[..., nx + nu:]

    def steps(self, z: torch.Tensor, x0: torch.Tensor) -> torch.Tensor:
        """``z: (B, N (nu + nx)), x0: (B, nx) -> s: (B, N, 2 nx + nu)``."""
        B = z.shape[0]
        w = z.reshape(B, -1, self.nu + self.nx)
        xs = torch.cat((x0[:, None], w[:, :-1, self.nu:]), dim=1)
        return torch.cat((xs, w), dim=-1)

    def unpack(self, z: torch.Tensor, x0: torch.Tensor):
        """``z: (B, n) -> states (B, N + 1, nx) (x_0 first), controls (B, N, nu)``."""
        w = z.reshape(z.shape[0], -1, self.nu + self.nx)
        return torch.cat((x0[:, None], w[..., self.nu:]), dim=1), w[..., :self.nu]

    def pack(self, states: torch.Tensor, controls: torch.Tensor) -> torch.Tensor:
        """Inverse of :meth:`unpack`: ``states (B, N + 1, nx), controls (B, N, nu) -> z (B, n)``."""
        return torch.cat((controls, states[:, 1:]), dim=-1).reshape(states.shape[0], -1)


@dataclass
class Evaluation:
    """Values of one batch of problems at z: numpy float64 for the QP builder."""

    cost: np.ndarray        # (B,)
    c_eq: np.ndarray        # (B, N nx)
    c_in: np.ndarray        # (B, N m)
    grad: np.ndarray | None = None     # (B, n)
    jac_eq: np.ndarray | None = None   # (B, N, nx, ns) per-step blocks
    jac_in: np.ndarray | None = None   # (B, N, m, ns)
    hess: np.ndarray | None = None     # (B, N, ns, ns) objective blocks (the terminal cost in the last)


def _batched_jacobian(out: torch.Tensor, inp: torch.Tensor, create_graph: bool = False) -> torch.Tensor:
    """Per-step Jacobians: ``out (B, N, m)`` of ``inp (B, N, ns)``, each step depending on its own
    row only -> ``(B, N, m, ns)``. One vectorised backward (``is_grads_batched``) for the m outputs."""
    m = out.shape[-1]
    eye = torch.eye(m, dtype=out.dtype, device=out.device)
    go = eye[:, None, None, :].expand(m, *out.shape).contiguous()
    (g,) = torch.autograd.grad(out, inp, go, is_grads_batched=True, retain_graph=True, create_graph=create_graph)
    return g.permute(1, 2, 0, 3)


def evaluate(nlp: TrajectoryNLP, z: torch.Tensor, x0: torch.Tensor, params: dict, derivatives: bool) -> Evaluation:
    """Cost and constraints at ``z (B, n)`` (float64), and with ``derivatives`` the gradient, the per-step
    constraint Jacobian blocks and the objective's Hessian blocks (the only Hessian CRISP uses)."""
    bparams = {k: (v[:, None] if torch.is_tensor(v) and v.dim() >= 1 else v) for k, v in params.items()}
    with torch.enable_grad():
        s = nlp.steps(z.detach(), x0).requires_grad_(derivatives)
        B, N, ns = s.shape
        xT = s[:, -1, nlp.nx + nlp.nu:]
        ceq = nlp.defect(s, bparams)
        cin = nlp.inequalities(s, bparams)
        stage = nlp.stage_cost(s, bparams)
        term = nlp.terminal_cost(xT, params)
        cost = stage.sum(-1) + term
        ev = Evaluation(cost=cost.detach().numpy(), c_eq=ceq.detach().reshape(B, -1).numpy(),
                        c_in=cin.detach().reshape(B, -1).numpy())
        if not derivatives:
            return ev
        jac_eq = _batched_jacobian(ceq, s)
        jac_in = _batched_jacobian(cin, s)
        (gs,) = torch.autograd.grad(cost.sum(), s, create_graph=True)
        hess = _batched_jacobian(gs, s)  # (B, N, ns, ns); the terminal part sits in the last block
    ev.jac_eq, ev.jac_in, ev.hess = (t.detach().numpy() for t in (jac_eq, jac_in, hess))
    g = gs.detach()
    # gradient in z: the u_k, x_{k+1} parts of s_k plus the x_k part of s_{k+1}
    gz = g[..., nlp.nx:].clone()
    gz[:, :-1, nlp.nu:] += g[:, 1:, :nlp.nx]
    ev.grad = gz.reshape(B, -1).numpy()
    return ev


class SparsePattern:
    """COO -> CSC assembly of the per-step blocks into matrices over z, computed once per (N, nx, nu, m).

    Column of entry j of s_k: x_k -> block k-1's state part (none for k = 0: x_0 is fixed),
    u_k -> block k's control part, x_{k+1} -> block k's state part.
    """

    def __init__(self, N: int, nx: int, nu: int, m: int):
        self.N, self.nx, self.nu, self.m = N, nx, nu, m
        w = nx + nu
        self.n = N * w
        cols = np.empty((N, 2 * nx + nu), dtype=np.int64)
        k = np.arange(N)[:, None]
        cols[:, :nx] = (k - 1) * w + nu + np.arange(nx)
        cols[0, :nx] = -1
        cols[:, nx:nx + nu] = k * w + np.arange(nu)
        cols[:, nx + nu:] = k * w + nu + np.arange(nx)
        self.cols = cols
        self.eq = self._block_pattern(nx, N * nx)
        self.inq = self._block_pattern(m, N * m)
        self.hess = self._hess_pattern()

    def _csc(self, rows, cols, shape):
        keep = cols >= 0
        key = cols[keep] * shape[0] + rows[keep]
        uniq, slot = np.unique(key, return_inverse=True)
        r, c = uniq % shape[0], uniq // shape[0]
        indptr = np.searchsorted(c, np.arange(shape[1] + 1))
        return dict(keep=keep, slot=slot, indices=r.astype(np.int32), indptr=indptr.astype(np.int32),
                    nnz=len(uniq), shape=shape)

    def _block_pattern(self, m, n_rows):
        N, ns = self.N, self.cols.shape[1]
        rows = (np.arange(N)[:, None, None] * m + np.arange(m)[None, :, None]) * np.ones((1, 1, ns), np.int64)
        cols = np.broadcast_to(self.cols[:, None, :], (N, m, ns))
        return self._csc(rows.ravel(), np.ascontiguousarray(cols).ravel(), (n_rows, self.n))

    def _hess_pattern(self):
        N, ns = self.cols.shape
        rows = np.broadcast_to(self.cols[:, :, None], (N, ns, ns)).ravel()
        cols = np.broadcast_to(self.cols[:, None, :], (N, ns, ns)).ravel()
        rows = np.where(cols < 0, -1, rows)
        cols = np.where(rows < 0, -1, cols)
        return self._csc(rows, cols, (self.n, self.n))

    @staticmethod
    def assemble(pat, blocks: np.ndarray) -> sp.csc_matrix:
        """``blocks`` in the pattern's COO order (flattened) -> CSC matrix (duplicates summed)."""
        data = np.bincount(pat["slot"], weights=blocks.ravel()[pat["keep"]], minlength=pat["nnz"])
        return sp.csc_matrix((data, pat["indices"], pat["indptr"]), shape=pat["shape"])
