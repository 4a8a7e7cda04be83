"""The shortest-path convex relaxation of a gcsopt graph, with the two-cycle cuts.

gcsopt's ``solve_shortest_path(binary=False)`` is the plain perspective formulation (flow conservation,
vertex flow <= 1). The graph of contact modes is full of two-cycles (free_i <-> free_j; the published
graph's free_i <-> contact_i too), and in the plain relaxation flow circulates around them: a vertex's
edge copies then hold different points whose flow-weighted mean is the vertex's, and the bound
collapses (a 324 % gap on a single push of the box through free_i <-> contact_i; with that edge left
out, the free-mode cycles alone still lower the box's bound by 12-30 %). The two-cycle cuts of
Marcucci et al. (2023, "Shortest paths in graphs of convex sets", section 5.3) remove that: for
edges e = (u, v) and e' = (v, u),

    y_e + y_e' <= y_v,   z_v - z^v_e - z^v_e'  in  (y_v - y_e - y_e') X_v   (the perspective of v's set),

and the same at u. Built on gcsopt's conic graph (its homogenisations of every vertex and edge set),
solved by cvxpy (``backend="cvxpy"``) or assembled straight into Clarabel's sparse conic form
(``backend="clarabel"``, the default: cvxpy's compilation of gcsopt's dense expressions took 15 s of
the 23 s of a push-box relaxation, the assembly here well under one).
"""
from __future__ import annotations

import time

import cvxpy as cp
import numpy as np


def shortest_path_relaxation(graph, source, target, cycle_cuts: bool = True, backend: str = "clarabel",
                             subtour_cuts: bool = False, **solve_kw):
    """Solve the relaxation of the source-target shortest path on ``graph`` (a gcsopt
    GraphOfConvexSets) and write the values back to its vertices and edges (flows in their
    ``binary_variable``, points as conditional values z / y). Returns a dict with ``status``,
    ``value``, ``solve_time`` (the solver's) and ``setup_time`` (the conic reformulation and cvxpy's
    compilation), in s."""
    from gcsopt.graph_problems.utils import define_variables, enforce_edge_programs, set_solution

    if backend == "clarabel":
        out = shortest_path_relaxations([(graph, source, target, dict(cycle_cuts=cycle_cuts, subtour_cuts=subtour_cuts))],
                                        threads=1, **solve_kw)[0]
        if isinstance(out, Exception):
            raise out
        return out
    if backend != "cvxpy":
        raise ValueError(f"backend must be 'clarabel' or 'cvxpy', got {backend!r}")
    t0 = time.perf_counter()
    conic = graph.to_conic()
    src, tgt = conic.get_vertex(source.name), conic.get_vertex(target.name)
    yv, zv, ye, ze, ze_tail, ze_head = define_variables(conic, False)
    cost, cons = enforce_edge_programs(conic, ye, ze, ze_tail, ze_head)
    cons += [ye >= 0]
    for i, v in enumerate(conic.vertices):
        inc, out = conic.incoming_edge_indices(v), conic.outgoing_edge_indices(v)
        if v is src:
            cost += v.cost_homogenization(zv[i], 1)
            cons += [yv[i] == 1, sum(ye[out]) == 1, zv[i] == sum(ze_tail[out])]
            cons += [ye[k] == 0 for k in inc]
        elif v is tgt:
            cost += v.cost_homogenization(zv[i], 1)
            cons += [yv[i] == 1, sum(ye[inc]) == 1, zv[i] == sum(ze_head[inc])]
            cons += [ye[k] == 0 for k in out]
        else:
            cost += v.cost_homogenization(zv[i], yv[i])
            cons += [yv[i] <= 1, yv[i] == sum(ye[inc]), yv[i] == sum(ye[out]),
                     zv[i] == sum(ze_head[inc]), zv[i] == sum(ze_tail[out])]
    if cycle_cuts:
        index = {e.name: k for k, e in enumerate(conic.edges)}
        for k, e in enumerate(conic.edges):
            u, v = e.name
            k2 = index.get((v, u))
            if k2 is None or k2 < k:
                continue
            for w in (e.tail, e.head):
                if w is src or w is tgt:
                    continue
                i = conic.vertex_index(w)
                # w's copies in the two edges: the head copy of the edge into w, the tail copy of the one out
                into, outof = (k, k2) if e.head is w else (k2, k)
                rest_y = yv[i] - ye[k] - ye[k2]
                cons += [rest_y >= 0]
                cons += w.constraint_homogenization(zv[i] - ze_head[into] - ze_tail[outof], rest_y)
    if subtour_cuts:
        for S, inside in _subtour_sets(conic.vertices, conic.edges, (src, tgt)):
            ys = [yv[i] for i in S]
            cons += [sum(ye[k] for k in inside) <= sum(ys) - y for y in ys]
    prob = cp.Problem(cp.Minimize(cost), cons)
    t1 = time.perf_counter()
    prob.solve(**solve_kw)
    total = time.perf_counter() - t1
    set_solution(conic, prob, ye, ze, yv, zv, 1e-4)
    graph._set_solution(conic)
    stats = prob.solver_stats
    solve_time = float(stats.solve_time) if stats is not None and stats.solve_time is not None else total
    return dict(status=str(prob.status), value=None if prob.value is None else float(prob.value),
                solve_time=solve_time, setup_time=(t1 - t0) + max(0.0, total - solve_time))


