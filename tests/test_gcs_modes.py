"""GCS's contact modes: geometry, the SO(2) and Shor relaxations, the sparse moment blocks and their
conic forms compiled without cvxpy."""
import math
import warnings

import numpy as np
import pytest

pytest.importorskip("gcsopt")

from torchcontact.planners.gcs import ContactMode, PolygonGeometry, SparseMoments, solve_shor
from torchcontact.planners.gcs.relaxation import shortest_path_relaxation
from torchcontact.sdf import tee_vertices

from gcs_cases import BOX, box_planner, mode_constants


def _residuals(q, x):
    """Every constraint of QCQP ``q`` at ``x = [1, y]``: (max |equality|, min inequality)."""
    quad = lambda M: float(x @ M @ x)  # noqa: E731
    eqs = [quad(q.matrix(t)) for _, t in q.eqs] + [float(q.vector(t) @ x) for _, t in q.lin_eqs]
    ins = [quad(q.matrix(t)) for _, t in q.ineqs] + [float(q.vector(t) @ x) for _, t in q.lins]
    return max(abs(v) for v in eqs), min(ins)


def test_geometry_normals_inertia_and_refusals():
    g = PolygonGeometry(BOX)
    np.testing.assert_allclose(g.n, [[0, -1], [1, 0], [0, 1], [-1, 0]], atol=1e-12)
    np.testing.assert_allclose(g.d, 0.1)
    assert g.inertia(1.0) == pytest.approx((0.2 ** 2 + 0.2 ** 2) / 12)
    # the Tee: two concave corners, regions cut back there and clear of the object
    tee = PolygonGeometry(np.asarray(tee_vertices()))
    assert np.nonzero(tee.concave)[0].tolist() == [2, 7] and not tee.convex
    tee.check_regions(0.005, 0.2)
    lo, hi = tee.lam_bounds(0.005)
    assert lo[2] > 0 and hi[1] < 1 and lo[0] == 0 and hi[0] == 1
    # the stem's right side: below the bar, right of the stem, and never under the bar's underside
    A, b = tee.region(1, 0.005)
    assert np.all(A @ np.array([0.03, -0.03]) >= b) and not np.all(A @ np.array([0.03, 0.009]) >= b)
    # a U: a wall's half-plane crosses the slot into the other arm, which one region per face cannot avoid
    U = np.array([[-0.1, -0.1], [0.1, -0.1], [0.1, 0.1], [0.05, 0.1], [0.05, -0.05], [-0.05, -0.05], [-0.05, 0.1],
                  [-0.1, 0.1]])
    u = PolygonGeometry(U)
    for _ in range(2):  # (the second time from the check's cache)
        with pytest.raises(ValueError, match="meets the object"):
            u.check_regions(0.005, 0.3)
    with pytest.raises(ValueError, match="counter-clockwise"):
        PolygonGeometry(BOX[::-1])
    with pytest.raises(ValueError, match="centre of mass"):
        PolygonGeometry(BOX + 0.5)


def test_so2_geodesic_relaxation_is_tight():
    """min sum |x_{k+1} - x_k|^2 on the unit circle between fixed ends: the relaxation returns the
    geodesic (equally spaced angles) with a rank-one moment matrix."""
    from torchcontact.planners.gcs.tightness import so2_qcqp

    d, th = 4, 2.0
    q = so2_qcqp(d, th)
    status, cost, X, y = solve_shor(q)
    assert status == "optimal"
    assert cost == pytest.approx(d * (2 * math.sin(th / (2 * d))) ** 2, rel=1e-5)
    w = np.sort(np.linalg.eigvalsh(X))[::-1]
    assert w[1] / w[0] < 1e-5
    ang = np.arctan2(y[1::2], y[0::2])
    np.testing.assert_allclose(ang, np.linspace(0, th, d + 1), atol=1e-4)


def test_sparse_blocks_match_the_full_moment_matrix():
    """A contact mode with fixed ends: the chain of clique blocks and one full moment matrix with the
    same constraints reach the same bound (Grone's completion theorem), and the clique products only
    tighten it."""
    import cvxpy as cp

    m = ContactMode(PolygonGeometry(BOX), 3, mode_constants(), knots=3, duration=1.0)
    q, I = m.qcqp, m.idx
    ends = ((0, dict(px=0.0, py=0.0, c=1.0, s=0.0)), (-1, dict(px=0.1, py=0.01, c=math.cos(0.1), s=math.sin(0.1))))
    for j, vals in ends:
        for var, val in vals.items():
            q.add_lin_eq("end", {0: -val, I[var][j]: 1.0})
    bounds = {}
    for products in (False, True):
        mom = SparseMoments(q, m.cliques())
        mom.variables(lambda shape, **kw: cp.Variable(shape, **kw))
        prob = cp.Problem(cp.Minimize(mom.cost()), mom.constraints(products=products))
        prob.solve(solver="CLARABEL")
        # Clarabel 0.11 stops the chain one step short of its tolerance (AlmostSolved) on some
        # installs; the bound below is what is checked, to 1e-4, and the planner accepts both too
        assert prob.status in ("optimal", "optimal_inaccurate")
        bounds[products] = prob.value
    status, full, X, y = solve_shor(q, products="none", eq_products=False)
    assert status == "optimal"
    assert bounds[False] == pytest.approx(full, rel=1e-4, abs=1e-7)
    assert bounds[True] >= bounds[False] * (1 - 1e-4) - 1e-7  # to the same tolerance


