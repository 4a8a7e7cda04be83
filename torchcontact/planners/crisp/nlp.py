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

from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import scipy.sparse as sp
import torch


class TrajectoryNLP:
    """Base class: set ``nx``, ``nu``, ``n_ineq`` and implement the four step functions."""

    nx: int
    nu: int
    n_ineq: int
    names_ineq: tuple[str, ...] = ()
    # a quadratic objective (with weights that are not params): its Hessian blocks are the same at every
    # z and for every problem, so CRISP computes them once (checked at its first solve's probes)
    constant_hessian: bool = False
    required_params: tuple[str, ...] = ()  # the params every solve must give (each with a leading batch dim)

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
    _derive: Callable | None = field(default=None, repr=False)

    def derived(self) -> "Evaluation":
        """This evaluation with its derivatives (computed now from the kept graph if they were
        deferred)."""
        if self.jac_eq is None:
            if self._derive is None:
                raise ValueError("this evaluation was made with derivatives=False and keeps no graph")
            self._derive()
        return self


def _batched_jacobian(out: torch.Tensor, inp: torch.Tensor, create_graph: bool = False) -> torch.Tensor:
    """Per-step Jacobians: ``out (B, N, m)`` of ``inp (B, N, ns)``, each step depending on its own
    row only -> ``(B, N, m, ns)``. One vectorised backward (``is_grads_batched``) for the m outputs."""
    m = out.shape[-1]
    eye = torch.eye(m, dtype=out.dtype, device=out.device)
    go = eye[:, None, None, :].expand(m, *out.shape).contiguous()
    (g,) = torch.autograd.grad(out, inp, go, is_grads_batched=True, retain_graph=True, create_graph=create_graph)
    return g.permute(1, 2, 0, 3)


def evaluate(nlp: TrajectoryNLP, z: torch.Tensor, x0: torch.Tensor, params: dict, derivatives: bool | str,
             hessian: np.ndarray | None = None) -> Evaluation:
    """Cost and constraints at ``z (B, n)`` (float64), and with ``derivatives`` the gradient, the per-step
    constraint Jacobian blocks and the objective's Hessian blocks (the only Hessian CRISP uses).
    ``derivatives="deferred"``: values now, the graph kept, the derivatives when :meth:`Evaluation.derived`
    asks for them (CRISP's trial points: a rejected one never needs them). ``hessian (N, ns, ns)``: the
    objective's Hessian blocks when they are known to be constant (not computed then)."""
    if derivatives not in (True, False, "deferred"):
        raise ValueError(f"derivatives must be True, False or 'deferred', got {derivatives!r}")
    bparams = {k: (v[:, None] if torch.is_tensor(v) and v.dim() >= 1 else v) for k, v in params.items()}
    with torch.enable_grad():
        s = nlp.steps(z.detach(), x0).requires_grad_(bool(derivatives))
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

    def derive():
        with torch.enable_grad():
            if hessian is None:
                jac_eq = _batched_jacobian(ceq, s)
                jac_in = _batched_jacobian(cin, s)
                (gs,) = torch.autograd.grad(cost.sum(), s, create_graph=True)
                hess = _batched_jacobian(gs, s).detach().numpy()  # (B, N, ns, ns); the terminal part in the last
            else:
                # one vectorised backward for every row: the constraints and each step's share of the cost
                # (the terminal cost in the last step's)
                step_cost = torch.cat((stage[:, :-1], (stage[:, -1] + term)[:, None]), dim=1)
                J = _batched_jacobian(torch.cat((ceq, cin, step_cost[..., None]), dim=-1), s)
                jac_eq, jac_in, gs = J[:, :, :nlp.nx], J[:, :, nlp.nx:-1], J[:, :, -1]
                hess = np.broadcast_to(hessian, (B, N, ns, ns))
        ev.jac_eq, ev.jac_in = (t.detach().numpy() for t in (jac_eq, jac_in))
        ev.hess = hess
        g = gs.detach()
        # gradient in z: the u_k, x_{k+1} parts of s_k plus the x_k part of s_{k+1}
        gz = g[..., nlp.nx:].clone()
        gz[:, :-1, nlp.nu:] += g[:, 1:, :nlp.nx]
        ev.grad = gz.reshape(B, -1).numpy()
        ev._derive = None  # drop the graph

    if derivatives == "deferred":
        ev._derive = derive
        return ev
    derive()
    return ev


def _same_coefficient(vals: np.ndarray, coef: np.ndarray) -> np.ndarray:
    """``vals (B, k)`` equal to ``coef (k,)`` in every row, to round-off -> ``(k,)`` bool."""
    return np.all(np.abs(vals - coef) <= 1e-12 * np.abs(coef), axis=0)