def shortest_path_relaxations(jobs, threads: int = 1, backend: str = "clarabel", **solve_kw) -> list:
    """Several relaxations, up to ``threads`` solved at once (Clarabel backend; with ``backend="cvxpy"``
    one after the other). ``jobs``: ``[(graph, source, target, {"cycle_cuts": ..., "subtour_cuts": ...}),
    ...]``. Returns, per job, the dict of :func:`shortest_path_relaxation` (``solve_time``: that job's own
    solve) or the exception it raised.

    Clarabel releases the GIL while it solves, so independent relaxations (the candidates' graph and the
    tight ones of a plan) overlap on a second core; the conic forms are built, and the solutions written
    back, in this thread, one job at a time (gcsopt and cvxpy objects are not shared across threads)."""
    from concurrent.futures import ThreadPoolExecutor

    if backend != "clarabel":
        out = []
        for graph, source, target, opts in jobs:
            try:
                out.append(shortest_path_relaxation(graph, source, target, backend=backend, **opts, **solve_kw))
            except Exception as exc:  # noqa: BLE001 - cvxpy raises SolverError on numerical failures
                out.append(exc)
        return out
    settings = dict(solve_kw)
    settings.pop("solver", None)
    ready, out = [], [None] * len(jobs)
    for n, (graph, source, target, opts) in enumerate(jobs):
        t0 = time.perf_counter()
        try:
            conic = graph.to_conic()
            src, tgt = conic.get_vertex(source.name), conic.get_vertex(target.name)
            P, cvec, finish = _assemble(conic, src, tgt, opts.get("cycle_cuts", True), opts.get("subtour_cuts", False))
        except Exception as exc:  # noqa: BLE001 - reported per job
            out[n] = exc
            continue
        ready.append((n, graph, conic, P, cvec, finish, time.perf_counter() - t0))

    def solve(item):
        try:
            return item[3].solve(item[4], dict(settings))
        except Exception as exc:  # noqa: BLE001
            return exc

    if threads > 1 and len(ready) > 1:
        # the largest problems first, so the longest solve does not start last
        order = sorted(range(len(ready)), key=lambda i: -len(ready[i][4]))
        with ThreadPoolExecutor(max_workers=min(int(threads), len(ready))) as pool:
            done = list(pool.map(solve, [ready[i] for i in order]))
        solved = [None] * len(ready)
        for i, res in zip(order, done):
            solved[i] = res
    else:
        solved = [solve(item) for item in ready]
    for (n, graph, conic, _, _, finish, t_setup), res in zip(ready, solved):
        if isinstance(res, Exception):
            out[n] = res
            continue
        t0 = time.perf_counter()
        info = finish(*res)
        graph._set_solution(conic)
        info["setup_time"] = t_setup + time.perf_counter() - t0
        out[n] = info
    return out