def test_shared_conic_forms_give_the_relaxations_of_unshared_graphs():
    """The graphs of one problem share their modes' conic forms (conic_cache.py): the candidates' graph,
    the chain graph, a restriction and a two-layer graph (whose layers share within it) have the bounds,
    flows and relaxed values they have when each compiles its own, and a vertex that shares builds no
    constraints of its own."""
    from torchcontact.planners.gcs.planner import _relaxed_values

    args = (np.zeros(3), np.array([-0.2, 0.0]), np.array([0.2, 0.1, 0.6]))
    kw = dict(tol_gap_abs=1e-7, tol_gap_rel=1e-7, tol_feas=1e-7)
    path = box_planner(contact_knots=3).one_push_paths(*args)[0]
    graphs = [dict(), dict(pin=True, chains=True), dict(path=path), dict(layers=2)]
    out = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for shared in (False, True):
            p1, p2 = box_planner(contact_knots=3), box_planner(contact_knots=3, mode_copies=2)
            cache = {} if shared else None
            p1._conic_cache = p2._conic_cache = cache  # (the two-layer graph's k equals the one-layer one's)
            for j, g in enumerate(graphs):
                g = dict(g)
                p = p2 if g.pop("layers", 1) == 2 else p1
                G, src, tgt, modes, handle, _ = p.build(*args, **g)
                contact = [v for v in G.vertices if v.name.startswith("contact")]
                if shared and j == 1:  # the chain graph's contact modes are lifted: a form of their own
                    assert p.cfg.lifted_rotations and not any(v.reuses for v in contact)
                elif shared and j > 0:
                    assert all(v.reuses and not v.constraints for v in contact)
                if shared and j == 3:  # (its contact modes were all compiled by the earlier graphs)
                    assert sum(e.key is not None and e.key in cache for e in G.edges) > 0
                info = shortest_path_relaxation(G, src, tgt, cycle_cuts="chains" not in g and "path" not in g, **kw)
                assert info["status"] in ("optimal", "optimal_inaccurate")
                names = sorted(modes)
                vals = _relaxed_values([modes[n] for n in names], handle)
                out[shared, j] = (info["value"], {e.name: e.binary_variable.value for e in G.edges}, vals)
    for j in range(len(graphs)):
        (v0, f0, x0), (v1, f1, x1) = out[False, j], out[True, j]
        assert v1 == pytest.approx(v0, rel=1e-9)
        assert f1 == pytest.approx(f0, abs=1e-9)
        for a, b in zip(x0, x1):
            assert (a is None) == (b is None)
            if a is not None:
                for key in a:
                    assert np.allclose(a[key], b[key], atol=1e-8)
    # a vertex that shares a form it can no longer find refuses to compile as an empty set
    p = box_planner(contact_knots=3)
    p._conic_cache = {}
    p.build(*args)[0].to_conic()
    G = p.build(*args)[0]
    p._conic_cache.clear()
    with pytest.raises(RuntimeError, match="shares is gone"):
        G.to_conic()


@pytest.mark.parametrize("lifted", [False, True])
def test_contact_mode_conic_form_without_cvxpy_is_cvxpys(lifted):
    """A contact mode's conic form assembled from its sparse systems (SparseMoments.conic_program) is,
    entry for entry, what gcsopt compiles through cvxpy's reduction chain from the same mode's cvxpy
    constraints: columns, rows, cones, cost."""
    from gcsopt.vertices import ConvexVertex

    p = box_planner()
    k = p.constants(np.zeros(3), np.array([0.2, 0.1, 0.5]), np.array([-0.2, 0.0]))
    mode = ContactMode(p.geom, 1, k, 5, 2.0, lifted=lifted)
    v = ConvexVertex("contact_1")
    mom = mode.add_to(v)  # (a plain gcsopt vertex: cvxpy constraints)
    ref, direct = v.to_conic(), mom.conic_program("contact_1", v.binary_variable)
    assert direct.id_to_range == ref.id_to_range and direct.size == ref.size
    assert [(K.__name__, n) for K, n in direct.K] == [(K.__name__, n) for K, n in ref.K]
    assert np.array_equal(direct.A.toarray(), ref.A)
    assert np.array_equal(direct.b, ref.b) and np.array_equal(direct.c, ref.c) and direct.d == ref.d


