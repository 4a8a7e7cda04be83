"""One conic form per mode and problem, shared by every graph built for that problem.

A plan builds several graphs over the same modes (the candidates' relaxation, the subtour-cut and chain
graphs for the bound, and one restriction per rounded path), and gcsopt turns every vertex into its
conic form through cvxpy's reduction chain, once per graph. For a contact mode that form (its blocks'
PSD cones and a few thousand sparse rows) is the same in each graph: the same face, knots and
constants. Compiled again it cost about a third of the box's relaxation time. Here the first vertex of
a kind compiles it, and later vertices of that kind get a copy of it that points at their own
variables (created in the same order, so matched one to one). Those vertices need no constraints at
all, so the mode's QCQP rows are not built for them either.
"""
from __future__ import annotations

from gcsopt.graphs import GraphOfConvexSets
from gcsopt.edges import ConicEdge, ConvexEdge
from gcsopt.vertices import ConicVertex, ConvexVertex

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

    def to_conic(self, conic_tail, conic_head):
        if self.key is None or self.variables:
            return super().to_conic(conic_tail, conic_head)
        template = self.cache.get(self.key)
        if template is None:
            conic = super().to_conic(conic_tail, conic_head)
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
    shared by several graphs of the same problem."""

    def __init__(self, cache: dict | None = None, directed: bool = True):
        super().__init__(directed)
        self.cache = cache

    def _add_vertex(self, name):
        vertex = SharedConicVertex(name, self.cache)
        self.vertices.append(vertex)
        return vertex

    def _add_edge(self, tail, head):
        edge = SharedConicEdge(tail, head, self.cache)
        self.edges.append(edge)
        return edge