class SparsePattern:
    """COO -> CSC assembly of the per-step blocks into matrices over z, computed once per (N, nx, nu, m).

    Column of entry j of s_k: x_k -> block k-1's state part (none for k = 0: x_0 is fixed),
    u_k -> block k's control part, x_{k+1} -> block k's state part.
    """

    def __init__(self, N: int, nx: int, nu: int, m: int, masks: dict | None = None, bounds: dict | None = None):
        """``masks``: optional structural sparsity of the blocks, boolean arrays broadcastable to
        ``eq (N, nx, ns)``, ``inq (N, m, ns)``, ``hess (N, ns, ns)`` (``ns = 2 nx + nu``); entries
        outside them are left out of the matrices (they must be zero), the rest are kept even where
        their value is zero, so the sparsity of the assembled matrices does not change between
        iterations. Default: every block dense.

        ``bounds``: the inequality rows that are bounds on one variable, ``a z_j + b >= 0`` with a
        constant (:meth:`probed` finds them): ``{"row": global row k m + r, "step": k, "entry": r's
        entry of s_k, "col": j, "coef": a}``, arrays of one length. Default: none."""
        self.N, self.nx, self.nu, self.m = N, nx, nu, m
        empty = dict(row=np.zeros(0, np.int64), step=np.zeros(0, np.int64), entry=np.zeros(0, np.int64),
                     col=np.zeros(0, np.int64), coef=np.zeros(0))
        self.bounds = {k: np.asarray(v) for k, v in (bounds or empty).items()}
        w = nx + nu
        ns = 2 * nx + nu
        self.n = N * w
        cols = np.empty((N, ns), dtype=np.int64)
        k = np.arange(N)[:, None]
        cols[:, :nx] = (k - 1) * w + nu + np.arange(nx)
        cols[0, :nx] = -1
        cols[:, nx:nx + nu] = k * w + np.arange(nu)
        cols[:, nx + nu:] = k * w + nu + np.arange(nx)
        self.cols = cols
        masks = masks or {}
        self.masks = {key: np.broadcast_to(np.asarray(masks[key], dtype=bool), (N, r, ns)).copy()
                      if key in masks else np.ones((N, r, ns), dtype=bool)
                      for key, r in (("eq", nx), ("inq", m), ("hess", ns))}
        self.eq = self._block_pattern(nx, N * nx, self.masks["eq"])
        self.inq = self._block_pattern(m, N * m, self.masks["inq"])
        self.hess = self._hess_pattern(self.masks["hess"])

    def _csc(self, rows, cols, shape, mask):
        keep = (cols >= 0) & mask.ravel()
        key = cols[keep] * shape[0] + rows[keep]
        uniq, slot = np.unique(key, return_inverse=True)
        r, c = uniq % shape[0], uniq // shape[0]
        indptr = np.searchsorted(c, np.arange(shape[1] + 1))
        return dict(keep=keep, slot=slot, indices=r.astype(np.int32), indptr=indptr.astype(np.int32),
                    nnz=len(uniq), shape=shape)

    def _block_pattern(self, m, n_rows, mask):
        N, ns = self.N, self.cols.shape[1]
        rows = (np.arange(N)[:, None, None] * m + np.arange(m)[None, :, None]) * np.ones((1, 1, ns), np.int64)
        cols = np.broadcast_to(self.cols[:, None, :], (N, m, ns))
        return self._csc(rows.ravel(), np.ascontiguousarray(cols).ravel(), (n_rows, self.n), mask)

    def _hess_pattern(self, mask):
        N, ns = self.cols.shape
        rows = np.broadcast_to(self.cols[:, :, None], (N, ns, ns)).ravel()
        cols = np.broadcast_to(self.cols[:, None, :], (N, ns, ns)).ravel()
        rows = np.where(cols < 0, -1, rows)
        cols = np.where(rows < 0, -1, cols)
        # symmetric, so H's upper triangle keeps the structure of the full matrix
        return self._csc(rows, cols, (self.n, self.n), mask | mask.transpose(0, 2, 1))

    @staticmethod
    def nonzeros(ev: "Evaluation") -> dict:
        """Where ``ev``'s derivative blocks are nonzero (or NaN) in any problem of its batch:
        ``{"eq": (N, nx, ns), "inq": (N, m, ns), "hess": (N, ns, ns)}`` bool, the masks' layout."""
        return {key: np.any(blocks != 0, axis=0)
                for key, blocks in (("eq", ev.jac_eq), ("inq", ev.jac_in), ("hess", ev.hess))}

    def covers(self, ev: "Evaluation") -> bool:
        """Whether every nonzero (or NaN) derivative entry of ``ev`` lies inside the masks, and every
        bound row's entry equals its coefficient."""
        return (all(not np.any(nz & ~self.masks[key]) for key, nz in self.nonzeros(ev).items())
                and bool(self._bound_holds(ev).all()))

    def _bound_holds(self, ev: "Evaluation") -> np.ndarray:
        bd = self.bounds
        return _same_coefficient(ev.jac_in[:, bd["step"], bd["row"] % self.m, bd["entry"]], bd["coef"])

    def grown(self, ev: "Evaluation") -> "SparsePattern":
        """A pattern whose masks also hold the nonzeros of ``ev`` (any problem of its batch), less the
        bounds whose rows now have a second entry or another coefficient."""
        masks = {key: self.masks[key] | nz for key, nz in self.nonzeros(ev).items()}
        bd = self.bounds
        keep = self._bound_holds(ev) & (masks["inq"][bd["step"], bd["row"] % self.m].sum(-1) == 1)
        return SparsePattern(self.N, self.nx, self.nu, self.m, masks, {k: v[keep] for k, v in bd.items()})

    def _find_bounds(self, ev: "Evaluation") -> dict:
        """The inequality rows whose only structural entry is one variable of z (not x_0), with the same
        nonzero derivative at every point of ``ev``: affine in that variable, so their linearisation is
        exact."""
        mask = self.masks["inq"]
        k, r = np.nonzero(mask.sum(-1) == 1)
        e = mask[k, r].argmax(-1)
        col = self.cols[k, e]
        vals = ev.jac_in[:, k, r, e]
        coef = vals[0] if len(vals) else np.zeros(0)
        ok = (col >= 0) & (coef != 0) & _same_coefficient(vals, coef)
        return dict(row=(k * self.m + r)[ok], step=k[ok], entry=e[ok], col=col[ok], coef=coef[ok])

    def step_box(self, c_in: np.ndarray, radius) -> tuple[np.ndarray, np.ndarray]:
        """The step's box: ``|p|_inf <= radius`` (a scalar or ``(n,)``) and the bound rows'
        ``a p_j >= -c`` at ``c_in (N m,)``, the rows' values at the current point -> ``lo, hi (n,)``."""
        lo = np.full(self.n, -1.0) * radius
        hi = np.full(self.n, 1.0) * radius
        bd = self.bounds
        if len(bd["row"]):
            lim = -c_in[bd["row"]] / bd["coef"]
            up = bd["coef"] < 0
            np.maximum.at(lo, bd["col"][~up], lim[~up])
            np.minimum.at(hi, bd["col"][up], lim[up])
            lo = np.minimum(lo, hi)  # round-off at an active pair of bounds must not empty the box
        return lo, hi

    @classmethod
    def probed(cls, nlp: TrajectoryNLP, N: int, x0: torch.Tensor, params: dict, probes: int = 4,
               seed: int = 0, find_bounds: bool = True) -> "SparsePattern":
        """The structural sparsity of ``nlp``'s blocks, read from its derivatives at ``probes`` random
        points per problem (``z``, ``x0`` standard normal; ``params`` as given, leading ``(B,)``). An
        entry that is zero at every probe is taken as structurally zero; CRISP checks every later
        evaluation against the masks and grows them when one is not (:meth:`grown`). ``find_bounds``: also
        record the rows that bound one variable (:attr:`bounds`)."""
        g = torch.Generator().manual_seed(int(seed))
        B = x0.shape[0]
        rep = {k: (v.repeat_interleave(probes, 0) if torch.is_tensor(v) and v.dim() >= 1 else v)
               for k, v in params.items()}
        n = N * (nlp.nx + nlp.nu)
        z = torch.randn(B * probes, n, generator=g, dtype=torch.float64)
        xs = torch.randn(B * probes, nlp.nx, generator=g, dtype=torch.float64)
        ev = evaluate(nlp, z, xs, rep, derivatives=True)
        if nlp.constant_hessian and not np.array_equal(ev.hess, np.broadcast_to(ev.hess[:1], ev.hess.shape)):
            raise ValueError(f"{type(nlp).__name__} sets constant_hessian, but its objective's Hessian differs "
                             f"between random points: it is not quadratic with constant weights")
        pat = cls(N, nlp.nx, nlp.nu, nlp.n_ineq, cls.nonzeros(ev))
        if find_bounds:
            pat.bounds = pat._find_bounds(ev)
        return pat

    @staticmethod
    def assemble_data(pat, blocks: np.ndarray) -> np.ndarray:
        """``blocks`` in the pattern's COO order (flattened) -> the CSC matrix's data (duplicates summed)."""
        return np.bincount(pat["slot"], weights=blocks.ravel()[pat["keep"]], minlength=pat["nnz"])

    @staticmethod
    def assemble(pat, blocks: np.ndarray) -> sp.csc_matrix:
        """``blocks`` in the pattern's COO order (flattened) -> CSC matrix (duplicates summed)."""
        return sp.csc_matrix((SparsePattern.assemble_data(pat, blocks), pat["indices"], pat["indptr"]),
                             shape=pat["shape"])
