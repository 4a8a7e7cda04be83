"""One conic form per mode and problem, shared by every graph built for that problem.

A plan builds several graphs over the same modes (the candidates' relaxation, the subtour-cut and chain
graphs for the bound, and one restriction per rounded path), and gcsopt turns every vertex into its
conic form through cvxpy's reduction chain, once per graph. For a contact mode that form (its blocks'
PSD cones and a few thousand sparse rows) is the same in each graph: the same face, knots and
constants. Compiled again it cost about a third of the box's relaxation time. Here the first vertex of
a kind compiles it, and later vertices of that kind get a copy of it that points at their own
variables (created in the same order, so matched one to one). Those vertices need no constraints at
all, so the mode's QCQP rows are not built for them either; a mode is claimed when its first vertex
is built, since a plan builds all its graphs before compiling any.

cvxpy's reduction chain costs 5-10 ms a program whatever its size, and a Tee problem has about 2,000
of them (its chain graph: 620 chains, 1,360 edges). So the forms the graphs are made of are assembled
here directly, in the layout gcsopt's cvxpy compile gives them (the same columns, rows, cones and
cost, entry for entry; tests/test_gcs.py): contact modes from their moment systems
(``SparseMoments.conic_program``), continuity edges from cvxpy's linear operator trees
(:func:`_equality_edge`) and free-motion chains (:func:`least_squares_vertex`). Anything else goes
through gcsopt.
"""
from __future__ import annotations

from gcsopt.graphs import GraphOfConicSets, GraphOfConvexSets
from gcsopt.edges import ConicEdge, ConvexEdge
from gcsopt.vertices import ConicVertex, ConvexVertex

from .qcqp import triu_columns
from .relaxation import slices_holder


class SharedConicVertex(ConvexVertex):
    """A gcsopt vertex whose conic form comes from ``cache[key]`` where an identical vertex compiled it."""

    def __init__(self, name, cache: dict | None):
        super().__init__(name)
        self.cache, self.key, self.reuses = cache, None, False
        # a callable giving this vertex's conic form without cvxpy (SparseMoments.conic_program); the
        # vertex then holds no cvxpy constraints
        self.direct = None

    def share(self, key) -> bool:
        """Mark this vertex as the mode ``key`` (hashable: everything its conic form depends on). True if
        an earlier vertex of that key compiled its form or will (it was built first, in this graph or
        another of the problem): then add the variables only (in the same order as that vertex), no
        constraints or cost."""
        if self.cache is None:
            return False
        self.key = key
        self.reuses = key in self.cache
        if not self.reuses:
            self.cache[key] = _Pending(self)
        return self.reuses

    def _compile(self):
        return self.direct() if self.direct is not None else super().to_conic()

    def to_conic(self):
        if self.key is None:
            return self._compile()
        hit = self.cache.get(self.key)
        if isinstance(hit, _Pending):
            # the first vertex of the key compiles it, whichever graph is compiled first
            if hit.vertex is not self:
                hit.vertex.to_conic()
                hit = self.cache.get(self.key)
            else:
                hit = None
        if hit is None:
            if self.reuses:  # (the cache was emptied between build and solve)
                raise RuntimeError(f"vertex {self.name!r}: the conic form of {self.key!r} it shares is gone")
            conic = self._compile()
            self.cache[self.key] = (conic, [(v.id, v.shape) for v in self.variables])
            return conic
        template, tvars = hit
        if [v.shape for v in self.variables] != [s for _, s in tvars]:
            raise RuntimeError(f"vertex {self.name!r} does not have the variables of the form {self.key!r} it shares")
        # the template's columns for this vertex's variables; its reductions' auxiliary variables keep their
        # entries (gcsopt sizes an edge from the largest column of its ends' maps)
        id_to_range = dict(template.id_to_range)
        for tid, _ in tvars:
            id_to_range.pop(tid, None)
        id_to_range.update({v.id: template.id_to_range[tid] for v, (tid, _) in zip(self.variables, tvars)
                            if tid in template.id_to_range})
        out = ConicVertex(self.name, template.size, id_to_range, self.binary_variable)
        # (the matrices are only read from here on: shared, not copied)
        out.c, out.d, out.A, out.b, out.K = template.c.copy(), template.d, template.A, template.b, list(template.K)
        out._sparse_slices = slices_holder(template)
        return out