class _Eye:
    """``coef`` times the ``n x n`` identity, as a term of :meth:`_Conic.add`."""

    def __init__(self, n: int, coef: float = 1.0):
        self.n, self.coef = int(n), float(coef)


class _Conic:
    """Rows ``G x + h`` in cones, assembled sparse; columns allocated per block of variables."""

    def __init__(self):
        self.n = 0
        self.rows, self.cols, self.vals, self.h, self.cones = [], [], [], [], []
        self.m = 0
        self.c: list = []

    def block(self, size: int) -> int:
        start = self.n
        self.n += size
        return start

    def add(self, cone, size: int, terms, const=None):
        """``terms``: list of (column start, matrix (size x k): dense, or an :class:`_Eye`) or (column index
        array, coefs)."""
        rows, cols, vals = [], [], []
        for col, M in terms:
            if isinstance(M, _Eye):  # (a vertex's point against its copies: thousands of columns, no dense eye)
                r = c = np.arange(M.n)
                v = np.full(M.n, M.coef)
            else:
                M = np.atleast_2d(np.asarray(M, dtype=np.float64))
                r, c = np.nonzero(M)
                v = M[r, c]
            rows.append(r)
            cols.append((col + c) if np.isscalar(col) else np.asarray(col)[c])
            vals.append(v)
        cat = lambda a, dtype: np.concatenate(a) if a else np.zeros(0, dtype)  # noqa: E731
        self.add_sparse(cone, size, cat(rows, int), cat(cols, int), cat(vals, float), const)

    def add_sparse(self, cone, size: int, r, c, v, const=None):
        """Rows ``size`` in ``cone`` from triplets (rows local to the block, absolute columns)."""
        self.rows.append(np.asarray(r) + self.m)
        self.cols.append(np.asarray(c))
        self.vals.append(np.asarray(v, dtype=np.float64))
        self.h.append(np.zeros(size) if const is None else np.asarray(const, dtype=np.float64))
        self.cones.append(cone)  # (kind, dimension): rows for zero / nonneg / soc, the matrix side for psd
        self.m += size

    def add_program(self, prog, x_cols, y_col, y_const=None):
        """``A x + b y in K`` of a gcsopt conic program; ``y_col`` None means y = ``y_const``."""
        if prog.A.shape[0] == 0:
            return
        x_cols = np.asarray(x_cols)
        for cone_key, size, (r, c, v), b in _program_slices(prog):
            if y_col is not None:
                nz = np.flatnonzero(b)
                self.add_sparse(cone_key, size, np.concatenate((r, nz)),
                                np.concatenate((x_cols[c], np.full(len(nz), y_col))), np.concatenate((v, b[nz])))
            else:
                self.add_sparse(cone_key, size, r, x_cols[c], v, b * y_const)

    def solve(self, cost, settings):
        import clarabel
        import scipy.sparse as sp

        G = sp.csc_matrix((np.concatenate(self.vals), (np.concatenate(self.rows), np.concatenate(self.cols))),
                          shape=(self.m, self.n))
        h = np.concatenate(self.h)
        # Clarabel: s = b - A x in K  with  s = G x + h  ->  A = -G, b = h; equal cones merged
        cones, last = [], None
        for (kind, size) in self.cones:
            if kind in ("zero", "nonneg") and last is not None and last[0] == kind:
                last[1] += size
                continue
            last = [kind, size]
            cones.append(last)
        cl = {"zero": clarabel.ZeroConeT, "nonneg": clarabel.NonnegativeConeT,
              "soc": clarabel.SecondOrderConeT, "psd": clarabel.PSDTriangleConeT}
        K = [cl[k](s) for k, s in cones]
        P = sp.csc_matrix((self.n, self.n))
        st = clarabel.DefaultSettings()
        st.verbose = bool(settings.pop("verbose", False))
        for k, v in settings.items():
            setattr(st, k, v)
        t = time.perf_counter()
        solver = clarabel.DefaultSolver(P, cost, -G.tocsc(), h, K, st)
        r = solver.solve()
        return r, time.perf_counter() - t


