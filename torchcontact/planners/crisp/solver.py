"""CRISP: trust-region sequential quadratic programming with an exact l1 merit (Li et al., RSS 2025).

For B problems at once. Each iteration linearises the constraints at z, solves the slack QP

    min_{p, v, w, t}  1/2 p'Hp + grad J'p + sum mu_eq (v + w) + sum mu_in t
    s.t.  A_eq p - v + w = -c_eq,  A_in p + t >= -c_in,  v, w, t >= 0,  |p|_inf <= Delta

with the config's QP solver (PIQP by default; Clarabel, OSQP, or ProxSuite's sparse backend with B QPs
in parallel), with H the objective's Hessian only, and accepts or rejects the step on the ratio of
actual to predicted decrease of the merit phi = J + sum mu_eq |c_eq| + sum mu_in max(0, -c_in), one
penalty per constraint. A rejected step first gets a second-order correction (the QP again with the
constraint values at z + p). When the trust region or the step gets small the problem has converged
if it is feasible; otherwise the penalties of the violated constraints grow tenfold, up to
``penalty_max``.

The QP matrices store only the structural nonzeros of the per-step blocks, read from the derivatives
at random points at the first solve (and grown if a later derivative falls outside them): most of a
dense block is zero, and the solvers' factorisations pay for every stored entry. The same probes find
the inequality rows that bound one variable (a z_j + b >= 0: force signs, contact ranges, force caps);
with ``exact_bounds`` they leave the slack QP and bound the step instead, ``a p_j >= -c``, inside the
trust region's box: their linearisation is exact, so they need no penalty.
"""
from __future__ import annotations

import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np
import proxsuite
import scipy.sparse as sp
import torch

from ..._checks import check_finite, check_positive
from .nlp import SparsePattern, TrajectoryNLP, evaluate

INF = 1e20
QP_SOLVERS = ("clarabel", "osqp", "proxsuite", "piqp")

CONVERGED = "converged"
INFEASIBLE = "penalty_maxed"        # penalties at their cap and constraints still violated
ITERATION_LIMIT = "iteration_limit"
QP_FAILURE = "qp_failure"
TIME_LIMIT = "time_limit"
RUNNING = "running"


@dataclass
class CRISPConfig:
    """The paper's constants by default (ANCHORS section 1); why the others are what they are:
    ``docs/design/crisp_solver.md``."""

    max_iterations: int = 1000          # SQP iterations
    trust_radius: float = 1.0           # Delta_0, in z's units (inf-norm)
    trust_radius_max: float = 10.0
    penalty: float = 10.0               # mu_0 of every row
    penalty_max: float = 1e6
    tolerance: float = 1e-6             # max constraint violation at convergence
    min_trust_radius: float = 1e-3      # converged (if feasible) below this radius
    min_relative_step: float = 1e-3     # ... or below this step, relative to max(1, |z|_inf)
    min_actual_reduction: float = 1e-9  # a step must lower the merit by this much to be accepted
    second_order_correction: bool = True  # a rejected step is tried again with the constraints at z + p
    penalty_update: str = "kind"        # "kind": raise every step's rows of a violated kind; "constraint": the row's
    qp_solver: str = "piqp"             # "piqp", "clarabel", "osqp" or "proxsuite"
    qp_eps_abs: float | None = None     # the QPs' tolerance; None: tolerance / 100 for PIQP, else 1e-6
    qp_max_iter: int = 4000             # OSQP's and ProxSuite's iteration cap per QP
    qp_refinement: bool = True          # Clarabel's iterative refinement of its KKT solves
    threads: int | None = None          # QPs solved in parallel (Clarabel, ProxSuite); None: all cores; 1: sequential
    sparsity_probes: int = 4            # random points that read the blocks' structural zeros (0: dense blocks)
    exact_bounds: bool = True           # rows bounding one variable bound the step instead (needs probes)
    near_feasible_rescue: bool = True   # capped penalties, violation < 1e3 tolerances: go on with tighter QPs
    rescue_proximal: float = 1.0        # eps of the rescue QPs' (eps / 2) |p|^2 (0: off)
    time_limit: float | None = None     # s, for the whole batch

    def __post_init__(self):
        if self.threads is not None and self.threads < 1:
            raise ValueError(f"threads must be None or >= 1, got {self.threads}")
        if self.sparsity_probes < 0:
            raise ValueError(f"sparsity_probes must be >= 0, got {self.sparsity_probes}")
        for k in ("trust_radius", "trust_radius_max", "penalty", "penalty_max", "tolerance", "min_trust_radius",
                  "min_relative_step"):
            check_positive(k, getattr(self, k))
        if self.qp_eps_abs is not None:
            check_positive("qp_eps_abs", self.qp_eps_abs)
        if not self.rescue_proximal >= 0:
            raise ValueError(f"rescue_proximal must be >= 0, got {self.rescue_proximal!r}")
        if self.penalty_update not in ("kind", "constraint"):
            raise ValueError(f"penalty_update must be 'kind' or 'constraint', got {self.penalty_update!r}")
        if self.qp_solver not in QP_SOLVERS:
            raise ValueError(f"qp_solver must be one of {QP_SOLVERS}, got {self.qp_solver!r}")
        if self.qp_eps_abs is None:
            self.qp_eps_abs = 1e-2 * self.tolerance if self.qp_solver == "piqp" else 1e-6
        if self.max_iterations < 1:
            raise ValueError(f"max_iterations must be >= 1, got {self.max_iterations}")