class _Pending:
    """A key claimed at build time by the vertex that will compile its form (graphs of a problem are all
    built before any is compiled, so the later ones would otherwise build the mode's rows again)."""

    def __init__(self, vertex):
        self.vertex = vertex


class SharedConicEdge(ConvexEdge):
    """A gcsopt edge whose conic form comes from ``cache[key]``: an edge of the same form between vertices
    of the same keys (so the same columns) compiled it."""

    def __init__(self, tail, head, cache: dict | None):
        super().__init__(tail, head)
        self.cache, self.key = cache, None

    def share(self, form) -> None:
        """Mark this edge's constraints as built by ``form`` (hashable) from its ends' variables alone; shared
        only where both ends are keyed vertices and the edge has no variables of its own."""
        tk, hk = getattr(self.tail, "key", None), getattr(self.head, "key", None)
        if self.cache is not None and tk is not None and hk is not None:
            self.key = ("edge", tk, hk, form)

    def _compile(self, conic_tail, conic_head):
        direct = _equality_edge(self, conic_tail, conic_head)
        return direct if direct is not None else super().to_conic(conic_tail, conic_head)

    def to_conic(self, conic_tail, conic_head):
        if self.key is None or self.variables:
            return self._compile(conic_tail, conic_head)
        template = self.cache.get(self.key)
        if template is None:
            conic = self._compile(conic_tail, conic_head)
            self.cache[self.key] = conic
            return conic
        # gcsopt's edge columns: the tail's, then the head's shifted by the tail's size (no slack here)
        id_to_range = dict(conic_tail.id_to_range)
        for i, r in conic_head.id_to_range.items():
            id_to_range[i] = range(r.start + conic_tail.size, r.stop + conic_tail.size)
        out = ConicEdge(conic_tail, conic_head, template.size, id_to_range, self.binary_variable)
        out.c, out.d, out.A, out.b, out.K = template.c.copy(), template.d, template.A, template.b, list(template.K)
        out._sparse_slices = slices_holder(template)
        return out


class SharedConicGraph(GraphOfConvexSets):
    """A gcsopt graph of :class:`SharedConicVertex`; ``cache`` (a dict, or None: nothing shared) may be
    shared by several graphs of the same problem. Names are checked against sets and vertices found by
    name through a dict: gcsopt scans its lists for both, and the Tee's chain graph has 1,360 edges."""

    def __init__(self, cache: dict | None = None, directed: bool = True):
        if not directed:
            raise ValueError("SharedConicGraph: directed graphs only")
        super().__init__(directed)
        self.cache = cache
        self._vertex_names, self._edge_names = set(), set()

    def has_vertex(self, name):
        return name in self._vertex_names

    def has_edge(self, name):
        return tuple(name) in self._edge_names

    def _add_vertex(self, name):
        vertex = SharedConicVertex(name, self.cache)
        self.vertices.append(vertex)
        self._vertex_names.add(name)
        return vertex

    def _add_edge(self, tail, head):
        edge = SharedConicEdge(tail, head, self.cache)
        self.edges.append(edge)
        self._edge_names.add((tail.name, head.name))
        return edge

    def to_conic(self):
        """gcsopt's ``GraphOfConvexSets.to_conic``, the vertices of each edge looked up by name in a dict
        (the names are unique here by construction, so its checks are not repeated)."""
        conic_graph = GraphOfConicSets(directed=True)
        by_name = {}
        for vertex in self.vertices:
            conic_vertex = vertex.to_conic()
            conic_graph.vertices.append(conic_vertex)
            by_name[vertex.name] = conic_vertex
        for edge in self.edges:
            conic_graph.edges.append(edge.to_conic(by_name[edge.tail.name], by_name[edge.head.name]))
        return conic_graph