def slices_holder(prog) -> list:
    """The one-item list in which :func:`_program_slices` keeps ``prog``'s sparse rows; a copy of ``prog``
    with the same matrices (conic_cache.py) takes the same list."""
    if getattr(prog, "_sparse_slices", None) is None:
        prog._sparse_slices = [None]
    return prog._sparse_slices


def _program_slices(prog) -> list:
    """A gcsopt conic program's rows per cone in Clarabel's order: ``[(cone key, rows, (r, c, v) of A's
    nonzeros, b), ...]``, computed once per program (and shared by the copies conic_cache.py makes of
    it: the same matrices, so the same slices); a program is added once per edge copy and cut."""
    import scipy.sparse as sp

    holder = slices_holder(prog)
    if holder[0] is not None:
        return holder[0]
    sparse = sp.issparse(prog.A)  # (SparseMoments.conic_program's CSR; gcsopt's own are dense)
    out, start = [], 0
    for cone, size in prog.K:
        A = prog.A[start:start + size]
        b = prog.b[start:start + size]
        name = cone.__name__
        if name == "SvecPSD":
            n = int(round((-1 + (1 + 8 * size) ** 0.5) / 2))
            # gcsopt: the upper triangle row by row; Clarabel: the upper triangle column by column
            order = [(i, j) for i in range(n) for j in range(i, n)]
            perm = np.argsort([j * (j + 1) // 2 + i for i, j in order])
            A, b = A[perm], b[perm]
            cone_key = ("psd", n)
        elif name == "PSD":
            raise NotImplementedError("full PSD cones: declare symmetric variables (gcsopt gives SvecPSD)")
        elif name in ("Zero", "NonNeg", "SOC"):
            cone_key = (name.lower(), size)
        else:
            raise NotImplementedError(f"cone {name}")
        if sparse:
            A = A.tocoo()
            keep = A.data != 0
            r, c, v = A.row[keep], A.col[keep], A.data[keep]
        else:
            r, c = np.nonzero(A)
            v = A[r, c]
        out.append((cone_key, size, (r, c, v), np.array(b, dtype=np.float64)))
        start += size
    holder[0] = out
    return out


def _implied_copies(V, E, terminals) -> set:
    """Edge copies of a vertex's program that the other copies already imply: ``{(edge index, "tail" |
    "head")}``.

    Flow conservation makes a vertex's point the sum of its incoming copies and also of its outgoing
    ones, each copy in the perspective cone of the vertex's set, and a sum of points of a convex cone
    stays in it. With a single incoming edge that copy *is* the vertex's point (and flow), so the
    outgoing copies imply it; with a single outgoing edge, likewise. Dropping it leaves the feasible
    set, and the bound, unchanged, and removes a whole copy of the mode's semidefinite blocks (a
    contact mode of the published graph has one edge in).
    """
    inc = {id(v): [] for v in V}
    out = {id(v): [] for v in V}
    for k, e in enumerate(E):
        out[id(e.tail)].append(k)
        inc[id(e.head)].append(k)
    skip = set()
    for v in V:
        if any(v is t for t in terminals):
            continue
        i, o = inc[id(v)], out[id(v)]
        if len(i) == 1 and o:
            skip.add((i[0], "head"))
        elif len(o) == 1 and i:
            skip.add((o[0], "tail"))
    return skip


def _subtour_sets(V, E, terminals, max_exhaustive: int = 10):
    """Vertex sets for the subtour-elimination cuts: ``[(vertex indices S, indices of the edges inside
    S)]``, every S of 3 or more vertices of a strongly connected component of the graph without its
    terminals (all subsets of a component of at most ``max_exhaustive`` vertices, those of 3 of a
    larger one).

    A simple path through S uses at most (vertices of S it visits) - 1 edges inside S, so
    ``sum_{e in E(S)} y_e <= sum_{v in S} y_v - y_k`` for every k in S. The relaxation otherwise
    circulates flow round three-cycles and longer ones of the non-collision modes (free_0 -> free_1 ->
    free_2 -> free_0 at 0.4-0.5 on the Tee): circulating flow of a finger at rest costs nothing and lets
    the path's finger jump across a mode whose point is the sum of its copies."""
    from itertools import combinations

    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    inner = [i for i, v in enumerate(V) if not any(v is t for t in terminals)]
    pos = {id(V[i]): j for j, i in enumerate(inner)}
    arcs = [(pos[id(e.tail)], pos[id(e.head)], k) for k, e in enumerate(E) if id(e.tail) in pos and id(e.head) in pos]
    if not arcs:
        return []
    a = np.array([(u, w) for u, w, _ in arcs])
    adj = sp.csr_matrix((np.ones(len(a)), (a[:, 0], a[:, 1])), shape=(len(inner), len(inner)))
    _, comp = connected_components(adj, directed=True, connection="strong")
    out = []
    for c in np.unique(comp):
        members = np.flatnonzero(comp == c).tolist()
        if len(members) < 3:
            continue
        sizes = range(3, len(members) + 1) if len(members) <= max_exhaustive else (3,)
        for r in sizes:
            for S in combinations(members, r):
                Sset = set(S)
                inside = [k for u, w, k in arcs if u in Sset and w in Sset]
                if len(inside) >= r:  # fewer edges than vertices cannot break the cut
                    out.append(([inner[j] for j in S], inside))
    return out


def _assemble(conic, src, tgt, cycle_cuts, subtour_cuts=False):
    """The relaxation of ``conic`` in Clarabel's form: ``(problem, cost vector, finish)``, where
    ``finish(result, solve time)`` writes the solution back to the conic graph and returns the info dict."""
    P = _Conic()
    V, E = conic.vertices, conic.edges
    yv = P.block(len(V))
    ye = P.block(len(E))
    zv = [P.block(v.size) for v in V]
    zt = [P.block(e.tail.size) for e in E]
    zh = [P.block(e.head.size) for e in E]
    zs = [P.block(e.slack_size) for e in E]
    c = []

    def add_cost(col, vec):  # (applied at the end, when the columns are all allocated)
        c.append((col, np.atleast_1d(np.asarray(vec, dtype=np.float64))))

    def cols(start, size):
        return np.arange(start, start + size)

    implied = _implied_copies(V, E, (src, tgt))
    for k, e in enumerate(E):
        x_cols = np.concatenate((cols(zt[k], e.tail.size), cols(zh[k], e.head.size), cols(zs[k], e.slack_size)))
        ec = np.asarray(e.c, dtype=np.float64)
        nt, nh = e.tail.size, e.head.size
        add_cost(zt[k], ec[:nt])
        add_cost(zh[k], ec[nt:nt + nh])
        add_cost(zs[k], ec[nt + nh:])
        add_cost(ye + k, e.d)
        P.add_program(e, x_cols, ye + k)
        if (k, "tail") not in implied:
            P.add_program(e.tail, cols(zt[k], e.tail.size), ye + k)
        if (k, "head") not in implied:
            P.add_program(e.head, cols(zh[k], e.head.size), ye + k)
    P.add(("nonneg", len(E)), len(E), [(ye, _Eye(len(E)))])
    vidx = {id(v): i for i, v in enumerate(V)}
    into_v, out_of_v = [[] for _ in V], [[] for _ in V]
    for k, e in enumerate(E):
        into_v[vidx[id(e.head)]].append(k)
        out_of_v[vidx[id(e.tail)]].append(k)
    for i, v in enumerate(V):
        inc, out = into_v[i], out_of_v[i]
        add_cost(zv[i], v.c)
        add_cost(yv + i, v.d)
        n = v.size
        one = np.ones((1, 1))

        def flow(ks):
            return [(np.array([ye + k]), -one) for k in ks]

        def copies(starts):
            return [(s, _Eye(n, -1.0)) for s in starts]

        if v is src or v is tgt:
            P.add(("zero", 1), 1, [(np.array([yv + i]), one)], [-1.0])
            through, blocked = (out, inc) if v is src else (inc, out)
            P.add(("zero", 1), 1, flow(through), [1.0])
            if blocked:
                P.add(("zero", len(blocked)), len(blocked), [(np.array([ye + k for k in blocked]), _Eye(len(blocked)))])
            P.add(("zero", n), n, [(zv[i], _Eye(n))] + copies([zt[k] for k in out] if v is src else [zh[k] for k in inc]))
        else:
            P.add(("nonneg", 1), 1, [(np.array([yv + i]), -one)], [1.0])
            P.add(("zero", 1), 1, [(np.array([yv + i]), one)] + flow(inc))
            P.add(("zero", 1), 1, [(np.array([yv + i]), one)] + flow(out))
            P.add(("zero", n), n, [(zv[i], _Eye(n))] + copies([zh[k] for k in inc]))
            P.add(("zero", n), n, [(zv[i], _Eye(n))] + copies([zt[k] for k in out]))
    if cycle_cuts:
        index = {e.name: k for k, e in enumerate(E)}
        for k, e in enumerate(E):
            k2 = index.get((e.name[1], e.name[0]))
            if k2 is None or k2 < k:
                continue
            for w in (e.tail, e.head):
                if w is src or w is tgt:
                    continue
                i = vidx[id(w)]
                into, outof = (k, k2) if e.head is w else (k2, k)
                ycols = np.array([yv + i, ye + k, ye + k2])
                P.add(("nonneg", 1), 1, [(ycols, np.array([[1.0, -1.0, -1.0]]))])
                # w's program at (z_w - z_head(into) - z_tail(outof), y_w - y_k - y_k2): a fresh block
                # equal to that difference keeps every row of the program sparse
                d = P.block(w.size)
                dy = P.block(1)
                P.add(("zero", w.size), w.size, [(d, _Eye(w.size)), (zv[i], _Eye(w.size, -1.0)),
                                                  (zh[into], _Eye(w.size)), (zt[outof], _Eye(w.size))])
                P.add(("zero", 1), 1, [(np.array([dy]), one), (ycols, -np.array([[1.0, -1.0, -1.0]]))])
                P.add_program(w, cols(d, w.size), dy)
    if subtour_cuts:
        for S, inside in _subtour_sets(V, E, (src, tgt)):
            r = len(S)
            # for each k in S: sum_{v in S, v != k} y_v - sum_{e in E(S)} y_e >= 0
            Ay = np.ones((r, r)) - np.eye(r)
            P.add(("nonneg", r), r, [(np.array([yv + i for i in S]), Ay),
                                     (np.array([ye + k for k in inside]), -np.ones((r, len(inside))))])
    cvec = np.zeros(P.n)
    for col, vec in c:
        cvec[col:col + len(vec)] += vec
    return P, cvec, lambda r, t_solve: _write_back(V, E, yv, ye, zv, zs, r, t_solve)


def _write_back(V, E, yv, ye, zv, zs, r, t_solve) -> dict:
    x = np.asarray(r.x)
    status = str(r.status)
    ok = status in ("Solved", "AlmostSolved") and np.all(np.isfinite(x))
    tol = 1e-4
    for i, v in enumerate(V):
        y = float(x[yv + i]) if ok else None
        v.binary_variable.value = y
        if v.size:
            v.x.value = x[zv[i]:zv[i] + v.size] / y if ok and y > tol else None
    for k, e in enumerate(E):
        y = float(x[ye + k]) if ok else None
        e.binary_variable.value = y
        if ok and y > tol and e.tail.x.value is not None and e.head.x.value is not None:
            slack = x[zs[k]:zs[k] + e.slack_size] / y
            e.x.value = np.concatenate((e.tail.x.value, e.head.x.value, slack)) if e.size else None
        elif e.size:
            e.x.value = None
    value = float(r.obj_val) if ok else None  # constants (d) sit on yv and ye, so none are left out
    return dict(status={"Solved": "optimal", "AlmostSolved": "optimal_inaccurate"}.get(status, status),
                value=value, solve_time=t_solve, iterations=int(r.iterations))