def test_edges_and_chain_vertices_compiled_without_cvxpy_are_cvxpys():
    """The continuity edges (affine equalities read from cvxpy's operator trees) and the chain graph's
    free-motion chains (linear set, least-squares cost) assembled without cvxpy's reduction chain are the
    forms gcsopt compiles through it, entry for entry (a chain's epigraph column aside, which has a
    fresh id either way)."""
    import cvxpy as cp
    from gcsopt.edges import ConvexEdge
    from gcsopt.vertices import ConvexVertex

    from torchcontact.planners.gcs.conic_cache import _equality_edge

    p = box_planner(contact_knots=3)
    args = (np.zeros(3), np.array([-0.2, 0.05]), np.array([0.2, 0.1, 0.6]))
    edges = chains = 0
    for kw in (dict(), dict(pin=True, chains=True)):
        G = p.build(*args, **kw)[0]
        conic = {v.name: v.to_conic() for v in G.vertices}
        for e in G.edges:
            direct = _equality_edge(e, conic[e.tail.name], conic[e.head.name])
            ref = ConvexEdge.to_conic(e, conic[e.tail.name], conic[e.head.name])
            assert direct is not None and direct.size == ref.size and direct.id_to_range == ref.id_to_range
            assert [(K.__name__, n) for K, n in direct.K] == [(K.__name__, n) for K, n in ref.K]
            assert np.array_equal(direct.A, ref.A) and np.array_equal(direct.b, ref.b)
            assert np.array_equal(direct.c, ref.c) and direct.d == ref.d
            edges += 1
        for v in (v for v in G.vertices if v.name.startswith("chain")):
            direct = v.to_conic()
            M, h, D, w = v.direct.args[2:]
            twin = ConvexVertex(v.name)
            x = twin.add_variable(v.variables[0].size)
            twin.add_constraint(M @ x >= h)
            twin.add_cost(w * cp.sum_squares(D @ x))
            ref = twin.to_conic()
            assert direct.size == ref.size and direct.id_to_range[v.variables[0].id] == ref.id_to_range[x.id]
            assert [(K.__name__, n) for K, n in direct.K] == [(K.__name__, n) for K, n in ref.K]
            assert np.array_equal(direct.A.toarray(), ref.A) and np.array_equal(direct.b, ref.b)
            assert np.array_equal(direct.c, ref.c) and direct.d == ref.d
            chains += 1
    assert edges > 20 and chains > 2
    # anything else (here: an edge with a cost) is left to gcsopt
    G = p.build(*args)[0]
    e = G.edges[0]
    e.add_cost(cp.sum(e.tail.variables[0]))
    assert _equality_edge(e, e.tail.to_conic(), e.head.to_conic()) is None
    # the graph's own name checks (sets, not gcsopt's list scans) still refuse duplicates
    with pytest.raises(ValueError, match="aleady defined"):
        G.add_vertex(G.vertices[1].name)
    with pytest.raises(ValueError, match="aleady defined"):
        G.add_edge(e.tail, e.head)
    with pytest.raises(ValueError, match="not defined"):
        G.add_edge(e.tail, type(e.head)("elsewhere", None))


def test_moment_systems_products_only_within_a_clique():
    """The linear inequalities' products are rows only for pairs that share a clique: two inequalities
    in two cliques with no common variable give none (and no error), one in each clique of a shared
    variable gives one; ``triu_columns`` indexes a symmetric matrix's upper triangle as np.triu_indices."""
    from torchcontact.planners.gcs.qcqp import QCQP, triu_columns

    q = QCQP()
    x, y, z = q.var("x"), q.var("y"), q.var("z")
    q.add_lin("a", {0: 1.0, x: -1.0})
    q.add_lin("b", {0: 1.0, z: -1.0})
    apart = SparseMoments(q, [[x], [z, y]])
    assert apart._systems(True)[1][0].shape[0] == 2  # the two first-moment rows, no product
    q.add_lin("c", {y: 1.0})
    shared = SparseMoments(q, [[x], [z, y]])
    Ain = shared._systems(True)[1][0]
    assert Ain.shape[0] == 3 + 1  # b and c share the second clique: one product row
    # the product row is b * c = (1 - z) y = y - z y, in the second block over [1, y, z]
    row = Ain[-1].toarray().ravel()[4:]  # (block one: 2 x 2 entries)
    M = row.reshape(3, 3, order="F")
    assert M[0, 1] + M[1, 0] == pytest.approx(1.0) and M[1, 2] + M[2, 1] == pytest.approx(-1.0)
    assert np.count_nonzero(M) == 2
    for n in (1, 4):
        M = np.zeros((n, n))
        a, b = np.triu_indices(n)
        M[a, b] = M[b, a] = np.arange(len(a))
        assert np.array_equal(triu_columns(n), M.reshape(-1, order="F"))