@dataclass
class CRISPResult:
    """``z (B, n)``, ``states (B, N + 1, nx)``, ``controls (B, N, nu)`` and per problem: status,
    iterations, merit history, max violation, solve time (s), and why QPs failed if they did."""

    z: torch.Tensor
    states: torch.Tensor
    controls: torch.Tensor
    status: list[str]
    iterations: list[int]
    merit_history: list[list[float]]
    max_violation: list[float]
    cost: list[float]
    time: list[float]
    qp_failures: list[list[str]] = field(default_factory=list)
    penalties: tuple | None = None  # final (mu_eq (B, N nx), mu_in (B, N m)), to warm-start a re-solve
    # the QP tolerance each problem ended with: the config's, or a hundredth of ``tolerance`` where the
    # solve stalled near-feasible at the penalty cap and went on with tighter QPs
    qp_tolerance: list[float] = field(default_factory=list)
    # with ``solve(differentiable=True)``: whether each plan carries its implicit gradient (converged
    # ones only; the others are detached), and how nearly it is a KKT point, |grad L| / max(|grad J|, 1)
    differentiable: list[bool] = field(default_factory=list)
    kkt_residual: list[float] = field(default_factory=list)

    @property
    def success(self) -> list[bool]:
        return [s == CONVERGED for s in self.status]

    def take(self, rows) -> "CRISPResult":
        """The result of problems ``rows`` (a sequence of indices), in that order."""
        rows = [int(r) for r in rows]
        lists = {k: [getattr(self, k)[r] for r in rows] if len(getattr(self, k)) else []
                 for k in ("status", "iterations", "merit_history", "max_violation", "cost", "time", "qp_failures",
                           "qp_tolerance", "differentiable", "kkt_residual")}
        pen = None if self.penalties is None else tuple(np.asarray(p)[rows] for p in self.penalties)
        return CRISPResult(self.z[rows], self.states[rows], self.controls[rows], penalties=pen, **lists)


def _violation(c_eq: np.ndarray, c_in: np.ndarray) -> np.ndarray:
    """Largest violation per problem, ``(B,)``."""
    v = np.zeros(c_eq.shape[0])
    if c_eq.shape[1]:
        v = np.maximum(v, np.abs(c_eq).max(1))
    if c_in.shape[1]:
        v = np.maximum(v, np.maximum(0.0, -c_in).max(1))
    return v


def _merit(cost, c_eq, c_in, mu_eq, mu_in):
    return cost + (mu_eq * np.abs(c_eq)).sum(-1) + (mu_in * np.maximum(0.0, -c_in)).sum(-1)


@dataclass
class _SolveState:
    """One batched solve between iterations: per problem the iterate, its values and derivatives
    (``cur``: cost, c_eq, c_in, grad, jac_eq, jac_in, hess), penalties, trust radius, rescue flag,
    status, iterations, merit history, QP failures and the kept QP solvers."""

    x0: torch.Tensor
    params: dict
    z: torch.Tensor
    cur: dict
    mu_eq: np.ndarray
    mu_in: np.ndarray
    delta: np.ndarray
    rescue: np.ndarray
    hess: np.ndarray | None
    t_start: float
    status: list
    iters: list
    t_done: list
    hist: list
    failures: list
    qps: list

    def sub(self, rows) -> dict:
        """The params of problems ``rows``."""
        return {k: (v[rows] if torch.is_tensor(v) else v) for k, v in self.params.items()}

    def finish(self, i: int, status: str) -> None:
        self.status[i], self.t_done[i] = status, time.perf_counter() - self.t_start