def _equality_edge(edge, conic_tail, conic_head):
    """The conic form gcsopt's ``ConvexEdge.to_conic`` compiles, for an edge whose constraints are affine
    equalities between its ends' variables (the graphs' continuity constraints), extracted straight
    from cvxpy's linear operator trees: no reduction chain, which cost 5 ms an edge (the Tee's chain graph
    has 1,360). None where the edge is anything else (own variables, a cost, another constraint or
    variable attribute): gcsopt compiles those."""
    from numbers import Number

    import cvxpy as cp
    import numpy as np
    from cvxpy.cvxcore.python import canonInterface
    from cvxpy.lin_ops.lin_op import CONSTANT_ID

    if edge.variables or not (isinstance(edge.cost, Number) and edge.cost == 0) or not edge.constraints:
        return None
    if not all(isinstance(c, cp.constraints.zero.Equality) for c in edge.constraints):
        return None
    # each variable's entries (column-major) -> its columns in the edge's program: the tail's, then the head's
    colmap = {}
    for conic, variables, shift in ((conic_tail, edge.tail.variables, 0), (conic_head, edge.head.variables, conic_tail.size)):
        for v in variables:
            r = conic.id_to_range.get(v.id)
            attrs = {k for k, on in v.attributes.items() if on}
            if r is None or attrs - {"symmetric"}:
                return None
            local = triu_columns(v.shape[0]) if attrs else np.arange(v.size)
            if len(r) != (local.max() + 1 if v.size else 0):
                return None
            colmap[v.id] = r.start + shift + local
    size = conic_tail.size + conic_head.size
    rows, cols, vals, b, K, m = [], [], [], [], [], 0
    for con in edge.constraints:
        expr = con.expr
        vs = expr.variables()
        if any(v.id not in colmap for v in vs) or expr.parameters():
            return None
        offsets, o = {}, 0
        for v in vs:
            offsets[v.id], o = o, o + v.size
        try:  # (cvxpy's internal API: should it change, gcsopt compiles the edge)
            T = canonInterface.get_problem_matrix([expr.canonical_form[0]], o, offsets, {CONSTANT_ID: 1},
                                                  {CONSTANT_ID: 0}, expr.size).tocoo()
        except Exception:  # noqa: BLE001
            return None
        r, c = T.row % expr.size, T.row // expr.size  # the tensor: (rows x (entries + 1)), column-major
        const = c == o
        bi = np.zeros(expr.size)
        np.add.at(bi, r[const], T.data[const])
        full = np.concatenate([colmap[v.id] for v in vs]) if vs else np.zeros(0, int)
        rows.append(r[~const] + m)
        cols.append(full[c[~const]])
        vals.append(T.data[~const])
        b.append(bi)
        K.append((cp.Zero, expr.size))
        m += expr.size
    A = np.zeros((m, size))  # (dense, as gcsopt's: a few rows)
    np.add.at(A, (np.concatenate(rows), np.concatenate(cols)), np.concatenate(vals))
    id_to_range = dict(conic_tail.id_to_range)
    for i, r in conic_head.id_to_range.items():
        id_to_range[i] = range(r.start + conic_tail.size, r.stop + conic_tail.size)
    out = ConicEdge(conic_tail, conic_head, size, id_to_range, edge.binary_variable)
    out.c, out.d, out.A, out.b, out.K = np.zeros(size), 0, A, np.concatenate(b), K
    return out


def least_squares_vertex(vertex, x, G, h, D, weight: float):
    """The conic form of the set ``G x >= h`` with the cost ``weight |D x|^2`` on a vertex whose one
    variable is ``x (n,)``, as gcsopt compiles it through cvxpy (an epigraph column t first, then x;
    ``G x - h`` nonnegative; ``(1 + t, 1 - t, 2 D x)`` in a second-order cone), assembled directly: the
    Tee's chain graph has 620 such vertices, 7 ms each through cvxpy."""
    import cvxpy as cp
    import numpy as np
    import scipy.sparse as sp

    G, D = np.asarray(G, dtype=np.float64), np.asarray(D, dtype=np.float64)
    n = x.size
    size = n + 1
    A = np.zeros((G.shape[0] + 2 + D.shape[0], size))
    A[:G.shape[0], 1:] = G
    A[G.shape[0], 0], A[G.shape[0] + 1, 0] = 1.0, -1.0
    A[G.shape[0] + 2:, 1:] = 2.0 * D
    A = sp.csr_matrix(A)
    out = ConicVertex(vertex.name, size, {cp.Variable().id: range(0, 1), x.id: range(1, size)},
                      vertex.binary_variable)
    out.c = np.zeros(size)
    out.c[0] = float(weight)
    out.d = 0.0
    out.A = A
    out.b = np.concatenate((-np.asarray(h, dtype=np.float64), [1.0, 1.0], np.zeros(D.shape[0])))
    out.K = [(cp.NonNeg, G.shape[0]), (cp.SOC, 2 + D.shape[0])]
    return out
