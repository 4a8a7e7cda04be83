"""Gradients of converged CRISP plans: implicit differentiation of the NLP's KKT conditions.

At a converged plan z* the conditions F(z, y; theta) = [grad_z L; c_eq; c_A] = 0 hold, with
L = J + y_eq' c_eq + y_A' c_A over the equalities and the active inequality rows A (c_in <= the active
tolerance). Differentiating F = 0 gives dz/dtheta; a loss's gradient is its adjoint, -w' dF/dtheta with
K w = [dl/dz; 0] and K = [[H_L, A'], [A, 0]] the KKT matrix (H_L the Lagrangian's Hessian). The
complementarity rows make the active Jacobian rank-deficient at every solution (lambda >= 0 and
-lambda gap >= 0 are both active where lambda = 0), so the rows are normalised and replaced by an
orthonormal basis of their span (an eigen-decomposition of A'A); the multipliers are the
least-squares ones of grad J + A'y = 0. Everything is batched over the B problems with padded
matrices: the rows live in any problem (zero where inactive in another), the null space as wide as the
widest problem's (zero columns in the others). Reasoning:
``docs/design/gradients.md``.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from .nlp import TrajectoryNLP

D64 = torch.float64


@dataclass
class KKTFactor:
    """What the adjoint needs at B converged plans: the row basis (``V (B, n, n)``, ``keep (B, n)`` its
    directions in the active rows' span, ``inv_s2``), the Lagrangian's Hessian ``H`` and its
    pseudo-inverse on the null space (``Z (B, n, k)``: V's dropped directions, ``Q, inv_e`` the reduced
    Hessian's eigenvectors and inverted eigenvalues), the rows' scaling and the multipliers."""

    H: torch.Tensor
    Z: torch.Tensor
    Q: torch.Tensor
    inv_e: torch.Tensor
    V: torch.Tensor
    keep: torch.Tensor
    inv_s2: torch.Tensor
    rows: torch.Tensor          # (B, L, n) the normalised rows live in any problem (others zero)
    idx: torch.Tensor           # (L,) their indices in [c_eq; c_in]
    scale: torch.Tensor         # (B, me + mi) 1 / row norm (0 for inactive or zero rows)
    y: torch.Tensor             # (B, me + mi) multipliers of [c_eq; c_in] (0 off the active set)
    residual: torch.Tensor      # (B,) |grad J + A'y| / max(|grad J|, 1): how nearly z* is a KKT point
    grad: torch.Tensor          # (B, n) the cost's gradient
    values: torch.Tensor        # (B, me + mi) the rows' values at z (0 for rows left out)
    violation: torch.Tensor     # (B,) the largest violation of any row, active or not
    active: torch.Tensor        # (B, N m) the active inequality rows
    c_in: torch.Tensor          # (B, N m) the inequality rows' values


def _dense(blocks: torch.Tensor, cols: torch.Tensor, n: int, accumulate: bool) -> torch.Tensor:
    """Per-step blocks ``(B, N, r, ns)`` over s_k -> ``(B, N r, n)`` over z (x_0's columns dropped)."""
    B, N, r, ns = blocks.shape
    out = blocks.new_zeros(B, N * r, n)
    row = (torch.arange(N)[:, None, None] * r + torch.arange(r)[None, :, None]).expand(N, r, ns)
    col = cols[:, None, :].expand(N, r, ns)
    keep = col >= 0
    b = torch.arange(B)[:, None]
    out.index_put_((b, row[keep][None], col[keep][None]), blocks[:, keep], accumulate=accumulate)
    return out


def _columns(nlp: TrajectoryNLP, N: int) -> torch.Tensor:
    """``(N, ns)``: the z column of each entry of s_k (-1 for x_0)."""
    w, nx, nu = nlp.nx + nlp.nu, nlp.nx, nlp.nu
    k = torch.arange(N)[:, None]
    cols = torch.cat(((k - 1) * w + nu + torch.arange(nx), k * w + torch.arange(nu), k * w + nu + torch.arange(nx)), 1)
    cols[0, :nx] = -1
    return cols


def _functions(nlp: TrajectoryNLP, z: torch.Tensor, x0: torch.Tensor, params: dict):
    """Cost ``(B,)``, equalities ``(B, N nx)`` and inequalities ``(B, N m)`` at ``z`` as torch functions."""
    bparams = {k: (v[:, None] if torch.is_tensor(v) and v.dim() >= 1 else v) for k, v in params.items()}
    s = nlp.steps(z, x0)
    B, N = s.shape[:2]
    cost = nlp.stage_cost(s, bparams).sum(-1) + nlp.terminal_cost(s[:, -1, nlp.nx + nlp.nu:], params)
    return cost, nlp.defect(s, bparams).reshape(B, -1), nlp.inequalities(s, bparams).reshape(B, -1)


def factor(nlp: TrajectoryNLP, N: int, z: torch.Tensor, x0: torch.Tensor, params: dict, active_tol: float,
           rank_tol: float = 1e-10, row_tol: float = 1e-8, flat_tol: float = 1e-11,
           active: torch.Tensor | None = None) -> KKTFactor:
    """The KKT system at plans ``z (B, n)`` (float64, detached) with ``x0 (B, nx)`` and ``params``:
    inequality rows at most ``active_tol`` are active, those whose gradient is below ``row_tol`` of the
    largest row's are dropped; directions of the normalised rows' Gram matrix
    with eigenvalue below ``rank_tol`` (of its largest) are dropped; directions of the null space in which
    the reduced Hessian's eigenvalue is below ``flat_tol`` of its largest (a contact point without force:
    the plan is not unique there) get no step and no gradient (a pseudo-inverse);
    ``active (B, N m)`` bool: the active set, if it is to be held instead of read off the values."""
    from .nlp import _batched_jacobian

    B, n = z.shape
    cols = _columns(nlp, N)
    with torch.enable_grad():
        s = nlp.steps(z.detach(), x0.detach()).requires_grad_(True)
        bparams = {k: (v.detach()[:, None] if torch.is_tensor(v) and v.dim() >= 1 else v) for k, v in params.items()}
        ceq = nlp.defect(s, bparams)
        cin = nlp.inequalities(s, bparams)
        cost = nlp.stage_cost(s, bparams).sum(-1) + nlp.terminal_cost(
            s[:, -1, nlp.nx + nlp.nu:], {k: (v.detach() if torch.is_tensor(v) else v) for k, v in params.items()})
        jeq = _batched_jacobian(ceq, s)                                   # (B, N, nx, ns)
        jin = _batched_jacobian(cin, s)                                   # (B, N, m, ns)
        (gs,) = torch.autograd.grad(cost.sum(), s, retain_graph=True)
    g = _dense(gs.detach()[:, :, None], cols, n, accumulate=False).sum(1)  # (B, n)
    if active is None:
        active = cin.detach().reshape(B, -1) <= active_tol
    A = torch.cat((_dense(jeq.detach(), cols, n, False), _dense(jin.detach(), cols, n, False)), 1)
    held = torch.cat((A.new_ones(B, A.shape[1] - active.shape[1]), active.to(A.dtype)), 1)  # equalities, active rows
    norm = A.norm(dim=-1) * held
    # a row whose gradient vanishes to round-off (-lambda_i lambda_j with both forces zero) constrains
    # nothing to first order: left out, or its normalisation would give it a huge multiplier
    live = norm > row_tol * norm.amax(-1, keepdim=True)
    scale = torch.where(live, 1.0 / norm.clamp_min(1e-300), torch.zeros_like(norm))
    idx = live.any(0).nonzero()[:, 0]  # the rows live in any problem: the rest only add zeros
    c_all = torch.cat((ceq.detach().reshape(B, -1), cin.detach().reshape(B, -1)), 1)
    values = c_all * held * live
    violation = torch.cat((c_all[:, :ceq.shape[1] * ceq.shape[2]].abs(), (-cin.detach().reshape(B, -1)).clamp_min(0)),
                          1).amax(-1)
    rows = A[:, idx] * scale[:, idx, None]
    s2, V = torch.linalg.eigh(rows.transpose(1, 2) @ rows)             # (B, n), (B, n, n)
    keep = s2 > rank_tol * s2.amax(-1, keepdim=True)
    inv_s2 = torch.where(keep, 1.0 / s2.clamp_min(1e-300), torch.zeros_like(s2))
    # least-squares multipliers of the normalised rows, then of the rows themselves
    y_hat = -(rows @ (V @ (inv_s2[..., None] * (V.transpose(1, 2) @ g[..., None]))))[..., 0]  # (B, L)
    y = _full(y_hat, idx, norm) * scale
    residual = (g + (rows.transpose(1, 2) @ y_hat[..., None])[..., 0]).norm(dim=-1) / g.norm(dim=-1).clamp_min(1.0)
    # the Lagrangian's Hessian, step by step
    me = ceq.shape[1] * ceq.shape[2]
    y_eq = y[:, :me].reshape(ceq.shape)
    y_in = y[:, me:].reshape(cin.shape)
    with torch.enable_grad():
        lag = cost.sum() + (y_eq * ceq).sum() + (y_in * cin).sum()
        (gl,) = torch.autograd.grad(lag, s, create_graph=True)
        hess = _batched_jacobian(gl, s).detach()                           # (B, N, ns, ns)
    H = _hessian_dense(hess, cols, n)
    H = 0.5 * (H + H.transpose(1, 2))
    # eigh sorts ascending, so the dropped directions (the null space) are V's first columns: k of them
    k = max(1, int((~keep).sum(-1).amax()))
    Z = V[:, :, :k] * (~keep[:, :k])[:, None, :]                          # (B, n, k) the null space, padded
    e, Q = torch.linalg.eigh(Z.transpose(1, 2) @ H @ Z)
    big = e.abs() > flat_tol * e.abs().amax(-1, keepdim=True).clamp_min(1e-300)
    inv_e = torch.where(big, 1.0 / torch.where(big, e, torch.ones_like(e)), torch.zeros_like(e))
    return KKTFactor(H, Z, Q, inv_e, V, keep, inv_s2, rows, idx, scale, y, residual, g, values, violation, active,
                     cin.detach().reshape(B, -1))


def _full(compact: torch.Tensor, idx: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """``(B, L)`` values of the rows ``idx`` -> ``(B, me + mi)`` like ``like``, zero elsewhere."""
    return torch.zeros_like(like).index_copy(1, idx, compact)


def _hessian_dense(blocks: torch.Tensor, cols: torch.Tensor, n: int) -> torch.Tensor:
    """Per-step Hessian blocks ``(B, N, ns, ns)`` -> ``(B, n, n)`` over z (summed where steps share x_k)."""
    B, N, ns, _ = blocks.shape
    out = blocks.new_zeros(B, n, n)
    r = cols[:, :, None].expand(N, ns, ns)
    c = cols[:, None, :].expand(N, ns, ns)
    keep = (r >= 0) & (c >= 0)
    out.index_put_((torch.arange(B)[:, None], r[keep][None], c[keep][None]), blocks[:, keep], accumulate=True)
    return out


def _null_solve(f: KKTFactor, r: torch.Tensor) -> torch.Tensor:
    """``Z (Z'HZ)^+ Z' r`` for ``r (B, n)``: the step in the active rows' null space that balances ``r``."""
    w = (f.Q.transpose(1, 2) @ (f.Z.transpose(1, 2) @ r[..., None]))[..., 0] * f.inv_e
    return (f.Z @ (f.Q @ w[..., None]))[..., 0]


def adjoint(f: KKTFactor, dz: torch.Tensor):
    """The adjoint of a loss with ``dl/dz (B, n)``: ``(a (B, n), y_adj (B, me + mi))`` such that
    dl/dtheta = -(a' d grad_z L/dtheta + y_adj' d[c_eq; c_in]/dtheta). It solves
    H a + A'y_adj = dl/dz, A a = 0 in the null-space form: a = Z (Z'HZ)^+ Z' dl/dz."""
    a = _null_solve(f, dz)
    beta = (f.V.transpose(1, 2) @ (dz - (f.H @ a[..., None])[..., 0])[..., None])[..., 0] * f.keep
    y_adj = _full((f.rows @ (f.V @ (f.inv_s2 * beta)[..., None]))[..., 0], f.idx, f.scale) * f.scale
    return a, y_adj


def newton_step(f: KKTFactor) -> torch.Tensor:
    """The Newton step ``(B, n)`` on the KKT conditions with the active set held: the rows' least-squares
    correction in their span, then the cost's stationarity in the null space."""
    t = -(f.inv_s2 * (f.V.transpose(1, 2) @ (f.rows.transpose(1, 2) @ (f.values * f.scale)[:, f.idx, None]))[..., 0])
    dc = (f.V @ (t * f.keep)[..., None])[..., 0]
    return dc - _null_solve(f, f.grad + (f.H @ dc[..., None])[..., 0])


def polish(nlp: TrajectoryNLP, N: int, z: torch.Tensor, x0: torch.Tensor, params: dict, active_tol: float,
           tolerance: float, iterations: int = 6, rounds: int = 3, target: float = 1e-12):
    """Newton steps on the KKT conditions of converged plans ``z (B, n)`` with their active sets held, so
    that the plans are KKT points to round-off and their implicit gradients exact (CRISP's SQP stops
    short of that: ``docs/design/gradients.md``). Where the Newton point crosses an inactive row, that
    row joins the active set and Newton starts again from ``z``, up to ``rounds`` times. A problem keeps
    its polished plan where every row is then within ``tolerance`` and the larger of residual and
    violation fell (or is at round-off); else its plan as given. Returns ``(z, factor at z)``."""
    z0 = z.detach()
    f0 = factor(nlp, N, z0, x0, params, active_tol)
    active = f0.active
    best_z, best_f = z0, f0
    err0 = torch.maximum(f0.residual, f0.violation)
    done = torch.zeros(len(z0), dtype=torch.bool)
    for r in range(rounds):
        z, f = z0, (f0 if r == 0 else factor(nlp, N, z0, x0, params, active_tol, active=active))
        err = torch.maximum(f.residual, f.violation)
        failed = torch.zeros_like(done)
        for _ in range(iterations):
            going = ~done & ~failed & (err > target)
            if not bool(going.any()):
                break
            z = z + newton_step(f) * going[:, None]
            f = factor(nlp, N, z, x0, params, active_tol, active=active)
            err = torch.maximum(f.residual, f.violation)
            # stationarity growing tenfold: diverging (an indefinite reduced Hessian, say), given up
            failed = failed | (going & ~(f.residual < 10 * f0.residual.clamp_min(target)))
        err = torch.where(failed, torch.full_like(err, float("inf")), err)
        ok = ~done & ((err < err0) | (err <= target)) & (f.violation <= tolerance) & torch.isfinite(z).all(-1)
        if bool(ok.all()):
            return z, f
        if bool(ok.any()):
            best_z = torch.where(ok[:, None], z, best_z)
            done = done | ok
        # a converged Newton point beyond an inactive row: that row joins the active set
        crossed = (f.c_in < -tolerance) & ~active & (~done & (f.residual <= 1e-8))[:, None]
        if bool(done.all()) or not bool(crossed.any()):
            break
        active = active | crossed
    if bool(done.any()):
        best_f = factor(nlp, N, best_z, x0, params, active_tol, active=torch.where(done[:, None], active, f0.active))
    return best_z, best_f


def vjp(nlp: TrajectoryNLP, f: KKTFactor, z: torch.Tensor, x0: torch.Tensor, params: dict, dz: torch.Tensor,
        wrt: dict) -> dict:
    """dl/dtheta for the tensors ``wrt`` (name -> tensor among ``"x0"`` and ``params``' keys), given
    ``dl/dz (B, n)`` at the plans ``z``."""
    a, y_adj = adjoint(f, dz)
    leaves = {k: v.detach().requires_grad_(True) for k, v in wrt.items()}
    xx = leaves.get("x0", x0.detach())
    pp = {k: leaves.get(k, v.detach() if torch.is_tensor(v) else v) for k, v in params.items()}
    with torch.enable_grad():
        zz = z.detach().requires_grad_(True)
        cost, ceq, cin = _functions(nlp, zz, xx, pp)
        me = ceq.shape[1]
        lag = cost.sum() + (f.y[:, :me] * ceq).sum() + (f.y[:, me:] * cin).sum()
        (gz,) = torch.autograd.grad(lag, zz, create_graph=True)
        psi = (a * gz).sum() + (y_adj[:, :me] * ceq).sum() + (y_adj[:, me:] * cin).sum()
        names = list(leaves)
        grads = torch.autograd.grad(psi, [leaves[k] for k in names], allow_unused=True)
    return {k: (torch.zeros_like(leaves[k]) if g is None else -g) for k, g in zip(names, grads)}


class ImplicitPlan(torch.autograd.Function):
    """``z`` as a function of ``x0`` and the params' tensors, its backward the adjoint of the KKT
    conditions at the plans ``rows`` (the converged ones, factored in ``f``); the others get no gradient."""

    @staticmethod
    def forward(ctx, info, z, x0, *values):
        ctx.info = info
        ctx.save_for_backward(z, x0, *values)
        return z.clone()

    @staticmethod
    def backward(ctx, dz):
        nlp, f, names, fixed, rows = ctx.info
        z, x0, *values = ctx.saved_tensors
        need = ctx.needs_input_grad
        wrt = {"x0": x0[rows]} if need[2] else {}
        wrt.update({k: v[rows] for k, v, nd in zip(names, values, need[3:]) if nd})
        out = [None] * (1 + len(values))
        if wrt and len(rows):
            params = {**fixed, **{k: v[rows] for k, v in zip(names, values)}}
            grads = vjp(nlp, f, z[rows], x0[rows], params, dz[rows].to(D64), wrt)
            for j, (k, v) in enumerate([("x0", x0)] + list(zip(names, values))):
                if k in grads:
                    full = torch.zeros_like(v)
                    full[rows] = grads[k].to(v)
                    out[j] = full
        elif wrt:
            out = [torch.zeros_like(v) if nd else None for v, nd in zip([x0] + values, need[2:])]
        return (None, None, *out)
