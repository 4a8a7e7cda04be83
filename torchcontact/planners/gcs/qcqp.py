"""Quadratically constrained quadratic programs and their semidefinite (Shor) relaxation.

A QCQP over ``y (n,)`` is written in the homogeneous vector ``x = [1, y]``: every function is
``x' M x`` with a symmetric ``M (n + 1, n + 1)``, so an affine function ``a'y + b`` has ``M[0, 1:] =
a / 2`` and ``M[0, 0] = b``. The relaxation replaces ``x x'`` by a matrix ``X`` with ``X >= 0`` (PSD)
and ``X[0, 0] = 1``; linear inequalities ``g_i(y) >= 0`` also give the products ``g_i g_j >= 0``
(which contain the McCormick envelopes of the bilinear terms). The relaxation is exact when ``X`` has
rank one, and then ``y = X[1:, 0]``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


@dataclass
class QCQP:
    """Named scalar variables, quadratic equalities ``= 0``, quadratic and linear inequalities ``>= 0``
    and a quadratic cost, all as ``(n + 1, n + 1)`` matrices over ``[1, y]``."""

    names: list[str] = field(default_factory=list)
    eqs: list[tuple[str, np.ndarray]] = field(default_factory=list)      # (kind, M): x'Mx = 0
    ineqs: list[tuple[str, np.ndarray]] = field(default_factory=list)    # quadratic x'Mx >= 0
    lins: list[tuple[str, np.ndarray]] = field(default_factory=list)     # (kind, a (n+1,)): a'x >= 0
    lin_eqs: list[tuple[str, np.ndarray]] = field(default_factory=list)  # a'x = 0
    cost_terms: list[np.ndarray] = field(default_factory=list)

    def var(self, name: str) -> int:
        """Add a variable; returns its index in ``x`` (1-based: 0 is the constant)."""
        if name in self.names:
            raise ValueError(f"variable {name!r} defined twice")
        self.names.append(name)
        return len(self.names)

    def index(self, name: str) -> int:
        return self.names.index(name) + 1

    @property
    def n(self) -> int:
        return len(self.names)

    # Functions are dicts {(i, j): coef} with i <= j over x's indices (0 = constant), grown to full
    # matrices only when the problem is complete, because variables may be added after a term.
    def matrix(self, terms: dict) -> np.ndarray:
        return _symmetric(terms, self.n + 1)

    def vector(self, terms: dict) -> np.ndarray:
        a = np.zeros(self.n + 1)
        for i, v in terms.items():
            a[i] += v
        return a

    def add_eq(self, kind: str, terms: dict):
        self.eqs.append((kind, terms))

    def add_ineq(self, kind: str, terms: dict):
        self.ineqs.append((kind, terms))

    def add_lin(self, kind: str, terms: dict):
        self.lins.append((kind, terms))

    def add_lin_eq(self, kind: str, terms: dict):
        self.lin_eqs.append((kind, terms))

    def add_cost(self, terms: dict):
        self.cost_terms.append(terms)

    # --- evaluation -------------------------------------------------------------------------
    def cost_matrix(self) -> np.ndarray:
        M = np.zeros((self.n + 1, self.n + 1))
        for t in self.cost_terms:
            M += self.matrix(t)
        return M

    def residuals(self, y: np.ndarray) -> dict[str, float]:
        """Largest violation per constraint kind at ``y (n,)``: |x'Mx| for equalities, max(0, -g) for
        inequalities."""
        x = np.concatenate(([1.0], np.asarray(y, dtype=np.float64)))
        out: dict[str, float] = {}
        for kind, t in self.eqs:
            out[kind] = max(out.get(kind, 0.0), abs(float(x @ self.matrix(t) @ x)))
        for kind, t in self.lin_eqs:
            out[kind] = max(out.get(kind, 0.0), abs(float(self.vector(t) @ x)))
        for kind, t in self.ineqs:
            out[kind] = max(out.get(kind, 0.0), max(0.0, -float(x @ self.matrix(t) @ x)))
        for kind, t in self.lins:
            out[kind] = max(out.get(kind, 0.0), max(0.0, -float(self.vector(t) @ x)))
        return out

    def cost(self, y: np.ndarray) -> float:
        x = np.concatenate(([1.0], np.asarray(y, dtype=np.float64)))
        return float(x @ self.cost_matrix() @ x)


def _symmetric(terms: dict, size: int, index=None) -> np.ndarray:
    """``{(i, j): coef}`` -> the symmetric ``M`` with ``x'Mx = sum coef x_i x_j`` (``index`` maps the
    variables to rows, e.g. into a clique)."""
    M = np.zeros((size, size))
    for (i, j), v in terms.items():
        a, b = (i, j) if index is None else (index[i], index[j])
        if a == b:
            M[a, a] += v
        else:
            M[a, b] += v / 2
            M[b, a] += v / 2
    return M


def shor_constraints(q: QCQP, X, products: str = "all", one=1.0, eq_products: bool = True):
    """cvxpy constraints of the Shor relaxation on ``X ((n + 1, n + 1), symmetric)``.

    ``products``: "all" pairs of linear inequalities, "none", or a callable ``(kind_i, kind_j) ->
    bool`` that selects the pairs. ``one`` is what ``X[0, 0]`` equals (1, or the perspective scale).
    ``eq_products``: linear equalities also multiply every variable (``E X = 0``), not just ``E x = 0``.
    """
    import cvxpy as cp

    cons = [X >> 0, X[0, 0] == one]
    for _, t in q.eqs:
        cons.append(cp.trace(q.matrix(t) @ X) == 0)
    for _, t in q.ineqs:
        cons.append(cp.trace(q.matrix(t) @ X) >= 0)
    if q.lin_eqs:
        E = np.stack([q.vector(t) for _, t in q.lin_eqs])
        cons.append(E @ X[:, 0] == 0)
        if eq_products:
            # a'x = 0 times every variable: E X = 0, which tightens the relaxation a lot
            cons.append(E @ X == 0)
    if q.lins:
        G = np.stack([q.vector(t) for _, t in q.lins])
        cons.append(G @ X[:, 0] >= 0)
        if products != "none":
            kinds = [k for k, _ in q.lins]
            if products == "all":
                pairs = [(i, j) for i in range(len(kinds)) for j in range(i + 1, len(kinds))]
            else:
                pairs = [(i, j) for i in range(len(kinds)) for j in range(i + 1, len(kinds))
                         if products(kinds[i], kinds[j])]
            if pairs:
                I = np.array([p[0] for p in pairs])
                J = np.array([p[1] for p in pairs])
                GX = G @ X
                # (g_i' x)(g_j' x) >= 0  ->  g_i' X g_j >= 0, vectorised over the pairs
                cons.append(cp.sum(cp.multiply(GX[I, :], G[J, :]), axis=1) >= 0)
    return cons


def triu_columns(n: int) -> np.ndarray:
    """``(n * n,)``: for each entry of an ``n x n`` symmetric matrix, column-major, its index in the upper
    triangle taken row by row (cvxpy's reduced symmetric variable, and gcsopt's ``np.triu_indices``)."""
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    a, b = np.minimum(i, j), np.maximum(i, j)
    return (a * n - a * (a - 1) // 2 + (b - a)).reshape(-1, order="F")


def rank_one_ratio(X: np.ndarray) -> float:
    """Second over first eigenvalue of a (relaxed) moment matrix: 0 for an exact (rank-one) relaxation."""
    w = np.linalg.eigvalsh(0.5 * (X + X.T))
    w = np.sort(np.abs(w))[::-1]
    return float(w[1] / w[0]) if w[0] > 0 else float("nan")


def solve_shor(q: QCQP, products="all", solver: str = "CLARABEL", eq_products: bool = True, **solver_kw):
    """Solve the relaxation of ``q`` alone: ``(status, cost, X (n + 1, n + 1), y = X[1:, 0])``."""
    import cvxpy as cp

    X = cp.Variable((q.n + 1, q.n + 1), symmetric=True)
    prob = cp.Problem(cp.Minimize(cp.trace(q.cost_matrix() @ X)), shor_constraints(q, X, products, eq_products=eq_products))
    prob.solve(solver=solver, **solver_kw)
    if X.value is None:
        return prob.status, float("nan"), None, None
    Xv = X.value
    return prob.status, float(prob.value), Xv, Xv[1:, 0].copy()


class SparseMoments:
    """The Shor relaxation over overlapping cliques of variables instead of one moment matrix.

    ``cliques``: lists of variable indices (1-based, as :meth:`QCQP.var` returns); each gets its own
    moment matrix over ``[1, y_clique]``, and overlapping blocks are equated. Every term of the QCQP
    (and every product of two linear inequalities) is placed in a clique that holds all its variables;
    a pair that fits in none is left out. When the cliques form a chordal pattern (a chain of
    overlapping time steps, say), the PSD blocks are exactly as tight as one full moment matrix
    restricted to the same terms (Grone et al.'s completion theorem), at a fraction of the cost: a
    contact mode of 4 knots has three 13 x 13 blocks instead of one 27 x 27.
    """

    def __init__(self, q: QCQP, cliques: list[list[int]]):
        self.q = q
        self.cliques = [[0] + sorted(set(c) - {0}) for c in cliques]
        self.pos = [{g: i for i, g in enumerate(c)} for c in self.cliques]
        missing = set(range(1, q.n + 1)) - {g for c in self.cliques for g in c}
        if missing:
            raise ValueError(f"variables {sorted(q.names[i - 1] for i in missing)} are in no clique")

    def _home(self, support) -> int | None:
        for k, c in enumerate(self.pos):
            if all(i in c for i in support):
                return k
        return None

    def _local_matrix(self, k: int, terms: dict) -> np.ndarray:
        return _symmetric(terms, len(self.cliques[k]), self.pos[k])

    def _local_vector(self, k: int, terms: dict) -> np.ndarray:
        a = np.zeros(len(self.cliques[k]))
        for i, v in terms.items():
            a[self.pos[k][i]] += v
        return a

    def _place_quadratic(self, terms: dict) -> int:
        sup = {i for key in terms for i in key} - {0}
        k = self._home(sup)
        if k is None:
            raise ValueError(f"a term over {sorted(sup)} fits in no clique")
        return k

    def variables(self, add_variable):
        """Create the block matrices with ``add_variable(shape, symmetric=True)`` (a gcsopt vertex's
        ``add_variable``, or cvxpy's ``Variable``)."""
        self.X = [add_variable((len(c), len(c)), symmetric=True) for c in self.cliques]
        return self.X

    def constraints(self, one=1.0, products: bool = True):
        """The relaxation's constraints; linear equalities of the QCQP act on the first moments, and with
        ``products`` they and the linear inequalities are also multiplied within their clique.

        Every constraint but the blocks' PSD cones is a row of one sparse equality and one sparse
        inequality system over the blocks' stacked entries: cvxpy (and gcsopt's conic form, which runs
        cvxpy per mode) then canonicalises two matrix products instead of thousands of small traces."""
        (Aeq, beq), (Ain, _) = self._systems(products)
        cons = [Xk >> 0 for Xk in self.X]
        x = self._stacked()
        cons.append(Aeq @ x == beq * one)
        if Ain.shape[0]:
            cons.append(Ain @ x >= 0)
        return cons

    def _stacked(self):
        import cvxpy as cp

        return cp.hstack([cp.vec(Xk, order="F") for Xk in self.X])

    def conic_program(self, name: str, binary_variable=None, products: bool = True):
        """The relaxation of :meth:`constraints` and :meth:`cost` as a gcsopt ``ConicVertex``, assembled
        from the sparse systems directly: what gcsopt's ``to_conic`` makes of them through cvxpy's
        reduction chain (a contact mode's took 0.1-0.2 s there, most of a box relaxation's compilation),
        in the same layout, so edges compiled by cvxpy against these blocks find their entries.

        Columns: each block's upper triangle row by row (cvxpy's reduced symmetric variable; gcsopt reads
        the values back by ``np.triu_indices``). Rows ``A x + b`` in cones: the equalities (zero cone),
        the inequalities (nonnegative) and, per block, the block in gcsopt's ``SvecPSD`` order (the upper
        triangle row by row, off-diagonal entries times sqrt 2). ``A`` is kept sparse (CSR)."""
        import scipy.sparse as sp
        from cvxpy.constraints.psd import SvecPSD
        import cvxpy as cp
        from gcsopt.vertices import ConicVertex

        (Aeq, beq), (Ain, _) = self._systems(products)
        sizes = [len(c) for c in self.cliques]
        tri = np.concatenate(([0], np.cumsum([n * (n + 1) // 2 for n in sizes])))
        # the stacked column-major entries of every block -> their upper-triangle columns
        full = np.concatenate([tri[k] + triu_columns(n) for k, n in enumerate(sizes)])
        N = int(tri[-1])
        S = sp.csr_matrix((np.ones(len(full)), (np.arange(len(full)), full)), shape=(len(full), N))
        scale = []
        for n in sizes:
            a, b = np.triu_indices(n)
            scale.append(np.where(a == b, 1.0, math.sqrt(2.0)))
        A = sp.vstack((Aeq @ S, Ain @ S, sp.diags(np.concatenate(scale)))).tocsr()
        A.sum_duplicates()
        A.eliminate_zeros()
        prog = ConicVertex(name, N, {Xk.id: range(int(tri[k]), int(tri[k + 1])) for k, Xk in enumerate(self.X)},
                           binary_variable)
        prog.c, prog.d = S.T @ self._cost_vector(), 0.0
        prog.A, prog.b = A, np.concatenate((-beq, np.zeros(A.shape[0] - len(beq))))
        prog.K = [(cp.Zero, Aeq.shape[0])] + ([(cp.NonNeg, Ain.shape[0])] if Ain.shape[0] else [])
        prog.K += [(SvecPSD, n * (n + 1) // 2) for n in sizes]
        return prog

    def _systems(self, products: bool):
        """``((A_eq, b_eq), (A_in, 0))`` sparse, over the blocks' entries stacked column-major: block k's
        entry (i, j) is column ``offset_k + j n_k + i``. Equalities: each block's X[0, 0] (= b_eq = 1, or
        the perspective scale), the shared entries of overlapping blocks (upper triangles), the QCQP's
        quadratic equalities and its linear equalities (times every clique variable with ``products``);
        inequalities: the quadratic ones, the linear ones on the first moments and, with ``products``,
        every pair of linear inequalities that shares a clique."""
        q = self.q
        sizes = [len(c) for c in self.cliques]
        off = self._offsets()
        eq, ineq = _Rows(), _Rows()

        def idx(k, i, j):
            return off[k] + j * sizes[k] + i

        for k in range(len(sizes)):
            eq.add({idx(k, 0, 0): 1.0}, 1.0)
        for a in range(len(sizes)):
            for b in range(a + 1, len(sizes)):
                shared = [g for g in self.cliques[a] if g in self.pos[b]]
                if len(shared) < 2:
                    continue
                for u, gu in enumerate(shared):
                    for gv in shared[u:]:
                        eq.add({idx(a, self.pos[a][gu], self.pos[a][gv]): 1.0,
                                idx(b, self.pos[b][gu], self.pos[b][gv]): -1.0})

        def quadratic(k, terms):
            M = self._local_matrix(k, terms)
            r, c = np.nonzero(M)
            return {idx(k, i, j): M[i, j] for i, j in zip(r, c)}

        for _, t in q.eqs:
            eq.add(quadratic(self._place_quadratic(t), t))
        for _, t in q.ineqs:
            ineq.add(quadratic(self._place_quadratic(t), t))
        for _, t in q.lin_eqs:
            k = self._home({i for i in t if i != 0})
            a = self._local_vector(k, t)
            for col in (range(sizes[k]) if products else (0,)):
                eq.add({idx(k, i, col): a[i] for i in np.nonzero(a)[0]})
        lins = [(t, {i for i in t if i != 0}) for _, t in q.lins]
        # which cliques hold each inequality's variables (L x K): a pair's home is the first clique in both
        holds = np.array([[all(i in p for i in sup) for p in self.pos] for _, sup in lins], dtype=bool)
        holds = holds.reshape(len(lins), len(self.pos))
        for (t, sup), h in zip(lins, holds):
            if not h.any():
                raise ValueError(f"an inequality over {sorted(sup)} fits in no clique")
            k = int(np.argmax(h))
            a = self._local_vector(k, t)
            ineq.add({idx(k, i, 0): a[i] for i in np.nonzero(a)[0]})
        if products and len(lins) > 1:
            # (g_a' x)(g_b' x) >= 0 -> g_a' X g_b >= 0 for every pair a < b sharing a clique, in that order;
            # vectorised per clique (a mode has ~200 inequalities, so ~20,000 pairs)
            A, B = np.triu_indices(len(lins), 1)
            both = holds[A] & holds[B]
            shared = both.any(1)
            A, B, home = A[shared], B[shared], np.argmax(both[shared], 1)
            rows = [(np.zeros(0, int), np.zeros(0, int), np.zeros(0))]  # (no pair may share a clique)
            for k in np.unique(home):
                sel = np.flatnonzero(home == k)
                n = sizes[k]
                G = np.zeros((len(lins), n))  # (L, n_k): the inequalities that clique k holds
                for m in np.flatnonzero(holds[:, k]):
                    G[m] = self._local_vector(k, lins[m][0])
                # entry (i, j) of the pair's row: g_a[i] g_b[j], at column off_k + j n_k + i
                outer = G[A[sel], :, None] * G[B[sel], None, :]
                r, i, j = np.nonzero(outer)
                rows.append((sel[r], off[k] + j * n + i, outer[r, i, j]))
            r, c, v = (np.concatenate(x) for x in zip(*rows))
            order = np.lexsort((c, r))  # (the pairs' order, as the rows were added one by one)
            ineq.add_rows(len(A), r[order], c[order], v[order])
        n = int(off[-1])
        return eq.matrix(n), ineq.matrix(n)

    def _offsets(self) -> np.ndarray:
        """Where each block's entries start in the stacked vector (and, last, its length)."""
        return np.concatenate(([0], np.cumsum([len(c) ** 2 for c in self.cliques])))

    def cost(self):
        return self._cost_vector() @ self._stacked()

    def _cost_vector(self) -> np.ndarray:
        """The cost's coefficients on the blocks' stacked (column-major) entries."""
        off = self._offsets()
        c = np.zeros(int(off[-1]))
        for t in self.q.cost_terms:
            k = self._place_quadratic(t)
            c[off[k]:off[k + 1]] += self._local_matrix(k, t).reshape(-1, order="F")
        return c

    def first(self, g: int):
        """The first moment (the relaxed value) of variable ``g``: an entry of a block's first column."""
        for k, p in enumerate(self.pos):
            if g in p:
                return self.X[k][p[g], 0]
        raise KeyError(g)

    def first_values(self) -> np.ndarray:
        """``y (n,)`` read from the solved blocks."""
        y = np.zeros(self.q.n)
        for g in range(1, self.q.n + 1):
            for k, p in enumerate(self.pos):
                if g in p and self.X[k].value is not None:
                    y[g - 1] = self.X[k].value[p[g], 0]
                    break
        return y

    def rank_ratio(self) -> float:
        """Largest second-over-first eigenvalue ratio over the blocks."""
        return max(rank_one_ratio(Xk.value) for Xk in self.X)


class _Rows:
    """Sparse rows ``{column: coefficient}`` and right-hand sides, collected then stacked."""

    def __init__(self):
        self.r, self.c, self.v, self.b = [], [], [], []

    def add(self, row: dict, rhs: float = 0.0):
        i = len(self.b)
        for col, val in row.items():
            if val:
                self.r.append(i)
                self.c.append(int(col))
                self.v.append(float(val))
        self.b.append(float(rhs))

    def add_rows(self, count: int, r, c, v):
        """``count`` rows at once from triplets (rows numbered from 0 within them; zero rhs)."""
        keep = np.asarray(v) != 0
        self.r.extend((np.asarray(r)[keep] + len(self.b)).tolist())
        self.c.extend(np.asarray(c)[keep].tolist())
        self.v.extend(np.asarray(v, dtype=np.float64)[keep].tolist())
        self.b.extend([0.0] * int(count))

    def matrix(self, n: int):
        import scipy.sparse as sp

        A = sp.csr_matrix((self.v, (self.r, self.c)), shape=(len(self.b), n))
        return A, np.array(self.b)