def test_graphs_built_before_any_is_compiled_build_a_modes_rows_once():
    """Every graph of a plan is built before the first is compiled. A later graph's vertex of a mode that
    an earlier one claimed builds no rows, whichever graph is compiled first, and both relaxations are
    those of graphs that compile their own."""
    args = (np.zeros(3), np.array([-0.2, 0.0]), np.array([0.2, 0.1, 0.6]))
    kw = dict(tol_gap_abs=1e-7, tol_gap_rel=1e-7, tol_feas=1e-7)
    p = box_planner(contact_knots=3)
    ref = []
    for pin in (False, True):
        G, src, tgt, *_ = p.build(*args, pin=pin)
        ref.append(shortest_path_relaxation(G, src, tgt, **kw)["value"])
    p._conic_cache = {}
    first, second = p.build(*args), p.build(*args, pin=True)
    c1 = [v for v in first[0].vertices if v.name.startswith("contact")]
    c2 = [v for v in second[0].vertices if v.name.startswith("contact")]
    assert all(v.direct is not None and not v.reuses for v in c1)
    assert all(v.direct is None and v.reuses and not v.constraints for v in c2)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        v2 = shortest_path_relaxation(*second[:3], **kw)["value"]  # compiles the first graph's modes
        v1 = shortest_path_relaxation(*first[:3], **kw)["value"]
    assert v1 == pytest.approx(ref[0], rel=1e-9) and v2 == pytest.approx(ref[1], rel=1e-9)


def test_lifted_turns_hold_on_every_plan_of_the_mode():
    """ContactMode(lifted=True) adds per interval w = lam c_n and the turn (cd, sd) with their laws: a
    trajectory of the quasi-static model (forces and contact points drawn, the pose integrated by the
    mode's own laws) satisfies every row, and a turn that disagrees with its torque violates one."""
    g = PolygonGeometry(BOX)
    k = box_planner().constants(np.zeros(3), np.array([0.3, 0.1, 0.5]), np.array([-0.2, 0.0]))
    rng = np.random.default_rng(3)
    for face in range(4):
        m = ContactMode(g, face, k, knots=6, duration=1.0, lifted=True)
        I, q, N = m.idx, m.qcqp, m.knots
        assert {"w", "cd", "sd"} <= set(I) and len(m.cliques()[0]) == 15  # a 16 x 16 block with the constant
        a, b = m.h / k.f_max ** 2, m.h / k.tau_max ** 2
        v, e, t, nin = g.vertices[face], g.e[face], g.t[face], -g.n[face]
        x = np.zeros(q.n + 1)
        x[0] = 1.0
        th, p = rng.uniform(-np.pi, np.pi), rng.uniform(-0.2, 0.2, 2)
        for j in range(N):
            lam = rng.uniform(0, 1)
            x[[I["lam"][j], I["c"][j], I["s"][j], I["px"][j], I["py"][j]]] = lam, np.cos(th), np.sin(th), *p
            if j == N - 1:
                break
            cn = rng.uniform(0, 2 * k.f_max)
            cf = rng.uniform(-k.finger_friction, k.finger_friction) * cn
            fB = cn * nin + cf * t
            pc = v + lam * e
            tau = float(pc[0] * fB[1] - pc[1] * fB[0])
            if abs(b * tau) > 0.8:  # (a turn of at most 53 degrees per step: the torque law needs |sd| <= 1)
                scale = 0.8 / abs(b * tau)
                cn, cf, fB, tau = cn * scale, cf * scale, fB * scale, tau * scale
            R = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
            x[[I["cn"][j], I["cf"][j], I["w"][j]]] = cn, cf, lam * cn
            x[[I["cd"][j], I["sd"][j]]] = np.sqrt(1 - (b * tau) ** 2), b * tau
            th, p = th + np.arcsin(b * tau), p + a * R @ fB
        eq, ineq = _residuals(q, x)
        assert eq < 1e-12 and ineq > -1e-12
        # the same knots with one step's turn of the opposite sense: the lifted rows catch it
        x[I["sd"][1]] *= -1
        assert _residuals(q, x)[0] > 1e-3