class CRISP:
    """Solve a :class:`TrajectoryNLP` for B problems (``x0 (B, nx)``, ``params`` with leading B)."""

    def __init__(self, nlp: TrajectoryNLP, horizon: int, config: CRISPConfig | None = None):
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        self.nlp, self.N = nlp, int(horizon)
        self.cfg = config or CRISPConfig()
        # dense blocks until the first solve probes the structure (it needs that solve's params)
        self.pattern = SparsePattern(self.N, nlp.nx, nlp.nu, nlp.n_ineq)
        self._probed = self.cfg.sparsity_probes == 0
        self._grew = False
        self._eps = None  # each problem's QP tolerance during a solve (see solve's stopping rules)
        n, me, mi = self.pattern.n, self.N * nlp.nx, self.N * nlp.n_ineq
        self.dims = (n, me, mi)

    # --- QP -------------------------------------------------------------------------------------
    def _layout(self):
        """The slack QP's matrices for the current sparsity pattern, with each stored entry's source
        (built once per pattern by assembling labels instead of values): every iteration then fills
        the same structures by one gather instead of rebuilding them with scipy."""
        pat = self.pattern
        if getattr(self, "_lay", None) is not None and self._lay["pattern"] is pat:
            return self._lay
        n, me, mi = self.dims
        rows = np.setdiff1d(np.arange(mi), pat.bounds["row"])  # the inequality rows the QP keeps
        mq = len(rows)
        ny = n + 2 * me + mq
        nh, ne, ni = pat.hess["nnz"], pat.eq["nnz"], pat.inq["nnz"]
        minus, plus = nh + ne + ni, nh + ne + ni + 1   # labels of the constants -1 and +1

        def lab(pt, start):  # the pattern's matrix with entry j labelled start + j + 1 (never 0)
            return sp.csc_matrix((np.arange(start + 1, start + pt["nnz"] + 1, dtype=np.float64), pt["indices"],
                                  pt["indptr"]), shape=pt["shape"])

        def eye(m, label):
            return sp.identity(m, format="csc") * float(label + 1)

        H, Aeq, Ain = lab(pat.hess, 0), lab(pat.eq, nh), lab(pat.inq, nh + ne)
        Hq = sp.block_diag((sp.triu(H), sp.csc_matrix((ny - n, ny - n))), format="csc")
        A = sp.hstack((Aeq, eye(me, minus), eye(me, plus), sp.csc_matrix((me, mq))), format="csc")
        G = sp.hstack((Ain[rows], sp.csc_matrix((mq, 2 * me)), eye(mq, plus)), format="csc")
        C = sp.vstack((G, eye(ny, plus)), format="csc")
        # Clarabel's rows [A; -C; C over the trust region] (every lower side is finite, only the trust
        # region's upper sides are): entries labelled by their position in [A.data, C.data], with signs
        na = A.nnz
        Al = sp.csc_matrix((np.arange(1, na + 1, dtype=np.float64), A.indices, A.indptr), shape=A.shape)
        Cl = sp.csc_matrix((np.arange(na + 1, na + C.nnz + 1, dtype=np.float64), C.indices, C.indptr), shape=C.shape)
        top = slice(mq, mq + n)
        Ml = sp.vstack((Al, Cl, Cl[top]), format="csc")
        one = lambda M, v: sp.csc_matrix((np.full(M.nnz, v), M.indices, M.indptr), shape=M.shape)  # noqa: E731
        sign = sp.vstack((one(A, 1.0), one(C, -1.0), one(C, 1.0)[top]), format="csc")
        assert np.array_equal(sign.indices, Ml.indices) and np.array_equal(sign.indptr, Ml.indptr)
        fhi = np.zeros(C.shape[0], dtype=bool)
        fhi[top] = True
        # ProxSuite's rows of [A; C] sorted by time step (stable: a step's rows keep their kinds' order):
        # its KKT keeps the row order it is given, so a step's rows together keep the fill banded
        step = lambda m: np.repeat(np.arange(self.N), m // self.N)  # noqa: E731  (every block is step-major)
        k_in = rows // (mi // self.N) if mi else rows
        order = np.argsort(np.concatenate((step(me), k_in, step(n), step(me), step(me), k_in)), kind="stable")
        self._lay = dict(pattern=pat, rows=rows, stage_order=order, mats={k: (M, M.data.astype(np.int64) - 1) for k, M in
                                            dict(H=H, Aeq=Aeq, Ain=Ain, Hq=Hq, A=A, G=G, C=C).items()},
                         clarabel=(Ml, Ml.data.astype(np.int64) - 1, sign.data, fhi, A.nnz, C.nnz))
        return self._lay

    def _qp_matrices(self, hess, jac_eq, jac_in):
        """One problem's per-step blocks -> H, A_eq, A_in over z and the slack QP's H (upper triangle),
        A, C and G (C's rows of the linearised inequalities)."""
        pat, lay = self.pattern, self._layout()
        vals = np.concatenate((SparsePattern.assemble_data(pat.hess, hess), SparsePattern.assemble_data(pat.eq, jac_eq),
                               SparsePattern.assemble_data(pat.inq, jac_in), (-1.0, 1.0)))
        out = {}
        for k, (M, src) in lay["mats"].items():
            m = sp.csc_matrix(M.shape)
            m.data, m.indices, m.indptr = vals[src], M.indices, M.indptr
            out[k] = m
        return out["H"], out["Aeq"], out["Ain"], out["Hq"], out["A"], out["C"], out["G"]

    def _proximal(self, Hq, eps: float):
        """The QP's Hessian (upper triangle) plus ``eps`` on the step's diagonal (not the slacks'), with
        Hq's stored zeros kept (a sum of sparse matrices would drop them): the same structure at every
        call, as PIQP's in-place updates need."""
        n = self.dims[0]
        c = Hq.tocoo()
        idx = np.arange(n)
        out = sp.coo_matrix((np.concatenate((c.data, np.full(n, eps))),
                             (np.concatenate((c.row, idx)), np.concatenate((c.col, idx)))), shape=Hq.shape).tocsc()
        out.sort_indices()
        return out

    def probe(self, x0: torch.Tensor, params: dict):
        """Read the blocks' structural sparsity (and, with ``exact_bounds``, the bound rows) from the
        derivatives at random points: ``x0 (B, nx)`` and ``params`` as for :meth:`solve`."""
        self.pattern = SparsePattern.probed(self.nlp, self.N, x0, params, self.cfg.sparsity_probes,
                                            find_bounds=self.cfg.exact_bounds)
        self._probed = True

    def _qp_vectors(self, grad, c_eq, c_in, mu_eq, mu_in, radius):
        """One problem's slack-QP vectors at the current point: ``g, b`` and the sides ``lo, hi`` of
        ``C = [G; I]`` (the kept inequality rows, then the step's box and the slacks' signs)."""
        n, me, _ = self.dims
        rows = self._layout()["rows"]
        mq = len(rows)
        lo_p, hi_p = self.pattern.step_box(c_in, radius)
        g = np.concatenate((grad, mu_eq, mu_eq, mu_in[rows]))
        lo = np.concatenate((-c_in[rows], lo_p, np.zeros(2 * me + mq)))
        hi = np.concatenate((np.full(mq, INF), hi_p, np.full(2 * me + mq, INF)))
        return g, -c_eq, lo, hi

    # --- main loop ------------------------------------------------------------------------------
    def solve(self, x0: torch.Tensor, params: dict | None = None, z0: torch.Tensor | None = None,
              progress: bool = False, penalties=None, max_iterations: int | None = None,
              differentiable: bool = False) -> CRISPResult:
        """``x0: (B, nx)``; ``z0: (B, n)`` initial guess (default all zeros, as in the paper);
        ``penalties``: ``(mu_eq (B, N nx), mu_in (B, N m))`` to start from (a previous result's
        ``penalties`` when re-solving a similar problem), default ``penalty`` everywhere;
        ``max_iterations``: this solve's iteration limit instead of the config's.

        ``differentiable``: the result's ``z``, ``states`` and ``controls`` are differentiable functions
        of ``x0`` and the tensors in ``params`` (goal, rho, f_max, obstacle poses) by implicit
        differentiation of the KKT conditions at each converged plan (``sensitivity``), after Newton
        steps on those conditions with the plan's active set held polish it into a KKT point to
        round-off (``result.kkt_residual``); plans that did not converge are detached (zero gradient,
        ``result.differentiable`` False, with a warning)."""
        from tqdm import tqdm

        max_it = self.cfg.max_iterations if max_iterations is None else int(max_iterations)
        if max_it < 1:
            raise ValueError(f"max_iterations must be >= 1, got {max_iterations}")
        params_in = dict(params or {})
        x0_c, params_c, z = self._checked(x0, params_in, z0)
        st = self._start(x0_c, params_c, z, penalties)
        bar = tqdm(total=max_it, desc="crisp", disable=not progress)
        for _ in range(max_it):
            act = [i for i in range(len(st.status)) if st.status[i] == RUNNING]
            if not act or self._out_of_time(st, act):
                break
            bar.update(1)
            if self._grew:  # the matrices' structure changed: the solvers kept for updates start anew
                st.qps, self._grew = [None] * len(st.status), False
            mats, steps, ok = self._step_qps(st, act)
            preds = self._predicted_decrease(st, act, mats, steps, ok)
            self._try_steps(st, act, mats, steps, ok, preds)
            self._stop_or_raise_penalties(st, act, steps, ok, max_it)
        bar.close()
        res = self._result(st)
        if differentiable:
            self._attach(res, x0, params_in, x0_c, params_c)
        return res

    # --- the steps of a solve -------------------------------------------------------------------
    def _checked(self, x0, params: dict, z0):
        """The inputs as detached float64 tensors, checked: ``x0 (B, nx)``, params with leading B, ``z0 (B, n)``."""
        nlp, n = self.nlp, self.dims[0]
        x0 = torch.as_tensor(x0, dtype=torch.float64).detach()
        if x0.dim() != 2 or x0.shape[1] != nlp.nx:
            raise ValueError(f"x0 must have shape (B, {nlp.nx}), got {tuple(x0.shape)}")
        check_finite("x0", x0)
        B = x0.shape[0]
        if B == 0:
            raise ValueError(f"x0 must hold at least one problem, got shape (0, {nlp.nx})")
        for k in nlp.required_params:
            if k not in params:
                raise ValueError(f"params must hold {k!r} with leading dim {B} ({type(nlp).__name__} needs "
                                 f"{', '.join(nlp.required_params)})")
        params = {k: (torch.as_tensor(v, dtype=torch.float64).detach() if not isinstance(v, (str, type(None))) else v)
                  for k, v in params.items()}
        for k, v in params.items():
            if torch.is_tensor(v):
                check_finite(f"params[{k!r}]", v)
                if v.dim() == 0 or v.shape[0] != B:
                    raise ValueError(f"params[{k!r}] must have a leading batch dimension {B}, got {tuple(v.shape)}")
        z = torch.zeros(B, n, dtype=torch.float64) if z0 is None else torch.as_tensor(z0, dtype=torch.float64).clone()
        if z.shape != (B, n):
            raise ValueError(f"z0 must have shape ({B}, {n}), got {tuple(z.shape)}")
        check_finite("z0", z)
        return x0, params, z

    def _start(self, x0, params, z, penalties) -> "_SolveState":
        """The state before the first iteration: penalties, trust radii, the guess projected onto the
        bound rows and evaluated with its derivatives."""
        cfg, nlp = self.cfg, self.nlp
        _, me, mi = self.dims
        B = x0.shape[0]
        self._eps = np.full(B, cfg.qp_eps_abs)  # per problem: tightened where the QPs' accuracy stalls it
        mu_eq = np.full((B, me), cfg.penalty)
        mu_in = np.full((B, mi), cfg.penalty)
        if penalties is not None:
            pe, pi = (np.asarray(x, dtype=np.float64) for x in penalties)
            if pe.shape != (B, me) or pi.shape != (B, mi) or not (np.isfinite(pe).all() and np.isfinite(pi).all()):
                raise ValueError(f"penalties must be finite arrays of shapes ({B}, {me}) and ({B}, {mi}), "
                                 f"got {pe.shape} and {pi.shape}")
            mu_eq = np.clip(pe, cfg.penalty, cfg.penalty_max)
            mu_in = np.clip(pi, cfg.penalty, cfg.penalty_max)
        if not self._probed:
            self.probe(x0, params)
        ev = self._covered(evaluate(nlp, z, x0, params, derivatives=True))
        if cfg.exact_bounds and len(self.pattern.bounds["row"]):
            # the guess projected onto the bound rows (the QPs keep them exactly from then on)
            shift = np.stack([np.clip(0.0, *self.pattern.step_box(ev.c_in[i], np.inf)) for i in range(B)])
            if np.any(shift != 0):
                z = z + torch.from_numpy(shift)
                ev = self._covered(evaluate(nlp, z, x0, params, derivatives=True))
        cur = dict(cost=ev.cost.copy(), c_eq=ev.c_eq.copy(), c_in=ev.c_in.copy(), grad=ev.grad.copy(),
                   jac_eq=ev.jac_eq.copy(), jac_in=ev.jac_in.copy(), hess=ev.hess.copy())
        return _SolveState(x0=x0, params=params, z=z, cur=cur, mu_eq=mu_eq, mu_in=mu_in,
                           delta=np.full(B, cfg.trust_radius), rescue=np.zeros(B, dtype=bool),
                           hess=ev.hess[0].copy() if nlp.constant_hessian else None, t_start=time.perf_counter(),
                           status=[RUNNING] * B, iters=[0] * B, t_done=[0.0] * B, hist=[[] for _ in range(B)],
                           failures=[[] for _ in range(B)], qps=[None] * B)

    def _out_of_time(self, st: "_SolveState", act) -> bool:
        if self.cfg.time_limit is None or time.perf_counter() - st.t_start <= self.cfg.time_limit:
            return False
        for i in act:
            st.finish(i, TIME_LIMIT)
        return True

    def _step_qps(self, st: "_SolveState", act):
        """Build and solve the slack QPs of the active problems: ``(mats, steps, ok)`` by problem."""
        cfg, cur = self.cfg, st.cur
        mats, steps, ok = {}, {}, {}
        for i in act:
            H, Aeq, Ain, Hq, A, C, G = self._qp_matrices(cur["hess"][i], cur["jac_eq"][i], cur["jac_in"][i])
            if st.rescue[i] and cfg.rescue_proximal > 0:
                Hq = self._proximal(Hq, cfg.rescue_proximal)
            g, b, lo, hi = self._qp_vectors(cur["grad"][i], cur["c_eq"][i], cur["c_in"][i], st.mu_eq[i], st.mu_in[i],
                                            st.delta[i])
            mats[i] = (H, Aeq, Ain, Hq, g, A, b, C, lo, hi, G)
        self._solve_qps(st.qps, mats, act, steps, ok, st.failures)
        return mats, steps, ok

    def _predicted_decrease(self, st: "_SolveState", act, mats, steps, ok) -> dict:
        """The merit model's predicted decrease of each solved step, before any trial point. A step that
        predicts none is rejected whatever the merit does there, so its trial point and second-order
        correction (a second QP) are skipped: the same iterates as the paper's loop, fewer QPs.
        Returns ``{i: (phi0, predicted)}``; counts the iteration and shrinks failed or useless steps' radii."""
        cur, out = st.cur, {}
        for i in act:
            st.iters[i] += 1
            if not ok[i]:
                st.delta[i] /= 4
                continue
            p = steps[i]
            H, Aeq, Ain = mats[i][:3]
            phi0 = _merit(cur["cost"][i], cur["c_eq"][i], cur["c_in"][i], st.mu_eq[i], st.mu_in[i])
            model = (cur["cost"][i] + cur["grad"][i] @ p + 0.5 * p @ (H @ p)
                     + st.mu_eq[i] @ np.abs(cur["c_eq"][i] + Aeq @ p)
                     + st.mu_in[i] @ np.maximum(0.0, -(cur["c_in"][i] + Ain @ p)))
            out[i] = (phi0, phi0 - model)
            if out[i][1] <= 0:
                st.delta[i] /= 4
                st.hist[i].append(float(phi0))
        return out

    def _try_steps(self, st: "_SolveState", act, mats, steps, ok, preds) -> None:
        """Evaluate the trial points of the steps that predict a decrease (with a second-order correction
        where the merit rose), accept or reject each on the ratio of actual to predicted decrease, and
        adapt the trust radii."""
        cfg, nlp = self.cfg, self.nlp
        good = [i for i in act if ok[i] and preds[i][1] > 0]
        if not good:
            return
        P = torch.from_numpy(np.stack([steps[i] for i in good]))
        zt = st.z[good] + P
        evt = evaluate(nlp, zt, st.x0[good], st.sub(good), derivatives="deferred", hessian=st.hess)
        for j, i in enumerate(good):
            p, (phi0, pred) = steps[i], preds[i]
            phit = _merit(evt.cost[j], evt.c_eq[j], evt.c_in[j], st.mu_eq[i], st.mu_in[i])
            ared = phi0 - phit
            take = (zt[j], evt, j)
            if ared < 0 and cfg.second_order_correction:
                soc = self._second_order_correction(st.qps, i, mats[i], p, evt.c_eq[j], evt.c_in[j], st.failures)
                if soc is not None:
                    zs = st.z[i:i + 1] + torch.from_numpy(soc)[None]
                    evs = evaluate(nlp, zs, st.x0[i:i + 1], st.sub([i]), derivatives="deferred", hessian=st.hess)
                    phis = _merit(evs.cost[0], evs.c_eq[0], evs.c_in[0], st.mu_eq[i], st.mu_in[i])
                    if phis < phit:
                        ared, p, take = phi0 - phis, soc, (zs[0], evs, 0)
            rho = ared / pred
            accept = True
            if rho < 0 or ared < cfg.min_actual_reduction:
                st.delta[i] /= 4
                accept = False
            elif rho < 0.25:
                st.delta[i] /= 4
            elif rho > 0.75 and np.abs(p).max() > 0.95 * st.delta[i]:
                st.delta[i] = min(2 * st.delta[i], cfg.trust_radius_max)
            if accept:
                zi, e, k = take
                e = self._covered(e.derived())
                st.z[i] = zi
                for key in st.cur:
                    st.cur[key][i] = getattr(e, key)[k]
            st.hist[i].append(float(_merit(st.cur["cost"][i], st.cur["c_eq"][i], st.cur["c_in"][i], st.mu_eq[i],
                                           st.mu_in[i])))
            steps[i] = p

    def _stop_or_raise_penalties(self, st: "_SolveState", act, steps, ok, max_it: int) -> None:
        """The stopping rules: a small trust region or step ends a feasible problem as converged; an
        infeasible one gets the penalties of its violated constraints raised tenfold (to ``penalty_max``),
        or the near-feasible rescue, or ends penalty_maxed; the iteration limit ends the rest."""
        cfg, cur = self.cfg, st.cur
        for i in act:
            small = st.delta[i] < cfg.min_trust_radius
            if ok[i]:
                tiny = np.abs(steps[i]).max() < cfg.min_relative_step * max(1.0, float(st.z[i].abs().max()))
                if tiny and st.rescue[i]:  # a tiny step is what fixes a tiny violation: stop only once feasible
                    tiny = _violation(cur["c_eq"][i:i + 1], cur["c_in"][i:i + 1])[0] < cfg.tolerance
                small = small or tiny
            if not small:
                if st.iters[i] >= max_it:
                    st.finish(i, ITERATION_LIMIT)
                continue
            viol = _violation(cur["c_eq"][i:i + 1], cur["c_in"][i:i + 1])[0]
            if viol < cfg.tolerance:
                st.finish(i, CONVERGED)
                continue
            if not ok[i] and len(st.failures[i]) >= 10:
                st.finish(i, QP_FAILURE)
                continue
            # the paper raises the penalties of constraints violated by more than 10 tol; when the
            # worst violation is between tol and 10 tol, those above tol are raised instead
            thr = 10 * cfg.tolerance if viol > 10 * cfg.tolerance else cfg.tolerance
            bad_eq = np.abs(cur["c_eq"][i]) > thr
            bad_in = -cur["c_in"][i] > thr
            if cfg.penalty_update == "kind":
                bad_eq = np.tile(bad_eq.reshape(self.N, -1).any(0), self.N)
                bad_in = np.tile(bad_in.reshape(self.N, -1).any(0), self.N)
            room = np.any(st.mu_eq[i][bad_eq] < cfg.penalty_max) or np.any(st.mu_in[i][bad_in] < cfg.penalty_max)
            if not room:
                if cfg.near_feasible_rescue and not st.rescue[i] and viol < 1e3 * cfg.tolerance:
                    # penalties at their cap, the violation just above tolerance: go on with QPs solved to a
                    # hundredth of the tolerance, stopping on a tiny step only once feasible
                    st.rescue[i] = True
                    self._eps[i] = min(self._eps[i], 1e-2 * cfg.tolerance)
                    st.delta[i] = cfg.trust_radius
                    continue
                st.finish(i, INFEASIBLE)
                continue
            st.mu_eq[i][bad_eq] = np.minimum(st.mu_eq[i][bad_eq] * 10, cfg.penalty_max)
            st.mu_in[i][bad_in] = np.minimum(st.mu_in[i][bad_in] * 10, cfg.penalty_max)
            st.delta[i] = cfg.trust_radius

    def _result(self, st: "_SolveState") -> CRISPResult:
        for i in range(len(st.status)):
            if st.status[i] == RUNNING:
                st.finish(i, ITERATION_LIMIT)
        states, controls = self.nlp.unpack(st.z, st.x0)
        cur = st.cur
        return CRISPResult(z=st.z, states=states, controls=controls, status=st.status, iterations=st.iters,
                           merit_history=st.hist, max_violation=_violation(cur["c_eq"], cur["c_in"]).tolist(),
                           cost=cur["cost"].tolist(), time=st.t_done, qp_failures=st.failures,
                           penalties=(st.mu_eq, st.mu_in), qp_tolerance=self._eps.tolist())

    def _attach(self, res: CRISPResult, x0_in, params_in: dict, x0: torch.Tensor, params: dict):
        """Make ``res``'s plans functions of ``x0_in`` and ``params_in``'s tensors (see :meth:`solve`)."""
        import warnings

        from .sensitivity import ImplicitPlan, polish

        rows = torch.tensor([i for i, s in enumerate(res.status) if s == CONVERGED], dtype=torch.long)
        names = [k for k, v in params_in.items() if torch.is_tensor(v)]
        fixed = {k: v for k, v in params.items() if k not in names}
        values = [torch.as_tensor(params_in[k], dtype=torch.float64) for k in names]
        x0g = torch.as_tensor(x0_in, dtype=torch.float64)
        residual = [float("nan")] * len(res.status)
        f, z = None, res.z.detach().clone()
        if len(rows):
            sub = {k: (v[rows] if torch.is_tensor(v) else v) for k, v in params.items()}
            # rows within ten tolerances of their bound count as active
            z[rows], f = polish(self.nlp, self.N, z[rows], x0[rows], sub, 10 * self.cfg.tolerance, self.cfg.tolerance)
            ev = evaluate(self.nlp, z[rows], x0[rows], sub, derivatives=False)
            viol = _violation(ev.c_eq, ev.c_in)
            for j, i in enumerate(rows.tolist()):
                residual[i] = float(f.residual[j])
                res.cost[i], res.max_violation[i] = float(ev.cost[j]), float(viol[j])
        z = ImplicitPlan.apply((self.nlp, f, names, fixed, rows), z, x0g, *values)
        res.z = z
        res.states, res.controls = self.nlp.unpack(z, x0g)
        res.differentiable = [s == CONVERGED for s in res.status]
        res.kkt_residual = residual
        lost = [i for i, s in enumerate(res.status) if s != CONVERGED]
        if lost:
            warnings.warn(f"CRISP: problems {lost} did not converge ({', '.join(res.status[i] for i in lost)}): "
                          f"their plans are detached (zero gradient)", stacklevel=3)
        rough = [i for i in rows.tolist() if not residual[i] <= 1e-6]
        if rough:
            warnings.warn(f"CRISP: the converged plans {rough} did not polish into KKT points (stationarity residual "
                          f"{', '.join(f'{residual[i]:.1e}' for i in rough)}): their gradients are approximate",
                          stacklevel=3)

    def _covered(self, ev):
        """``ev``, after growing the sparsity pattern if one of its derivatives lies outside it (the
        QP solvers then set up anew: the number of stored entries changed)."""
        if not self.pattern.covers(ev):
            self.pattern = self.pattern.grown(ev)
            self._grew = True
        return ev

    def _solve_qps(self, qps, mats, act, steps, ok, failures):
        n = self.dims[0]
        if self.cfg.qp_solver == "clarabel":
            workers = min(len(act), self.cfg.threads or os.cpu_count() or 1)
            if workers > 1:
                with ThreadPoolExecutor(workers) as pool:
                    results = dict(zip(act, pool.map(lambda i: self._clarabel(*mats[i][3:10], eps=self._qp_eps(i)), act)))
            else:
                results = {i: self._clarabel(*mats[i][3:10], eps=self._qp_eps(i)) for i in act}
        elif self.cfg.qp_solver == "piqp":
            results = {i: self._piqp(qps, i, *mats[i][3:]) for i in act}  # PIQP also takes G, the last entry
            for i in act:  # PIQP stalls now and then on the high-penalty QPs: Clarabel takes those
                if results[i][0] is None:
                    x, msg = self._clarabel(*mats[i][3:10], eps=self._qp_eps(i))
                    results[i] = (x, "") if x is not None else (None, results[i][1] + "; then " + msg)
        elif self.cfg.qp_solver == "osqp":
            results = {i: self._osqp(qps, i, *mats[i][3:10]) for i in act}
        else:
            results = self._proxsuite(qps, mats, act)
        for i in act:
            x, msg = results[i]
            if x is not None:
                # not clipped into the step's box: at penalties of 1e6 a clip of the QP's 1e-7 round-off
                # moves the model's merit by 0.1, enough to reject the step (Clarabel's push T from zeros
                # then ended penalty_maxed more often); a bound row left off by round-off is back inside
                # after the next step, whose box starts at -c / a
                steps[i], ok[i] = x[:n].copy(), True
            else:
                ok[i] = False
                failures[i].append(msg)

    def _clarabel(self, Hq, g, A, b, C, lo, hi, eps=None):
        """Clarabel on A x = b, lo <= C x <= hi (finite sides only), upper triangle of H, to tolerance ``eps``
        (default the config's)."""
        import clarabel

        flo, fhi = lo > -INF / 2, hi < INF / 2
        Ml, src, sign, lay_fhi, na, nc = self._layout()["clarabel"]
        if flo.all() and np.array_equal(fhi, lay_fhi) and A.nnz == na and C.nnz == nc:
            # the layout's rows: filled from A's and C's data, no scipy stacking
            M = sp.csc_matrix(Ml.shape)
            M.data, M.indices, M.indptr = np.concatenate((A.data, C.data))[src] * sign, Ml.indices, Ml.indptr
        else:
            M = sp.vstack((A, -C[flo], C[fhi]), format="csc")
        rhs = np.concatenate((b, -lo[flo], hi[fhi]))
        cones = [clarabel.ZeroConeT(A.shape[0]), clarabel.NonnegativeConeT(int(flo.sum() + fhi.sum()))]
        st = clarabel.DefaultSettings()
        st.verbose = False
        eps = self.cfg.qp_eps_abs if eps is None else float(eps)
        st.tol_gap_abs = st.tol_gap_rel = eps
        st.tol_feas = eps
        st.max_iter = 200
        st.iterative_refinement_enable = self.cfg.qp_refinement
        r = clarabel.DefaultSolver(Hq, g, M, rhs, cones, st).solve()  # Hq: upper triangle already
        x = np.asarray(r.x)
        if str(r.status) not in ("Solved", "AlmostSolved") or not np.all(np.isfinite(x)):
            return None, f"Clarabel status {r.status} after {r.iterations} iterations"
        return x, ""

    def _piqp(self, qps, i, Hq, g, A, b, C, lo, hi, G):
        """PIQP (proximal interior point) with the trust region and the slacks' signs as variable bounds,
        so only the linearised inequalities are constraint rows. The solver of problem ``i`` is kept and
        updated in place (same sparsity: no new symbolic factorisation)."""
        import piqp

        mi = len(self._lay["rows"])
        P = Hq  # the upper triangle already
        h_u = np.full(mi, np.inf)
        x_u = np.where(hi[mi:] >= INF / 2, np.inf, hi[mi:])
        key = (P.nnz, A.nnz, G.nnz)
        if qps[i] is not None and qps[i][1] == key:
            s = qps[i][0]
            s.settings.eps_abs = self._qp_eps(i)
            s.update(P=P, c=g, A=A, b=b, G=G, h_l=lo[:mi], h_u=h_u, x_l=lo[mi:], x_u=x_u)
        else:
            s = piqp.SparseSolver()
            st = s.settings
            st.verbose = False
            st.eps_abs, st.eps_rel = self._qp_eps(i), 0.0
            st.max_iter = 200
            s.setup(P, g, A, b, G, lo[:mi], h_u, lo[mi:], x_u)
            qps[i] = (s, key)
        status = s.solve()
        x = np.asarray(s.result.x)
        if status != piqp.PIQP_SOLVED or not np.all(np.isfinite(x)):
            qps[i] = None
            return None, f"PIQP status {status} after {s.result.info.iter} iterations"
        return x.copy(), ""

    def _osqp(self, qps, i, Hq, g, A, b, C, lo, hi):
        """OSQP on [A; C] with l = [b; lo], u = [b; hi]; warm-started from the last solution."""
        import osqp

        M = sp.vstack((A, C), format="csc")
        l = np.concatenate((b, lo))
        u = np.concatenate((b, np.where(hi >= INF, np.inf, hi)))
        s = osqp.OSQP()
        s.setup(Hq, g, M, l, u, verbose=False, eps_abs=self._qp_eps(i), eps_rel=0.0, polishing=True,
                max_iter=self.cfg.qp_max_iter)
        if qps[i] is not None and len(qps[i][0]) == Hq.shape[0]:
            s.warm_start(x=qps[i][0], y=qps[i][1])
        r = s.solve(raise_error=False)
        if r.info.status_val not in (1, 2) or r.x is None or not np.all(np.isfinite(r.x)):  # solved (inaccurate)
            return None, f"OSQP status {r.info.status} after {r.info.iter} iterations"
        qps[i] = (r.x, r.y)
        return r.x, ""

    def _proxsuite_qp(self, Hq, g, A, b, C, lo, hi):
        """The slack QP for ProxSuite: the equalities as rows with equal sides, in one block with the
        inequalities, every row in time-step order (the layout's ``stage_order``)."""
        order = self._lay["stage_order"]
        M = sp.vstack((A, C), format="csr")[order].tocsc()
        l = np.concatenate((b, lo))[order]
        u = np.concatenate((b, hi))[order]
        return Hq, g, sp.csc_matrix((0, Hq.shape[0])), np.zeros(0), M, l, u

    def _proxsuite(self, qps, mats, act):
        results = {}
        if len(act) > 1 and (self.cfg.threads is None or self.cfg.threads > 1):
            batch = proxsuite.proxqp.sparse.BatchQP()
            for i in act:
                Hq, g, A, b, C, lo, hi = self._proxsuite_qp(*mats[i][3:10])
                q = batch.init_qp_in_place(Hq.shape[0], A.shape[0], C.shape[0])
                self._settings(q, self._qp_eps(i))
                q.init(Hq, g, A, b, C, lo, hi)
            if self.cfg.threads:
                proxsuite.proxqp.sparse.solve_in_parallel(batch, self.cfg.threads)
            else:
                proxsuite.proxqp.sparse.solve_in_parallel(batch)
            res = {i: batch.get(j).results for j, i in enumerate(act)}
        else:
            res = {}
            for i in act:
                Hq, g, A, b, C, lo, hi = self._proxsuite_qp(*mats[i][3:10])
                if qps[i] is None:
                    qps[i] = proxsuite.proxqp.sparse.QP(Hq.shape[0], A.shape[0], C.shape[0])
                    self._settings(qps[i], self._qp_eps(i))
                    qps[i].init(Hq, g, A, b, C, lo, hi)
                else:
                    qps[i].settings.eps_abs = self._qp_eps(i)
                    qps[i].update(Hq, g, A, b, C, lo, hi)
                qps[i].solve()
                res[i] = qps[i].results
        for i, r in res.items():
            st = r.info.status
            if st in (proxsuite.proxqp.PROXQP_SOLVED, proxsuite.proxqp.PROXQP_SOLVED_CLOSEST_PRIMAL_FEASIBLE) \
                    and np.all(np.isfinite(r.x)):
                results[i] = (np.array(r.x), "")
            else:
                results[i] = (None, f"ProxSuite status {st} after {r.info.iter} iterations")
        return results

    def _qp_eps(self, i: int) -> float:
        """Problem ``i``'s QP tolerance in the current solve (the config's before any)."""
        return self.cfg.qp_eps_abs if self._eps is None else float(self._eps[i])

    def _settings(self, q, eps):
        q.settings.eps_abs, q.settings.eps_rel = eps, 0.0
        q.settings.max_iter, q.settings.verbose = self.cfg.qp_max_iter, False
        q.settings.initial_guess = proxsuite.proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT

    def _second_order_correction(self, qps, i, mat, p, c_eq_t, c_in_t, failures):
        """The QP again with the constraint values at z + p, linearised back to z: rhs -(c(z + p) - J p)."""
        H, Aeq, Ain, Hq, g, A, b, C, lo, hi, G = mat
        rows = self._lay["rows"]
        b2 = -(c_eq_t - Aeq @ p)
        lo2 = lo.copy()
        lo2[:len(rows)] = -(c_in_t - Ain @ p)[rows]
        mats = {i: (H, Aeq, Ain, Hq, g, A, b2, C, lo2, hi, G)}
        steps, ok, fail = {}, {}, {i: []}
        self._solve_qps(qps, mats, [i], steps, ok, fail)
        if not ok[i]:
            failures[i].append("second-order correction: " + fail[i][0])
            return None
        return steps[i]
